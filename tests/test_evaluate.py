"""Evaluating checkpoints: the table and JSON of every run, a video, and bad input.

The env is the coordination game with a tiny MuJoCo body attached (its two
slide joints show the step and the target), so evaluation and rendering run
the real code paths in seconds.
"""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from flax import struct
from test_checkpoint import (
    LATE_READ_FIRST,
    compile_cache,  # noqa: F401  (the shared compilation cache)
    tree_bytes,
    truncate_an_array_file,
)
from toy_env import CoordinationGame

import mbvd_jax.build as build_mod
import mbvd_jax.loop as loop
import mbvd_jax.train as train_mod
from mbvd_jax import config as C
from mbvd_jax import evaluate, video
from mbvd_jax.cli import run_main

TESTS = Path(__file__).resolve().parent
# subprocess and imageio's ffmpeg fork then exec at once, which JAX's warning does not know.
pytestmark = pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")

BODY_XML = """
<mujoco>
  <worldbody>
    <light pos="0 0 3"/>
    <geom type="plane" size="2 2 0.1" rgba=".8 .8 .8 1"/>
    <body name="box" pos="0 0 0.2">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom type="box" size="0.1 0.1 0.1" rgba="1 0 0 1"/>
    </body>
  </worldbody>
</mujoco>
"""


@struct.dataclass
class Body:
    qpos: jnp.ndarray
    qvel: jnp.ndarray


class BodyGame(CoordinationGame):
    """CoordinationGame whose states carry a physics state of ``mj_model``."""

    def __init__(self, episode_limit: int = 4):
        super().__init__(episode_limit=episode_limit)
        self.mj_model = mujoco.MjModel.from_xml_string(BODY_XML)
        self.dt = 0.1

    def _state(self, key, step, reward, terminated, truncated):
        s = super()._state(key, step, reward, terminated, truncated)
        target = jnp.argmax(s.global_state).astype(jnp.float32)
        qpos = jnp.stack([0.2 * step.astype(jnp.float32), 0.2 * target])
        return s.replace(data=Body(qpos=qpos, qvel=jnp.zeros(2)))


