import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from engine_toys import ToyDataset  # noqa: E402

from torchvision_pose.engine.data import (
    EpochSampler,
    SeededDataset,
    ShardSampler,
    build_eval_loader,
    build_train_loader,
    sample_seed,
)


def test_epoch_order_depends_on_seed_and_epoch_only():
    a = EpochSampler(10, batch_size=2, seed=3)
    b = EpochSampler(10, batch_size=2, seed=3)
    assert a.order(1) == b.order(1) != a.order(2)
    assert sorted(a.order(0)) == list(range(10))
    assert EpochSampler(10, batch_size=2, seed=4).order(1) != a.order(1)


def test_start_batch_skips_consumed_batches():
    s = EpochSampler(10, batch_size=2, seed=0)
    s.set_epoch(2)
    full = list(s)
    s.set_epoch(2, start_batch=3)
    assert list(s) == full[6:]
    assert len(s) == 4 and s.batches_per_epoch == 5


def test_ranks_split_the_global_batch():
    single = EpochSampler(9, batch_size=4, seed=1)
    ranks = [EpochSampler(9, batch_size=2, seed=1, rank=r, world_size=2) for r in range(2)]
    single.set_epoch(0)
    for r in ranks:
        r.set_epoch(0)
    one = [i for i, _ in single]
    per_rank = [[i for i, _ in r] for r in ranks]
    assert single.batches_per_epoch == ranks[0].batches_per_epoch == 2
    for step in range(2):
        global_batch = one[4 * step: 4 * step + 4]
        assert sorted(global_batch) == sorted(per_rank[0][2 * step: 2 * step + 2] + per_rank[1][2 * step: 2 * step + 2])


def test_too_small_dataset_is_a_clear_error():
    with pytest.raises(ValueError, match=r"holds 3 images, fewer than one global batch \(batch_size 2 x 2"):
        EpochSampler(3, batch_size=2, world_size=2)


def test_augmentation_is_reproducible_across_workers_and_resume():
    ds = ToyDataset(6)
    s = EpochSampler(6, batch_size=2, seed=0)

    def epoch_images(workers, start_batch=0):
        s.set_epoch(1, start_batch)
        return [torch.stack(images) for images, _ in build_train_loader(ds, s, workers=workers)]

    reference = epoch_images(0)
    torch.rand(5)  # the global stream must not matter
    assert all(torch.equal(a, b) for a, b in zip(reference, epoch_images(1)))
    assert all(torch.equal(a, b) for a, b in zip(reference[1:], epoch_images(0, start_batch=1)))


def test_seeded_dataset_restores_the_global_rng():
    ds = SeededDataset(ToyDataset(2))
    state = torch.get_rng_state()
    ds[(0, 5)]
    assert torch.equal(torch.get_rng_state(), state)
    with pytest.raises(TypeError, match=r"\(index, sample_seed\) keys"):
        ds[0]


def test_eval_shards_cover_each_image_once():
    shards = [list(ShardSampler(5, rank=r, world_size=2)) for r in range(2)]
    assert sorted(i for s in shards for i, _ in s) == list(range(5))
    images, targets = next(iter(build_eval_loader(ToyDataset(3), batch_size=2)))
    assert len(images) == 2 and targets[1]["index"] == 1


def test_sample_seed_is_63_bit_and_spread():
    seeds = {sample_seed(0, e, i) for e in range(3) for i in range(50)}
    assert len(seeds) == 150 and all(0 <= s < 2 ** 63 for s in seeds)


def test_open_dataset_names_what_is_missing(tmp_path):
    from torchvision_pose.engine.data import _ycbv_image_set, open_dataset

    with pytest.raises(FileNotFoundError, match=f"dataset folder {tmp_path / 'nope'} does not exist"):
        open_dataset("bop", tmp_path / "nope", "test")
    with pytest.raises(ValueError, match="dataset kind must be"):
        open_dataset("coco", tmp_path, "test")
    (tmp_path / "image_sets").mkdir()
    (tmp_path / "image_sets" / "keyframe.txt").write_text("0048/000001\n")
    assert _ycbv_image_set(str(tmp_path), "keyframe") == str(tmp_path / "image_sets" / "keyframe.txt")
    assert _ycbv_image_set(str(tmp_path), "all") is None
    assert _ycbv_image_set(str(tmp_path), "data_syn") == "data_syn"  # a folder, passed by name
    with pytest.raises(FileNotFoundError, match=r"image sets there: \['keyframe'\]"):
        _ycbv_image_set(str(tmp_path), "train")


def test_engine_exports_load_lazily():
    import torchvision_pose.engine as engine

    assert engine.TrainConfig().batch_size == 2
    assert callable(engine.train) and callable(engine.load_trained_model)
    with pytest.raises(AttributeError):
        engine.nothing_here
