"""The benchmark scripts refuse bad arguments in one line, before compiling anything."""

import json
import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


def run_script(script, *argv, cwd):
    return subprocess.run(
        [sys.executable, str(BENCHMARKS / script), *argv],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
    )


@pytest.mark.parametrize(
    "script, argv, needle",
    [
        ("train_throughput.py", ["--envs", "nosuch"], "--envs nosuch: unknown scenario 'nosuch'"),
        ("train_throughput.py", ["--algos", "qmix", "nosuch"], "--algos: unknown nosuch; valid: "),
        ("train_throughput.py", ["--seeds", "8", "0"], "expected an integer >= 1, got 0"),
        ("env_throughput.py", ["--profiles", "fast", "nosuch"], "physics must be one of"),
        ("collect_latency.py", ["--repeats", "0"], "--repeats: expected an integer >= 1"),
        ("env_parity.py", ["--robots", "nosuch"], "--robots: unknown nosuch; valid: halfcheetah"),
        ("env_throughput.py", ["--extra-profile", "p:1"], "--extra-profile 'p:1': expected NAME"),
        ("profile_update.py", ["--mbvd-set", "mbvd.max_horizon=0"], "mbvd.max_horizon: must be"),
        ("profile_update.py", ["--seeds", "1", "0"], "--seeds: expected an integer >= 1"),
        ("profile_update.py", ["--set", "train.nosuch=1"], "unknown key train.nosuch"),
        ("eval_cost.py", ["--algo", "qmix", "nosuch"], "--algo: unknown nosuch; valid: "),
        ("eval_cost.py", ["--set", "train.lr=0"], "train.lr: must be > 0"),
        ("eval_cost.py", ["--env", "nosuch"], "--env nosuch: unknown scenario 'nosuch'"),
        ("rolling_collect.py", ["--epsilon", "1.5"], "--epsilon: 1.5 is not in [0, 1]"),
        ("rolling_collect.py", ["--scenario", "nosuch"], "--scenario nosuch: unknown scenario"),
        ("profile_update.py", ["--agent-scan", "nosuch"], "--agent-scan: unknown nosuch"),
        ("world_model_fit.py", ["--epsilon", "1.5"], "--epsilon: 1.5 is not in [0, 1]"),
        ("world_model_fit.py", ["--episodes", "16", "8"], "--batch 32: more than the 16"),
        ("world_model_fit.py", ["--set", "mbvd.nosuch=1"], "unknown key mbvd.nosuch"),
        ("profile_update.py", ["--algos", "vdn"], "--algos: unknown vdn; valid: qmix, mbvd"),
        (
            "profile_update.py",
            ["--algos", "qmix", "--mbvd-set", "mbvd.max_horizon=8"],
            "--algos must include mbvd",
        ),
    ],
)
def test_bad_argument_is_one_line_exit_2(script, argv, needle, tmp_path, monkeypatch, capsys):
    # env_parity.py prints its rows instead of writing a JSON.
    out = [] if script == "env_parity.py" else ["--json", str(tmp_path / "out.json")]
    code = run_in_process(script, [*argv, *out], tmp_path, monkeypatch)
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], captured.err
    assert not (tmp_path / "out.json").exists()


def run_in_process(script, argv, cwd, monkeypatch) -> int:
    """A script run as ``python SCRIPT ARGV`` in this process: its exit code.

    In process, not a subprocess: each subprocess would import the env suite
    (MJX) again, seconds per case; the one-line errors are the same either way.
    """
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", [str(BENCHMARKS / script), *argv])
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    monkeypatch.setenv(
        "XLA_PYTHON_CLIENT_MEM_FRACTION", os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.9")
    )
    try:
        runpy.run_path(str(BENCHMARKS / script), run_name="__main__")
    except SystemExit as exit_:
        return 0 if exit_.code is None else int(exit_.code)
    return 0


