"""Results report: ``python -m mbvd_jax.report DIR [DIR ...] --out FOLDER``.

Takes run directories (``metrics.csv`` + ``config.yaml``) and results folders
(any folder whose sub-folders hold them, such as ``results/`` or
``results/<task>/``, whose ``<algo>/`` folders hold every seed of one
algorithm), groups the seeds by (task, algorithm label) and writes into FOLDER:

- ``<task>.png``: per algorithm the median and 25-75% band over seeds of the
  greedy test return against env steps, the random policy's return as a dashed
  line when it is known;
- ``summary.md``: per task a table of the seeds' final returns and normalised
  AUCs (median [IQR]), the IQM of the final returns with a stratified-bootstrap
  95% CI, and the probability of improvement of the candidate over the
  baseline and over every other algorithm, with its bootstrap CI;
- ``marl_eval.json``: the evaluations in marl-eval's raw-data layout, to feed
  its plots (sample-efficiency curves, performance profiles).

The task is the config's ``env.name``; the label the run's folder name
(``--labels algo``: the config's ``algo``), so variants such as
``mbvd_adaptive`` stay apart, and each sweep point of a sweep gets its values
appended. Definitions, per seed, before any aggregate over seeds:

- curve alignment: a seed's value at env step g is its last evaluation at or
  before g (a step function, no interpolation: every value drawn is one that
  was logged). The grid of one algorithm's curve has one point per evaluation
  index e, up to the fewest evaluations any of its seeds made: the step by
  which every seed had made its e-th evaluation (the largest of their e-th
  evaluation steps).
- evaluation marks: an evaluation runs at the first chunk boundary at or past
  a multiple of ``run.eval_every``, its mark; where episodes end early each
  seed lands on its own boundary past the mark, and a program evaluates all
  its runs once the slowest has passed it. The statistics compare seeds on
  their marks (each evaluation up to one chunk past its mark), so runs
  evaluated on other intervals (one env per seed every 5,000 steps against 32
  every 32,000) meet at the same marks.
- final return: the mean of the seed's last :data:`FINAL_EVALS` evaluations
  with marks up to the task's last grid mark, the earliest last evaluation of
  any seed of the task: runs of unequal length are compared at the same env
  steps.
- AUC: the normalised area under the curve, the seed's mean test return over
  the task's comparison grid (every algorithm's seeds together): every mark
  any seed was evaluated at, from the latest first evaluation to the earliest
  last one, a seed's value at a mark its last evaluation at or before it, so
  that the algorithms of a task are compared over the same steps.
- IQM: the interquartile mean (25% trimmed mean) of the seeds' final returns,
  with a 95% CI from rliable's stratified bootstrap; one task is one stratum,
  so the bootstrap resamples seeds.
- P(X > Y): rliable's probability of improvement, the chance that a random
  seed of X ends above a random seed of Y (ties count half), on final returns;
  its 95% CI resamples the seeds of X and Y independently.

The statistics are pure functions of numpy arrays; rliable (the ``report``
extra) is imported only where they need it.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import re
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mbvd_jax import config as C
from mbvd_jax.cli import (
    OneLineParser,
    UsageError,
    prepare_output_file,
    prepare_output_folder,
    run_main,
)
from mbvd_jax.plot import METRICS, Curve, plot_curves, plot_panels, quartiles, read_test_returns

# The evaluations averaged into a seed's final return: one evaluation is a few
# episodes of one policy, noisy; the last few smooth that out.
FINAL_EVALS = 3
# marl-eval's top-level key: the environment family these tasks belong to.
ENV_NAME = "MaMuJoCo-MJX"
# Every task of a report in one figure, beside the figure of each.
TASKS_FIGURE = "tasks.png"
RANDOM_FILE = "random_policy.json"
DEFAULT_CANDIDATE = "mbvd"
DEFAULT_BASELINE = "qmix"
INSTALL_HINT = 'pip install -e ".[report]"'


# Statistics: pure functions of numpy arrays.


def evaluation_grid(steps: Sequence[np.ndarray]) -> np.ndarray:
    """The common grid [G] of seeds evaluated at env steps ``steps[s]`` [E_s] (increasing).

    Point e is the largest e-th evaluation step, the step by which every seed had
    made its e-th evaluation; the grid stops at the step of the earliest last
    evaluation (its last point). The runs of one program collect the same number
    of episodes between evaluations, so a seed whose episodes last longer makes
    more env steps: past the earliest last evaluation, that seed's value would
    be one it scored with fewer env steps than the point's. Where a seed's last
    evaluation comes before another's first (one evaluation each, made at unequal
    steps), the one point is the latest first evaluation, so that every seed has a
    value there.
    """
    count = min(len(s) for s in steps)
    grid = np.max([np.asarray(s[:count], dtype=np.float64) for s in steps], axis=0)
    until = min(float(s[-1]) for s in steps)
    kept = grid[grid <= until]
    if not len(kept):
        return grid[:1]
    if kept[-1] < until:
        kept = np.append(kept, until)
    return kept


def evaluation_marks(steps: np.ndarray, every: float | None) -> np.ndarray:
    """The ``run.eval_every`` mark [E] each evaluation at env ``steps`` [E] was made for.

    An evaluation runs at the first chunk boundary at or past its mark, so its mark
    is the last multiple of ``every`` at or before it: seeds whose episodes end
    early (each on its own boundary) and runs of other chunk sizes line up on the
    marks. ``every`` None (not known): the steps themselves.
    """
    steps = np.asarray(steps, np.float64)
    if every is None or every <= 0:
        return steps
    return np.floor(steps / every) * every


def program_marks(steps: Sequence[np.ndarray], every: float | None) -> tuple[np.ndarray, ...]:
    """The marks of one program's runs, evaluated at env steps ``steps[r]`` [E_r].

    A program evaluates every run in the same chunk, once its slowest run has passed
    the mark (the runs of a task whose episodes end early reach different steps):
    the e-th evaluation's mark is that of the fewest steps any run had made there.
    """
    count = max((len(s) for s in steps), default=0)
    slowest = np.array(
        [min(float(s[e]) for s in steps if len(s) > e) for e in range(count)], np.float64
    )
    marks = evaluation_marks(slowest, every)
    return tuple(marks[: len(s)] for s in steps)


def comparison_grid(marks: Sequence[np.ndarray]) -> np.ndarray:
    """The grid [G] on which a task's seeds are compared, from each seed's marks [E_s].

    From the latest first evaluation to the earliest last one, every mark any seed
    was evaluated at: every seed has been evaluated at or before each point, and
    none past its last evaluation. Seeds evaluated on other intervals (one env per
    seed every 5,000 steps, 32 every 32,000) meet on one span of env steps. Where
    the spans do not overlap, the one point is the earliest last evaluation.
    """
    start = max(float(m[0]) for m in marks)
    until = min(float(m[-1]) for m in marks)
    points = np.unique(np.concatenate([np.asarray(m, np.float64) for m in marks]))
    grid = points[(points >= start) & (points <= until)]
    return grid if len(grid) else np.array([until])


def align(steps: np.ndarray, returns: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """A seed's returns on ``grid`` [G]: the last evaluation at or before each point.

    ``steps`` [E] (increasing env steps) and ``returns`` [E] are the seed's
    evaluations; a grid point before its first evaluation gets NaN.
    """
    steps, returns = np.asarray(steps, np.float64), np.asarray(returns, np.float64)
    index = np.searchsorted(steps, np.asarray(grid, np.float64), side="right") - 1
    return np.where(index >= 0, returns[np.maximum(index, 0)], np.nan)


def final_return(
    returns: np.ndarray, last: int = FINAL_EVALS, steps=None, until: float | None = None
) -> float:
    """The mean of the last ``last`` of a seed's evaluation returns [E] (all, if fewer);
    with ``steps`` [E] and ``until``, of those evaluated at or before env step ``until``."""
    returns = np.asarray(returns, np.float64)
    if until is not None:
        returns = returns[np.asarray(steps, np.float64) <= until]
    # No evaluation by then (spans that do not overlap): no final return.
    return float(np.mean(returns[-last:])) if len(returns) else math.nan


def normalised_auc(steps: np.ndarray, returns: np.ndarray, grid: np.ndarray) -> float:
    """The seed's mean return over ``grid`` [G], its values there as :func:`align` gives
    them: the area under its curve over the grid's span, in return units, where the
    evaluations are evenly spaced."""
    return float(np.mean(align(steps, returns, grid)))


def median_iqr(values: np.ndarray) -> tuple[float, float, float]:
    """(median, 25th, 75th percentile) of per-seed values [S]."""
    low, median, high = quartiles(np.asarray(values, np.float64)[:, None])
    return float(median[0]), float(low[0]), float(high[0])


@contextlib.contextmanager
def _seeded_global_rng(seed: int) -> Iterator[None]:
    # rliable 1.2 draws its resampling indices from numpy's global RNG
    # (np.random.choice) whatever random_state it is given: seed that for
    # repeatable intervals, and give the caller its RNG back as it was.
    state = np.random.get_state()  # noqa: NPY002
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def _rliable():
    from rliable import library, metrics

    return library, metrics


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of per-seed scores [S] (rliable: scipy's 25% trimmed mean,
    which drops the lowest and highest floor(S / 4) scores)."""
    _, metrics = _rliable()
    return float(metrics.aggregate_iqm(np.asarray(scores, np.float64)[:, None]))


