"""Checkpoints: exact resume, recovery from SIGKILL, refusal to overwrite, divergence.

Everything trains the coordination game of ``toy_env`` (4-step episodes), so a
whole train() call compiles and runs in seconds.
"""

import asyncio
import csv
import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from toy_env import CoordinationGame

import mbvd_jax.build as build_mod
from mbvd_jax import checkpoint as ckpt
from mbvd_jax import config as C
from mbvd_jax.cli import UsageError
from mbvd_jax.logging import MetricsWriter, trim_metrics
from mbvd_jax.loop import NonFiniteLoss, train
from mbvd_jax.train import main as train_main
from mbvd_jax.train import prepare_run_dir

TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module", autouse=True)
def compile_cache(tmp_path_factory):
    """One persistent compilation cache for the session's tests and their subprocesses.

    Every train() call builds a new program; with the toy env they are all the
    same program, which on a 2-core CPU takes ~20 s to compile once.
    """
    where = tmp_path_factory.getbasetemp() / "jax_cache"
    names = (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes",
    )
    old = {n: getattr(jax.config, n) for n in names}
    for name, value in zip(names, (str(where), 0.0, 0), strict=True):
        jax.config.update(name, value)
    yield str(where)
    for name, value in old.items():
        jax.config.update(name, value)


def toy_config(total_steps=160, **run) -> C.Config:
    """Two seeds, a chunk of 4 episodes (16 env steps), saves every 3 chunks."""
    run_cfg = {
        "log_every": 16,
        "eval_every": 32,
        "eval_episodes": 4,
        "save_every": 48,
        "keep_checkpoints": 2,
        "progress": False,
        "tensorboard": False,
        "compile_cache": "none",
    }
    run_cfg.update(run)
    return C.from_dict(
        {
            "algo": "qmix",
            "env": {"episode_limit": 4},
            "train": {
                "seeds": 2,
                "total_steps": total_steps,
                "buffer_size": 32,
                "batch_size": 4,
                "eps_anneal_steps": 100,
                "target_update_episodes": 8,
            },
            "run": run_cfg,
        }
    )


def new_dir(cfg, path):
    return prepare_run_dir(cfg, str(path), resume=False, overwrite=False)


def leaves(ts):
    return jax.tree.leaves(jax.device_get(ckpt.to_saveable(ts)))


def metric_rows(run_dir):
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    return [{k: v for k, v in r.items() if k not in ("sps", "wall_time")} for r in rows]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """The toy run made straight through to step 160 (what every resume must match)."""
    cfg = toy_config()
    run_dir = new_dir(cfg, tmp_path_factory.mktemp("straight") / "run")
    result = train(cfg, run_dir, env=CoordinationGame(episode_limit=4))
    assert result.env_steps == 160
    return result


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    """The same run stopped after 5 chunks: checkpoints at steps 48 and 80 (tests copy it).

    80 is off the save schedule, so the end-of-call save is the latest.
    """
    cfg = toy_config()
    run_dir = new_dir(cfg, tmp_path_factory.mktemp("stopped") / "run")
    first = train(cfg, run_dir, env=CoordinationGame(episode_limit=4), max_chunks=5)
    assert first.env_steps == 80
    assert saved_steps(run_dir) == [48, 80]
    return run_dir


