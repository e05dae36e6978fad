import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from engine_toys import ToyDataset, ToyModel  # noqa: E402

from torchvision_pose.engine.checkpoint import capture_rng_state, restore_rng_state
from torchvision_pose.engine.data import EpochSampler, build_train_loader
from torchvision_pose.engine.errors import NonFiniteLossError
from torchvision_pose.engine.run_log import RunLog, read_metrics_csv
from torchvision_pose.engine.trainer import (
    FitResult,
    build_lr_scheduler,
    build_optimizer,
    fit,
    flush_subnormals_to_zero,
    lr_factor,
    make_grad_scaler,
    resolve_amp_dtype,
    subnormals_flushed,
)


def test_flush_subnormals_to_zero():
    tiny = torch.finfo(torch.float32).tiny
    x = torch.tensor([tiny])
    assert not subnormals_flushed() and (x / 4).item() > 0  # torch's default keeps subnormals
    assert flush_subnormals_to_zero()  # x86-64 with SSE3, as every CI machine here
    assert subnormals_flushed() and (x / 4).item() == 0.0
    assert (x * 4).item() == pytest.approx(4 * tiny)  # normal floats are untouched


class TestLrFactor:
    def test_warmup_is_linear_from_warmup_factor(self):
        f = [lr_factor(s, total_steps=100, schedule="constant", warmup_iters=10, warmup_factor=0.1) for s in range(12)]
        assert f[0] == pytest.approx(0.1) and f[5] == pytest.approx(0.55) and f[10] == f[11] == 1.0

    def test_warmup_is_capped_at_a_tenth_of_the_run(self):
        assert lr_factor(2, total_steps=20, schedule="constant", warmup_iters=100, warmup_factor=0.0) == 1.0

    def test_multistep_milestones_are_fractions(self):
        f = [lr_factor(s, total_steps=10, milestones=[0.5, 0.8], gamma=0.1) for s in (4, 5, 7, 8, 9)]
        assert f == pytest.approx([1.0, 0.1, 0.1, 0.01, 0.01])

    def test_cosine_closed_form(self):
        for s in (0, 3, 9):
            expected = 0.5 * (1 + math.cos(math.pi * s / 10))
            assert lr_factor(s, total_steps=10, schedule="cosine") == pytest.approx(expected)

    def test_unknown_schedule(self):
        with pytest.raises(ValueError, match="schedule must be"):
            lr_factor(0, total_steps=3, schedule="poly")


def test_amp_dtypes():
    cpu = torch.device("cpu")
    assert resolve_amp_dtype(cpu, False) is None
    assert resolve_amp_dtype(cpu, True, "auto") is torch.bfloat16
    with pytest.raises(ValueError, match="'fp16' needs a GPU"):
        resolve_amp_dtype(cpu, True, "fp16")
    assert make_grad_scaler(cpu, torch.bfloat16) is None


def test_no_trainable_parameter_is_a_clear_error():
    m = torch.nn.Linear(2, 2).requires_grad_(False)
    with pytest.raises(ValueError, match="no parameter requires a gradient"):
        build_optimizer(m.parameters())


def _setup(seed=0, nan_at=None, total=6, nan_grad_at=None):
    torch.manual_seed(seed)
    model = ToyModel(nan_at=nan_at, noisy=True, nan_grad_at=nan_grad_at)
    opt = build_optimizer(model.parameters(), lr=0.01)
    sched = build_lr_scheduler(opt, total_steps=total, schedule="cosine", warmup_iters=2)
    sampler = EpochSampler(5, batch_size=2, seed=seed)  # 2 batches per epoch: crosses epochs
    return model, opt, sched, sampler, build_train_loader(ToyDataset(5), sampler)


