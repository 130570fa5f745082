"""SMAX scenarios through the trainer's host side: the scenario's own defaults, the
env fields it takes, and one-line refusals of the others."""

import pytest

from mbvd_jax.cli import UsageError, assemble_config, run_main
from mbvd_jax.train import main

pytest.importorskip("jaxmarl")


def config(env, *sets):
    return assemble_config(
        env_name=env, algo="mbvd", config_files=[], sets=list(sets), sweeps=[], extra={}
    )


def test_a_smax_scenario_brings_its_episode_limit_and_the_fa_loss():
    cfg = config("smax_3m")
    assert (cfg.env.episode_limit, cfg.mbvd.fa_head) == (100, True)
    # What the user gives wins over the scenario's defaults.
    cfg = config("smax_3m", "env.episode_limit=40", "mbvd.fa_head=false")
    assert (cfg.env.episode_limit, cfg.mbvd.fa_head) == (40, False)
    # The MuJoCo scenarios keep the config's defaults (the paper's).
    cfg = config("hopper_3x1")
    assert (cfg.env.episode_limit, cfg.mbvd.fa_head) == (1000, False)


def test_make_env_builds_a_smax_env_with_masks_and_wins():
    from mbvd_jax.build import make_env

    env = make_env(config("smax_3m", "env.episode_limit=30"))
    assert env.episode_limit == 30 and env.has_action_masks and env.reports_wins
    with pytest.raises(UsageError, match=r"^env.num_bins does not apply to smax_3m; "):
        make_env(config("smax_3m", "env.num_bins=11"))


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--env", "smax_3m", "--set", "env.obs_k=2"], "env.obs_k does not apply to smax_3m"),
        (["--env", "smax_3m", "--set", "env.physics=fast"], "its env fields: env.episode_limit"),
        (["--env", "smax_3m", "--set", "env.episode_limit=0"], "env.episode_limit: must be >= 1"),
    ],
)
def test_bad_smax_input_is_one_line_exit_2(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = run_main(main, argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_qmix_on_smax_3m_wins_more_than_the_random_policy(tmp_path):
    """QMIX with TD(lambda) on smax_3m, 2 seeds x 16 envs, about 20k env steps per
    seed (about 6 minutes on a 2-core CPU; at 16k both seeds won 7 of 32 greedy
    episodes, from none at 8k): the greedy win rate of the last
    evaluation against the heuristic enemies rises above the random policy's,
    both measured here (the random policy's over 64 episodes per seed)."""
    import csv

    import jax
    import numpy as np

    from mbvd_jax.build import make_env
    from mbvd_jax.core.collect import collect
    from mbvd_jax.core.program import make_train
    from mbvd_jax.loop import train

    cfg = assemble_config(
        env_name="smax_3m",
        algo="qmix",
        config_files=[],
        sets=[
            "train.batch_size=16",
            "train.buffer_size=1000",
            "train.eps_anneal_steps=10000",
            "train.target_update_episodes=64",
            "train.td_lambda=0.8",
            "run.log_every=1600",
            "run.eval_every=2000",
            "run.eval_episodes=32",
            "run.progress=false",
            "run.tensorboard=false",
            "run.save_every=1000000",
        ],
        sweeps=[],
        extra={"train.seeds": 2, "train.total_steps": 20000, "train.envs_per_seed": 16},
    )
    env = make_env(cfg)
    trainer = make_train(cfg, env)
    params = trainer.init().params["agent"]
    rollout = jax.jit(
        jax.vmap(lambda p, k: collect(env, trainer.learner.agent, p, None, 1.0, k, 64)[1].won)
    )
    random_rate = float(np.mean(rollout(params, jax.random.split(jax.random.key(5), 2))))
    (tmp_path / "run").mkdir()
    train(cfg, tmp_path / "run", env=env)
    with (tmp_path / "run" / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["test_win_rate"]]
    last = {r["run"]: float(r["test_win_rate"]) for r in rows}  # each run's last evaluation
    assert len(last) == 2
    assert random_rate < 0.05, random_rate
    assert np.mean(list(last.values())) > random_rate + 0.1, (random_rate, last)
