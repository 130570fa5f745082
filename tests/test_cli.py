"""The training command line: bad input gives one line and exit code 2; a real short run."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import mbvd_jax.build as build_mod
from mbvd_jax.cli import UsageError, prepare_output_file, run_main
from mbvd_jax.train import main


def run(argv, capsys):
    code = run_main(main, argv)
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--env", "cheetah"], "unknown scenario"),
        (["--env", "ant_4x2", "--set", "mbvd.fa_head=true"], "fa_head predicts one mask"),
        (["--set", "mbvd.fa_head=true"], "fa_head learns the env's action masks"),
        (["--algo", "dqn"], "unknown algorithm 'dqn'"),
        (["--set", "train.nope=1"], "unknown key train.nope"),
        (["--set", "train.lr=0"], "train.lr: must be > 0"),
        (["--set", "train.lr=-0.1"], "train.lr: must be > 0"),
        (["--set", "train.batch_size=0"], "train.batch_size: must be >= 1"),
        (["--seeds", "0"], "--seeds (train.seeds): must be >= 1"),
        (["--total-steps", "-5"], "--total-steps (train.total_steps): must be >= 1"),
        (["--envs-per-seed", "0"], "--envs-per-seed (train.envs_per_seed): must be >= 1"),
        (["--devices", "-1"], "--devices (run.devices): must be >= 0"),
        (["--devices", "64"], "run.devices=64 but only"),
        (["--set", "env.num_bins=1"], "num_bins"),
        (["--sweep", "model.hidden_dim=32,64"], "cannot be swept"),
        (["--resume"], "--resume needs --run-dir"),
        (["--step", "48"], "--step needs --resume"),
        (["--resume", "--step", "-1"], "--step must be >= 0"),
        (["--seeds", "2", "--set", "train.update_group=3"], "update_group=3 does not divide"),
        (["--set", "train.seed=4294967296"], "train.seed: must be <= "),
        (["--set", "train.seed=10000000000000000000"], "train.seed: must be <= "),
        (["--set", "train.total_steps=3000000000"], "train.total_steps: must be <= 2147483647"),
        (["--set", "train.gamma=1.5"], "train.gamma: must be <= 1.0"),
        (["--env", ""], "env.name: expected a name (a non-empty string)"),
        (["--algo", ""], "algo: expected a name (a non-empty string)"),
        (["--set", "env.physics=quick"], "env.physics: must be one of default, faithful"),
        (["--bogus-flag"], "unrecognized arguments"),
    ],
)
def test_bad_input_is_one_line_exit_2(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert_refused_in_one_line(argv, needle, capsys, tmp_path)


def assert_refused_in_one_line(argv, needle, capsys, cwd):
    """Exit code 2, one line naming the problem, and no run directory made under cwd."""
    code, err = run(argv, capsys)
    assert code == 2
    assert len(err) == 1 and needle in err[0], err
    assert not (cwd / "runs").exists()


@pytest.mark.parametrize("saved", [False, True])
def test_out_of_device_memory_is_one_line(saved, capsys, tmp_path, monkeypatch):
    import jax

    import mbvd_jax.loop as loop_mod

    def exhausted(cfg, run_dir, **_):
        if saved:
            (run_dir / "checkpoints" / "48").mkdir(parents=True)
            (run_dir / "checkpoints" / "64.orbax-checkpoint-tmp-1").mkdir()  # unfinished
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 9 bytes.\n")

    monkeypatch.setattr(loop_mod, "train", exhausted)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    run_dir = tmp_path / "run"
    code, err = run(["--env", "hopper_3x1", "--run-dir", str(run_dir)], capsys)
    assert code == 2 and len(err) == 1, err
    # The contract: what ran out, the memory share in effect, the fields that cut
    # memory, and what the run directory keeps.
    assert err[0].startswith("error: out of device memory") and "RESOURCE_EXHAUSTED" in err[0]
    assert "XLA_PYTHON_CLIENT_MEM_FRACTION=0.9" in err[0]
    for lever in ("train.seeds", "train.envs_per_seed", "train.buffer_size", "train.remat"):
        assert lever in err[0], lever
    assert "train.update_group" in err[0]
    if saved:  # the newest finished checkpoint, not the unfinished one
        assert "step 48" in err[0] and "--resume" in err[0] and "step 64" not in err[0]
    else:
        assert "nothing was saved" in err[0] and "--overwrite" in err[0]


def test_device_memory_fraction_is_set_unless_the_user_set_it(monkeypatch):
    from mbvd_jax.cli import DEVICE_MEMORY_FRACTION

    seen = []
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    run_main(lambda argv: seen.append(os.environ["XLA_PYTHON_CLIENT_MEM_FRACTION"]))
    monkeypatch.setenv("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.5")
    run_main(lambda argv: seen.append(os.environ["XLA_PYTHON_CLIENT_MEM_FRACTION"]))
    assert seen == [DEVICE_MEMORY_FRACTION, "0.5"] and DEVICE_MEMORY_FRACTION == "0.9"


def test_other_runtime_errors_keep_their_traceback(tmp_path, monkeypatch):
    import jax

    import mbvd_jax.loop as loop_mod

    def broken(cfg, run_dir, **_):
        raise jax.errors.JaxRuntimeError("INTERNAL: something else")

    monkeypatch.setattr(loop_mod, "train", broken)
    with pytest.raises(jax.errors.JaxRuntimeError, match="INTERNAL"):
        run_main(main, ["--env", "hopper_3x1", "--run-dir", str(tmp_path / "run")])


def test_malformed_yaml_and_missing_file(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: {lr: [\n")
    code, err = run(["--config", str(bad)], capsys)
    assert code == 2 and len(err) == 1 and "malformed YAML" in err[0]
    code, err = run(["--config", str(tmp_path / "none.yaml")], capsys)
    assert code == 2 and "not found" in err[0]


def test_existing_run_dir_is_never_overwritten(capsys, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.csv").write_text("precious\n")
    code, err = run(["--run-dir", str(run_dir)], capsys)
    assert code == 2 and "exists" in err[0] and "--resume" in err[0]
    assert (run_dir / "metrics.csv").read_text() == "precious\n"
    code, err = run(["--run-dir", str(run_dir), "--resume"], capsys)
    assert code == 2 and "no config.yaml" in err[0]
    assert (run_dir / "metrics.csv").read_text() == "precious\n"


@pytest.mark.parametrize(
    "text, flags, needle",
    [
        ("env: hopper_3x1\n", [], "env: expected a mapping"),
        ("train: 5\n", ["--set", "train.lr=0.1"], "train: expected a mapping of fields"),
        ("sweep: [1]\n", ["--sweep", "train.lr=0.1,0.2"], "sweep: expected a mapping"),
        ("env: {name: 5}\n", [], "env.name: expected a name (a non-empty string), got 5"),
        ("algo: [qmix]\n", [], "algo: expected a name (a non-empty string), got ['qmix']"),
    ],
)
def test_config_file_of_the_wrong_shape(text, flags, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.yaml").write_text(text)
    assert_refused_in_one_line(["--config", "c.yaml", *flags], needle, capsys, tmp_path)


def test_config_file_that_is_not_text(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.yaml").write_bytes(b"\xff\xfe env")
    assert_refused_in_one_line(
        ["--config", "c.yaml"], "c.yaml is not a UTF-8 text file", capsys, tmp_path
    )


def test_run_dir_that_is_a_file_or_cannot_be_made(capsys, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("precious\n")
    code, err = run(["--env", "hopper_3x1", "--run-dir", str(afile)], capsys)
    assert code == 2 and len(err) == 1 and "is a file, not a directory" in err[0], err
    assert afile.read_text() == "precious\n"
    code, err = run(["--env", "hopper_3x1", "--run-dir", str(afile / "sub")], capsys)
    assert code == 2 and len(err) == 1 and "is a file" not in err[0], err
    assert "cannot create run directory" in err[0], err


def test_output_file_is_checked_without_making_anything(tmp_path):
    out = tmp_path / "a" / "b" / "x.png"
    assert prepare_output_file(out, "--out") == out
    assert not (tmp_path / "a").exists()  # the writer makes the folders, once it writes
    (tmp_path / "afile").write_text("precious\n")
    with pytest.raises(UsageError, match=r"cannot make folder .*afile/sub \(.*afile is a file\)"):
        prepare_output_file(tmp_path / "afile" / "sub" / "x.png", "--out")
    with pytest.raises(UsageError, match="is a directory, not a file"):
        prepare_output_file(tmp_path, "--out")
    assert (tmp_path / "afile").read_text() == "precious\n"


def test_overwrite_refused_by_a_config_check_keeps_the_old_run(capsys, tmp_path):
    # The config's checks come before --overwrite deletes anything.
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text("precious: true\n")
    (run_dir / "metrics.csv").write_text("step\n1\n")
    argv = ["--seeds", "2", "--set", "train.update_group=3", "--run-dir", str(run_dir)]
    code, err = run([*argv, "--overwrite"], capsys)
    assert code == 2 and len(err) == 1 and "does not divide the 2 runs" in err[0], err
    assert (run_dir / "config.yaml").read_text() == "precious: true\n"
    assert (run_dir / "metrics.csv").read_text() == "step\n1\n"


def test_overwrite_deletes_only_a_run_directory(capsys, tmp_path):
    folder = tmp_path / "work"
    folder.mkdir()
    (folder / "notes.txt").write_text("precious\n")
    code, err = run(["--env", "hopper_3x1", "--run-dir", str(folder), "--overwrite"], capsys)
    assert code == 2 and len(err) == 1 and "holds no run" in err[0], err
    assert (folder / "notes.txt").read_text() == "precious\n"


@pytest.mark.parametrize(
    "argv",
    [
        ["--env", "nope"],
        # Refused after the MuJoCo model compiled: MuJoCo's own notes (halfcheetah's
        # deprecated settotalmass) must not reach stderr or leave a MUJOCO_LOG.TXT.
        ["--env", "halfcheetah_6x1", "--devices", "64"],
    ],
)
def test_subprocess_error_has_no_traceback(argv, tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "mbvd_jax.train", *argv],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert out.stdout == ""
    assert not list(tmp_path.iterdir())  # no run directory, no log file


def _short_run_argv(run_dir, env="hopper_3x1"):
    return [
        "--env",
        env,
        "--algo",
        "qmix",
        "--seeds",
        "2",
        "--total-steps",
        "60",
        "--envs-per-seed",
        "2",
        "--set",
        "env.episode_limit=15",
        "--set",
        "train.batch_size=2",
        "--set",
        "train.buffer_size=8",
        "--set",
        "run.log_every=15",
        "--set",
        "run.eval_every=30",
        "--set",
        "run.eval_episodes=2",
        "--set",
        "run.progress=false",
        "--set",
        "run.compile_cache=none",
        "--run-dir",
        str(run_dir),
    ]


def test_short_run_leaves_a_run_directory(tmp_path, monkeypatch):
    """The whole command on the coordination game (compiles in seconds)."""

    sys.path.insert(0, str(Path(__file__).parent))
    from toy_env import CoordinationGame

    monkeypatch.setattr(
        build_mod, "make_env", lambda cfg: CoordinationGame(episode_limit=cfg.env.episode_limit)
    )
    run_dir = tmp_path / "run"
    assert main(_short_run_argv(run_dir)) == 0
    check_run_dir(run_dir)


@pytest.mark.slow
def test_short_real_run_on_hopper(tmp_path):
    run_dir = tmp_path / "run"
    assert main(_short_run_argv(run_dir)) == 0
    check_run_dir(run_dir)


def check_run_dir(run_dir):
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert cfg["env"]["episode_limit"] == 15 and cfg["algo"] == "qmix"
    assert cfg["train"]["envs_per_seed"] == 2  # the flag's field
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert {r["seed"] for r in rows} == {"0", "1"}
    assert {"env_steps", "train_return", "test_return", "loss_td", "sps"} <= set(rows[0])
    assert any(r["test_return"] for r in rows)
    # Every evaluated row says how long the greedy episodes ran (the limit is 15)
    # and how hard they pushed, a squared place in [-1, 1].
    for r in rows:
        if r["test_return"]:
            assert 1 <= float(r["test_length"]) <= 15
            assert 0 <= float(r["test_action_sq"]) <= 1
    assert list((run_dir / "tensorboard").iterdir())
    assert (run_dir / "checkpoints").is_dir()


CACHE_SCRIPT = """
import json, sys
from collections import Counter
import jax
import jax.monitoring
sys.path.insert(0, {tests!r})
import mbvd_jax.loop as loop_mod
import mbvd_jax.train as train_mod
from toy_env import CoordinationGame