def iqm_interval(scores: np.ndarray, reps: int, seed: int = 0) -> tuple[float, float, float]:
    """(IQM, low, high): the IQM of scores [S] of one task and its 95% stratified-bootstrap CI."""
    library, metrics = _rliable()
    data = {"x": np.asarray(scores, np.float64)[:, None]}  # [runs, tasks = 1]
    with _seeded_global_rng(seed):
        point, interval = library.get_interval_estimates(
            data,
            lambda x: np.array([metrics.aggregate_iqm(x)]),
            reps=reps,
        )
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, reps: int, seed: int = 0
) -> tuple[float, float, float]:
    """(P(X > Y), low, high) on one task, from per-seed scores x [S_x] and y [S_y].

    P is rliable's: the Mann-Whitney U statistic over S_x * S_y, the share of
    (seed of X, seed of Y) pairs where X scores higher, ties counting half.
    The 95% CI comes from a bootstrap that resamples each one's seeds
    independently.
    """
    library, metrics = _rliable()
    pair = [np.asarray(x, np.float64)[:, None], np.asarray(y, np.float64)[:, None]]
    with _seeded_global_rng(seed):
        point, interval = library.get_interval_estimates(
            {"x,y": pair},
            lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
            reps=reps,
        )
    return float(point["x,y"][0]), float(interval["x,y"][0, 0]), float(interval["x,y"][1, 0])