def make_body_env(cfg):
    return BodyGame(episode_limit=cfg.env.episode_limit)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A finished run: two sweep points x one seed, checkpoints at steps 16 and 32.

    Returns ``(cfg, result)``; ``result.state`` is the final carry as training left
    it in memory (never saved nor restored).
    """
    cfg = C.from_dict(
        {
            "algo": "vdn",
            "env": {"episode_limit": 4},
            "train": {"seeds": 1, "total_steps": 32, "buffer_size": 16, "batch_size": 4},
            "run": {
                "log_every": 16,
                "eval_every": 16,
                "eval_episodes": 4,
                "save_every": 16,
                "progress": False,
                "tensorboard": False,
                "compile_cache": "none",
            },
            "sweep": {"train.lr": [5e-4, 1e-3]},
        }
    )
    path = tmp_path_factory.mktemp("eval") / "run"
    path = train_mod.prepare_run_dir(cfg, str(path), resume=False, overwrite=False)
    return cfg, loop.train(cfg, path, env=make_body_env(cfg))


@pytest.fixture(scope="module")
def run_dir(trained):
    return trained[1].run_dir


@pytest.fixture
def body_env(monkeypatch):
    monkeypatch.setattr(build_mod, "make_env", make_body_env)


def run(argv, capsys):
    code = run_main(evaluate.main, argv)
    out = capsys.readouterr()
    return code, out.out.strip().splitlines(), out.err.strip().splitlines()


def test_json_has_one_list_of_returns_per_run(trained, run_dir, body_env, capsys):
    code, out, _ = run(["--run", str(run_dir), "--json", "--episodes", "3"], capsys)
    assert code == 0 and len(out) == 1
    result = json.loads(out[0])
    assert result["step"] == 32 and result["episodes"] == 3
    assert result["labels"] == ["train.lr=0.0005/seed0", "train.lr=0.001/seed0"]
    returns = np.asarray(result["returns"])
    assert returns.shape == (2, 3)
    # 0..4 rewarded steps (reward 1 each) per episode.
    assert ((returns >= 0) & (returns <= 4)).all() and (returns == np.round(returns)).all()
    # The same greedy episodes (eval seed 0, 3 per run) played by the final carry of
    # training, taken from memory: the restored checkpoint is that carry.
    import jax

    from mbvd_jax.core.program import make_train

    cfg, final = trained
    cfg = C.replace_dotted(cfg, "run.eval_episodes", 3)
    want = make_train(cfg, make_body_env(cfg)).evaluate(final.state, jax.random.key(0))
    np.testing.assert_array_equal(returns, np.asarray(want))
    np.testing.assert_allclose(result["mean"], returns.mean(axis=1))
    np.testing.assert_allclose(result["std"], returns.std(axis=1))
    assert result["median"] == pytest.approx(np.median(returns.mean(axis=1)))


def test_table_names_every_run_and_an_older_step(run_dir, body_env, capsys):
    code, out, _ = run(["--run", str(run_dir), "--step", "16"], capsys)
    assert code == 0
    assert out[0].startswith("checkpoint at env step 16 of ")
    assert "train.lr=0.0005/seed0" in out[2] and "train.lr=0.001/seed0" in out[3]
    assert out[-1].startswith("median over runs of the mean return:")


def corrupt(path: Path) -> None:
    for f in (path / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"\x00garbage" * 8)


def other_config(path: Path) -> None:
    cfg = C.load_yaml(path / "config.yaml")
    cfg["model"]["hidden_dim"] = 32
    (path / "config.yaml").write_text(__import__("yaml").safe_dump(cfg))


@pytest.mark.parametrize(
    "case, argv, needle",
    [
        ("missing", [], "not found"),
        ("no_config", [], "no config.yaml"),
        ("ok", ["--step", "7"], "no checkpoint at step 7; saved steps: 16, 32"),
        ("ok", ["--seed-index", "2"], "--seed-index 2 is out of range: the run holds 2 runs"),
        ("ok", ["--seed-index", "-1"], "--seed-index -1 is out of range"),
        ("ok", ["--episodes", "0"], "--episodes (run.eval_episodes): must be >= 1"),
        ("ok", ["--step", "x"], "invalid int value"),
        # The step named cannot be read: no fallback to the older one.
        ("corrupt", ["--step", "32"], "cannot restore checkpoint 32"),
        ("corrupt_all", [], "none of the 2 checkpoints"),
        (
            "other_config",
            [],
            "another configuration (model.hidden_dim: 64 in the checkpoint, 32 here)",
        ),
        ("no_checkpoints", [], "no checkpoints in"),
        ("is_file", [], "is a file, not a directory"),
        ("ok", ["--eval-seed", "4294967296"], "a seed must be in [0, 2**32)"),
        ("ok", ["--video", "afile/e.gif"], "--video afile/e.gif: cannot make folder afile"),
    ],
)
def test_bad_input_is_one_line_exit_2(
    case, argv, needle, run_dir, body_env, tmp_path, capsys, monkeypatch
):
    path = tmp_path / "run"
    if case not in ("missing", "is_file"):
        shutil.copytree(run_dir, path)
    if case == "no_config":
        (path / "config.yaml").unlink()
    if case.startswith("corrupt"):
        corrupt(path / "checkpoints" / "32")
    if case == "corrupt_all":
        corrupt(path / "checkpoints" / "16")
    if case == "other_config":
        other_config(path)
    if case == "no_checkpoints":
        shutil.rmtree(path / "checkpoints")
    if case == "is_file":
        path.write_text("precious\n")
    monkeypatch.chdir(tmp_path)
    Path("afile").write_text("precious\n")
    before = tree_bytes(tmp_path)
    code, out, err = run(["--run", str(path), *argv], capsys)
    assert code == 2 and not out
    assert len(err) == 1 and needle in err[0], err
    assert tree_bytes(tmp_path) == before


def test_newest_readable_checkpoint_is_used_with_one_note(run_dir, body_env, tmp_path, capsys):
    path = tmp_path / "run"
    shutil.copytree(run_dir, path)
    truncate_an_array_file(path / "checkpoints" / "32")
    before = tree_bytes(path)
    code, out, err = run(["--run", str(path), "--json"], capsys)
    assert code == 0 and json.loads(out[0])["step"] == 16
    assert len(err) == 1 and err[0].startswith("note: checkpoint 32 ") and "using 16" in err[0], err
    # Evaluation moves nothing: the run stays as training left it.
    assert tree_bytes(path) == before
    code, older, _ = run(["--run", str(path), "--json", "--step", "16"], capsys)
    assert code == 0 and json.loads(older[0]) == json.loads(out[0])


# The evaluate CLI on the body env, as its own process.
EVAL_SCRIPT = textwrap.dedent("""
    import sys
    import jax
    jax.config.update("jax_compilation_cache_dir", {cache!r})
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    sys.path.insert(0, {tests!r})
    import mbvd_jax.train as train_mod
    from mbvd_jax import evaluate
    from mbvd_jax.cli import run_main
    from test_evaluate import make_body_env
    import mbvd_jax.build as build_mod
    build_mod.make_env = make_body_env
    {prelude}
    sys.exit(run_main(evaluate.main, sys.argv[1:]))
