"""Greedy evaluation of a checkpoint: ``python -m mbvd_jax.evaluate --run DIR``.

Restores the newest readable checkpoint of a run directory (or ``--step N``), plays
``--episodes`` greedy episodes with every run of the batch (sweep points x
seeds) and prints each run's mean and std return; ``--json`` prints one JSON
line instead::

    {"step": 200000, "episodes": 8, "labels": [...], "returns": [[...], ...],
     "mean": [...], "std": [...], "median": 1234.5}

``--video FILE.mp4`` also renders one greedy episode of run ``--seed-index``
offscreen (see :mod:`mbvd_jax.video`). The OpenGL backend is chosen by
``MUJOCO_GL``, read when ``mujoco`` is first imported:

- ``MUJOCO_GL=egl``: headless GPU servers (set here when MUJOCO_GL is unset and
  there is no DISPLAY);
- ``MUJOCO_GL=osmesa``: CPU-only machines (software rendering, ``libosmesa6``);
- ``MUJOCO_GL=glfw``: a machine with a display.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.cli import (
    OneLineParser,
    UsageError,
    check_at_least,
    check_seed_index,
    prepare_output_file,
    prng_seed,
    run_main,
)


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="python -m mbvd_jax.evaluate",
        description="Greedy episodes from a saved checkpoint of a training run.",
    )
    p.add_argument("--run", required=True, help="run directory (holds config.yaml, checkpoints/)")
    p.add_argument(
        "--step",
        type=int,
        help="checkpoint env step (default: the newest that can be read, with a note "
        "naming any newer one skipped)",
    )
    p.add_argument(
        "--episodes",
        type=int,
        help="greedy episodes per run (default: run.eval_episodes of the run)",
    )
    p.add_argument(
        "--seed-index",
        type=int,
        default=0,
        help="run whose episode --video renders (index in metrics.csv's run column)",
    )
    p.add_argument("--eval-seed", type=prng_seed, default=0, help="seed of the evaluation episodes")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.add_argument(
        "--video",
        metavar="FILE.mp4",
        help="render one episode of --seed-index to this file (GIF without ffmpeg)",
    )
    p.add_argument(
        "--size",
        type=int,
        nargs=2,
        default=(480, 640),
        metavar=("H", "W"),
        help="video frame size in pixels",
    )
    return p


@dataclass
class Evaluation:
    """What :func:`evaluate_run` found: the JSON summary and what produced it."""

    summary: dict[str, Any]  # step, episodes, labels, returns [R][episodes], mean, std, median
    state: Any  # the restored carry (no replay buffers)
    trainer: Any
    env: Any


def evaluate_run(
    run_dir: str | Path,
    step: int | None = None,
    episodes: int | None = None,
    eval_seed: int = 0,
    env=None,
) -> Evaluation:
    """Greedy returns of every run of a checkpoint (the Python API of this command)."""
    import jax

    run_dir = Path(run_dir)
    cfg = build.load_run_config(run_dir)
    if episodes is not None:
        cfg = C.with_values(
            cfg, {"run.eval_episodes": episodes}, {"run.eval_episodes": "--episodes"}
        )
    env, trainer = build.build(cfg, env)
    step, ts = build.restore(run_dir, cfg, trainer, step)
    stats = jax.device_get(trainer.evaluate_stats(ts, jax.random.key(eval_seed)))
    returns = np.asarray(stats["returns"], np.float64)
    means = returns.mean(axis=1)
    summary = {
        "step": int(step),
        "episodes": int(returns.shape[1]),
        "labels": build.run_labels(trainer.runs),
        "returns": returns.tolist(),
        "mean": means.tolist(),
        "std": returns.std(axis=1).tolist(),
        "median": float(np.median(means)),
    }
    if "won" in stats:  # envs that report wins (SMAX): each run's share of won episodes
        summary["win_rate"] = np.asarray(stats["won"], np.float64).mean(axis=1).tolist()
    return Evaluation(summary=summary, state=ts, trainer=trainer, env=env)


def format_table(result: dict, run_dir: Path) -> str:
    labels = result["labels"]
    width = max(len("run"), *(len(label) for label in labels))
    wins = result.get("win_rate")
    lines = [
        f"checkpoint at env step {result['step']} of {run_dir}: "
        f"{result['episodes']} greedy episodes per run",
        f"{'#':>3}  {'run':<{width}}  {'mean':>10}  {'std':>10}" + ("  win rate" if wins else ""),
    ]
    for i, (label, mean, std) in enumerate(zip(labels, result["mean"], result["std"], strict=True)):
        won = f"  {wins[i]:>8.3f}" if wins else ""
        lines.append(f"{i:>3}  {label:<{width}}  {mean:>10.3f}  {std:>10.3f}{won}")
    lines.append(f"median over runs of the mean return: {result['median']:.3f}")
    if wins:
        lines.append(f"median over runs of the win rate: {float(np.median(wins)):.3f}")
    return "\n".join(lines)


def render_video(result: Evaluation, index: int, path: str, size, eval_seed: int) -> Path:
    """Render one greedy episode of run ``index`` to ``path``; returns the file written."""
    import jax

    from mbvd_jax import video

    env, trainer, ts = result.env, result.trainer, result.state
    from envs import RenderableEnv

    if not isinstance(env, RenderableEnv):
        raise UsageError("--video: this env has no MuJoCo model to render (the MuJoCo tasks have)")
    run = jax.tree.map(lambda x: x[index], (ts.params["agent"], ts.norm))
    key = jax.random.fold_in(jax.random.key(eval_seed), index)
    episode = jax.jit(lambda p, n, k: video.greedy_episode(env, trainer.learner.agent, p, n, k))
    trace = jax.device_get(episode(*run, key))
    frames = int(trace.length) + 1
    images = video.render_frames(
        env.mj_model, trace.qpos[:frames], trace.qvel[:frames], height=size[0], width=size[1]
    )
    fps = 1.0 / env.dt
    written = video.write_video(images, path, fps=fps)
    print(
        f"video: {written} ({frames} frames, {fps:.1f} fps, return "
        f"{float(trace.reward.sum()):.2f}) of run {index} ({result.summary['labels'][index]})",
        file=sys.stderr,
    )
    return written


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    check_at_least("--step", args.step, 0)
    if args.size[0] < 1 or args.size[1] < 1:
        raise UsageError(f"--size must be positive, got {args.size[0]} {args.size[1]}")
    if args.video:
        from mbvd_jax.video import check_video_path

        try:  # before the evaluation, which may take minutes
            check_video_path(args.video)
        except ValueError as err:
            raise UsageError(f"--video: {err}") from None
        prepare_output_file(args.video, "--video")
    run_dir = Path(args.run)
    cfg = build.load_run_config(run_dir)
    check_seed_index(args.seed_index, C.run_count(cfg))
    if args.video and "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        # Must precede the first import of mujoco, which reads it once.
        os.environ["MUJOCO_GL"] = "egl"
    result = evaluate_run(run_dir, step=args.step, episodes=args.episodes, eval_seed=args.eval_seed)
    if args.video:
        render_video(result, args.seed_index, args.video, args.size, args.eval_seed)
    summary = result.summary
    print(json.dumps(summary) if args.json else format_table(summary, run_dir))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