def test_quickest_profile_skips_rows_without_a_suite_time(tmp_path):
    rows = [
        {"batch": 128, "profile": "fast", "suite_ms_per_step": 2.0},
        {"batch": 128, "profile": "fast_scan", "suite_ms_per_step": 1.5},
        {"batch": 8, "profile": "p1_4", "suite_ms_per_step": 0.5},
        {"batch": 128, "profile": "mamujoco", "mamujoco_steps_per_s": 5000.0},
    ]
    (tmp_path / "env.json").write_text(json.dumps({"rows": rows}))
    (tmp_path / "bad.json").write_text("not json")
    ok = run_script(
        "quickest_profile.py", "env.json", "missing.json", "--batch", "128", cwd=tmp_path
    )
    assert ok.returncode == 0 and ok.stdout.strip() == "fast_scan", ok.stderr
    for argv, needle in [
        (["bad.json", "--batch", "128"], "bad.json: not an env_throughput JSON"),
        (["env.json", "--batch", "32"], "no suite rows at batch 32"),
    ]:
        proc = run_script("quickest_profile.py", *argv, cwd=tmp_path)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr


def _reproduce():
    import importlib.util

    spec = importlib.util.spec_from_file_location("reproduce", BENCHMARKS / "reproduce.py")
    reproduce = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reproduce)
    return reproduce


def test_reproduce_counts_every_run_of_a_sweep(tmp_path):
    """reproduce.json's sustained env steps/s counts each run, seeds x sweep points, at
    its own last step (the hopper's runs of one program reach different steps), and
    only the steps made in this command (a resumed run's earlier ones are not)."""
    reproduce = _reproduce()
    metrics = tmp_path / "metrics.csv"
    assert reproduce.run_steps(metrics) == {}
    rows = ["run,seed,train.td_lambda,env_steps"]
    rows += [
        f"{r},{r % 2},{0.8 * (r // 2)},{s + 100 * r}" for s in (32000, 64000) for r in range(4)
    ]
    metrics.write_text("\n".join(rows) + "\n")
    after = reproduce.run_steps(metrics)
    assert after == {"0": 64000, "1": 64100, "2": 64200, "3": 64300}
    fresh = reproduce.throughput({}, after, wall=100.0)
    assert fresh == {
        "runs": 4,
        "env_steps_per_run": [64000, 64300],
        "env_steps": 256600,
        "sustained_env_steps_per_s": 2566.0,
    }
    resumed = reproduce.throughput({"0": 32000, "1": 32100, "2": 32200, "3": 32300}, after, 64.0)
    assert resumed["env_steps"] == 128000 and resumed["sustained_env_steps_per_s"] == 2000.0


def test_reproduce_variants_and_resume_checks(tmp_path):
    """Several --envs-per-seed values are one process each, in <algo>_e<N> folders;
    --resume continues only runs whose checkpoint holds the replay buffer."""
    reproduce = _reproduce()
    args = reproduce.parse_args(
        ["--env", "halfcheetah_6x1", "--algos", "qmix", "mbvd", "--envs-per-seed", "1", "32"]
    )
    names = [(j.name, j.algo, j.envs_per_seed) for j in reproduce.jobs(args)]
    assert names == [
        ("qmix_e1", "qmix", 1),
        ("qmix_e32", "qmix", 32),
        ("mbvd_e1", "mbvd", 1),
        ("mbvd_e32", "mbvd", 32),
    ]
    one = reproduce.parse_args(["--env", "hopper_3x1", "--algos", "vdn", "--tag", "l08"])
    (job,) = reproduce.jobs(one)
    assert (job.name, job.envs_per_seed) == ("vdn_l08", 32)
    cmd = reproduce.train_command(one, job, tmp_path / "vdn_l08")
    assert "--overwrite" in cmd and "--resume" not in cmd
    assert "train.envs_per_seed=32" in cmd and "run.log_every=32" in cmd
    assert not any("save_buffer" in c for c in cmd)  # the buffer is kept, for --resume
    again = reproduce.parse_args(["--env", "hopper_3x1", "--algos", "vdn", "--resume"])
    assert "--resume" in reproduce.train_command(again, job, tmp_path / "vdn_l08")

    run = tmp_path / "vdn"
    assert "holds no run" in reproduce.resumable(run)
    run.mkdir()
    (run / "config.yaml").write_text("algo: vdn\n")
    (run / "checkpoints" / "64000" / "state").mkdir(parents=True)
    assert "no checkpoint with its replay buffer" in reproduce.resumable(run)
    (run / "checkpoints" / "64000" / "buffer").mkdir()
    assert reproduce.resumable(run) is None
    # A resume with nothing to continue stops before starting any process.
    argv = ["--env", "hopper_3x1", "--algos", "vdn", "--resume", "--work", str(tmp_path / "w")]
    assert reproduce.main([*argv, "--results", str(tmp_path / "r")]) == 2
    assert not (tmp_path / "r").exists()


