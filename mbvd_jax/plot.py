"""Learning curves: ``python -m mbvd_jax.plot RUN [RUN ...] --out FILE.png``.

Test return against env steps, as in the paper's figures: for each run
directory (and each sweep point of a sweep), the median over seeds of the
greedy test return with the 25-75% band between seeds. Points come from the
rows of ``metrics.csv`` that carry a ``test_return``; a line is labelled by the
algorithm and env of the run's ``config.yaml`` (plus the sweep values).
"""

from __future__ import annotations

import csv
import itertools
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mbvd_jax import config as C
from mbvd_jax.cli import OneLineParser, UsageError, check_run_dir, prepare_output_file, run_main

# The most curves on one axes whose seeds' own lines are drawn too.
SEED_LINES_UP_TO = 4

# Figure size in inches and resolution: the PNG is FIG_SIZE * DPI pixels.
FIG_SIZE = (7.0, 4.5)
DPI = 120


@dataclass
class Curve:
    """One line: x [P] env steps, and the median and quartiles over seeds [P];
    ``runs``, where given, each seed's own evaluations (env steps [E_s], values
    [E_s]), drawn thin under the median (they may run past its last point)."""

    label: str
    steps: np.ndarray
    median: np.ndarray
    low: np.ndarray
    high: np.ndarray
    seeds: int
    runs: tuple[tuple[np.ndarray, np.ndarray], ...] = ()


def cell_number(text: str | None) -> float:
    """A metrics.csv cell as a float; NaN where it is empty or missing."""
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


# What a curve can show: the evaluations' columns of metrics.csv, and their axis labels.
METRICS = {"test_return": "test return", "test_win_rate": "test win rate"}


def read_test_returns(
    metrics: Path, sweep_keys: list[str], column: str = "test_return"
) -> dict[tuple[str, ...], dict[str, np.ndarray]]:
    """The evaluations of a ``metrics.csv``, per sweep point and per run (seed).

    Returns ``{sweep values as logged: {run id: [E, 2]}}``, each row (env steps,
    greedy test return, or the evaluation's ``column``) of one evaluation, in the
    order logged; rows without one (log points between evaluations) are left out.
    UsageError when a needed column is missing or no row has a value.
    """
    with metrics.open(newline="") as f:
        reader = csv.DictReader(f)
        needed = {"run", "env_steps", column, *sweep_keys}
        missing = needed - set(reader.fieldnames or [])
        if missing:
            raise UsageError(f"{metrics} lacks the column(s) {', '.join(sorted(missing))}")
        points: dict[tuple[str, ...], dict[str, list[tuple[float, float]]]] = {}
        for row in reader:
            ret = cell_number(row[column])
            if math.isnan(ret):
                continue
            point = tuple(row[k] for k in sweep_keys)
            points.setdefault(point, {}).setdefault(row["run"], []).append(
                (cell_number(row["env_steps"]), ret)
            )
    if not points:
        raise UsageError(f"{metrics} has no {METRICS[column]}s yet (no evaluation was logged)")
    return {
        point: {run: np.array(series, dtype=np.float64) for run, series in runs.items()}
        for point, runs in points.items()
    }


def quartiles(returns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """25th percentile, median and 75th percentile over seeds of returns [S, P], each [P]."""
    low, median, high = np.percentile(returns, [25, 50, 75], axis=0)
    return low, median, high


def read_curves(run_dir: Path, metric: str = "test_return") -> list[Curve]:
    """The curves of one run directory (one per sweep point) of an evaluation ``metric``."""
    run_dir = Path(run_dir)
    check_run_dir(run_dir)
    metrics = run_dir / "metrics.csv"
    if not metrics.is_file():
        raise UsageError(f"{run_dir} has no metrics.csv")
    cfg = C.from_dict(C.load_yaml(run_dir / "config.yaml"))
    sweep_keys = list(cfg.sweep)
    points = read_test_returns(metrics, sweep_keys, metric)
    base = f"{cfg.algo.upper()} {cfg.env.name}"
    curves = []
    for point, runs in points.items():
        # Every seed is evaluated at the same loop points: align by evaluation
        # index, the x value being the mean env step of the seeds there.
        n = min(len(series) for series in runs.values())
        data = np.array([series[:n] for series in runs.values()])  # [seeds, n, 2]
        low, median, high = quartiles(data[:, :, 1])
        extra = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(sweep_keys, point, strict=True))
        curves.append(
            Curve(
                label=f"{base} ({extra})" if extra else base,
                steps=data[:, :, 0].mean(axis=0),
                median=median,
                low=low,
                high=high,
                seeds=len(runs),
            )
        )
    return curves