# Data: what was read, and what the report says about it.


@dataclass(frozen=True, eq=False)
class Seeds:
    """Every seed of one algorithm (label) on one task.

    ``steps[s]`` [E_s] are seed s's evaluation env steps (increasing) and
    ``returns[s]`` [E_s] its greedy test returns there; ``episode_limits``
    holds the ``env.episode_limit`` of each run directory they came from,
    ``origins[s]`` (its run directory, its config seed) where known, and
    ``marks[s]`` [E_s] the ``run.eval_every`` mark each evaluation was made for
    (:func:`evaluation_marks`; the steps themselves where it is not known).
    """

    task: str
    label: str
    steps: tuple[np.ndarray, ...]
    returns: tuple[np.ndarray, ...]
    episode_limits: frozenset[int | None] = frozenset()
    origins: tuple[tuple[str, int | None], ...] = ()
    marks: tuple[np.ndarray, ...] = ()

    def nominal(self) -> tuple[np.ndarray, ...]:
        """Each seed's evaluation marks [E_s], its steps where the marks are not known."""
        return self.marks or self.steps


@dataclass(frozen=True)
class AlgoSummary:
    """One algorithm's row: per-seed finals [S] and AUCs [S], their IQM interval."""

    label: str
    seeds: int
    steps_reached: tuple[int, int]  # fewest and most env steps of a seed's last evaluation
    final: np.ndarray
    auc: np.ndarray
    iqm: tuple[float, float, float]
    # Per seed (its config seed where known, else its index), its whole run:
    # (seed, env steps of its last evaluation, last return, best return, its env steps).
    per_seed: tuple[tuple[int, int, float, float, int], ...] = ()


@dataclass(frozen=True)
class Comparison:
    """P(candidate > other) on final returns, and its 95% CI."""

    candidate: str
    other: str
    p: float
    low: float
    high: float


@dataclass(frozen=True)
class TaskSummary:
    """What summary.md says of one task."""

    task: str
    auc_until: int  # the comparison grid's last mark, reached by every seed of the task
    auc_points: int  # its grid points
    algos: list[AlgoSummary]
    comparisons: list[Comparison]
    note: str  # why there is no comparison, else ""
    random: dict | None = None  # the random policy's entry, where it applies
    random_note: str = ""  # why an entry that does not apply is left out
    auc_from: int = 0  # the grid's first mark, by which every seed had been evaluated


def task_curves(groups: Sequence[Seeds]) -> list[Curve]:
    """One curve per algorithm: median and quartiles over seeds on its own grid,
    and each seed's own evaluations."""
    curves = []
    for g in groups:
        grid = evaluation_grid(g.steps)
        values = np.array([align(s, r, grid) for s, r in zip(g.steps, g.returns, strict=True)])
        low, median, high = quartiles(values)
        runs = tuple(zip(g.steps, g.returns, strict=True))
        curves.append(Curve(g.label, grid, median, low, high, seeds=len(g.steps), runs=runs))
    return curves


def comparison_order(labels: Sequence[str], candidate: str, baseline: str) -> list[str]:
    """The algorithms the candidate is compared with: the baseline first, then the rest."""
    others = [label for label in labels if label != candidate]
    return sorted(others, key=lambda label: label != baseline)


