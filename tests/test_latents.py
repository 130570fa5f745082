"""The latent-space picture: a toy MBVD run, its latents, the PNG and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from toy_env import CoordinationGame

import mbvd_jax.build as build_mod
import mbvd_jax.loop as loop
from mbvd_jax import config as C
from mbvd_jax import latents
from mbvd_jax.build import restore
from mbvd_jax.cli import run_main
from mbvd_jax.core.imagination import WorldModel
from mbvd_jax.core.networks import AgentRNN
from mbvd_jax.core.program import make_train

pytest.importorskip("sklearn")

EPISODE_LIMIT = 6


def toy_env_for(cfg):
    return CoordinationGame(episode_limit=cfg.env.episode_limit)


def toy_config(algo="mbvd") -> C.Config:
    """Two seeds, chunks of 5 episodes (30 env steps), two chunks, a checkpoint at the end."""
    return C.from_dict(
        {
            "algo": algo,
            "env": {"episode_limit": EPISODE_LIMIT},
            "train": {
                "seeds": 2,
                "total_steps": 60,
                "buffer_size": 16,
                "batch_size": 4,
                "eps_anneal_steps": 60,
                "target_update_episodes": 4,
            },
            "run": {
                "log_every": 30,
                "eval_every": 60,
                "eval_episodes": 2,
                "save_every": 60,
                "progress": False,
                "tensorboard": False,
                "compile_cache": "none",
            },
        }
    )


@pytest.fixture(scope="module")
def mbvd_run(tmp_path_factory):
    cfg = toy_config()
    run_dir = tmp_path_factory.mktemp("latents") / "run"
    run_dir.mkdir()
    result = loop.train(cfg, run_dir, env=toy_env_for(cfg))
    assert result.env_steps == 60
    return cfg, run_dir


@pytest.fixture
def toy_make_env(monkeypatch):
    monkeypatch.setattr(build_mod, "make_env", toy_env_for)


def run_cli(argv, capsys):
    code = run_main(latents.main, argv)
    return code, capsys.readouterr().err.strip().splitlines()


def test_episode_latents_follow_the_learners_rollout(mbvd_run):
    cfg, run_dir = mbvd_run
    env = toy_env_for(cfg)
    trainer = make_train(cfg, env)
    _, ts = restore(run_dir, cfg, trainer, None)
    one = jax.tree.map(lambda x: x[1], ts)
    lat = jax.device_get(
        jax.jit(lambda s, k: latents.episode_latents(trainer, s, env, k))(one, jax.random.key(0))
    )
    T, n, k = EPISODE_LIMIT, env.num_agents, cfg.mbvd.horizon
    Z = n * cfg.mbvd.latent_per_agent
    assert lat.real.shape == (T + 1, Z)
    assert lat.imagined.shape == (T + 1, k, Z)
    assert lat.actions.shape == (T, n)
    assert lat.valid.all()  # the toy game never terminates early
    assert np.isfinite(lat.imagined).all()

    # Step 1 of each rollout is the prior mean from real[t] under the greedy
    # joint action; at epsilon 0 that is the action the episode actually took.
    wm = trainer.learner.world_model
    wm_params, agent_params = one.params["world_model"], one.params["agent"]
    onehot = jax.nn.one_hot(lat.actions, env.num_actions)
    prior_mean, _ = wm.apply(wm_params, jnp.asarray(lat.real[:-1]), onehot, method=WorldModel.prior)
    np.testing.assert_allclose(lat.imagined[:-1, 0], prior_mean, rtol=1e-5, atol=1e-5)

    # Step 2 acts greedily on the hidden states decoded from the step-1 latent.
    first = jnp.asarray(lat.imagined[:, 0])
    h1 = wm.apply(wm_params, first.reshape(T + 1, n, -1), method=WorldModel.decode)
    u1 = jnp.argmax(trainer.learner.agent.apply(agent_params, h1, method=AgentRNN.q_values), -1)
    second, _ = wm.apply(
        wm_params, first, jax.nn.one_hot(u1, env.num_actions), method=WorldModel.prior
    )
    np.testing.assert_allclose(lat.imagined[:, 1], second, rtol=1e-5, atol=1e-5)


def test_writes_a_png_of_the_expected_size(mbvd_run, toy_make_env, tmp_path, capsys):
    import matplotlib.image

    _, run_dir = mbvd_run
    out = tmp_path / "pics" / "latents.png"
    code, err = run_cli(["--run", str(run_dir), "--out", str(out), "--seed-index", "1"], capsys)
    assert code == 0, err
    image = matplotlib.image.imread(out)
    width, height = (round(s * latents.DPI) for s in latents.FIGSIZE)
    assert image.shape[:2] == (height, width)
    assert image[..., :3].std() > 0.05  # something was drawn

    out2 = tmp_path / "short.png"
    code, err = run_cli(
        ["--run", str(run_dir), "--out", str(out2), "--step", "60", "--episode-steps", "3"], capsys
    )
    assert code == 0, err
    assert out2.is_file()


def test_bad_input_is_one_line_exit_2(mbvd_run, toy_make_env, tmp_path, capsys):
    cfg, run_dir = mbvd_run
    out = str(tmp_path / "x.png")

    def check(argv, needle):
        code, err = run_cli(argv, capsys)
        assert code == 2
        assert len(err) == 1 and needle in err[0], err

    check(["--run", str(tmp_path / "nope"), "--out", out], "nope not found")
    (tmp_path / "bare").mkdir()
    check(["--run", str(tmp_path / "bare"), "--out", out], "no config.yaml")
    check(["--run", str(run_dir), "--out", out, "--seed-index", "2"], "--seed-index")
    check(["--run", str(run_dir), "--out", out, "--seed-index", "-1"], "--seed-index")
    check(["--run", str(run_dir), "--out", out, "--step", "7"], "no checkpoint at step 7")
    check(["--run", str(run_dir), "--out", str(tmp_path / "x.jpg")], ".png")
    check(["--run", str(run_dir)], "--out")
    (tmp_path / "afile").write_text("precious\n")
    check(["--run", str(run_dir), "--out", str(tmp_path / "afile" / "x.png")], "cannot make folder")
    check(["--run", str(run_dir), "--out", out, "--episode-seed", "-1"], "a seed must be in")
    check(["--run", str(run_dir), "--out", out, "--step", "-1"], "--step must be >= 0")
    steps = ["--run", str(run_dir), "--out", out, "--episode-steps", "0"]
    check(steps, "--episode-steps (env.episode_limit): must be >= 1")

    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.yaml").write_text(yaml.safe_dump(C.to_dict(cfg)))
    check(["--run", str(empty), "--out", out], "no checkpoints")

    for algo in ("qmix", "vdn", "qmix_rs"):
        other = tmp_path / algo
        other.mkdir()
        (other / "config.yaml").write_text(yaml.safe_dump(C.to_dict(toy_config(algo))))
        check(["--run", str(other), "--out", out], f"algorithm {algo!r} trains no world model")
    assert not (tmp_path / "x.png").exists()
