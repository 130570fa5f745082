"""What a training run's rows cost, fitted from its own metrics.csv (no device needed).

Each row of a reproduction run is one iteration (`run.log_every` at most one
iteration's env steps). Its time is the difference of `wall_time` to the row
before, and the row logs the steps its collection loop ran (`batch_steps`: the
whole env batch's sequential steps) and the mean length of its updates' version
(`update_steps`). An ordinary least-squares fit of the row's time on those, and on
whether the row played greedy test episodes, splits a row between collection and
updates:

    python benchmarks/row_costs.py results/hopper_3x1/qmix_l08_rolling/metrics.csv
    python benchmarks/row_costs.py results/humanoid_17x1/*/metrics.csv --last 15

Which rows are fitted:
- A process's first row holds its compile and its last row the end of the call (an
  evaluation played on its own, a deadline's stop): both are left out. (A checkpoint's
  save falls in the row after it; the reproductions save only at their end.)
  A process starts at the file's first row and wherever `wall_time` (seconds since the
  process started) falls; a resumed process whose first row came later than the
  previous process's last would not be seen, which a call of minutes never gives.
- Under `run.fused_eval` (read from the `config.yaml` beside the file) an evaluation
  logged on a row plays its episodes in the next row's chunk, so that row is the one
  marked; otherwise the row that logs it. (One due at a checkpoint plays on its own in
  the row that logs it, which the shift misplaces; the reproductions save only at
  their end.) With few evaluation rows their coefficient is little more than those
  rows' residuals: the count is printed beside it.
- A term that is the same in every row (the humanoid's `update_steps`, 250 throughout)
  cannot be told from the intercept and is left out, named as such; a row missing a
  fitted term's value is left out (counted).
All runs of a program share its rows, so the run axis is reduced: `batch_steps` by its
maximum (the loop runs to the slowest run), `update_steps` by its mean.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from mbvd_jax import config as C
from mbvd_jax.plot import cell_number

TERMS = ("batch_steps", "update_steps", "evaluation")


def fused_evaluations(path: Path) -> bool:
    """``run.fused_eval`` of the config beside ``path`` (False where there is none)."""
    config = path.parent / "config.yaml"
    if not config.is_file():
        return False
    run = C.load_yaml(config).get("run") or {}
    if not isinstance(run, dict):
        raise ValueError(f"{config}: run: expected a mapping")
    return bool(run.get("fused_eval", False))


def row_table(path: Path, fused: bool | None = None) -> dict[str, np.ndarray]:
    """Per-iteration columns of one metrics.csv: ``seconds``, ``env_steps`` and
    :data:`TERMS`, [fitted rows]; ``fused``: ``run.fused_eval`` (None: read beside it)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no rows")
    missing = [c for c in ("run", "wall_time", "batch_steps") if c not in rows[0]]
    if missing:
        raise ValueError(f"{path}: no column {', '.join(missing)} (logged by later versions)")
    if fused is None:
        fused = fused_evaluations(path)
    by_run: dict[str, list[dict]] = {}
    for r in rows:
        by_run.setdefault(r["run"], []).append(r)
    runs = sorted(by_run, key=int)
    count = min(len(v) for v in by_run.values())
    first = by_run[runs[0]][:count]
    clock = np.array([cell_number(r["wall_time"]) for r in first])
    starts = np.zeros(count, bool)
    starts[0] = True
    starts[1:] = ~(clock[1:] > clock[:-1])  # the clock fell (or is unreadable): a new process
    ends = np.append(starts[1:], True)
    logged = np.array([r.get("test_return", "") != "" for r in first])
    played = np.append(False, logged[:-1]) if fused else logged

    out: dict[str, list[float]] = {k: [] for k in ("seconds", "env_steps", *TERMS)}
    for i in range(1, count):
        if starts[i] or ends[i]:
            continue
        batch = [cell_number(by_run[k][i].get("batch_steps")) for k in runs]
        update = [cell_number(by_run[k][i].get("update_steps")) for k in runs]
        out["seconds"].append(clock[i] - clock[i - 1])
        out["env_steps"].append(cell_number(first[i].get("env_steps")))
        out["batch_steps"].append(np.nan if np.all(np.isnan(batch)) else np.nanmax(batch))
        out["update_steps"].append(np.nan if np.all(np.isnan(update)) else np.nanmean(update))
        out["evaluation"].append(float(played[i]))
    return {k: np.asarray(v, float) for k, v in out.items()}