def random_reference(ref: dict | None, groups: Sequence[Seeds]) -> tuple[dict | None, str]:
    """The random policy's entry for a task if it applies to its runs, else (None, why not).

    An entry that names its ``episode_limit`` applies only to runs of that limit:
    a return is a sum over an episode's steps.
    """
    limit = None if ref is None else ref.get("episode_limit")
    runs = {x for g in groups for x in g.episode_limits} - {None}
    if limit is None or not runs or runs == {limit}:
        return ref, ""
    used = ", ".join(str(x) for x in sorted(runs))
    return None, (
        f"Random policy not shown: it was measured with {limit}-step episodes, the runs use {used}"
    )


def summarize_task(
    groups: Sequence[Seeds],
    candidate: str,
    baseline: str,
    reps: int,
    seed: int = 0,
    random: dict | None = None,
) -> TaskSummary:
    """The summary of one task's algorithms (``groups``), as the module docstring defines
    it; ``random`` is the random policy's entry for the task, if there is one."""
    task_grid = comparison_grid([m for g in groups for m in g.nominal()])
    algos = []
    for g in groups:
        final = np.array(
            [
                final_return(r, steps=m, until=task_grid[-1])
                for m, r in zip(g.nominal(), g.returns, strict=True)
            ]
        )
        auc = np.array(
            [normalised_auc(m, r, task_grid) for m, r in zip(g.nominal(), g.returns, strict=True)]
        )
        last = [int(s[-1]) for s in g.steps]
        algos.append(
            AlgoSummary(
                label=g.label,
                seeds=len(g.steps),
                steps_reached=(min(last), max(last)),
                final=final,
                auc=auc,
                iqm=iqm_interval(final, reps, seed),
                per_seed=seed_rows(g),
            )
        )
    finals = {a.label: a.final for a in algos}
    comparisons, note = [], ""
    if max(float(m[0]) for g in groups for m in g.nominal()) > task_grid[-1]:
        note = (
            "no comparison: the seeds were evaluated over spans of env steps that do not "
            f"overlap (a seed's first evaluation comes after another's last, {task_grid[-1]:,.0f})"
        )
    elif candidate not in finals:
        note = f"no comparison: the candidate {candidate} has no runs on this task"
    elif len(finals) == 1:
        note = f"no comparison: {candidate} is the only algorithm on this task"
    else:
        for other in comparison_order(list(finals), candidate, baseline):
            p, low, high = probability_of_improvement(finals[candidate], finals[other], reps, seed)
            comparisons.append(Comparison(candidate, other, p, low, high))
    ref, random_note = random_reference(random, groups)
    return TaskSummary(
        task=groups[0].task,
        auc_until=int(task_grid[-1]),
        auc_points=len(task_grid),
        auc_from=int(task_grid[0]),
        algos=algos,
        comparisons=comparisons,
        note=note,
        random=ref,
        random_note=random_note,
    )


def seed_rows(g: Seeds) -> tuple[tuple[int, int, float, float, int], ...]:
    """Each seed's whole run: (its config seed, else its index; env steps of its last
    evaluation; that return; its best return; the env steps of the best)."""
    rows = []
    for i, (steps, returns) in enumerate(zip(g.steps, g.returns, strict=True)):
        origin = g.origins[i][1] if i < len(g.origins) else None
        best = int(np.argmax(returns))
        rows.append(
            (
                i if origin is None else origin,
                int(steps[-1]),
                float(returns[-1]),
                float(returns[best]),
                int(steps[best]),
            )
        )
    return tuple(rows)


def _num(x: float) -> str:
    return f"{x:.2f}"


def _steps(reached: tuple[int, int]) -> str:
    low, high = reached
    return f"{low:,}" if low == high else f"{low:,}-{high:,}"


