"""Run outputs: metrics.csv, TensorBoard events and the progress bar."""

from __future__ import annotations

import csv
import io
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

# Columns that always lead metrics.csv, in this order; metric names follow.
LEAD_COLUMNS = [
    "run",
    "seed",
    "env_steps",
    "episodes",
    "updates",
    "train_return",
    "test_return",
    "test_return_std",
    "test_length",
    "test_action_sq",
    "sps",
    "wall_time",
]


def summarize_chunk(metrics: dict[str, np.ndarray]) -> list[dict[str, float]]:
    """Per-run summary of a chunk's metrics (leaves [R, iterations]).

    Counters take their last value; everything else the mean over iterations
    with an update (NaN entries mark iterations without one).
    """
    counters = {"env_steps", "episodes", "updates"}
    runs = next(iter(metrics.values())).shape[0]
    rows = []
    for r in range(runs):
        row = {}
        for name, value in metrics.items():
            v = np.asarray(value[r], dtype=np.float64)
            if name in counters:
                row[name] = int(v[-1])
            else:
                ok = ~np.isnan(v)
                row[name] = float(v[ok].mean()) if ok.any() else math.nan
        rows.append(row)
    return rows


class MetricsWriter:
    """Appends one row per run per log point to ``metrics.csv`` (and TensorBoard: one
    folder of events per run, ``tensorboard/<run label>/``, so that TensorBoard shows
    the runs as runs, overlaid on one chart per metric)."""

    def __init__(
        self,
        run_dir: Path,
        run_columns: list[str],
        tensorboard: bool,
        resume: bool = False,
        resumed_from: dict[str, int] | None = None,
    ):
        """``resumed_from``: on a resume, the env step each run (by label) continues
        from; TensorBoard then hides the events an earlier process logged past it (as
        trim_metrics cuts metrics.csv's rows), since the new process logs those steps
        again. Per run, as runs whose episodes end early reach different steps."""
        self.path = run_dir / "metrics.csv"
        self.run_columns = run_columns
        self._fields: list[str] | None = None
        if resume and self.path.exists():
            with self.path.open() as f:
                header = f.readline().strip()
            self._fields = header.split(",") if header else None
        self._tb: dict[str, Any] = {}  # run label -> its open SummaryWriter
        self._open_events = None  # run label -> a new SummaryWriter; None: no TensorBoard
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                print("note: tensorboardX is not installed; no TensorBoard events", file=sys.stderr)
            else:
                resumed = resumed_from or {}
                self._open_events = lambda label: SummaryWriter(
                    str(run_dir / "tensorboard" / label),
                    purge_step=resumed[label] + 1 if label in resumed else None,
                )

    def _events(self, label: str):
        """The run's TensorBoard writer, opened at its first row."""
        if label not in self._tb:
            self._tb[label] = self._open_events(label)
        return self._tb[label]

    def _extend_header(self, names: list[str]) -> None:
        """Add columns that a resumed run's rows have and the file's header lacks (a
        metric of an option turned on at the resume): rewritten, the older rows empty
        there."""
        with self.path.open(newline="") as f:
            old = list(csv.DictReader(f))
        self._fields = self._fields + names
        with self.path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._fields)
            w.writeheader()
            w.writerows(old)

    def write(self, rows: list[dict[str, Any]], run_labels: list[str]) -> None:
        if not rows:
            return
        names = {k for row in rows for k in row}
        if self._fields is None:
            rest = sorted(names - set(LEAD_COLUMNS) - set(self.run_columns))
            self._fields = LEAD_COLUMNS[:2] + self.run_columns + LEAD_COLUMNS[2:] + rest
            with self.path.open("w", newline="") as f:
                csv.writer(f).writerow(self._fields)
        elif new := sorted(names - set(self._fields)):
            self._extend_header(new)
        with self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._fields)
            for row in rows:
                w.writerow({k: _fmt(row.get(k, "")) for k in self._fields})
        if self._open_events is not None:
            for row, label in zip(rows, run_labels, strict=True):
                events = self._events(label)
                step = int(row["env_steps"])
                for key, value in row.items():
                    if (
                        isinstance(value, int | float)
                        and key not in ("run", "seed")
                        and not (isinstance(value, float) and math.isnan(value))
                    ):
                        events.add_scalar(key, value, step)
                events.flush()

    def close(self) -> None:
        for events in self._tb.values():
            events.close()


def _fmt(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return v


class Progress:
    """A tqdm bar over env steps per run, or plain lines when not on a terminal."""

    def __init__(self, total: int, initial: int, enabled: bool):
        self._bar = None
        if enabled:
            from tqdm import tqdm

            self._bar = tqdm(
                total=total,
                initial=initial,
                unit="step",
                dynamic_ncols=True,
                file=sys.stderr,
                smoothing=0.3,
            )
        self._last = initial

    def update(self, env_steps: int, sps: float, median_test: float | None) -> None:
        if self._bar is None:
            return
        self._bar.update(max(0, env_steps - self._last))
        self._last = env_steps
        post = {"SPS": f"{sps:,.0f}"}
        if median_test is not None and not math.isnan(median_test):
            post["test"] = f"{median_test:.1f}"
        self._bar.set_postfix(post, refresh=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def trim_metrics(path: Path, episodes: int) -> None:
    """Drop the rows of ``metrics.csv`` logged after a checkpoint (and any torn last line).

    A run killed after its latest checkpoint, or resumed from an older one (an
    unreadable newest step, ``--step``), has logged chunks that the resumed run
    logs again; rows are matched by the ``episodes`` counter, which every run
    shares: pass that of the state actually restored.
    """
    path = Path(path)
    if not path.is_file():
        return
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    header, body = rows[0], rows[1:]
    if "episodes" not in header:
        return
    col = header.index("episodes")
    keep = []
    for row in body:
        if len(row) != len(header):
            continue
        try:
            if int(float(row[col])) <= episodes:
                keep.append(row)
        except ValueError:
            continue
    if len(keep) == len(body):
        return
    buf = io.StringIO()
    csv.writer(buf).writerows([header, *keep])
    tmp = path.with_suffix(".csv.tmp")
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)