def fit(table: dict[str, np.ndarray]) -> dict:
    """Least squares of ``seconds`` on an intercept and the terms that vary.

    Returns ``{"coef": {term: s per unit}, "intercept": s, "r2": float, "constant":
    [terms left out], "rows": rows fitted, "dropped": rows missing a fitted term}``.
    """
    all_rows = np.ones(table["seconds"].shape, bool)

    def has(terms):  # the rows holding a value of every term named
        return np.all([np.isfinite(table[t]) for t in terms], axis=0) if terms else all_rows

    def varies(term, rows):
        values = table[term][rows]
        return values.size > 0 and np.ptp(values) > 0

    # A term is fitted where it varies among the rows it was logged in, and then among
    # the rows that hold every such term; one missing or constant is left out.
    used = [t for t in TERMS if varies(t, has([t]))]
    used = [t for t in used if varies(t, has(used))]
    keep = has(used)
    y = table["seconds"][keep]
    if len(y) < len(used) + 2:
        raise ValueError(f"{len(y)} usable rows: too few to fit {len(used)} terms")
    x = np.column_stack([np.ones_like(y)] + [table[t][keep] for t in used])
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    residual = y - x @ beta
    total = ((y - y.mean()) ** 2).sum()
    # An intercept alone explains nothing of the variance: 0 by definition.
    r2 = 1.0 - (residual**2).sum() / total if used and total > 0 else 0.0
    return {
        "coef": dict(zip(used, beta[1:].tolist(), strict=True)),
        "intercept": float(beta[0]),
        "r2": float(r2),
        "constant": [t for t in TERMS if t not in used],
        "rows": len(y),
        "dropped": int((~keep).sum()),
    }


def describe(path: Path, last: int) -> str:
    table = row_table(path)
    result = fit(table)
    coef = result["coef"]
    dropped = f", {result['dropped']} rows missing a term left out" if result["dropped"] else ""
    lines = [f"{path}: {result['rows']} rows fitted{dropped}, R^2 {result['r2']:.3f}"]
    lines.append(f"  intercept {result['intercept']:.3f} s")
    for term, value in coef.items():
        count = ""
        if term == "evaluation":
            played = int(np.nansum(table[term]))
            count = f" ({played} row{'s' * (played != 1)} played one)"
        lines.append(f"  {term}: {value:.5f} s per unit{count}")
    for term in result["constant"]:
        values = table[term]
        if not np.isfinite(values).any():
            lines.append(f"  {term}: not logged")
        else:
            value = values[np.isfinite(values)][0]
            rows = "every row" if np.isfinite(values).all() else "every row that has it"
            lines.append(f"  {term}: the same in {rows} ({value:g}), in the intercept")
    tail = {k: v[-last:] for k, v in table.items()}
    median = {k: float(np.nanmedian(tail[k])) for k in ("seconds", *coef)}
    parts = ", ".join(
        f"{term} {median[term]:g} -> {coef[term] * median[term]:.2f} s"
        for term in ("batch_steps", "update_steps")
        if term in coef
    )
    span = f"from env step {tail['env_steps'][0]:,.0f}"
    tail_line = f"  last {len(tail['seconds'])} rows ({span}): median {median['seconds']:.2f} s"
    lines.append(f"{tail_line}; {parts}" if parts else tail_line)
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("metrics", nargs="+", type=Path, help="metrics.csv files")
    parser.add_argument("--last", type=int, default=30, help="rows the tail's medians span")
    args = parser.parse_args(argv)
    if args.last < 1:
        parser.error(f"--last must be at least 1, got {args.last}")
    failed = False
    for path in args.metrics:
        try:
            print(describe(path, args.last))
        except (OSError, ValueError) as err:
            # One line naming the file, whatever the error's own layout; the next file
            # is still read.
            text = " ".join(str(err).split())
            print(f"error: {text if str(path) in text else f'{path}: {text}'}", file=sys.stderr)
            failed = True
    return 2 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