def render_summary(
    tasks: Sequence[TaskSummary], reps: int, sources: str, metric: str = "test return"
) -> str:
    """summary.md: the definitions, then per task its tables (of ``metric``, the
    evaluations' value they are computed on)."""
    lines = [
        "# Results",
        "",
        f"Runs: {sources}.",
        "",
        *([] if metric == "test return" else [f"Every figure below is of the {metric}.", ""]),
        "- **marks**: an evaluation's mark is the multiple of `run.eval_every` it was made "
        "for (it runs at the first chunk boundary past it, up to a chunk later); seeds are "
        "compared on their marks, so runs evaluated on other intervals meet at the same "
        "marks.",
        f"- **final**: the mean of a seed's last {FINAL_EVALS} greedy test returns with marks "
        "up to the last one every seed of the task reached (all of them where it has fewer), "
        "so that runs of unequal length are compared at the same env steps; median "
        "[25%, 75%] over seeds.",
        "- **AUC**: normalised area under the curve, a seed's mean test return over the "
        "task's marks from the latest first evaluation to the earliest last one (a seed's "
        "value at a mark is its last evaluation at or before it); median [25%, 75%] over "
        "seeds.",
        "- **IQM final**: interquartile mean (25% trimmed mean) of the seeds' final returns, "
        f"95% CI from rliable's stratified bootstrap ({reps} resamples; one task is one "
        "stratum, so it resamples seeds).",
        "- **P(X > Y)**: rliable's probability of improvement on final returns, the chance "
        "that a random seed of X ends above a random seed of Y (ties count half); 95% CI "
        f"from {reps} bootstrap resamples of each one's seeds.",
    ]
    for t in tasks:
        lines += ["", f"## {t.task}", ""]
        if t.random is not None:
            lines += [f"Random policy: {_random_text(t.random)}.", ""]
            zero = zero_reference(t.random)
            if zero is not None:
                text = _random_text(zero)
                lines += [f"Zero-action policy (every joint's middle bin): {text}.", ""]
        if t.random_note:
            lines += [t.random_note + ".", ""]
        lines += [
            f"Final returns up to the evaluation mark at env step {t.auc_until:,}; AUC over "
            f"{t.auc_points} mark(s) from {t.auc_from:,} to {t.auc_until:,}.",
            "",
            "| algorithm | seeds | last evaluation (env steps) | final | AUC "
            "| IQM final [95% CI] |",
            "|---|---|---|---|---|---|",
        ]
        for a in t.algos:
            final, auc = median_iqr(a.final), median_iqr(a.auc)
            lines.append(
                f"| {a.label} | {a.seeds} | {_steps(a.steps_reached)} "
                f"| {_num(final[0])} [{_num(final[1])}, {_num(final[2])}] "
                f"| {_num(auc[0])} [{_num(auc[1])}, {_num(auc[2])}] "
                f"| {_num(a.iqm[0])} [{_num(a.iqm[1])}, {_num(a.iqm[2])}] |"
            )
        lines.append("")
        if t.note:
            lines.append(t.note + ".")
        else:
            lines += ["| comparison | P(X > Y) [95% CI] |", "|---|---|"]
            for c in t.comparisons:
                lines.append(
                    f"| {c.candidate} > {c.other} | {_num(c.p)} [{_num(c.low)}, {_num(c.high)}] |"
                )
        lines += _seed_table(t)
    return "\n".join(lines) + "\n"


def _seed_table(t: TaskSummary) -> list[str]:
    """Each seed's whole run, past the marks the statistics stop at."""
    rows = [(a.label, row) for a in t.algos for row in a.per_seed]
    if not rows:
        return []
    lines = [
        "",
        "Each seed's whole run (its last evaluation may lie past the statistics' marks):",
        "",
        "| algorithm | seed | last evaluation (env steps) | last return "
        "| best return (env steps) |",
        "|---|---|---|---|---|",
    ]
    for label, (seed, steps, last, best, best_steps) in rows:
        lines.append(
            f"| {label} | {seed} | {steps:,} | {_num(last)} | {_num(best)} ({best_steps:,}) |"
        )
    return lines


def zero_reference(ref: dict | None) -> dict | None:
    """The zero-action policy's entry of a task's reference entry (None if it has none),
    with the episode count they share."""
    if ref is None or ref.get("zero_action") is None:
        return None
    return {"episodes": ref.get("episodes"), **ref["zero_action"]}


def _random_text(ref: dict) -> str:
    text = _num(ref["mean"])
    if ref.get("std") is not None:
        text += f" ± {_num(ref['std'])}"
    if ref.get("episodes") is not None:
        text += f" over {ref['episodes']} episodes"
    return text


def common_evaluations(groups: Sequence[Seeds]) -> int:
    """The evaluations every seed has: what marl-eval's arrays keep of each run."""
    return min(len(s) for g in groups for s in g.steps)


