"""Train QMIX, VDN, MBVD and its ablations: ``python -m mbvd_jax.train --env NAME``.

The thin shell around :func:`mbvd_jax.trainer.make_train`: assembles the
config, prepares the run directory, and runs compiled chunks in a Python loop
that logs, evaluates and checkpoints between them.
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.algos import ALGOS
from mbvd_jax.cli import OneLineParser, UsageError, assemble_config, run_main


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="python -m mbvd_jax.train",
        description="Train a value-decomposition learner on a multi-agent MuJoCo (MJX) task. "
        "Config precedence: defaults < --config < flags < --set < --sweep.",
        epilog="Algorithms (--algo):\n  "
        + "\n  ".join(f"{name:<8} {spec.summary}" for name, spec in ALGOS.items())
        + "\n\nConfig fields (set with --set section.key=value):\n  "
        + "\n  ".join(C.describe()),
        formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", help="scenario, e.g. halfcheetah_6x1 (see envs.list_scenarios())")
    p.add_argument("--algo", help=f"algorithm, default {C.Config().algo}: {', '.join(ALGOS)}")
    p.add_argument("--seeds", type=int, help="seeds trained side by side (train.seeds)")
    p.add_argument("--total-steps", type=int, help="env steps per seed (train.total_steps)")
    p.add_argument(
        "--envs-per-seed",
        type=int,
        help="parallel envs per seed, E (train.envs_per_seed): an iteration collects E "
        "episodes per seed, then takes E gradient steps; a chunk holds "
        "run.log_every // (E x episode_limit) iterations",
    )
    p.add_argument(
        "--config",
        action="append",
        default=[],
        help="YAML file with config overrides (repeatable; later files win)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one config field (repeatable)",
    )
    p.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="SECTION.KEY=V1,V2",
        help="train every value of a sweepable field in the same program "
        "(repeatable; the product of all sweeps times the seeds is trained)",
    )
    p.add_argument("--run-dir", help="output directory (default runs/<env>-<algo>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir")
    p.add_argument(
        "--step",
        type=int,
        metavar="N",
        help="with --resume: continue from the checkpoint at env step N (default: the "
        "newest that can be read). Newer checkpoints are moved aside, not deleted, so "
        "the run can save past them: to checkpoints/unreadable-STEP, or skipped-STEP "
        "with --step",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="delete an existing --run-dir and start afresh"
    )
    p.add_argument("--devices", type=int, help="devices to shard runs over (run.devices)")
    return p


def check_devices(cfg: C.Config) -> None:
    """Refuse a ``run.devices`` that the visible devices or the run count cannot take."""
    import jax

    from mbvd_jax.sharding import ShardingError, choose_device_count

    num_runs = C.run_count(cfg)
    try:
        choose_device_count(num_runs, cfg.run.devices, len(jax.devices()))
    except ShardingError as err:
        raise UsageError(str(err)) from None


def prepare_run_dir(cfg: C.Config, run_dir: str | None, resume: bool, overwrite: bool) -> Path:
    """Create (or check, for --resume) the run directory without losing anything.

    --overwrite deletes only a directory that holds a run (its config.yaml), so
    a mistyped path cannot wipe unrelated files.
    """
    if resume and overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if run_dir is None:
        if resume:
            raise UsageError("--resume needs --run-dir")
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = f"runs/{cfg.env.name.replace('|', '_')}-{cfg.algo}-{stamp}"
    path = Path(run_dir)
    if path.exists() and not path.is_dir():
        raise UsageError(f"run directory {path} is a file, not a directory")
    if resume:
        if not (path / "config.yaml").is_file():
            raise UsageError(f"--resume: {path} holds no run (no config.yaml)")
        from mbvd_jax.checkpoint import (
            CONFIG_FREE_KEYS,
            CONFIG_FREE_SECTIONS,
            config_difference,
            config_record,
        )

        saved = C.from_dict(C.load_yaml(path / "config.yaml"))
        diff = config_difference(config_record(saved), cfg, "config.yaml")
        if diff is not None:
            free = [*CONFIG_FREE_KEYS, *(f"the {s} section" for s in CONFIG_FREE_SECTIONS)]
            raise UsageError(
                f"--resume: the config differs from the one saved in {path}: {diff}; "
                f"only {', '.join(free)} may change"
            )
        return path
    if path.exists() and any(path.iterdir()):
        if not overwrite:
            raise UsageError(
                f"run directory {path} exists; pass --resume to continue it or "
                "--overwrite to replace it"
            )
        if not (path / "config.yaml").is_file():
            raise UsageError(
                f"--overwrite: {path} holds no run (no config.yaml); refusing to delete it"
            )
        shutil.rmtree(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"cannot create run directory {path}: {err.strerror}") from None
    return path


def setup_compile_cache(where: str) -> None:
    """JAX's persistent compilation cache, so a second run of a config skips compiling.

    ``where``: ``run.compile_cache``, a directory, "auto" (a user cache) or "none".
    """
    import jax

    if where == "none":
        return
    if where == "auto":
        base = os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache"))
        where = os.path.join(base, "mbvd_jax", "jax_cache")
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _write_config(cfg: C.Config, run_dir: Path) -> None:
    (run_dir / "config.yaml").write_text(yaml.safe_dump(C.to_dict(cfg), sort_keys=False))


@dataclass
class TrainResult:
    """What a finished (or stopped) training call leaves behind."""

    state: object
    run_dir: Path
    env_steps: int
    test_returns: np.ndarray | None  # [R, eval_episodes] of the last evaluation


def _restore_for_resume(manager, template, step: int | None):
    """``(step, state, extra)`` of the checkpoint a resume continues from; None if none is saved.

    ``step`` None: the newest that restores. Steps newer than the one restored are
    moved aside (after the restore succeeded, so a refused resume changes nothing):
    left in place they would stop the run saving (see CheckpointManager.set_aside).
    Prints one note when it skipped or moved any. Raises UsageError in one line.
    """
    from mbvd_jax import checkpoint as ckpt

    saved = manager.all_steps()
    if step is None and not saved:
        return None
    try:
        if step is None:
            got = manager.restore_readable(template)
        else:
            got = ckpt.Restored(*manager.restore(template, step=step), unreadable=())
        newer = [s for s in sorted(saved, reverse=True) if s > got.step]
        # Named by what is known of them: only the fallback tried (and failed) to read them.
        moved = manager.set_aside(newer, "unreadable" if step is None else "skipped")
    except ckpt.CheckpointError as err:
        raise UsageError(f"--resume: {err}") from None
    if got.unreadable:
        print(
            ckpt.fallback_note(manager.directory, got.unreadable, got.step, moved), file=sys.stderr
        )
    elif moved:
        print(
            f"note: --step {step}: the newer checkpoint{'s' if len(newer) > 1 else ''} "
            f"{', '.join(map(str, newer))} in {manager.directory} "
            f"{'are' if len(newer) > 1 else 'is'} kept there as "
            f"{', '.join(m.name for m in moved)}",
            file=sys.stderr,
        )
    return got.step, got.state, got.extra


def train(
    cfg: C.Config,
    run_dir: Path,
    *,
    resume: bool = False,
    step: int | None = None,
    env=None,
    max_chunks: int | None = None,
) -> TrainResult:
    """Run training to ``cfg.train.total_steps`` env steps per run (Python API).

    ``step``: with ``resume``, the checkpoint to continue from (default: the newest
    that can be read).
    """
    if step is not None and not resume:
        raise UsageError("--step needs --resume")
    import jax

    from mbvd_jax import checkpoint as ckpt
    from mbvd_jax.logging import MetricsWriter, Progress, summarize_chunk
    from mbvd_jax.sharding import shard_runs
    from mbvd_jax.trainer import make_train

    env = env if env is not None else build.make_env(cfg)
    run_dir = Path(run_dir)
    if not resume:
        # First, so that even a run that fails to compile is one --overwrite may replace.
        _write_config(cfg, run_dir)

    trainer = make_train(cfg, env)
    runs = trainer.runs
    labels = build.run_labels(runs)
    manager = ckpt.CheckpointManager(run_dir, cfg)
    ts = trainer.init()
    last_test = None
    # The evaluation keys are a stream of their own, carried across a resume
    # so a resumed run evaluates on exactly the episodes of an unbroken one.
    eval_key = jax.random.key(cfg.train.seed + 10_007)
    if resume:
        try:
            found = _restore_for_resume(manager, ts, step)
        except UsageError:
            manager.close()
            raise
        if found is not None:
            restored, ts, extra = found
            last_test = extra.get("test_returns")
            if extra.get("eval_key") is not None:
                eval_key = ckpt.key_from_json(extra["eval_key"], eval_key)
            print(f"resuming from the checkpoint at env step {restored}", file=sys.stderr)
        # Rows logged after the restored checkpoint (which may be older than the
        # newest, see above) are logged again by this run: cut at its episode count.
        ckpt.trim_metrics(run_dir / "metrics.csv", int(np.max(np.asarray(ts.episodes))))
        # Rewritten only after the restore, so a refused resume leaves the saved config.
        _write_config(cfg, run_dir)
    # After the restore, so that a refused resume says only why, in one line.
    if jax.default_backend() == "cpu":
        print("note: no GPU found, training on the CPU", file=sys.stderr)
    ts = shard_runs(ts, cfg.run.devices)
    # Restored arrays are committed to their device and fresh ones are not; jit
    # compiles a program for each, so commit both alike (one compile, one cache entry).
    ts = jax.tree.map(lambda x: x if x.committed else jax.device_put(x, x.sharding), ts)

    writer = MetricsWriter(run_dir, list(runs[0].point), cfg.run.tensorboard, resume=resume)
    steps = int(np.min(np.asarray(ts.env_steps)))
    progress = Progress(cfg.train.total_steps, steps, cfg.run.progress)
    next_eval = (steps // cfg.run.eval_every + 1) * cfg.run.eval_every
    # Both schedules are functions of the step alone, so a resumed run keeps them.
    next_save = (steps // cfg.run.save_every + 1) * cfg.run.save_every
    t_start, steps_start = time.perf_counter(), steps
    chunks = 0
    try:
        while steps < cfg.train.total_steps and (max_chunks is None or chunks < max_chunks):
            t0 = time.perf_counter()
            ts, metrics = trainer.chunk(ts)
            metrics = jax.device_get(metrics)
            chunks += 1
            prev = steps
            steps = int(np.min(np.asarray(metrics["env_steps"])[:, -1]))
            elapsed = time.perf_counter() - t0
            sps = (steps - prev) * len(runs) / max(elapsed, 1e-9)
            _stop_if_nonfinite(metrics, ts, runs, manager)
            rows = summarize_chunk({k: v for k, v in metrics.items() if k != "nonfinite"})
            test = None
            if steps >= next_eval or steps >= cfg.train.total_steps:
                eval_key, k = jax.random.split(eval_key)
                evaluation = jax.device_get(trainer.evaluate_stats(ts, k))
                last_test = np.asarray(evaluation["returns"])
                test = last_test
                next_eval = (steps // cfg.run.eval_every + 1) * cfg.run.eval_every
            wall = time.perf_counter() - t_start
            for r, row in enumerate(rows):
                row.update(run=r, seed=runs[r].seed, sps=sps, wall_time=wall, **runs[r].point)
                if test is not None:
                    row.update(
                        test_return=float(test[r].mean()),
                        test_return_std=float(test[r].std()),
                        test_length=float(np.mean(evaluation["lengths"][r])),
                        test_action_sq=float(np.mean(evaluation["action_sq"][r])),
                    )
            writer.write(rows, labels)
            median = (
                float(np.median(test.mean(axis=1)))
                if test is not None
                else (float(np.median(last_test.mean(axis=1))) if last_test is not None else None)
            )
            progress.update(min(steps, cfg.train.total_steps), sps, median)
            if steps >= next_save:
                manager.save(
                    steps, ts, {"test_returns": last_test, "eval_key": ckpt.key_to_json(eval_key)}
                )
                next_save = (steps // cfg.run.save_every + 1) * cfg.run.save_every
        if steps > 0 and manager.latest_step() != steps:
            manager.save(
                steps, ts, {"test_returns": last_test, "eval_key": ckpt.key_to_json(eval_key)}
            )
    finally:
        manager.wait()
        manager.close()
        progress.close()
        writer.close()
    total = time.perf_counter() - t_start
    if cfg.run.progress and total > 0:
        print(
            f"done: {steps:,} env steps per run, {len(runs)} runs, "
            f"{(steps - steps_start) * len(runs) / total:,.0f} env steps/s overall; "
            f"run directory {run_dir}",
            file=sys.stderr,
        )
    return TrainResult(state=ts, run_dir=run_dir, env_steps=steps, test_returns=last_test)


class NonFiniteLoss(UsageError):
    """Training diverged; reported in one line, the last good checkpoint stays."""


def _stop_if_nonfinite(metrics, ts, runs, manager) -> None:
    """Raise NonFiniteLoss naming the first diverged run, before its state is saved."""
    from mbvd_jax import checkpoint as ckpt

    loss_bad = np.asarray(metrics["nonfinite"])  # [R, iterations]
    bad = sorted(set(np.flatnonzero(loss_bad.any(axis=1))) | set(ckpt.nonfinite_runs(ts)))
    if not bad:
        return
    r = int(bad[0])
    env_steps = np.asarray(metrics["env_steps"])[r]
    at = int(env_steps[np.argmax(loss_bad[r])] if loss_bad[r].any() else env_steps[-1])
    manager.wait()
    kept = manager.latest_step()
    kept = f"step {kept}" if kept is not None else "none yet"
    which = ", ".join([*(f"{k}={v}" for k, v in runs[r].point.items()), f"seed {runs[r].seed}"])
    raise NonFiniteLoss(
        f"non-finite loss at env step {at} in run {r} ({which}); training "
        f"stopped, last good checkpoint: {kept}"
    )


def _out_of_memory(err: Exception, cfg: C.Config, run_dir: Path) -> UsageError | None:
    """A one-line UsageError for XLA running out of device memory, else None."""
    import jax

    from mbvd_jax.checkpoint import CheckpointError, CheckpointManager

    if not isinstance(err, jax.errors.JaxRuntimeError) or "RESOURCE_EXHAUSTED" not in str(err):
        return None
    try:
        with CheckpointManager(run_dir, cfg, read_only=True) as manager:
            step = manager.latest_step()
    except CheckpointError:  # no checkpoints directory yet
        step = None
    kept = (
        f"{run_dir} keeps step {step} (--resume continues it)"
        if step is not None
        else f"nothing was saved in {run_dir} (--overwrite replaces it)"
    )
    # A larger share of the card is not offered as a cure: XLA's scratch request grew
    # with it in the one run measured (docs/benchmarks.md); the share in effect is named.
    fraction = os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.75")
    return UsageError(
        f"out of device memory ({str(err).splitlines()[0][:120]}, with "
        f"XLA_PYTHON_CLIENT_MEM_FRACTION={fraction}); fewer train.seeds, "
        f"train.envs_per_seed or train.buffer_size, train.remat=true, or a "
        f"train.update_group below the runs, fit more; {kept}"
    )


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    bounds = (("seeds", 1), ("total_steps", 1), ("envs_per_seed", 1), ("devices", 0), ("step", 0))
    for name, low in bounds:
        v = getattr(args, name)
        if v is not None and v < low:
            raise UsageError(f"--{name.replace('_', '-')} must be >= {low}, got {v}")
    if args.step is not None and not args.resume:
        raise UsageError("--step needs --resume (it picks the checkpoint to continue from)")
    extra = {
        "train.seeds": args.seeds,
        "train.total_steps": args.total_steps,
        "train.envs_per_seed": args.envs_per_seed,
        "run.devices": args.devices,
    }
    config_files = args.config
    if (
        args.resume
        and args.run_dir
        and (Path(args.run_dir) / "config.yaml").is_file()
        and not (args.env or args.algo or args.config or args.set or args.sweep)
    ):
        # A bare --resume continues the saved config; the same assembly as a fresh
        # run's, so --seeds and --total-steps are checked and coerced alike.
        config_files = [str(Path(args.run_dir) / "config.yaml")]
    cfg = assemble_config(
        env_name=args.env,
        algo=args.algo,
        config_files=config_files,
        sets=args.set,
        sweeps=args.sweep,
        extra=extra,
    )
    # Bad scenarios and device counts fail before the run directory is touched.
    env = build.make_env(cfg)
    check_devices(cfg)
    run_dir = prepare_run_dir(cfg, args.run_dir, args.resume, args.overwrite)
    setup_compile_cache(cfg.run.compile_cache)
    try:
        result = train(cfg, run_dir, resume=args.resume, step=args.step, env=env)
    except Exception as err:
        oom = _out_of_memory(err, cfg, run_dir)
        if oom is None:
            raise
        raise oom from None
    if result.test_returns is not None and not math.isnan(float(result.test_returns.mean())):
        med = float(np.median(result.test_returns.mean(axis=1)))
        print(f"median test return over runs: {med:.2f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
