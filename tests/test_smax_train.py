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