def draw_curves(
    ax,
    curves: Sequence[Curve],
    title: str | None = None,
    references: Sequence[tuple[str, float]] = (),
    metric: str = "test_return",
    colors: dict[str, str] | None = None,
) -> None:
    """Draw the curves (median line, 25-75% band) and the reference lines on ``ax``;
    ``colors``: a colour per curve label, so panels of one figure agree. Each seed's
    own line (``Curve.runs``) is drawn thin where the axes hold at most
    :data:`SEED_LINES_UP_TO` curves; past that they would hide the medians."""
    seed_lines = len(curves) <= SEED_LINES_UP_TO
    for c in curves:
        color = (colors or {}).get(c.label)
        # A marker, else a curve of one evaluation would draw nothing.
        (line,) = ax.plot(
            c.steps,
            c.median,
            marker="o",
            markersize=3,
            color=color,
            label=f"{c.label} [{c.seeds} seeds]",
        )
        ax.fill_between(c.steps, c.low, c.high, color=line.get_color(), alpha=0.2, linewidth=0)
        for steps, values in c.runs if seed_lines else ():
            # A seed of one evaluation is a point, which a line alone would not draw.
            marker = "." if len(steps) == 1 else None
            ax.plot(steps, values, color=line.get_color(), alpha=0.3, linewidth=0.6, marker=marker)
    # One dash pattern per reference, so two lines at similar returns stay apart.
    for (label, value), style in zip(references, itertools.cycle(("--", ":", "-.")), strict=False):
        ax.axhline(value, color="0.3", linestyle=style, linewidth=1, label=label)
    ax.set_xlabel("env steps")
    seeds = "; thin: each seed" if seed_lines and any(c.runs for c in curves) else ""
    ax.set_ylabel(f"{METRICS[metric]} (median, 25-75%{seeds})")
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out: Path) -> Path:
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # No bbox_inches="tight": the image keeps exactly its figure size times DPI pixels.
    fig.savefig(out, dpi=DPI)
    _pyplot().close(fig)
    return out


def plot_curves(
    curves: list[Curve],
    out: Path,
    title: str | None = None,
    references: Sequence[tuple[str, float]] = (),
    metric: str = "test_return",
) -> Path:
    """Draw the curves on one axes into ``out``; ``references`` are (label, return)
    pairs drawn as horizontal dashed lines (e.g. the random policy's return)."""
    fig, ax = _pyplot().subplots(figsize=FIG_SIZE, dpi=DPI)
    draw_curves(ax, curves, title, references, metric)
    return _save(fig, out)


def plot_panels(
    panels: Sequence[tuple[list[Curve], str, Sequence[tuple[str, float]]]],
    out: Path,
    metric: str = "test_return",
) -> Path:
    """One figure of several tasks: a panel per ``(curves, title, references)``, at most
    two a row, each curve label in the same colour in every panel."""
    plt = _pyplot()
    cols = min(2, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(FIG_SIZE[0] * cols, FIG_SIZE[1] * rows), dpi=DPI, squeeze=False
    )
    labels = sorted({c.label for curves, _, _ in panels for c in curves})
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colors = {label: palette[i % len(palette)] for i, label in enumerate(labels)}
    for ax, (curves, title, references) in zip(axes.flat, panels, strict=False):
        draw_curves(ax, curves, title, references, metric, colors)
    for ax in list(axes.flat)[len(panels) :]:
        ax.set_visible(False)
    return _save(fig, out)


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="python -m mbvd_jax.plot",
        description="Test return against env steps: median over seeds with "
        "the 25-75% band, one line per run directory (and sweep point).",
    )
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories")
    p.add_argument("--out", required=True, help="output image (PNG, or any matplotlib format)")
    p.add_argument("--title", help="figure title")
    p.add_argument(
        "--metric",
        choices=list(METRICS),
        default="test_return",
        help="what the curves show (test_win_rate: envs that report wins, SMAX)",
    )
    return p


def check_out(out: Path) -> None:
    """Refuse an output path matplotlib cannot write as named (UsageError)."""
    from matplotlib.backend_bases import FigureCanvasBase

    formats = sorted(FigureCanvasBase.get_supported_filetypes())
    if out.suffix.lower().lstrip(".") not in formats:
        raise UsageError(
            f"--out {out}: unknown image format {out.suffix or '(no suffix)'}; "
            f"valid: {', '.join('.' + f for f in formats)}"
        )
    prepare_output_file(out, "--out")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    check_out(Path(args.out))
    curves = [c for run in args.runs for c in read_curves(Path(run), args.metric)]
    out = plot_curves(curves, Path(args.out), args.title, metric=args.metric)
    print(f"wrote {out} ({len(curves)} curves)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