def test_resume_matches_an_uninterrupted_run(tmp_path):
    model, opt, sched, sampler, loader = _setup()
    full = fit(model, opt, sched, loader, sampler, total_steps=6, progress=False)
    reference = {k: v.clone() for k, v in model.state_dict().items()}

    saved = {}

    def on_checkpoint(step, metrics):
        if step == 3:
            saved.update(model=dict(m1.state_dict()), opt=o1.state_dict(), sched=s1.state_dict(),
                         rng=capture_rng_state())
            torch.save(saved, tmp_path / "c.pt")

    m1, o1, s1, sp1, l1 = _setup()
    with pytest.raises(KeyboardInterrupt):
        def interrupt_after_checkpoint(step, metrics):
            on_checkpoint(step, metrics)
            if step == 3:
                raise KeyboardInterrupt
        fit(m1, o1, s1, l1, sp1, total_steps=6, checkpoint_every=1, on_checkpoint=interrupt_after_checkpoint,
            progress=False)

    torch.manual_seed(123)  # a fresh process: another RNG state until the checkpoint's is restored
    m2, o2, s2, sp2, l2 = _setup(seed=0)
    state = torch.load(tmp_path / "c.pt", weights_only=True)
    m2.load_state_dict(state["model"])
    o2.load_state_dict(state["opt"])
    s2.load_state_dict(state["sched"])
    restore_rng_state(state["rng"])
    resumed = fit(m2, o2, s2, l2, sp2, total_steps=6, start_step=3, progress=False)
    assert resumed.step == full.step == 6
    assert resumed.losses == full.losses
    for k, v in m2.state_dict().items():
        assert torch.equal(v, reference[k]), k


def test_a_resumed_runs_checkpoints_keep_the_last_evaluation_until_the_next(tmp_path):
    def run(start_step, metrics=None):
        model, opt, sched, sampler, loader = _setup(total=8)
        held = {}
        fit(model, opt, sched, loader, sampler, total_steps=8, start_step=start_step, eval_every=4,
            on_evaluate=lambda step: {"step": float(step)}, checkpoint_every=1,
            on_checkpoint=lambda step, result: held.update({step: dict(result.metrics)}), progress=False,
            metrics=metrics)
        return held

    full = run(0)
    assert full[3] == {} and full[5] == full[7] == {"step": 4.0} and full[8] == {"step": 8.0}
    resumed = run(5, metrics=full[5])  # what the checkpoint at step 5 holds
    assert {s: resumed[s] for s in (6, 7, 8)} == {s: full[s] for s in (6, 7, 8)}


def _evaluation_fails(step):
    raise RuntimeError("CUDA out of memory in the evaluation")


def test_an_evaluation_that_fails_loses_no_checkpoint(tmp_path):
    # The final step evaluates and saves: the weights are saved before the evaluation runs.
    model, opt, sched, sampler, loader = _setup(total=4)
    saved = []

    with pytest.raises(RuntimeError, match="out of memory in the evaluation"):
        fit(model, opt, sched, loader, sampler, total_steps=4, eval_every=0, on_evaluate=_evaluation_fails,
            checkpoint_every=0, on_checkpoint=lambda step, result: saved.append(step), progress=False)
    assert saved == [4]


def test_a_resume_after_a_failed_evaluation_runs_it_first_also_when_no_step_is_left(tmp_path):
    # The checkpoint saved before the failing evaluation is marked; a resume from it evaluates
    # that step before anything else, and saves again with the metrics (not the stale ones).
    model, opt, sched, sampler, loader = _setup(total=4)
    saved = []

    with pytest.raises(RuntimeError, match="out of memory"):
        fit(model, opt, sched, loader, sampler, total_steps=4, eval_every=2, on_evaluate=_evaluation_fails,
            checkpoint_every=2, metrics={"old": 1.0}, progress=False,
            on_checkpoint=lambda step, result: saved.append((step, result.evaluation_pending, dict(result.metrics))))
    assert saved == [(2, True, {"old": 1.0})]
    for total, trained in ((2, 0), (4, 2)):  # at the end; midway
        model, opt, sched, sampler, loader = _setup(total=4)
        evaluated, saved = [], []
        resumed = fit(model, opt, sched, loader, sampler, total_steps=total, start_step=2, eval_every=2,
                      on_evaluate=lambda step: evaluated.append(step) or {"step": float(step)}, checkpoint_every=2,
                      on_checkpoint=lambda step, result: saved.append((step, result.evaluation_pending,
                                                                       dict(result.metrics))),
                      metrics={"old": 1.0}, evaluate_first=True, progress=False)
        assert evaluated[0] == 2 and resumed.step == total and len(resumed.step_times) == trained
        assert saved[0] == (2, False, {"step": 2.0})
        assert resumed.metrics == {"step": float(total)}
    # Not marked: no evaluation before the first step, as before.
    model, opt, sched, sampler, loader = _setup(total=4)
    evaluated = []
    fit(model, opt, sched, loader, sampler, total_steps=4, start_step=2, eval_every=2,
        on_evaluate=lambda step: evaluated.append(step) or {}, progress=False)
    assert evaluated == [4]