def test_reproduce_passes_config_files_and_refuses_bad_ones_before_any_run(
    tmp_path, capsys, monkeypatch
):
    """--config files reach every training process (absolute: they run in the checkout's
    root), and a missing file or a config the trainer would refuse ends the command in
    one line, exit 2, before any process starts or any folder is made."""
    reproduce = _reproduce()
    monkeypatch.chdir(BENCHMARKS.parent)
    preset = "configs/presets/mbvd_forecast.yaml"
    base = ["--env", "halfcheetah_6x1", "--algos", "mbvd", "qmix"]
    base += ["--work", str(tmp_path / "w"), "--results", str(tmp_path / "r")]
    args = reproduce.parse_args([*base, "--config", preset, "--set", "mbvd.w_kl=0.5"])
    assert reproduce.config_error(args) is None
    cmd = reproduce.train_command(args, reproduce.jobs(args)[0], tmp_path / "mbvd")
    at = cmd.index("--config")
    assert cmd[at + 1] == str(BENCHMARKS.parent.resolve() / preset)
    assert cmd.index("mbvd.w_kl=0.5") > at  # --set wins over the file
    cases = [
        (
            ["--config", str(tmp_path / "nosuch.yaml")],
            f"--config: config file not found: {tmp_path}/nosuch.yaml",
        ),
        (["--set", "train.nosuch=1"], "unknown key train.nosuch"),
        # Valid for MBVD, refused for QMIX: every job is checked.
        (["--sweep", "mbvd.horizon=1,3"], "qmix: sweep mbvd.horizon: algo qmix has no"),
    ]
    for extra, needle in cases:
        assert reproduce.main([*base, *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
        assert not (tmp_path / "w").exists() and not (tmp_path / "r").exists()


def test_reproduce_stops_every_run_at_once(tmp_path):
    """At the deadline every training process gets its SIGINT at once, not after the
    one before it has finished stopping (here the first takes 2 s to stop)."""
    import subprocess
    import sys
    import time

    reproduce = _reproduce()
    script = (
        "import signal, sys, time\n"
        "def stop(*_):\n"
        "    open(sys.argv[1], 'w').write(repr(time.time()))\n"
        "    time.sleep(float(sys.argv[2]))\n"
        "    sys.exit(130)\n"
        "signal.signal(signal.SIGINT, stop)\n"
        "print('ready', flush=True)\n"
        "time.sleep(60)\n"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, str(tmp_path / f"{i}.t"), str(linger)],
            stdout=subprocess.PIPE,
            text=True,
        )
        for i, linger in enumerate((2.0, 0.0))
    ]
    assert all(p.stdout.readline().strip() == "ready" for p in procs)
    t0 = time.time()
    reproduce.stop_all(procs)
    assert [p.returncode for p in procs] == [130, 130]
    got = [float((tmp_path / f"{i}.t").read_text()) for i in range(2)]
    assert abs(got[1] - got[0]) < 1.0 and time.time() - t0 < 10


