"""The host loop: runs the compiled program chunk by chunk, evaluating, logging and
checkpointing between chunks (:func:`train`, also the Python API).

``python -m mbvd_jax.train`` is its command line (mbvd_jax/train.py); the
program itself is :func:`mbvd_jax.core.program.make_train`'s.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np
import yaml

from mbvd_jax import build
from mbvd_jax import checkpoint as ckpt
from mbvd_jax import config as C
from mbvd_jax.cli import STEP_NEEDS_RESUME, UsageError
from mbvd_jax.logging import MetricsWriter, Progress, summarize_chunk, trim_metrics
from mbvd_jax.sharding import ShardingError, choose_device_count, shard_runs


def check_devices(cfg: C.Config) -> None:
    """Refuse a ``run.devices`` that the visible devices or the run count cannot take."""
    num_runs = C.run_count(cfg)
    try:
        choose_device_count(num_runs, cfg.run.devices, len(jax.devices()))
    except ShardingError as err:
        raise UsageError(str(err)) from None


def setup_compile_cache(where: str) -> None:
    """JAX's persistent compilation cache, so a second run of a config skips compiling.

    ``where``: ``run.compile_cache``, a directory, "auto" (a user cache) or "none".
    """
    folder = C.compile_cache_dir(where)
    if folder is None:
        return
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def write_config(cfg: C.Config, run_dir: Path) -> None:
    (run_dir / "config.yaml").write_text(yaml.safe_dump(C.to_dict(cfg), sort_keys=False))


@dataclass
class TrainResult:
    """What a finished (or stopped) training call leaves behind."""

    state: object
    run_dir: Path
    env_steps: int
    test_returns: np.ndarray | None  # [R, eval_episodes] of the last evaluation
    interrupted: bool = False  # stopped early by an interrupt (its checkpoint saved)


@dataclass
class StopRequest:
    """Whether training should stop after the chunk in flight (see :func:`stop_on_interrupt`);
    mutable: a signal handler sets it while the loop runs."""

    requested: bool = False


@contextlib.contextmanager
def stop_on_interrupt():
    """Within: the first SIGINT (Ctrl-C, or a deadline's signal) asks :func:`train` to stop
    after the chunk in flight, with that chunk's rows, its evaluation and a checkpoint
    (a chunk lasts seconds on a GPU); a second one stops at once (KeyboardInterrupt).

    Yields the :class:`StopRequest` it sets. Outside the main thread, where Python
    delivers no signals, it installs nothing.
    """
    stop = StopRequest()
    # Nothing to catch outside the main thread (Python delivers no signals there) or
    # where SIGINT is ignored (a background job of a shell script keeps ignoring it).
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    ):
        yield stop
        return

    def handler(signum, frame):
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True
        # os.write, not print: a handler that prints while the interrupted code is
        # printing to the same stream (the progress bar) raises a reentrant-call error.
        os.write(
            2,
            b"interrupt: stopping after this chunk, with its rows, evaluation and a "
            b"checkpoint; interrupt again to stop now\n",
        )

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        # None: a handler installed outside Python, which Python cannot put back.
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)


class EvaluateAhead:
    """``trainer.evaluate_stats``, compiled in a background thread from the first chunk on.

    Under ``run.fused_eval`` the evaluations play inside the training chunks, except
    those no chunk follows (a run's last, one due at a checkpoint or at an interrupt):
    they play on their own, in a program otherwise compiled only then. On the GPU that
    compile took about a minute (an MJX task's episode), so at a deadline stop it could
    outlast a scheduler's grace, and the second interrupt lost the checkpoint (MBVD on
    walker2d_6x1, 2026-12-23). Every run that ends calls it, so the compile is never
    wasted; the thread compiles while the card trains.
    """

    def __init__(self, trainer):
        self._trainer = trainer
        self._thread: threading.Thread | None = None
        self._compiled = None

    def start(self, ts) -> None:
        """Compile for carries shaped and placed as ``ts`` (a chunk's output), once."""
        if self._thread is not None:
            return
        spec = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), ts
        )

        def work():
            try:
                self._compiled = self._trainer.compile_evaluate(spec)
            except Exception:  # the inline compile in __call__ then says why
                self._compiled = None

        self._thread = threading.Thread(target=work, name="compile-evaluate", daemon=True)
        self._thread.start()

    def __call__(self, ts, key):
        if self._thread is not None:
            self._thread.join()
        if self._compiled is not None:
            return self._compiled(ts, key)
        return self._trainer.evaluate_stats(ts, key)


def _restore_for_resume(manager, template, step: int | None):
    """``(step, state, extra)`` of the checkpoint a resume continues from; None if none is saved.

    ``step`` None: the newest that restores. Steps newer than the one restored are
    moved aside (after the restore succeeded, so a refused resume changes nothing):
    left in place they would stop the run saving (see CheckpointManager.set_aside).
    Prints one note when it skipped or moved any. Raises UsageError in one line.
    """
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
    trainer=None,
    max_chunks: int | None = None,
    stop: StopRequest | None = None,
) -> TrainResult:
    """Run training to ``cfg.train.total_steps`` env steps per run (Python API).

    ``step``: with ``resume``, the checkpoint to continue from (default: the newest
    that can be read). ``env``, ``trainer``: those of :func:`mbvd_jax.build.build`
    where the caller built them (``env`` alone: the trainer is built on it); by
    default built from ``cfg``. ``stop``: checked after every chunk; once requested,
    training ends there as at ``total_steps`` (the chunk's evaluation if one is due,
    a checkpoint). None: the first SIGINT requests it (:func:`stop_on_interrupt`).
    """
    given = contextlib.nullcontext(stop) if stop is not None else stop_on_interrupt()
    with given as stop:
        if step is not None and not resume:
            raise UsageError(STEP_NEEDS_RESUME)
        if trainer is None:
            env, trainer = build.build(cfg, env)
        elif env is None:
            raise TypeError("train(trainer=...) needs the env it was built on (env=...)")
        run_dir = Path(run_dir)
        if not resume:
            # First, so that even a run that fails to compile is one --overwrite may replace.
            write_config(cfg, run_dir)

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
            trim_metrics(run_dir / "metrics.csv", int(np.max(np.asarray(ts.episodes))))
            # Rewritten only after the restore, so a refused resume leaves the saved config.
            write_config(cfg, run_dir)
        # After the restore, so that a refused resume says only why, in one line.
        if jax.default_backend() == "cpu":
            print("note: no GPU found, training on the CPU", file=sys.stderr)
        ts = shard_runs(ts, cfg.run.devices)
        # Restored arrays are committed to their device and fresh ones are not; jit
        # compiles a program for each, so commit both alike (one compile, one cache entry).
        ts = jax.tree.map(lambda x: x if x.committed else jax.device_put(x, x.sharding), ts)

        wins = env.reports_wins
        writer = MetricsWriter(
            run_dir,
            list(runs[0].point),
            cfg.run.tensorboard,
            resume=resume,
            resumed_from=(
                dict(zip(labels, np.asarray(ts.env_steps).tolist(), strict=True))
                if resume
                else None
            ),
        )

        def write_rows(rows, evaluation):
            """A chunk's rows, with its evaluation's columns where it had one."""
            for r, row in enumerate(rows):
                if wins:  # a column from the first row on, so metrics.csv's header has it
                    row.setdefault("test_win_rate", math.nan)
                if evaluation is not None:
                    row.update(test_summary(evaluation, r))
            writer.write(rows, labels)

        # run.fused_eval: the rows of a chunk whose evaluation the next chunk plays wait
        # for it here ("rows" and the evaluation's "keys"). No checkpoint is saved while
        # one waits (those evaluations play on their own), so a resume never lacks one.
        waiting = None
        # Keys of a fused chunk that has no evaluation to play (its test envs start as
        # ended: they neither play nor hold the collection open).
        idle_keys = jax.random.split(jax.random.key(0), len(runs))
        steps = int(np.min(np.asarray(ts.env_steps)))
        progress = Progress(cfg.train.total_steps, steps, cfg.run.progress)
        next_eval = (steps // cfg.run.eval_every + 1) * cfg.run.eval_every
        # Both schedules are functions of the step alone, so a resumed run keeps them.
        next_save = (steps // cfg.run.save_every + 1) * cfg.run.save_every
        t_start, steps_start = time.perf_counter(), steps
        evaluate_stats = EvaluateAhead(trainer)
        chunks = 0
        stopping = False
        try:
            while steps < cfg.train.total_steps and (max_chunks is None or chunks < max_chunks):
                if stop.requested and waiting is None:
                    # Requested after the last chunk's check (in its evaluation or save):
                    # no need for another chunk, unless one is to play a waiting evaluation.
                    stopping = True
                    break
                t0 = time.perf_counter()
                test = None
                if cfg.run.fused_eval:
                    keys = waiting["keys"] if waiting is not None else idle_keys
                    ts, metrics, played = trainer.chunk_eval(
                        ts, keys, np.bool_(waiting is not None)
                    )
                    if waiting is not None:
                        evaluation = jax.device_get(played)
                        last_test = test = np.asarray(evaluation["returns"])
                        held, waiting = waiting["rows"], None
                        write_rows(held, evaluation)
                else:
                    ts, metrics = trainer.chunk(ts)
                metrics = jax.device_get(metrics)
                evaluate_stats.start(ts)
                # Read once: a request arriving later in this iteration is the next one's.
                stopping = stop.requested
                chunks += 1
                prev = steps
                steps = int(np.min(np.asarray(metrics["env_steps"])[:, -1]))
                elapsed = time.perf_counter() - t0
                sps = (steps - prev) * len(runs) / max(elapsed, 1e-9)
                _stop_if_nonfinite(metrics, ts, runs, manager)
                rows = summarize_chunk({k: v for k, v in metrics.items() if k != "nonfinite"})
                for r, row in enumerate(rows):
                    # wall_time set below; named here to keep its column's place.
                    row.update(run=r, seed=runs[r].seed, sps=sps, wall_time=None, **runs[r].point)
                evaluation = None
                if steps >= next_eval or steps >= cfg.train.total_steps:
                    eval_key, k = jax.random.split(eval_key)
                    next_eval = (steps // cfg.run.eval_every + 1) * cfg.run.eval_every
                    last = steps >= cfg.train.total_steps or chunks == max_chunks or stopping
                    if cfg.run.fused_eval and not last and steps < next_save:
                        waiting = {"rows": rows, "keys": jax.random.split(k, len(runs))}
                    else:
                        evaluation = jax.device_get(evaluate_stats(ts, k))
                        last_test = test = np.asarray(evaluation["returns"])
                # After the evaluation played on its own, as the rows' time includes it.
                for row in rows:
                    row["wall_time"] = time.perf_counter() - t_start
                if waiting is None or waiting["rows"] is not rows:
                    write_rows(rows, evaluation)
                median = (
                    float(np.median(test.mean(axis=1)))
                    if test is not None
                    else (
                        float(np.median(last_test.mean(axis=1))) if last_test is not None else None
                    )
                )
                progress.update(min(steps, cfg.train.total_steps), sps, median)
                if steps >= next_save:
                    manager.save(
                        steps,
                        ts,
                        {"test_returns": last_test, "eval_key": ckpt.key_to_json(eval_key)},
                    )
                    next_save = (steps // cfg.run.save_every + 1) * cfg.run.save_every
                if stopping:
                    break
            if steps > 0 and manager.latest_step() != steps:
                manager.save(
                    steps, ts, {"test_returns": last_test, "eval_key": ckpt.key_to_json(eval_key)}
                )
        finally:
            if waiting is not None:  # stopped before the next chunk played its evaluation
                write_rows(waiting["rows"], None)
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
        return TrainResult(
            state=ts,
            run_dir=run_dir,
            env_steps=steps,
            test_returns=last_test,
            interrupted=stopping and steps < cfg.train.total_steps,
        )


def test_summary(evaluation: dict, r: int) -> dict[str, float]:
    """Run ``r``'s row entries of an evaluation (``Trainer.evaluate_stats``'s arrays)."""
    returns = np.asarray(evaluation["returns"][r])
    row = {
        "test_return": float(returns.mean()),
        "test_return_std": float(returns.std()),
        "test_length": float(np.mean(evaluation["lengths"][r])),
    }
    if "action_sq" in evaluation:
        row["test_action_sq"] = float(np.mean(evaluation["action_sq"][r]))
    if "won" in evaluation:
        row["test_win_rate"] = float(np.mean(evaluation["won"][r]))
    return row


class NonFiniteLoss(UsageError):
    """Training diverged; reported in one line, the last good checkpoint stays."""


def _stop_if_nonfinite(metrics, ts, runs, manager) -> None:
    """Raise NonFiniteLoss naming the first diverged run, before its state is saved."""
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


def out_of_memory(err: Exception, cfg: C.Config, run_dir: Path) -> UsageError | None:
    """A one-line UsageError for XLA running out of device memory, else None."""
    if not isinstance(err, jax.errors.JaxRuntimeError) or "RESOURCE_EXHAUSTED" not in str(err):
        return None
    try:
        with ckpt.CheckpointManager(run_dir, cfg, read_only=True) as manager:
            step = manager.latest_step()
    except ckpt.CheckpointError:  # no checkpoints directory yet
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