def test_nonfinite_loss_stops_naming_the_term(tmp_path):
    model, opt, sched, sampler, loader = _setup(nan_at=2)
    with pytest.raises(NonFiniteLossError) as e:
        fit(model, opt, sched, loader, sampler, total_steps=6, diagnostic_dir=tmp_path, progress=False)
    err = e.value
    assert err.terms == ["loss_b"] and err.step == 2
    assert "loss term loss_b became non-finite (loss_b=nan) at step 2 (epoch 1" in str(err)
    diag = torch.load(err.diagnostic, weights_only=True)
    assert diag["nonfinite_terms"] == ["loss_b"] and math.isfinite(diag["losses"]["loss_a"])
    assert len(diag["images"]) == 2 and "value" in diag["targets"][0]
    assert all(torch.isfinite(p).all() for p in model.parameters())  # no update was made with it


def test_nonfinite_gradient_stops_before_the_update(tmp_path):
    # Every loss term finite, the gradient NaN: clip_grad_norm_ would spread the NaN into every
    # gradient; the step must not be taken, nor a checkpoint written after it.
    model, opt, sched, sampler, loader = _setup(nan_grad_at=2)
    saved = []
    with pytest.raises(NonFiniteLossError) as e:
        fit(model, opt, sched, loader, sampler, total_steps=6, diagnostic_dir=tmp_path, clip_grad_norm=1.0,
            checkpoint_every=1, on_checkpoint=lambda step, result: saved.append(step), progress=False)
    err = e.value
    assert err.terms == ["gradient"] and err.step == 2 and saved == [1, 2]
    assert "the gradient became non-finite (norm nan) at step 2" in str(err)
    assert "every loss term was finite (loss_a=" in str(err)
    assert "no update was made with it, and the last checkpoint is as it was" in str(err)
    assert torch.load(err.diagnostic, weights_only=True)["nonfinite_terms"] == ["gradient"]
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_unclipped_nonfinite_gradient_is_never_checkpointed_or_evaluated(tmp_path):
    # Without clipping the norm is not computed: the NaN update is made, and the weights check
    # before the next evaluation and checkpoint stops the run with the last good ones kept.
    model, opt, sched, sampler, loader = _setup(nan_grad_at=2)
    saved, evaluated = [], []
    with pytest.raises(NonFiniteLossError) as e:
        fit(model, opt, sched, loader, sampler, total_steps=6, checkpoint_every=1, eval_every=1,
            on_evaluate=lambda step: evaluated.append(step) or {},
            on_checkpoint=lambda step, result: saved.append(step), progress=False)
    assert e.value.terms == ["parameters"] and e.value.step == 3
    assert saved == [1, 1, 2, 2] and evaluated == [1, 2]  # before and after each evaluation
    assert "neither an evaluation nor the checkpoint of this step was made" in str(e.value)


def test_nonfinite_weights_are_not_checkpointed(tmp_path):
    # A finite loss and gradient, but a step that overflows the weights (as too large a learning
    # rate would): the checkpoint after it must not replace the last good one.
    model, opt, sched, sampler, loader = _setup()

    def overflow(optimizer, args, kwargs):
        with torch.no_grad():
            model.lin.weight.fill_(float("inf"))

    opt.register_step_post_hook(overflow)
    saved = []
    with pytest.raises(NonFiniteLossError) as e:
        fit(model, opt, sched, loader, sampler, total_steps=6, checkpoint_every=1,
            on_checkpoint=lambda step, result: saved.append(step), progress=False)
    assert saved == [] and e.value.terms == ["parameters"] and e.value.step == 1
    assert "parameters became non-finite at step 1 (lin.weight" in str(e.value)
    assert "the last checkpoint is as it was" in str(e.value)


def test_log_csv_clip_and_bf16_autocast(tmp_path):
    model, opt, sched, sampler, loader = _setup()
    log = RunLog(tmp_path, tensorboard=True)
    out = fit(model, opt, sched, loader, sampler, total_steps=4, log=log, log_every=2, clip_grad_norm=0.5,
              amp_dtype=torch.bfloat16, progress=False)
    log.close()
    rows = read_metrics_csv(tmp_path / "metrics.csv")
    assert sorted({r["step"] for r in rows}) == [2, 4]
    tags = {r["tag"] for r in rows}
    assert {"train/loss_a", "train/loss_b", "train/loss", "train/lr", "train/grad_norm", "train/images_per_s"} <= tags
    assert math.isfinite(out.losses["loss_a"]) and len(out.step_times) == 4
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tensorboard").iterdir())
    # a resumed run at step 2 drops the rows after it
    RunLog(tmp_path, start_step=2, tensorboard=False).close()
    assert {r["step"] for r in read_metrics_csv(tmp_path / "metrics.csv")} == {2}


