"""What a training run's rows cost, fitted from its own metrics.csv (no device needed).

Each row of a reproduction run is one iteration (`run.log_every` at most one
iteration's env steps). Its time is the difference of `wall_time` to the row
before, and the row logs the steps its collection loop ran (`batch_steps`: the
whole env batch's sequential steps) and the mean length of its updates' version
(`update_steps`). An ordinary least-squares fit of the row's time on those, and on
whether the row played a greedy evaluation, splits a row between collection and
updates:

    python benchmarks/row_costs.py results/hopper_3x1/qmix_l08_rolling/metrics.csv
    python benchmarks/row_costs.py results/humanoid_17x1/*/metrics.csv --last 15

A column that is the same in every row (the humanoid's `update_steps`, 250 throughout)
cannot be told from the intercept and is left out of the fit, named as such. Rows of a
resumed run whose `wall_time` restarts (a new process) are skipped, as is the first.
All runs of a program share its rows, so the run axis is reduced: `batch_steps` by its
maximum (the loop runs to the slowest run), `update_steps` by its mean.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

TERMS = ("batch_steps", "update_steps", "evaluation")


def row_table(path: Path) -> dict[str, np.ndarray]:
    """Per-iteration columns of one metrics.csv: ``seconds`` and :data:`TERMS`, [rows]."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no rows")
    missing = [c for c in ("run", "wall_time", "batch_steps") if c not in rows[0]]
    if missing:
        raise ValueError(f"{path}: no column {', '.join(missing)} (logged by later versions)")
    by_run: dict[str, list[dict]] = {}
    for r in rows:
        by_run.setdefault(r["run"], []).append(r)
    runs = sorted(by_run, key=int)
    count = min(len(v) for v in by_run.values())

    def number(text: str | None) -> float:
        try:
            return float(text)
        except (TypeError, ValueError):
            return float("nan")

    out: dict[str, list[float]] = {k: [] for k in ("seconds", *TERMS)}
    first = by_run[runs[0]]
    for i in range(1, count):
        seconds = number(first[i]["wall_time"]) - number(first[i - 1]["wall_time"])
        if not seconds > 0:  # a resumed process's first row, or an unreadable time
            continue
        batch = [number(by_run[k][i].get("batch_steps")) for k in runs]
        update = [number(by_run[k][i].get("update_steps")) for k in runs]
        if np.all(np.isnan(batch)):
            continue
        out["seconds"].append(seconds)
        out["batch_steps"].append(float(np.nanmax(batch)))
        out["update_steps"].append(
            np.nan if np.all(np.isnan(update)) else float(np.nanmean(update))
        )
        out["evaluation"].append(float(first[i].get("test_return", "") != ""))
    return {k: np.asarray(v, float) for k, v in out.items()}


def fit(table: dict[str, np.ndarray]) -> dict:
    """Least squares of ``seconds`` on an intercept and the terms that vary.

    Returns ``{"coef": {term: s per unit}, "intercept": s, "r2": float, "constant":
    [terms left out], "rows": n}``.
    """
    y = table["seconds"]
    if len(y) < 3:
        raise ValueError(f"{len(y)} usable rows: too few to fit")
    used = [t for t in TERMS if np.all(np.isfinite(table[t])) and np.ptp(table[t]) > 0]
    x = np.column_stack([np.ones_like(y)] + [table[t] for t in used])
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    residual = y - x @ beta
    total = ((y - y.mean()) ** 2).sum()
    r2 = 1.0 - (residual**2).sum() / total if total > 0 else float("nan")
    return {
        "coef": dict(zip(used, beta[1:].tolist(), strict=True)),
        "intercept": float(beta[0]),
        "r2": float(r2),
        "constant": [t for t in TERMS if t not in used],
        "rows": len(y),
    }


def describe(path: Path, last: int) -> str:
    table = row_table(path)
    result = fit(table)
    coef = result["coef"]
    lines = [f"{path}: {result['rows']} rows, R^2 {result['r2']:.3f}"]
    lines.append(f"  intercept {result['intercept']:.3f} s")
    for term, value in coef.items():
        lines.append(f"  {term}: {value:.5f} s per unit")
    for term in result["constant"]:
        if np.all(np.isnan(table[term])):
            lines.append(f"  {term}: not logged")
        elif np.all(np.isfinite(table[term])):
            lines.append(f"  {term}: the same in every row ({table[term][0]:g}), in the intercept")
        else:
            lines.append(f"  {term}: missing in some rows, left out")
    tail = {k: v[-last:] for k, v in table.items()}
    median = {
        k: float(np.nanmedian(v)) if np.any(np.isfinite(v)) else np.nan for k, v in tail.items()
    }
    parts = ", ".join(
        f"{term} {median[term]:g} -> {coef[term] * median[term]:.2f} s"
        for term in ("batch_steps", "update_steps")
        if term in coef
    )
    tail_line = f"  last {len(tail['seconds'])} rows: median {median['seconds']:.2f} s"
    lines.append(f"{tail_line}; {parts}" if parts else tail_line)
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("metrics", nargs="+", type=Path, help="metrics.csv files")
    parser.add_argument("--last", type=int, default=30, help="rows the tail's medians span")
    args = parser.parse_args(argv)
    if args.last < 1:
        parser.error(f"--last must be at least 1, got {args.last}")
    for path in args.metrics:
        try:
            print(describe(path, args.last))
        except (OSError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