def marl_eval_data(groups: Sequence[Seeds], env_name: str = ENV_NAME) -> dict:
    """The evaluations in marl-eval's raw-data JSON layout.

    Layout, from marl-eval's README ("Data Structure for Raw Experiment data")
    and its ``JsonLogger`` (instadeepai/marl-eval, commit 5675ad6, 2024-11-04)::

        {env_name: {task: {algorithm: {"run_<i>": {
            "step_<k>": {"step_count": <int>, "return": [<float>]},
            ...,
            "absolute_metrics": {"return": [<float>]}}}}}}

    - ``step_<k>`` (k from 0, as JsonLogger numbers them) is the run's k-th
      evaluation: ``step_count`` its env steps and ``return`` a one-element
      list, the mean over that evaluation's episodes (metrics.csv keeps no
      per-episode returns; marl-eval takes one element or one per episode).
    - Every run keeps only the first :func:`common_evaluations` evaluations:
      marl-eval stacks the steps of all runs, algorithms and tasks of an
      environment into one array, indexing every run by the step keys of the
      first one, so all must have the same count.
    - Runs are ``run_<i>``, i the seed's index within its algorithm, not the
      seed itself: marl-eval reads every algorithm's runs by the run keys of
      the first algorithm, so the names must be the same everywhere.
    - ``absolute_metrics`` is meant to hold the return of the run's best
      policy evaluated anew with ten times the episodes (the README points to
      Gorsane et al. 2022, p. 9; Mava's systems keep the parameters of their
      best evaluation and run such an evaluation at the end). The report reads
      only metrics.csv, so it holds the best evaluation as logged, over all
      the run's evaluations: with few episodes per evaluation that maximum is
      biased upwards.
    """
    keep = common_evaluations(groups)
    data: dict = {env_name: {}}
    for g in groups:
        runs = {}
        for i, (steps, returns) in enumerate(zip(g.steps, g.returns, strict=True)):
            run: dict = {
                f"step_{k}": {"step_count": int(steps[k]), "return": [float(returns[k])]}
                for k in range(keep)
            }
            run["absolute_metrics"] = {"return": [float(np.max(returns))]}
            runs[f"run_{i}"] = run
        data[env_name].setdefault(g.task, {})[g.label] = runs
    return data


# Input: run directories, results folders, the random-policy file.


def find_run_dirs(paths: Sequence[Path]) -> list[Path]:
    """The run directories named, or found under the folders named (each once)."""
    found: dict[Path, None] = {}
    for path in paths:
        if not path.exists():
            raise UsageError(f"{path} not found")
        if not path.is_dir():
            raise UsageError(f"{path} is a file, not a directory")
        if (path / "metrics.csv").is_file():
            runs = [path]
        else:
            runs = sorted(m.parent for m in path.rglob("metrics.csv") if m.is_file())
            if not runs:
                raise UsageError(f"{path}: no metrics.csv in it or its sub-folders")
        for run in runs:
            if not (run / "config.yaml").is_file():
                raise UsageError(f"{run} has a metrics.csv but no config.yaml")
            found.setdefault(run.resolve(), None)
    return list(found)


def _same(a, b) -> bool:
    try:
        return float(a) == float(b)
    except (TypeError, ValueError):
        return str(a) == str(b)


def read_seeds(
    run_dir: Path, labels: str = "folder", where: dict | None = None, metric: str = "test_return"
) -> list[Seeds]:
    """The seeds of one run directory, one :class:`Seeds` per sweep point.

    ``where`` {dotted field: value}: only the points whose field has that value (a
    sweep's value, else the run's config value; a field missing from the config
    keeps its default's, which the report does not know: such runs are left out),
    labelled without those fields. ``metric``: the evaluations' column read as the
    seeds' ``returns`` (``test_win_rate`` for envs that report wins).
    """
    where = where or {}
    # The raw YAML, not a validated Config: results outlive the config's
    # schema, and the report needs only three fields of it.
    cfg = C.load_yaml(run_dir / "config.yaml")
    env = cfg.get("env") if isinstance(cfg.get("env"), dict) else {}
    task, algo = env.get("name"), cfg.get("algo")
    if not isinstance(task, str) or not isinstance(algo, str):
        raise UsageError(f"{run_dir / 'config.yaml'} names no algo and env.name")
    sweep = cfg.get("sweep") or {}
    sweep_keys = list(sweep) if isinstance(sweep, dict) else []
    base = run_dir.name if labels == "folder" else algo
    out = []
    seed_of = run_seeds(run_dir / "metrics.csv")
    run = cfg.get("run") if isinstance(cfg.get("run"), dict) else {}
    every = run.get("eval_every") if _finite(run.get("eval_every")) else None
    for point, runs in read_test_returns(run_dir / "metrics.csv", sweep_keys, metric).items():
        values = dict(zip(sweep_keys, point, strict=True))
        if not all(
            _same(values[k] if k in values else C.get_dotted(cfg, k), v) for k, v in where.items()
        ):
            continue
        # No commas: marl-eval refuses algorithm names that have one.
        extra = ";".join(f"{k.split('.')[-1]}={v}" for k, v in values.items() if k not in where)
        out.append(
            Seeds(
                task=task,
                label=f"{base}[{extra}]" if extra else base,
                steps=tuple(series[:, 0] for series in runs.values()),
                returns=tuple(series[:, 1] for series in runs.values()),
                episode_limits=frozenset([env.get("episode_limit")]),
                origins=tuple((str(run_dir), seed_of.get(run)) for run in runs),
                marks=program_marks([series[:, 0] for series in runs.values()], every),
            )
        )
    return out