def test_a_resume_that_reruns_the_start_steps_evaluation_drops_only_its_rows(tmp_path):
    # The checkpoint at step 4 was saved before its evaluation, whose rows may be logged already
    # (the checkpoint after it failed): the resumed run evaluates again, and each tag keeps one value.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = RunLog(tmp_path, tensorboard=True)
    for step in (2, 4):
        log.scalars(step, {"loss": 1.0 / step}, prefix="train/")
        log.scalars(step, {"auc": 10.0 * step}, prefix="val/")
    log.close()
    log = RunLog(tmp_path, start_step=4, rerun_prefix="val/", tensorboard=True)
    assert read_metrics_csv(tmp_path / "metrics.csv") == [
        {"step": 2, "tag": "train/loss", "value": 0.5}, {"step": 2, "tag": "val/auc", "value": 20.0},
        {"step": 4, "tag": "train/loss", "value": 0.25}]
    log.scalars(4, {"auc": 41.0}, prefix="val/")
    log.close()
    assert read_metrics_csv(tmp_path / "metrics.csv")[-1] == {"step": 4, "tag": "val/auc", "value": 41.0}
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert [(e.step, e.value) for e in events.Scalars("val/auc")] == [(2, 20.0), (4, 41.0)]
    assert [(e.step, e.value) for e in events.Scalars("train/loss")] == [(2, 0.5), (4, 0.25)]
    # Without a rerun the start step's evaluation stays (a checkpoint saved after it).
    RunLog(tmp_path, start_step=4, tensorboard=False).close()
    assert [r["tag"] for r in read_metrics_csv(tmp_path / "metrics.csv") if r["step"] == 4] == ["train/loss",
                                                                                               "val/auc"]


def test_a_new_run_in_a_reused_folder_drops_the_earlier_attempts_events(tmp_path):
    # An attempt that crashed before its first checkpoint, then the same command again (step 0):
    # the CSV starts empty, and TensorBoard must not show the first attempt's values beside it.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = RunLog(tmp_path, tensorboard=True)
    for step in (1, 2, 3):
        log.scalars(step, {"loss": 10.0 + step}, prefix="train/")
    log.close()
    log = RunLog(tmp_path, tensorboard=True)
    log.scalars(1, {"loss": 1.0}, prefix="train/")
    log.close()
    assert read_metrics_csv(tmp_path / "metrics.csv") == [{"step": 1, "tag": "train/loss", "value": 1.0}]
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert [(e.step, e.value) for e in events.Scalars("train/loss")] == [(1, 1.0)]


def test_a_torn_last_row_of_the_log_is_dropped_on_resume(tmp_path):
    # A crash (power loss, full disk) in the middle of a row leaves "3,train/loss_po": the resumed
    # run drops it with a warning instead of failing on it; reading the file names the line.
    log = RunLog(tmp_path, tensorboard=False)
    log.scalars(2, {"loss": 0.5}, prefix="train/")
    log.close()
    with open(tmp_path / "metrics.csv", "a") as f:
        f.write("3,train/loss_po")
    with pytest.raises(ValueError, match=r"metrics.csv: line 3 is not a row 'step,tag,value', instead got "
                                         r"\['3', 'train/loss_po'\]"):
        read_metrics_csv(tmp_path / "metrics.csv")
    with pytest.warns(RuntimeWarning, match=r"dropped 1 malformed row\(s\) \(lines \[3\]\)"):
        RunLog(tmp_path, start_step=2, tensorboard=False).close()
    assert read_metrics_csv(tmp_path / "metrics.csv") == [{"step": 2, "tag": "train/loss", "value": 0.5}]
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.csv"]  # no temporary file left


def test_step_time_record_excludes_warm_up_and_merges_an_earlier_part():
    assert FitResult(step=0).step_time_record() is None
    assert FitResult(step=0).step_time_record({"steps": 3, "mean_s": 0.5}) == {"steps": 3, "mean_s": 0.5}
    # more than 4 steps: the first two are warm-up
    record = FitResult(step=6, step_times=[9.0, 9.0, 1.0, 2.0, 3.0, 4.0]).step_time_record()
    assert record == {"steps": 4, "mean_s": 2.5}
    merged = FitResult(step=8, step_times=[1.0, 3.0]).step_time_record(record)
    assert merged["steps"] == 6 and merged["mean_s"] == pytest.approx((10.0 + 4.0) / 6, rel=1e-12)