events = Counter()
jax.monitoring.register_event_listener(lambda name, **kw: events.update([name]))
import mbvd_jax.build as build_mod
build_mod.make_env = lambda cfg: CoordinationGame(episode_limit=cfg.env.episode_limit)
setup = loop_mod.setup_compile_cache


def setup_every_program(where):
    # Every program, not those over the 1 s threshold: a compile time near the
    # threshold would make the runs' entries depend on the machine's load.
    setup(where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


loop_mod.setup_compile_cache = setup_every_program
argv = {argv!r}
assert train_mod.main(argv) == 0
print(json.dumps(dict(events)))
"""


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
def test_second_run_of_a_config_reuses_the_compilation_cache(tmp_path):
    """`run.compile_cache` (default: a user cache) persists compiled programs across runs."""
    cache = tmp_path / "cache"

    def train_once(name):
        argv = _short_run_argv(tmp_path / name)
        argv[argv.index("run.compile_cache=none")] = f"run.compile_cache={cache}"
        script = CACHE_SCRIPT.format(tests=str(Path(__file__).parent), argv=argv)
        out = subprocess.run(
            [sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path
        )
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    def programs():  # one file per program (access-time files only with a size limit)
        return sorted(p.name for p in cache.iterdir() if not p.name.endswith("-atime"))

    first = train_once("a")
    entries = programs()
    assert first.get("/jax/compilation_cache/cache_misses", 0) > 0 and entries
    second = train_once("b")
    # Every program written by the first run is read back, none is missed.
    assert second.get("/jax/compilation_cache/cache_hits", 0) == len(entries)
    assert second.get("/jax/compilation_cache/cache_misses", 0) == 0
    assert programs() == entries


def test_the_tests_folder_on_sys_path_hides_no_project_package(tmp_path):
    # Scripts the tests run put tests/ first on sys.path (for toy_env); a folder
    # there named like a project package would stand in for it as a namespace
    # package wherever the install is an import hook rather than a path entry.
    tests = Path(__file__).parent
    script = (
        f"import sys; sys.path.insert(0, {str(tests)!r}); import envs, mbvd_jax; "
        "print(envs.__file__); print(mbvd_jax.__file__)"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [sys.executable, "-P", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    files = proc.stdout.split()
    assert len(files) == 2 and all(f.endswith("__init__.py") for f in files), files
    assert not any(Path(f).is_relative_to(tests) for f in files), files
