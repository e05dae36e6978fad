import argparse

import pytest
import yaml

from torchvision_pose.engine.config import (
    TrainConfig,
    add_config_arguments,
    config_from_sources,
    config_to_yaml,
    parse_key_values,
)


def _parse(argv):
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    return vars(parser.parse_args(argv))


def test_flags_hold_only_what_was_typed():
    assert _parse([]) == {}
    ns = _parse(["--batch-size", "4", "--no-non-local", "--milestones", "0.5", "0.8", "--resume"])
    assert ns == {"batch_size": "4", "non_local": False, "milestones": ["0.5", "0.8"], "resume": "last"}


def test_every_field_has_a_flag_and_yaml_round_trip():
    cfg = TrainConfig(batch_size=3, iterations=7, model_kwargs={"trainable_backbone_layers": 2})
    text = config_to_yaml(cfg)
    assert TrainConfig.from_dict(yaml.safe_load(text)) == cfg
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    dests = {a.dest for a in parser._actions}
    assert {f for f in cfg.to_dict()} <= dests


def test_layers_later_wins_and_dash_or_underscore_keys():
    yaml_layer = {"batch-size": 8, "lr": 0.02, "lr_schedule": "cosine"}
    flags = _parse(["--lr", "0.05", "--val-split", "none"])
    cfg = config_from_sources(yaml_layer, flags)
    assert (cfg.batch_size, cfg.lr, cfg.lr_schedule, cfg.val_split) == (8, 0.05, "cosine", None)


def test_the_depth_prior_flag_reaches_the_builder():
    cfg = config_from_sources(_parse(["--pose-depth-prior", "roi"]))
    assert cfg.pose_depth_prior == "roi" and cfg.builder_kwargs()["pose_depth_prior"] == "roi"
    assert TrainConfig().builder_kwargs()["pose_depth_prior"] == "image"


def test_synthetic_size_and_model_kwargs_from_flags():
    cfg = config_from_sources(_parse(["--synthetic-size", "96", "72", "--model-kwargs", "a=1", "b=[1, 2]", "c=x"]))
    assert cfg.synthetic_size == [96, 72]
    assert cfg.model_kwargs == {"a": 1, "b": [1, 2], "c": "x"}
    assert cfg.builder_kwargs()["a"] == 1


@pytest.mark.parametrize(
    "mapping, message",
    [
        ({"batch_sise": 2}, "unknown option 'batch_sise'"),
        ({"batch_size": "two"}, "batch_size must be an integer"),
        ({"amp": "maybe"}, "amp must be true or false"),
        ({"epochs": 2, "iterations": 3}, "give one of epochs and iterations"),
        ({"optimizer": "lion"}, "optimizer must be one of"),
        ({"milestones": [0.9, 0.5]}, "milestones must be increasing fractions"),
        ({"dataset": "bop"}, "needs its root folder"),
        ({"lr": 0}, "lr must be > 0"),
        ({"lr": float("inf")}, r"lr must be a finite number > 0, instead got inf"),
        ({"gamma": -2}, r"gamma must be in \(0, 1\] \(the factor of each milestone\), instead got -2"),
        ({"warmup_factor": -3}, r"warmup_factor must be in \[0, 1\], instead got -3"),
        ({"weight_decay": -1}, r"weight_decay must be a finite number >= 0, instead got -1"),
        ({"momentum": 1.5}, r"momentum must be in \[0, 1\) \(SGD momentum, AdamW beta1\), instead got 1.5"),
        ({"clip_grad_norm": float("nan")}, r"clip_grad_norm must be a finite number > 0, instead got nan"),
        ({"weights_backbone": "ResNet18_Weights.NOPE"},
         r"weights_backbone must name an entry of ResNet18_Weights \(model posercnn_resnet18_fpn\), "
         r"such as 'ResNet18_Weights.IMAGENET1K_V1', instead got 'ResNet18_Weights.NOPE'"),
        ({"model": "posercnn_mobilenet_v3_large_fpn", "weights_backbone": "ResNet18_Weights.IMAGENET1K_V1"},
         r"weights_backbone must name an entry of MobileNet_V3_Large_Weights"),
        ({"weights": "COCO_V1"}, r"weights: model posercnn_resnet18_fpn has no torchvision detector weights"),
        ({"pose_depth_prior": "box"}, r"pose_depth_prior must be one of \('image', 'roi'\), instead got 'box'"),
        ({"pose_parameterization": "direct", "pose_depth_prior": "roi"},
         r"pose_depth_prior='roi' applies to pose_parameterization='roi'; the direct codes have no depth prior"),
    ],
)
def test_bad_options_name_the_option(mapping, message):
    with pytest.raises((ValueError, TypeError), match=message):
        TrainConfig.from_dict(mapping)


def test_a_warm_up_from_zero_is_accepted():
    assert TrainConfig.from_dict({"warmup_factor": 0}).warmup_factor == 0  # as runs recorded it


def test_weights_names_in_both_forms_are_accepted():
    cfg = TrainConfig.from_dict({"model": "posercnn_resnet50_fpn", "weights": "COCO_V1",
                                 "weights_backbone": "ResNet50_Weights.IMAGENET1K_V2"})
    assert cfg.builder_kwargs()["weights"] == "COCO_V1"


def test_to_dict_is_plain_types():
    def plain(v):
        if isinstance(v, dict):
            return all(isinstance(k, str) and plain(x) for k, x in v.items())
        if isinstance(v, list):
            return all(plain(x) for x in v)
        return v is None or isinstance(v, (bool, int, float, str))

    assert plain(TrainConfig().to_dict())


def test_parse_key_values_rejects_missing_equals():
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_key_values(["oops"])


def test_pose_loss_choices_are_the_models():
    from torchvision_pose.engine.config import POSE_LOSSES
    from torchvision_pose.models import POSE_LOSSES as MODEL_POSE_LOSSES

    assert POSE_LOSSES == MODEL_POSE_LOSSES


def test_both_spellings_in_one_source_is_an_error():
    with pytest.raises(ValueError, match="option batch_size is given twice in one source"):
        config_from_sources({"batch_size": 1, "batch-size": 2})