def run_seeds(metrics: Path) -> dict[str, int | None]:
    """{run id: its config seed} of a ``metrics.csv`` (None where no ``seed`` column)."""
    with metrics.open(newline="") as f:
        reader = csv.DictReader(f)
        if "seed" not in (reader.fieldnames or []):
            return {}
        seeds: dict[str, int | None] = {}
        for row in reader:
            if row["run"] not in seeds:
                try:
                    seeds[row["run"]] = int(float(row["seed"]))
                except ValueError:
                    seeds[row["run"]] = None
        return seeds


def shared_seed(a: Seeds, b: Seeds) -> tuple[str, str, int] | None:
    """(a's directory, b's directory, seed) of a seed number both hold, else None."""
    there = {seed: where for where, seed in a.origins if seed is not None}
    for where, seed in b.origins:
        if seed is not None and seed in there:
            return there[seed], where, seed
    return None


def group_seeds(sets: Sequence[Seeds]) -> dict[str, list[Seeds]]:
    """{task: its algorithms}, tasks and labels sorted; the seeds of one
    (task, label) from several run directories joined.

    UsageError where two of those directories hold the same seed number: a run's
    seed fixes its initial networks and random streams, so two runs of one seed
    are not independent samples and the statistics would count one twice.
    """
    joined: dict[tuple[str, str], Seeds] = {}
    for s in sets:
        key = (s.task, s.label)
        if key in joined:
            j = joined[key]
            clash = shared_seed(j, s)
            if clash is not None:
                first, second, seed = clash
                raise UsageError(
                    f"{s.label} on {s.task}: seed {seed} is in both {first} and {second}; "
                    "runs of one seed are not independent samples: name the directories "
                    "to keep one, or label them apart (--labels folder)"
                )
            s = Seeds(
                s.task,
                s.label,
                j.steps + s.steps,
                j.returns + s.returns,
                j.episode_limits | s.episode_limits,
                j.origins + s.origins,
                j.nominal() + s.nominal(),
            )
        joined[key] = s
    tasks: dict[str, list[Seeds]] = {}
    for task, label in sorted(joined):
        tasks.setdefault(task, []).append(joined[(task, label)])
    return tasks