@pytest.mark.slow  # two short trainings of two algorithms: minutes on a 2-core CPU
def test_reproduce_resume_continues_every_run(tmp_path):
    """A second command with --resume continues each run from its checkpoint (with its
    replay buffer): the evidence holds both calls' rows, the second record only its own
    steps, and the first record is kept."""
    argv = [
        sys.executable,
        str(BENCHMARKS / "reproduce.py"),
        "--env", "hopper_3x1", "--algos", "qmix", "vdn", "--seeds", "2",
        "--envs-per-seed", "2", "--eval-every", "300", "--eval-episodes", "2",
        "--set", "env.episode_limit=50", "--set", "train.batch_size=4",
        "--set", "train.buffer_size=20", "--work", str(tmp_path / "w"),
        "--results", str(tmp_path / "r"), "--poll", "1",
    ]  # fmt: skip
    # XLA's own optimisation level: the suite's level 0 (conftest) makes each chunk of
    # these runs a hundred times slower, where compiling is not what is tested.
    flags = os.environ.get("XLA_FLAGS", "").replace("--xla_backend_optimization_level=0", "")
    env = {**os.environ, "XLA_FLAGS": flags.strip()}
    first = subprocess.run([*argv, "--total-steps", "400"], capture_output=True, text=True, env=env)
    assert first.returncode == 0, first.stdout[-2000:]
    results = tmp_path / "r" / "hopper_3x1"
    steps_before = _reproduce().run_steps(results / "qmix" / "metrics.csv")
    assert min(steps_before.values()) >= 400
    second = subprocess.run(
        [*argv, "--total-steps", "800", "--resume"], capture_output=True, text=True, env=env
    )
    assert second.returncode == 0, second.stdout[-2000:]
    assert (
        "resuming from the checkpoint" in (tmp_path / "w" / "hopper_3x1" / "qmix.log").read_text()
    )
    reproduce_steps = _reproduce().run_steps(results / "qmix" / "metrics.csv")
    assert min(reproduce_steps.values()) >= 800
    (resumed,) = results.glob("reproduce_resumed_*.json")
    record = json.loads(resumed.read_text())
    assert record["resumed"] and (results / "reproduce.json").is_file()
    made = record["runs"]["qmix"]["env_steps"]
    assert made == sum(reproduce_steps.values()) - sum(steps_before.values())


def test_run_gpu_names_every_phase_in_its_usage_and_its_error():
    text = (BENCHMARKS / "run_gpu.sh").read_text()
    phases = {
        p for label in re.findall(r"^  ([a-z0-9|-]+)\)$", text, re.M) for p in label.split("|")
    }
    usage = re.search(r"run_gpu\.sh (\S+)", text).group(1).split("|")
    error = re.search(r"unknown phase '\$1'; phases: ([^\"]+)\"", text).group(1).split()
    assert "late" in phases and len(phases) > 20
    assert set(usage) == phases and set(error) == phases


@pytest.mark.slow  # two short world-model fits on halfcheetah_6x1: about a minute
@pytest.mark.parametrize("residual", [False, True])
def test_world_model_fit_reports_the_forecast_and_trains_the_world_model(tmp_path, residual):
    """The fit's rows: ``ratio`` is ``prior_err / still``; a residual prior starts at
    exactly "nothing changes" (ratio 1: its learned step starts at zero); 60 steps
    of the world-model losses lower the held-out posterior reconstruction."""
    out = tmp_path / "fit.json"
    argv = ["--episode-limit", "10", "--episodes", "8", "4", "--batch", "4"]
    argv += ["--steps", "60", "--eval-every", "30", "--json", str(out)]
    if residual:
        argv += ["--set", "mbvd.prior_residual=true"]
    proc = run_script("world_model_fit.py", *argv, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert [r["step"] for r in rows] == [0, 30, 60]
    for row in rows:
        test = row["test"]
        assert test["ratio"] == pytest.approx(test["prior_err"] / test["still"])
    first, last = rows[0]["test"], rows[-1]["test"]
    if residual:
        assert first["ratio"] == pytest.approx(1.0, abs=1e-6)
    else:
        assert first["ratio"] > 1.0  # an untrained prior is no forecast
    assert last["loss_rc"] < 0.8 * first["loss_rc"]
    assert result["set"] == ({"mbvd.prior_residual": True} if residual else {})