""")


@pytest.mark.parametrize(
    "case, argv, needle",
    [
        # Opening the checkpoints must not log Orbax's warnings before the error.
        ("ok", ["--step", "7"], "error: no checkpoint at step 7"),
        # One array unreadable: Orbax's other reads, still in flight, must not each
        # print a traceback after the error line (LATE_READ_FIRST: see test_checkpoint).
        # The reads in their natural order are slow-marked: the forced order is the
        # case that used to fail, and each case is a process of its own (~10 s).
        pytest.param(
            "no_data",
            ["--step", "32"],
            "error: cannot restore checkpoint 32",
            marks=pytest.mark.slow,
        ),
        ("no_data_late_read_first", ["--step", "32"], "error: cannot restore checkpoint 32"),
        pytest.param("no_data_all", [], "error: none of the 2 checkpoints", marks=pytest.mark.slow),
        ("no_data_all_late_read_first", [], "error: none of the 2 checkpoints"),
        ("ok", ["--video", "episode.txt"], "error: --video: episode.txt: a video file must end"),
    ],
)
def test_error_of_the_real_process_is_its_only_line(
    case,
    argv,
    needle,
    run_dir,
    tmp_path,
    compile_cache,  # noqa: F811
):
    # In-process tests cannot see this: pytest takes the log records for itself.
    path = tmp_path / "run"
    shutil.copytree(run_dir, path)
    if case.startswith("no_data"):
        shutil.rmtree(path / "checkpoints" / "32" / "state" / "d")
    if case.startswith("no_data_all"):
        shutil.rmtree(path / "checkpoints" / "16" / "state" / "d")
    proc = run_eval_cli(["--run", str(path), *argv], tmp_path, compile_cache, case)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(needle), proc.stderr
    assert not (tmp_path / "episode.txt").exists()


def run_eval_cli(argv, cwd, cache, case=""):
    prelude = LATE_READ_FIRST if case.endswith("late_read_first") else ""
    script = EVAL_SCRIPT.format(cache=cache, tests=str(TESTS), prelude=prelude)
    return subprocess.run(
        [sys.executable, "-c", script, *argv], capture_output=True, text=True, timeout=120, cwd=cwd
    )


@pytest.mark.parametrize(
    "case",
    [
        pytest.param("truncated", marks=pytest.mark.slow),  # the forced order's case below
        "truncated_late_read_first",
        "no_data",
    ],
)
def test_fallback_of_the_real_process_is_one_note(
    case,
    run_dir,
    tmp_path,
    compile_cache,  # noqa: F811
):
    # The failed restore of step 32 leaves reads in flight while 16 is restored and
    # evaluated: none of them may print (see checkpoint._silence_late_reads).
    path = tmp_path / "run"
    shutil.copytree(run_dir, path)
    if case == "no_data":
        shutil.rmtree(path / "checkpoints" / "32" / "state" / "d")
    else:
        truncate_an_array_file(path / "checkpoints" / "32")
    proc = run_eval_cli(["--run", str(path), "--json"], tmp_path, compile_cache, case)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["step"] == 16
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("note: checkpoint 32 "), proc.stderr
    assert "using 16" in lines[0]


def test_writer_makes_mp4_or_gif_from_frames(tmp_path, monkeypatch):
    frames = np.zeros((6, 33, 47, 3), np.uint8)  # odd sizes: padded for H.264
    frames[:, :, :, 0] = np.arange(6)[:, None, None] * 40
    if video.has_mp4_encoder():
        mp4 = video.write_video(frames, tmp_path / "a.mp4", fps=10)
        assert mp4.suffix == ".mp4" and mp4.stat().st_size > 0
    gif = video.write_video(frames, tmp_path / "b.gif", fps=10)
    assert gif.stat().st_size > 0
    from PIL import Image

    with Image.open(gif) as img:
        assert img.size == (47, 33) and img.n_frames == 6
    # Without an encoder, an MP4 request becomes a GIF beside it.
    monkeypatch.setattr(video, "has_mp4_encoder", lambda: False)
    assert video.write_video(frames, tmp_path / "c.mp4").name == "c.gif"
    with pytest.raises(ValueError, match="uint8 frames"):
        video.write_video(frames[..., 0], tmp_path / "d.gif")


def test_greedy_episode_keeps_each_steps_physics_state():
    import jax

    from mbvd_jax.core.program import build_learner, init_params

    env = BodyGame(episode_limit=4)
    cfg = C.from_dict({"algo": "vdn"})
    learner = build_learner(cfg, env)
    params = init_params(learner, env, jax.random.key(0))["agent"]
    trace = video.greedy_episode(env, learner.agent, params, None, jax.random.key(1))
    assert trace.qpos.shape == (5, 2) and trace.qvel.shape == (5, 2)
    assert int(trace.length) == 4
    np.testing.assert_allclose(trace.qpos[:, 0], 0.2 * np.arange(5), atol=1e-6)


def gl_backend() -> str | None:
    """A MUJOCO_GL value that renders here (probed in subprocesses), or None."""
    probe = (
        "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
        "r = mujoco.Renderer(m, 16, 16); r.render(); r.close()"
    )
    for backend in ("egl", "osmesa"):
        env = {**os.environ, "MUJOCO_GL": backend}
        if (
            subprocess.run(
                [sys.executable, "-c", probe], env=env, capture_output=True, timeout=60
            ).returncode
            == 0
        ):
            return backend
    return None


def test_video_of_one_seed_is_written(run_dir, tmp_path, compile_cache):  # noqa: F811
    backend = gl_backend()
    if backend is None:
        pytest.skip("no OpenGL backend renders here (tried MUJOCO_GL=egl and osmesa)")
    out = tmp_path / "episode.mp4"
    script = EVAL_SCRIPT.format(cache=compile_cache, tests=str(TESTS), prelude="")
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            script,
            "--run",
            str(run_dir),
            "--seed-index",
            "1",
            "--json",
            "--video",
            str(out),
            "--size",
            "64",
            "96",
        ],
        env={**os.environ, "MUJOCO_GL": backend},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    written = out if out.exists() else out.with_suffix(".gif")
    assert written.stat().st_size > 0
    assert "5 frames" in proc.stderr and "of run 1 (train.lr=0.001/seed0)" in proc.stderr
    assert json.loads(proc.stdout)["step"] == 32
    frames = np.asarray(__import__("imageio.v2", fromlist=["x"]).mimread(written))
    assert frames.shape[1:] == (64, 96, 3) and frames.std() > 0


def test_video_needs_a_mujoco_env(run_dir, monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(
        build_mod, "make_env", lambda cfg: CoordinationGame(episode_limit=cfg.env.episode_limit)
    )
    code, _, err = run(["--run", str(run_dir), "--video", str(tmp_path / "v.mp4")], capsys)
    assert code == 2 and len(err) == 1 and "--video" in err[0] and "MuJoCo" in err[0]