def test_stopped_and_resumed_run_matches_a_straight_run(straight, stopped, tmp_path, capsys):
    # TensorBoard on for the resume (the run section may change on a resume).
    cfg, env = toy_config(tensorboard=True), CoordinationGame(episode_limit=4)
    run_dir = tmp_path / "b"
    shutil.copytree(stopped, run_dir)
    capsys.readouterr()
    resumed = train(cfg, run_dir, env=env, resume=True)
    assert "resuming from the checkpoint at env step 80" in capsys.readouterr().err
    assert resumed.env_steps == 160

    for x, y in zip(leaves(straight.state), leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(x, y)
    # The logs continue under one header, with the same evaluations.
    assert metric_rows(straight.run_dir) == metric_rows(run_dir)
    assert (run_dir / "metrics.csv").read_text().count("run,seed") == 1
    np.testing.assert_allclose(straight.test_returns, resumed.test_returns)
    # Latest two kept; the end of the run is saved.
    assert saved_steps(run_dir) == [144, 160]
    # Its TensorBoard events hide any an earlier process logged past step 80.
    assert session_starts(run_dir / "tensorboard" / "seed0") == [81]
    shown = tensorboard_view(run_dir / "tensorboard" / "seed1")
    assert [step for step, _ in shown["loss_td"]] == list(range(96, 161, 16))


def truncate_an_array_file(step_dir: Path) -> None:
    """Cut the largest array file of a checkpoint's state to a quarter (a torn copy)."""
    biggest = max((f for f in (step_dir / "state").rglob("*") if f.is_file()), key=os.path.getsize)
    data = biggest.read_bytes()
    biggest.write_bytes(data[: len(data) // 4])


def tree_bytes(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for a folder)."""
    return {
        str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
        for p in sorted(root.rglob("*"))
    }


# The training CLI on the toy game, as its own process (the one-line contract of stderr).
TRAIN_SCRIPT = textwrap.dedent("""
    import sys
    import jax
    jax.config.update("jax_compilation_cache_dir", {cache!r})
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    sys.path.insert(0, {tests!r})
    import mbvd_jax.train as train_mod
    from mbvd_jax.cli import run_main
    from toy_env import CoordinationGame
    import mbvd_jax.build as build_mod
    build_mod.make_env = lambda cfg: CoordinationGame(episode_limit=cfg.env.episode_limit)
    {prelude}
    sys.exit(run_main(train_mod.main, sys.argv[1:]))
""")

# Every restore first sees the two kinds of report a read left behind by a failed
# restore can make, naming the step being restored: a read that lands on the event
# loop Orbax closed, and a failed read nobody awaits, which asyncio logs. The slowest
# order of events, where they come before the failure reaches the caller.
LATE_READ_FIRST = textwrap.dedent("""
    import asyncio
    import orbax.checkpoint as ocp
    from test_checkpoint import late_read_report, unretrieved_read_report
    closed = asyncio.new_event_loop()
    closed.close()
    original = ocp.CheckpointManager.restore
    def restore(self, step, *args, **kwargs):
        late_read_report(closed)
        unretrieved_read_report(f"{self.directory}/{step}/state/")
        return original(self, step, *args, **kwargs)
    ocp.CheckpointManager.restore = restore
""")


def run_train_cli(argv, cwd, cache, late_reads_first=False):
    script = TRAIN_SCRIPT.format(
        cache=cache, tests=str(TESTS), prelude=LATE_READ_FIRST if late_reads_first else ""
    )
    return subprocess.run(
        [sys.executable, "-c", script, *argv],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=cwd,
    )


def test_fused_evaluations_log_what_evaluations_on_their_own_log(straight, tmp_path):
    """run.fused_eval plays each evaluation beside the next chunk's collection: the
    same test episodes (the same keys), so the same rows and the same training. Here
    the evaluations at 32, 64 and 128 are fused; at 96 (a save) and 160 (the end)
    they play on their own; stopped after 5 chunks and resumed, it still matches."""
    env = CoordinationGame(episode_limit=4)
    cfg = toy_config(fused_eval=True)
    run_dir = new_dir(cfg, tmp_path / "fused")
    first = train(cfg, run_dir, env=env, max_chunks=5)
    assert first.env_steps == 80 and saved_steps(run_dir) == [48, 80]
    result = train(cfg, run_dir, env=env, resume=True)
    assert result.env_steps == 160
    rows = metric_rows(run_dir)
    assert rows == metric_rows(straight.run_dir)
    tested = sorted({int(r["env_steps"]) for r in rows if r["test_return"]})
    assert tested == [32, 64, 96, 128, 160]
    assert len({r["test_return"] for r in rows if r["test_return"]}) > 2
    for x, y in zip(leaves(straight.state), leaves(result.state), strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(result.test_returns, straight.test_returns)


def test_a_fused_run_stopped_while_its_evaluation_waits_keeps_the_chunk_rows(
    straight, tmp_path, monkeypatch
):
    """Interrupted in the chunk that would play step 32's evaluation: step 32's rows
    are logged without their test columns, nothing else lost or changed."""

    def third_raises(call):
        if call == 3:
            raise KeyboardInterrupt

    before_trainer_calls(monkeypatch, "chunk_eval", third_raises)
    cfg = toy_config(fused_eval=True)
    run_dir = new_dir(cfg, tmp_path / "run")
    with pytest.raises(KeyboardInterrupt):
        train(cfg, run_dir, env=CoordinationGame(episode_limit=4))
    rows = metric_rows(run_dir)
    expected = [r for r in metric_rows(straight.run_dir) if int(r["env_steps"]) <= 32]
    assert len(rows) == len(expected) == 4  # two chunks of two runs
    test_columns = [k for k in rows[0] if k.startswith("test_")]
    assert test_columns and expected[-1]["test_return"]
    for got, want in zip(rows, expected, strict=True):
        assert all(got[k] == "" for k in test_columns)
        assert {k: v for k, v in got.items() if k not in test_columns} == {
            k: v for k, v in want.items() if k not in test_columns
        }


def patch_trainer(monkeypatch, replace) -> None:
    """Make the next train() call's trainer ``dataclasses.replace(trainer,
    **replace(trainer))``."""
    import mbvd_jax.core.program as program_mod

    real = program_mod.make_train

    def make_train(cfg, env):
        trainer = real(cfg, env)
        return dataclasses.replace(trainer, **replace(trainer))

    monkeypatch.setattr(program_mod, "make_train", make_train)


@pytest.fixture
def sigint_handled():
    """SIGINT raising KeyboardInterrupt, as in a foreground process, for the tests that
    send it: a shell's background job starts with it ignored, where the trainer rightly
    installs no handler (test_an_ignored_interrupt_stays_ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def before_trainer_calls(monkeypatch, method: str, before) -> None:
    """Make the trainer of the next train() call run ``before(n)`` ahead of its n-th
    call of ``method`` (n from 1)."""

    def replace(trainer):
        calls = []

        def wrapped(*args):
            calls.append(1)
            before(len(calls))
            return getattr(trainer, method)(*args)

        return {method: wrapped}

    patch_trainer(monkeypatch, replace)


def interrupt_in_chunk(monkeypatch, when: int, times: int = 1) -> None:
    """Make the ``when``-th chunk of the next train() call receive ``times`` SIGINTs as it
    starts (fused evaluation: every chunk is a chunk_eval call)."""

    def interrupt(call):
        if call == when:
            signal.raise_signal(signal.SIGINT)
            for _ in range(times - 1):
                # The handler itself: a raised signal's handler runs at Python's next
                # check, which may fall inside a gc callback that swallows the
                # KeyboardInterrupt a second one raises.
                signal.getsignal(signal.SIGINT)(signal.SIGINT, None)

    before_trainer_calls(monkeypatch, "chunk_eval", interrupt)


def test_an_interrupt_stops_after_the_chunk_with_its_evaluation_and_a_checkpoint(
    straight, tmp_path, monkeypatch, capfd, sigint_handled
):
    """SIGINT during the chunk that ends at step 64 (an evaluation step, fused): the
    chunk finishes, its evaluation plays on its own, a checkpoint is saved at 64 and
    the handler is put back; resumed, the run is the straight run, rows and state."""
    before = signal.getsignal(signal.SIGINT)
    interrupt_in_chunk(monkeypatch, when=4)
    cfg = toy_config(fused_eval=True)
    run_dir = new_dir(cfg, tmp_path / "run")
    env = CoordinationGame(episode_limit=4)
    first = train(cfg, run_dir, env=env)
    assert signal.getsignal(signal.SIGINT) is before
    assert "interrupt: stopping after this chunk" in capfd.readouterr().err  # written to fd 2
    assert first.interrupted and first.env_steps == 64
    assert saved_steps(run_dir) == [48, 64]
    rows = metric_rows(run_dir)
    assert rows == [r for r in metric_rows(straight.run_dir) if int(r["env_steps"]) <= 64]
    assert sorted({int(r["env_steps"]) for r in rows if r["test_return"]}) == [32, 64]
    monkeypatch.undo()
    result = train(cfg, run_dir, env=env, resume=True)
    assert not result.interrupted and result.env_steps == 160
    assert metric_rows(run_dir) == metric_rows(straight.run_dir)
    for x, y in zip(leaves(straight.state), leaves(result.state), strict=True):
        np.testing.assert_array_equal(x, y)


def test_a_second_interrupt_stops_at_once(tmp_path, monkeypatch, sigint_handled):
    """Two SIGINTs: KeyboardInterrupt in the chunk ending at 48, before its save; the
    rows of the chunks before it stay, step 32's without the evaluation that chunk
    was playing."""
    before = signal.getsignal(signal.SIGINT)
    interrupt_in_chunk(monkeypatch, when=3, times=2)
    cfg = toy_config(fused_eval=True)
    run_dir = new_dir(cfg, tmp_path / "run")
    with pytest.raises(KeyboardInterrupt):
        train(cfg, run_dir, env=CoordinationGame(episode_limit=4))
    assert signal.getsignal(signal.SIGINT) is before
    assert saved_steps(run_dir) == []
    rows = metric_rows(run_dir)
    assert [int(r["env_steps"]) for r in rows] == [16, 16, 32, 32]
    assert not any(r["test_return"] for r in rows)


def test_an_interrupt_between_chunks_stops_before_the_next(tmp_path, monkeypatch, sigint_handled):
    """SIGINT during step 32's evaluation (played on its own, after that chunk's
    check): the run stops there, saved at 32, without another chunk."""

    def replace(trainer):
        # The loop plays a standalone evaluation with the program it compiled ahead
        # (loop.EvaluateAhead): the interrupt comes as that program starts.
        def compile_evaluate(spec):
            compiled = trainer.compile_evaluate(spec)

            def evaluate(*args):
                signal.raise_signal(signal.SIGINT)
                return compiled(*args)

            return evaluate

        return {"compile_evaluate": compile_evaluate}

    patch_trainer(monkeypatch, replace)
    cfg = toy_config()
    run_dir = new_dir(cfg, tmp_path / "run")
    result = train(cfg, run_dir, env=CoordinationGame(episode_limit=4))
    assert result.interrupted and result.env_steps == 32
    assert saved_steps(run_dir) == [32]
    assert [int(r["env_steps"]) for r in metric_rows(run_dir)] == [16, 16, 32, 32]


def test_an_ignored_interrupt_stays_ignored():
    """A process started with SIGINT ignored (a background job of a shell script)
    keeps ignoring it while it trains."""
    from mbvd_jax.loop import stop_on_interrupt

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with stop_on_interrupt() as stop:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)
            assert not stop.requested
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_the_cli_exits_130_naming_the_step_after_an_interrupt(tmp_path, monkeypatch, capsys):
    import mbvd_jax.loop as loop_mod
    from mbvd_jax.cli import run_main

    def stopped(cfg, run_dir, **_):
        return loop_mod.TrainResult(None, run_dir, 64_000, None, interrupted=True)

    monkeypatch.setattr(loop_mod, "train", stopped)
    run_dir = tmp_path / "run"
    code = run_main(train_main, ["--env", "hopper_3x1", "--run-dir", str(run_dir)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 130
    # The step reached, that a checkpoint is there, and the command that continues.
    assert "64,000" in err[-1] and "checkpoint" in err[-1]
    assert f"--resume --run-dir {run_dir}" in err[-1]


def test_resume_falls_back_past_an_unreadable_checkpoint(
    straight, stopped, tmp_path, compile_cache
):
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    truncate_an_array_file(run_dir / "checkpoints" / "80")
    torn = tree_bytes(run_dir / "checkpoints" / "80")
    proc = run_train_cli(["--resume", "--run-dir", str(run_dir)], tmp_path, compile_cache, True)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr and not proc.stdout
    notes = [line for line in lines if "cannot be read" in line]
    assert len(notes) == 1 and notes[0].startswith("note: checkpoint 80 "), lines
    assert "using 48" in notes[0] and "unreadable-80" in notes[0]
    # Nothing else but what any resume prints.
    others = ("note: no GPU found", "resuming from the checkpoint at env step 48", "median test")
    assert all(line.startswith(others) for line in lines if line != notes[0]), lines
    # The unreadable step is kept as it was, out of the way of the saves that followed.
    assert tree_bytes(run_dir / "checkpoints" / "unreadable-80") == torn
    assert saved_steps(run_dir) == [144, 160]
    # Continued exactly as the run made straight through from step 48, its logs too
    # (the rows logged after 48 by the stopped run were dropped and logged again).
    cfg = toy_config()
    from mbvd_jax.core.program import make_train

    with ckpt.CheckpointManager(run_dir, cfg, read_only=True) as manager:
        template = make_train(cfg, CoordinationGame(episode_limit=4)).init()
        _, final, _ = manager.restore(template)
    for x, y in zip(leaves(straight.state), leaves(final), strict=True):
        np.testing.assert_array_equal(x, y)
    assert metric_rows(straight.run_dir) == metric_rows(run_dir)


def test_resume_from_the_step_named_sets_the_newer_ones_aside(straight, stopped, tmp_path, capsys):
    cfg, env = toy_config(), CoordinationGame(episode_limit=4)
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    newer = tree_bytes(run_dir / "checkpoints" / "80")
    capsys.readouterr()
    resumed = train(cfg, run_dir, env=env, resume=True, step=48)
    err = capsys.readouterr().err
    assert "resuming from the checkpoint at env step 48" in err
    assert "skipped-80" in err and "cannot be read" not in err
    assert tree_bytes(run_dir / "checkpoints" / "skipped-80") == newer
    assert saved_steps(run_dir) == [144, 160]
    for x, y in zip(leaves(straight.state), leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(x, y)
    assert metric_rows(straight.run_dir) == metric_rows(run_dir)


@pytest.mark.parametrize(
    "torn, argv, named",
    [
        # The step named cannot be read: no fallback, whatever older steps there are.
        ([80], ["--step", "80"], ["cannot restore checkpoint 80"]),
        # None can be read: every step named.
        ([80, 48], [], ["none of the 2 checkpoints", "80", "48"]),
        ([], ["--step", "7"], ["no checkpoint at step 7; saved steps: 48, 80"]),
    ],
)
def test_refused_resume_is_one_line_and_changes_nothing(
    torn, argv, named, stopped, tmp_path, capsys, monkeypatch
):
    import mbvd_jax.train as train_mod
    from mbvd_jax.cli import run_main

    monkeypatch.setattr(
        build_mod, "make_env", lambda cfg: CoordinationGame(episode_limit=cfg.env.episode_limit)
    )
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    for step in torn:
        truncate_an_array_file(run_dir / "checkpoints" / str(step))
    before = tree_bytes(run_dir)
    capsys.readouterr()
    code = run_main(train_mod.main, ["--resume", "--run-dir", str(run_dir), *argv])
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert code == 2 and not out.out
    assert len(lines) == 1 and lines[0].startswith("error: --resume: "), lines
    assert all(needle in lines[0] for needle in named), lines
    assert tree_bytes(run_dir) == before


def test_a_step_set_aside_no_longer_stops_saves_below_it(stopped, tmp_path):
    cfg = toy_config()
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    from mbvd_jax.core.program import make_train

    template = make_train(cfg, CoordinationGame(episode_limit=4)).init()
    with ckpt.CheckpointManager(run_dir, cfg) as manager:
        _, ts, extra = manager.restore(template, step=48)
        # Orbax skips, without an error, any save at a step below its latest.
        manager.save(64, ts, extra)
        manager.wait()
        assert saved_steps(run_dir) == [48, 80]
        moved = manager.set_aside([80], "unreadable")
        assert [p.name for p in moved] == ["unreadable-80"]
        manager.save(64, ts, extra)
        manager.wait()
        assert manager.all_steps() == [48, 64]
        # Kept beside the steps, outside Orbax's count of the latest N.
        manager.save(96, ts, extra)
        manager.wait()
        assert saved_steps(run_dir) == [64, 96]
        assert (run_dir / "checkpoints" / "unreadable-80" / "state").is_dir()
        # A second step of that name (set aside by a later resume) keeps both.
        assert [p.name for p in manager.set_aside([96], "unreadable")] == ["unreadable-96"]
        (run_dir / "checkpoints" / "unreadable-64").mkdir()
        assert [p.name for p in manager.set_aside([64], "unreadable")] == ["unreadable-64-2"]
        assert manager.all_steps() == []


def test_fallback_note_and_error_name_every_step(tmp_path):
    where = tmp_path / "checkpoints"
    note = ckpt.fallback_note(where, [(400, "OUT_OF_RANGE: " + "x" * 500)], 200)
    assert "\n" not in note and len(note) < 300
    assert note.startswith("note: checkpoint 400 ") and "using 200" in note
    note = ckpt.fallback_note(where, [(400, "a"), (300, "b")], 200, [where / "unreadable-400"])
    assert "400, 300" in note and "using 200" in note and "unreadable-400" in note
    assert "400: a; 300: b" in note  # each step's own reason
    # A reason shared by every step is said once; long ones are cut to keep one short line.
    same = ckpt.fallback_note(where, [(400, "truncated"), (300, "truncated")], 200)
    assert same.count("truncated") == 1
    # The same failure naming each step's own files is the same reason.
    paths = [
        (s, f'OUT_OF_RANGE: Error reading "x" at local file "{s}/state/d/0"') for s in (400, 300)
    ]
    assert ckpt.fallback_note(where, paths, 200).count("OUT_OF_RANGE") == 1
    long = ckpt.fallback_note(where, [(400, "y" * 500), (300, "z" * 500)], 200)
    assert "\n" not in long and len(long) < len(str(where)) + 250
    assert "400: y" in long and "300: z" in long
    error = ckpt.none_readable_message(where, [(400, "a"), (300, "b"), (200, "c")])
    assert "none of the 3 checkpoints" in error and "400, 300, 200" in error
    assert "400: a; 300: b; 200: c" in error
    # One checkpoint: the error of that one.
    assert ckpt.none_readable_message(where, [(400, "a")]).startswith(
        "cannot restore checkpoint 400"
    )


def test_refused_resume_leaves_the_saved_config(tmp_path):
    cfg, env = toy_config(total_steps=48), CoordinationGame(episode_limit=4)
    run_dir = new_dir(cfg, tmp_path / "run")
    train(cfg, run_dir, env=env)
    saved = (run_dir / "config.yaml").read_bytes()
    shutil.rmtree(run_dir / "checkpoints" / "48" / "state" / "d")  # the arrays' data
    longer = C.replace_dotted(cfg, "train.total_steps", 96)
    with pytest.raises(UsageError, match="--resume: cannot restore checkpoint 48"):
        train(longer, run_dir, env=env, resume=True)
    assert (run_dir / "config.yaml").read_bytes() == saved


class _ReportsOnCollection:
    """Raises ``fail()`` when collected, which Python reports as unraisable."""

    def __init__(self, fail):
        self.fail = fail

    def __del__(self):
        self.fail()


def late_read_report(loop):
    """What a read that completes after Orbax closed ``loop`` reports."""
    _ReportsOnCollection(lambda: loop.call_soon_threadsafe(print))


def unretrieved_read_report(path):
    """What asyncio logs when it collects a failed read of ``path`` that nobody awaited."""
    loop = asyncio.new_event_loop()
    future = loop.create_future()
    future.set_exception(ValueError(f'OUT_OF_RANGE: Error reading "x" at local file "{path}"'))
    del future  # collected now: asyncio logs "Future exception was never retrieved"
    loop.close()


def unretrieved_task_report(path):
    """The same read as a task: asyncio logs "Task exception was never retrieved"."""

    async def read():
        raise ValueError(f'OUT_OF_RANGE: Error reading "x" at local file "{path}"')

    loop = asyncio.new_event_loop()
    task = loop.create_task(read())
    loop.run_until_complete(asyncio.sleep(0.01))  # the task fails; nobody awaits it
    del task
    loop.close()


def test_only_the_late_reads_of_a_failed_restore_are_silenced(monkeypatch):
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(str(u.exc_value)))
    ckpt._silence_late_reads()
    ckpt._silence_late_reads()  # installed once, however many restores run
    loop = asyncio.new_event_loop()
    loop.close()

    def same_words_elsewhere():
        raise RuntimeError("Event loop is closed")

    def other():
        raise RuntimeError("disk on fire")

    late_read_report(loop)
    _ReportsOnCollection(same_words_elsewhere)
    _ReportsOnCollection(other)
    assert seen == ["Event loop is closed", "disk on fire"]


def test_only_unretrieved_reads_of_a_restored_step_are_silenced(tmp_path, caplog):
    restored, other = tmp_path / "checkpoints" / "80", tmp_path / "elsewhere"
    ckpt._silence_late_reads(restored)
    ckpt._silence_late_reads(restored)  # one filter, however many restores run
    with caplog.at_level("ERROR", logger="asyncio"):
        for report in (unretrieved_read_report, unretrieved_task_report):
            report(f"{restored}/state/")
            report(f"{other}/state/")
    messages = [r.getMessage().split(" exception")[0] for r in caplog.records]
    assert messages == ["Future", "Task"]  # each kind of report reached the log
    assert [r.exc_info[1].args[0].split('"')[-2] for r in caplog.records] == [f"{other}/state/"] * 2


def test_restore_round_trip_without_buffer_and_config_check(tmp_path):
    cfg = toy_config(total_steps=32, save_buffer=False)
    env = CoordinationGame(episode_limit=4)
    result = train(cfg, new_dir(cfg, tmp_path / "run"), env=env)
    from mbvd_jax.core.program import make_train

    trainer = make_train(cfg, env)
    template = trainer.init()
    manager = ckpt.CheckpointManager(tmp_path / "run", cfg, read_only=True)
    step, ts, extra = manager.restore(template)  # closed by the last line
    assert step == 32 and not (tmp_path / "run" / "checkpoints" / "32" / "buffer").exists()
    for x, y in zip(leaves(result.state.params), leaves(ts.params), strict=True):
        np.testing.assert_array_equal(x, y)
    assert int(np.asarray(ts.buffer.num_stored).max()) == 0  # the template's empty buffer
    assert extra["test_returns"].shape == (2, 4)
    # The state normalisation (on by default) is part of the checkpoint, and
    # evaluation acts with the saved statistics: evaluate's returns are the live
    # state's, and other statistics give other returns.
    assert cfg.train.normalize and int(np.asarray(ts.norm.count).min()) > 0
    for x, y in zip(leaves(result.state.norm), leaves(ts.norm), strict=True):
        np.testing.assert_array_equal(x, y)
    from mbvd_jax.evaluate import evaluate_run

    evaluated = np.asarray(evaluate_run(tmp_path / "run", env=env).summary["returns"])
    key = jax.random.key(0)
    np.testing.assert_array_equal(evaluated, np.asarray(trainer.evaluate(result.state, key)))
    raw = np.asarray(trainer.evaluate(result.state.replace(norm=None), key))
    assert not np.array_equal(evaluated, raw)
    # An abstract template restores too (what evaluation uses).
    _, ts2, _ = manager.restore(
        jax.eval_shape(trainer.init).replace(buffer=None), with_buffer=False
    )
    np.testing.assert_array_equal(jax.random.key_data(ts2.key), jax.random.key_data(ts.key))

    other = C.replace_dotted(cfg, "train.lr", 1e-3)
    with (
        ckpt.CheckpointManager(tmp_path / "run", other, read_only=True) as wrong,
        pytest.raises(ckpt.CheckpointError, match=r"another configuration \(train.lr"),
    ):
        wrong.restore(template)
    # The run section, the run length and the update's speed knobs may change.
    longer = C.replace_dotted(
        C.replace_dotted(cfg, "train.total_steps", 64), "run.eval_episodes", 7
    )
    knobs = (
        ("train.remat", True),
        ("train.scan_unroll", 4),
        ("train.target_scan", "paired"),
        ("train.update_group", 1),
        ("train.length_buckets", 2),
    )
    for key, value in knobs:
        longer = C.replace_dotted(longer, key, value)
    with ckpt.CheckpointManager(tmp_path / "run", longer, read_only=True) as same:
        assert same.check_step(None) == 32
    with pytest.raises(ckpt.CheckpointError, match=r"step 5\b.*saved steps: 32$"):
        manager.restore(template, step=5)
    manager.close()
    with pytest.raises(ckpt.CheckpointError, match="no checkpoints in"):
        ckpt.CheckpointManager(tmp_path / "nothing", cfg, read_only=True)


def test_trim_metrics_drops_rows_past_the_checkpoint_and_torn_lines(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("run,seed,episodes,x\n0,0,4,1\n1,1,4,2\n0,0,8,3\n1,1,8,4\n0,0,1")
    trim_metrics(path, 4)
    assert path.read_text().splitlines() == ["run,seed,episodes,x", "0,0,4,1", "1,1,4,2"]


def tensorboard_events(folder: Path) -> list:
    """Every Event proto of the TFRecord event files in ``folder``, in the order written."""
    from tensorboardX.proto.event_pb2 import Event

    events = []
    for path in sorted(folder.iterdir(), key=lambda f: f.stat().st_mtime_ns):
        data, at = path.read_bytes(), 0
        while at < len(data):
            size = int.from_bytes(data[at : at + 8], "little")
            events.append(Event.FromString(data[at + 12 : at + 12 + size]))
            at += 12 + size + 4  # length, its crc, the record, its crc
    return events


def session_starts(folder: Path) -> list[int]:
    from tensorboardX.proto.event_pb2 import SessionLog

    return [e.step for e in tensorboard_events(folder) if e.session_log.status == SessionLog.START]


def tensorboard_view(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """The (step, value) points TensorBoard shows per tag, a step logged twice twice:
    a SessionLog START at step s hides what was written before it at steps >= s (its
    documented purge)."""
    from tensorboardX.proto.event_pb2 import SessionLog

    shown: dict[str, list[tuple[int, float]]] = {}
    for event in tensorboard_events(folder):
        if event.session_log.status == SessionLog.START:
            shown = {tag: [p for p in points if p[0] < event.step] for tag, points in shown.items()}
        for value in event.summary.value:
            shown.setdefault(value.tag, []).append((event.step, value.simple_value))
    return shown


def test_tensorboard_hides_the_steps_a_resume_logs_again(tmp_path):
    """metrics.csv loses its rows past the restored checkpoint (trim_metrics); each
    run's TensorBoard events past its own restored step are hidden by the resumed
    writer, so each step shows once, the resumed run's value. Run b's episodes end
    sooner, so it is further along at the same checkpoint."""
    a = lambda step, x: {"env_steps": step, "episodes": step // 100, "x": x}
    b = lambda step, x: {"env_steps": 3 * step, "episodes": step // 100, "x": x}
    first = MetricsWriter(tmp_path, [], tensorboard=True)
    for step in (100, 200, 300):
        first.write([a(step, 1.0), b(step, 1.0)], ["a", "b"])
    first.close()
    time.sleep(1.1)  # event files are named by the second they open in
    again = MetricsWriter(
        tmp_path, [], tensorboard=True, resume=True, resumed_from={"a": 200, "b": 600}
    )
    for step in (300, 400):
        again.write([a(step, 2.0), b(step, 2.0)], ["a", "b"])
    again.close()
    folder = tmp_path / "tensorboard"
    assert sorted(p.name for p in folder.iterdir()) == ["a", "b"]
    assert tensorboard_view(folder / "a")["x"] == [(100, 1.0), (200, 1.0), (300, 2.0), (400, 2.0)]
    assert tensorboard_view(folder / "b")["x"] == [(300, 1.0), (600, 1.0), (900, 2.0), (1200, 2.0)]


def test_a_resume_that_logs_a_new_metric_adds_its_column(tmp_path):
    """A metric the resumed run logs and the file lacks (an option turned on at the
    resume, e.g. train.length_buckets' update_steps) gets a column; older rows are empty
    there, and nothing else changes."""
    row = lambda step, **extra: {"env_steps": step, "episodes": step, "x": 1.0, **extra}
    first = MetricsWriter(tmp_path, [], tensorboard=False)
    first.write([row(1)], ["a"])
    again = MetricsWriter(tmp_path, [], tensorboard=False, resume=True)
    again.write([row(2, update_steps=63.0)], ["a"])
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [(r["env_steps"], r["x"], r["update_steps"]) for r in rows] == [
        ("1", "1", ""),
        ("2", "1", "63"),
    ]


SIGKILL_SCRIPT = textwrap.dedent("""
    import sys
    import jax
    jax.config.update("jax_compilation_cache_dir", {cache!r})
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    sys.path.insert(0, {tests!r})
    from test_checkpoint import toy_config
    from toy_env import CoordinationGame
    from mbvd_jax.loop import train
    train(toy_config(total_steps=10**9, save_every=16, keep_checkpoints=3), {run_dir!r},
          env=CoordinationGame(episode_limit=4))
""")


def saved_steps(run_dir):
    d = run_dir / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def test_run_killed_with_sigkill_resumes_from_its_latest_complete_checkpoint(
    tmp_path, capsys, compile_cache
):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    script = SIGKILL_SCRIPT.format(tests=str(TESTS), run_dir=str(run_dir), cache=compile_cache)
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        deadline = time.time() + 90
        while len(saved_steps(run_dir)) < 2 and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()
        assert saved_steps(run_dir), "no checkpoint appeared in time"
        time.sleep(0.13)  # an arbitrary moment, often mid-save
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    before = saved_steps(run_dir)
    cfg = toy_config(total_steps=before[-1] + 48, save_every=16, keep_checkpoints=3)
    capsys.readouterr()
    result = train(
        cfg,
        prepare_run_dir(cfg, str(run_dir), resume=True, overwrite=False),
        env=CoordinationGame(episode_limit=4),
        resume=True,
    )
    err = capsys.readouterr().err
    restored = int(err.split("resuming from the checkpoint at env step ")[1].split()[0])
    # Unfinished saves live in temporary directories, not under a step's name, so
    # the latest step directory is complete and is the one restored.
    assert restored == before[-1]
    assert result.env_steps == cfg.train.total_steps
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    keys = [(r["run"], r["episodes"]) for r in rows]
    assert len(keys) == len(set(keys))  # no chunk logged twice
    assert sorted({int(r["episodes"]) for r in rows}) == list(
        range(4, result.env_steps // 4 + 1, 4)
    )


def test_existing_run_dir_needs_resume_or_overwrite(tmp_path):
    cfg = toy_config()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("precious")
    with pytest.raises(UsageError, match="exists; pass --resume"):
        prepare_run_dir(cfg, str(run_dir), resume=False, overwrite=False)
    assert (run_dir / "notes.txt").read_text() == "precious"
    with pytest.raises(UsageError, match="exclude each other"):
        prepare_run_dir(cfg, str(run_dir), resume=True, overwrite=True)
    with pytest.raises(UsageError, match=r"no config\.yaml"):
        prepare_run_dir(cfg, str(run_dir), resume=True, overwrite=False)
    # --overwrite deletes a run directory only: this one holds no config.yaml.
    with pytest.raises(UsageError, match=r"holds no run \(no config\.yaml\); refusing"):
        prepare_run_dir(cfg, str(run_dir), resume=False, overwrite=True)
    assert (run_dir / "notes.txt").read_text() == "precious"
    dump = __import__("yaml").safe_dump
    (run_dir / "config.yaml").write_text(dump(C.to_dict(C.replace_dotted(cfg, "train.lr", 1e-3))))
    with pytest.raises(UsageError, match=r"config differs .*: train\.lr: 0\.001 in config\.yaml"):
        prepare_run_dir(cfg, str(run_dir), resume=True, overwrite=False)
    # The run section and the run length may change on resume, as for a checkpoint.
    later = C.replace_dotted(C.replace_dotted(cfg, "run.eval_every", 7), "train.total_steps", 99)
    (run_dir / "config.yaml").write_text(dump(C.to_dict(cfg)))
    assert prepare_run_dir(later, str(run_dir), resume=True, overwrite=False) == run_dir
    assert prepare_run_dir(cfg, str(run_dir), resume=False, overwrite=True) == run_dir
    assert not any(run_dir.iterdir())
    # An empty directory may be used; a fresh one is created.
    empty = tmp_path / "empty"
    empty.mkdir()
    assert prepare_run_dir(cfg, str(empty), resume=False, overwrite=False) == empty
    assert prepare_run_dir(cfg, str(tmp_path / "new" / "run"), False, False).is_dir()


def test_nonfinite_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path):
    """A huge learning rate: the one update of chunk 1 (episode 4, step 16) blows the
    parameters up, and the first update of chunk 2 (step 20) has a non-finite loss."""
    cfg = C.replace_dotted(toy_config(save_every=16), "train.lr", 1e30)
    env = CoordinationGame(episode_limit=4)
    with pytest.raises(NonFiniteLoss) as info:
        train(cfg, new_dir(cfg, tmp_path / "run"), env=env)
    # One line naming the step, the run and its seed, and the checkpoint kept.
    message = str(info.value)
    assert "\n" not in message and "non-finite loss" in message
    assert all(part in message for part in ("step 20", "run 0", "seed 0", "step 16"))
    assert saved_steps(tmp_path / "run") == [16]  # none of the diverged state at step 32
    from mbvd_jax.core.program import make_train

    with ckpt.CheckpointManager(tmp_path / "run", cfg, read_only=True) as manager:
        _, ts, _ = manager.restore(make_train(cfg, env).init())
    assert len(ckpt.nonfinite_runs(ts)) == 0


def test_nonfinite_runs_looks_at_parameters_and_optimizer_state():
    from types import SimpleNamespace

    ok = np.zeros((3, 2), np.float32)
    bad = ok.copy()
    bad[2, 1] = np.inf
    counts = np.zeros(3, np.int32)
    ts = SimpleNamespace(params={"w": ok}, target_params={"w": ok}, opt_state=(bad, counts))
    np.testing.assert_array_equal(ckpt.nonfinite_runs(ts), [2])
    ts.opt_state = (ok, counts)
    assert len(ckpt.nonfinite_runs(ts)) == 0


def test_a_checkpoint_without_a_newer_hyperparameter_restores_with_it(tmp_path):
    """A checkpoint of an earlier version holds fewer hyperparameters (the carry's
    ``hp``): the saved ones are restored as they are, the others come from the
    configuration, which the checkpoint's own was checked to equal."""
    from mbvd_jax.core.program import make_train

    cfg = toy_config(total_steps=32, save_buffer=False)
    trainer = make_train(cfg, CoordinationGame(episode_limit=4))
    ts = trainer.init()
    saved_hp = {f.name: getattr(ts.hp, f.name) for f in dataclasses.fields(ts.hp)}
    del saved_hp["horizon"]  # a field added since the checkpoint was written
    saved_hp["lr"] = 2 * saved_hp["lr"]  # told apart from the configuration's
    new_dir(cfg, tmp_path / "run")
    with ckpt.CheckpointManager(tmp_path / "run", cfg) as writer:
        writer.save(16, ts.replace(hp=saved_hp), {"test_returns": None})
    with ckpt.CheckpointManager(tmp_path / "run", cfg, read_only=True) as reader:
        for template in (ts, jax.eval_shape(trainer.init).replace(hp=trainer.hypers)):
            step, got, _ = reader.restore(template, with_buffer=False)
            assert step == 16
            np.testing.assert_array_equal(got.hp.lr, 2 * np.asarray(ts.hp.lr))
            np.testing.assert_array_equal(got.hp.horizon, ts.hp.horizon)
            np.testing.assert_array_equal(got.hp.gamma, ts.hp.gamma)
            for x, y in zip(leaves(got.params), leaves(ts.params), strict=True):
                np.testing.assert_array_equal(x, y)
        # An abstract template has no values to give: a one-line error names the field.
        with pytest.raises(ckpt.CheckpointError, match=r"predates the hyperparameters horizon;"):
            reader.restore(jax.eval_shape(trainer.init), with_buffer=False)


def test_a_checkpoint_from_before_a_state_field_restores_without_it(tmp_path, monkeypatch):
    """A checkpoint of a version before a state field that is None unless an option uses
    it (``rolling``, train.collect=rolling's envs) lacks that field: it restores, the
    field None as the configuration has it, everything else as saved."""
    from mbvd_jax.core.program import make_train

    cfg = toy_config(total_steps=32, save_buffer=False)
    trainer = make_train(cfg, CoordinationGame(episode_limit=4))
    ts = trainer.init()
    assert ts.rolling is None
    saveable = ckpt.to_saveable

    def older(tree):
        saved = saveable(tree)
        return {
            f.name: getattr(saved, f.name) for f in dataclasses.fields(saved) if f.name != "rolling"
        }

    new_dir(cfg, tmp_path / "run")
    with monkeypatch.context() as patch:
        patch.setattr(ckpt, "to_saveable", older)
        with ckpt.CheckpointManager(tmp_path / "run", cfg) as writer:
            writer.save(16, ts, {"test_returns": None})
    with ckpt.CheckpointManager(tmp_path / "run", cfg, read_only=True) as reader:
        for template in (ts, jax.eval_shape(trainer.init)):
            step, got, _ = reader.restore(template, with_buffer=False)
            assert step == 16 and got.rolling is None and type(got) is type(ts)
            for x, y in zip(leaves(got), leaves(ts.replace(buffer=got.buffer)), strict=True):
                np.testing.assert_array_equal(x, y)