def _finite(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def read_random(path: Path) -> dict[str, dict]:
    """{task: {"mean": float, "std": float, "episodes": int}} from a random-policy JSON;
    an entry may hold the zero-action policy's as ``zero_action: {"mean": ..., ...}``."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise UsageError(f"cannot read {path}: {err.strerror}") from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise UsageError(f"{path} is not a JSON file") from None
    if not isinstance(data, dict):
        raise UsageError(
            f'{path}: expected {{task: {{"mean": ..., ...}}}}, got a {type(data).__name__}'
        )
    for task, ref in data.items():
        if not isinstance(ref, dict) or not _finite(ref.get("mean")):
            raise UsageError(f'{path}: task {task} has no numeric "mean"')
        zero = ref.get("zero_action")
        if zero is not None and not (isinstance(zero, dict) and _finite(zero.get("mean"))):
            raise UsageError(f'{path}: task {task}\'s "zero_action" has no numeric "mean"')
    return data


def default_random_file(paths: Sequence[Path]) -> Path | None:
    """``random_policy.json`` in a folder named or up to two folders above it
    (``results/`` from ``results/<task>/<algo>``), the nearest first."""
    for path in paths:
        for folder in [path, *path.resolve().parents[:2]]:
            candidate = folder / RANDOM_FILE
            if candidate.is_file():
                return candidate
    return None


def shown_path(path: Path) -> str:
    """``path`` as the summary names it: relative to the working folder when inside it,
    so a committed summary does not carry one machine's absolute paths."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def require_rliable() -> None:
    """UsageError, saying how to install it, unless rliable imports."""
    try:
        _rliable()
    # Not only ImportError: rliable imports arch, which fails with other
    # exceptions under a pandas it does not support.
    except Exception as err:
        raise UsageError(
            f"the report needs rliable ({type(err).__name__}: {err}); {INSTALL_HINT}"
        ) from None


def safe_name(task: str) -> str:
    """A file name for a task (``humanoid_9|8`` -> ``humanoid_9_8``)."""
    return re.sub(r"[^\w.-]", "_", task)


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="python -m mbvd_jax.report",
        description="Per task: a figure of test return against env steps, a summary "
        "(final return, AUC, IQM with bootstrap CIs, probability of improvement) and "
        "marl-eval's JSON, from run directories and results folders.",
    )
    p.add_argument("dirs", nargs="+", metavar="DIR", help="run directories or results folders")
    p.add_argument("--out", required=True, help="folder for the figures and summary.md")
    p.add_argument(
        "--candidate", help=f"the algorithm compared with the others (default {DEFAULT_CANDIDATE})"
    )
    p.add_argument(
        "--baseline", help=f"the algorithm compared with first (default {DEFAULT_BASELINE})"
    )
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--json", help="marl-eval JSON path (default OUT/marl_eval.json)")
    p.add_argument(
        "--random",
        help=f"random-policy returns, {{task: {{mean, std, episodes}}}} (default: "
        f"{RANDOM_FILE} in a folder named or up to two above it, if there is one)",
    )
    p.add_argument(
        "--metric",
        choices=list(METRICS),
        default="test_return",
        help="the evaluations' value the figures and statistics are of (test_win_rate: "
        "envs that report wins, SMAX; no random-policy line then)",
    )
    p.add_argument(
        "--where",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="only the runs (and sweep points) whose config field has this value, labelled "
        "without it (repeatable), e.g. --where train.td_lambda=0.8",
    )
    p.add_argument(
        "--labels",
        choices=["folder", "algo"],
        default="folder",
        help="label algorithms by their run folder's name (default) or config's algo",
    )
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.reps < 1:
        raise UsageError(f"--reps must be at least 1, got {args.reps}")
    require_rliable()
    out = prepare_output_folder(args.out, "--out")
    summary_path = prepare_output_file(out / "summary.md", "--out")
    json_path = prepare_output_file(
        Path(args.json) if args.json else out / "marl_eval.json", "--json"
    )
    dirs = [Path(d) for d in args.dirs]
    run_dirs = find_run_dirs(dirs)
    where = dict(C.parse_assignment(text) for text in args.where)
    tasks = group_seeds(
        [s for run in run_dirs for s in read_seeds(run, args.labels, where, args.metric)]
    )
    if not tasks:
        raise UsageError(f"no runs match --where {' '.join(args.where)}")
    labels = {g.label for groups in tasks.values() for g in groups}
    for flag, name in (("--candidate", args.candidate), ("--baseline", args.baseline)):
        if name is not None and name not in labels:
            raise UsageError(f"{flag} {name}: no such algorithm; found {', '.join(sorted(labels))}")
    candidate = args.candidate or DEFAULT_CANDIDATE
    baseline = args.baseline or DEFAULT_BASELINE
    random_path = Path(args.random) if args.random else default_random_file(dirs)
    if args.random and not random_path.is_file():
        raise UsageError(f"--random {random_path} not found")
    random = read_random(random_path) if random_path else {}
    if args.metric != "test_return":  # the references are returns
        random_path, random = None, {}

    summaries = [
        summarize_task(groups, candidate, baseline, args.reps, random=random.get(task))
        for task, groups in tasks.items()
    ]
    out.mkdir(parents=True, exist_ok=True)
    panels = []
    for summary, groups in zip(summaries, tasks.values(), strict=True):
        ref = summary.random
        refs = [(f"random policy ({_random_text(ref)})", float(ref["mean"]))] if ref else []
        zero = zero_reference(ref)
        if zero is not None:
            refs.append((f"zero action ({_random_text(zero)})", float(zero["mean"])))
        curves = task_curves(groups)
        figure = out / f"{safe_name(summary.task)}.png"
        plot_curves(curves, figure, summary.task, refs, metric=args.metric)
        panels.append((curves, summary.task, refs))
    # Every task in one figure (the README's), in the order the tasks were found.
    plot_panels(panels, out / TASKS_FIGURE, metric=args.metric)
    sources = f"{len(run_dirs)} run directories" + (
        f", random policy from {shown_path(random_path)}" if random_path else ""
    )
    summary_path.write_text(render_summary(summaries, args.reps, sources, METRICS[args.metric]))
    all_groups = [g for groups in tasks.values() for g in groups]
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(marl_eval_data(all_groups), indent=2) + "\n")

    keep = common_evaluations(all_groups)
    if any(len(s) > keep for g in all_groups for s in g.steps):
        print(
            f"note: {json_path} keeps the first {keep} evaluations of every run "
            "(marl-eval needs the same count everywhere)",
            file=sys.stderr,
        )
    if len({len(g.steps) for g in all_groups}) > 1:
        print(
            "note: the algorithms have different numbers of seeds; marl-eval needs the same",
            file=sys.stderr,
        )
    seeds = sum(len(g.steps) for g in all_groups)
    print(
        f"wrote {out}: {len(tasks)} task figure(s), {TASKS_FIGURE} and summary.md, and {json_path} "
        f"({len(all_groups)} algorithm-task pair(s), {seeds} seeds)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
