"""The records of a run: a CSV of losses and metrics, TensorBoard event files, the progress bar.

Only rank 0 writes (a :class:`RunLog` created with ``enabled=False`` does nothing). A resumed run
first drops the rows past its checkpoint's step (and those of an evaluation at that step that it
runs again), so the CSV and TensorBoard (``purge_step``) hold one value per step and tag, as an
uninterrupted run would.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import warnings
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchvision_pose.engine.checkpoint import _temporary

__all__ = ["RunLog", "ProgressBar", "read_metrics_csv"]

_FIELDS = ("step", "tag", "value")


class RunLog:
    """Appends scalars to ``folder/metrics.csv`` (columns ``step, tag, value``) and to TensorBoard
    event files in ``folder/tensorboard``.

    Args:
        folder: the run folder.
        enabled: ``False`` on ranks other than 0.
        start_step: rows with a larger step are dropped (a resumed run's checkpoint step).
        rerun_prefix: the tags (e.g. ``"val/"``) of an evaluation at ``start_step`` that the resumed
            run does again (its checkpoint was saved before the evaluation was, see
            :func:`~torchvision_pose.engine.trainer.fit`): their rows at ``start_step`` are dropped
            too, so the evaluation's values are not recorded twice.
        tensorboard: write event files (needs the ``tensorboard`` package; skipped with a warning
            when it is missing).
    """

    def __init__(self, folder: str | os.PathLike, *, enabled: bool = True, start_step: int = 0,
                 rerun_prefix: str | None = None, tensorboard: bool = True) -> None:
        self.folder = Path(folder)
        self.enabled = enabled
        self.csv_path = self.folder / "metrics.csv"
        self._writer = None
        self._file = None
        if not enabled:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        rows = []
        if self.csv_path.exists():
            # A crash mid-write can leave a torn last row; it is dropped (with a warning), like every
            # row logged after the checkpoint the run resumes from.
            rows, torn = _read_rows(self.csv_path, skip_malformed=True)
            rows = [r for r in rows if r["step"] < start_step or (
                r["step"] == start_step and not (rerun_prefix and r["tag"].startswith(rerun_prefix)))]
            if torn:
                warnings.warn(f"{self.csv_path}: dropped {len(torn)} malformed row(s) (lines {torn[:5]}), "
                              f"as a crash while writing leaves them", RuntimeWarning, stacklevel=2)
        # Rewritten through a temporary file: a crash meanwhile leaves the old log, not a truncated one.
        # The checkpoint's temporary name: a start in the folder sweeps what a crash left of either.
        tmp = _temporary(self.csv_path, str(os.getpid()))
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(_FIELDS)
            w.writerows((r["step"], r["tag"], repr(float(r["value"]))) for r in rows)
        os.replace(tmp, self.csv_path)
        self._file = open(self.csv_path, "a", newline="")
        self._csv = csv.writer(self._file)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as e:  # the 'engine' extra is optional
                warnings.warn(f"TensorBoard logging disabled ({e}); install tensorboard to enable it",
                              RuntimeWarning, stacklevel=2)
            else:
                # Events from the start step on are purged (a new run in a reused folder, step 0,
                # drops an earlier attempt's), and the rows kept at the start step are written again:
                # TensorBoard purges whole steps, not the rerun's tags alone.
                self._writer = SummaryWriter(str(self.folder / "tensorboard"), purge_step=start_step)
                for r in rows:
                    if r["step"] == start_step:
                        self._writer.add_scalar(r["tag"], float(r["value"]), int(r["step"]))

    def scalars(self, step: int, values: Mapping[str, float], prefix: str = "") -> None:
        """Record ``values`` at ``step``, each under ``prefix + name``."""
        if not self.enabled or self._file is None:
            return
        for name, value in values.items():
            tag = f"{prefix}{name}"
            self._csv.writerow((int(step), tag, repr(float(value))))
            if self._writer is not None:
                self._writer.add_scalar(tag, float(value), int(step))
        self._file.flush()

    def text(self, tag: str, text: str, step: int = 0) -> None:
        """Record a text (e.g. the configuration) in TensorBoard."""
        if self.enabled and self._writer is not None:
            self._writer.add_text(tag, text, step)

    def close(self) -> None:
        """Flush and close the files."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def read_metrics_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of a run's ``metrics.csv`` as dicts with ``step`` (int), ``tag`` and ``value``
    (float).

    Raises:
        ValueError: a row that is not ``step,tag,value`` (the message names the file and line).
    """
    return _read_rows(Path(path), skip_malformed=False)[0]


def _read_rows(path: Path, skip_malformed: bool) -> tuple[list[dict[str, Any]], list[int]]:
    # The rows, and the line numbers of the malformed ones (skipped, or raised on).
    rows, bad = [], []
    with open(path, newline="") as f:
        for line, r in enumerate(csv.DictReader(f), start=2):
            try:
                rows.append({"step": int(r["step"]), "tag": str(r["tag"]), "value": float(r["value"])})
            except (TypeError, ValueError):
                if not skip_malformed:
                    raise ValueError(f"{path}: line {line} is not a row 'step,tag,value', instead got "
                                     f"{[v for v in r.values() if v is not None]}") from None
                bad.append(line)
    return rows, bad


class ProgressBar:
    """A ``tqdm`` bar over optimizer steps showing running-mean losses (last ``window`` steps)
    and throughput; no bar when disabled (``--no-progress``), and :meth:`write` prints only when
    ``echo`` (rank 0)."""

    def __init__(self, total: int, initial: int = 0, *, enabled: bool = True, echo: bool = True,
                 window: int = 20, desc: str = "train") -> None:
        self._bar = None
        self.echo = echo
        self._hist: dict[str, deque[float]] = {}
        self.window = window
        if enabled:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, unit="it", dynamic_ncols=True,
                             file=sys.stderr, mininterval=0.5)

    def update(self, losses: Mapping[str, float], images_per_s: float) -> None:
        """Advance by one step, with its loss values and throughput."""
        for k, v in losses.items():
            self._hist.setdefault(k, deque(maxlen=self.window)).append(v)
        if self._bar is None:
            return
        shown = {k.removeprefix("loss_"): f"{sum(v) / len(v):.3g}" for k, v in self._hist.items()
                 if all(math.isfinite(x) for x in v)}
        shown["img/s"] = f"{images_per_s:.1f}"
        self._bar.set_postfix(shown, refresh=False)
        self._bar.update(1)

    def write(self, message: str) -> None:
        """Print a line without breaking the bar."""
        if self._bar is not None:
            self._bar.write(message, file=sys.stderr)
        elif self.echo:
            print(message, file=sys.stderr)

    def close(self) -> None:
        """Close the bar."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
