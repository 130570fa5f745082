"""MBVD and its ablations inside the compiled trainer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import test_program
from toy_env import CoordinationGame

from mbvd_jax import config as C
from mbvd_jax.core.learner import loss_fn, time_major
from mbvd_jax.core.program import make_train
from mbvd_jax.core.replay import buffer_sample


def cfg_for(algo, **mbvd):
    return C.from_dict(
        {
            "algo": algo,
            "mbvd": mbvd,
            "train": {"seeds": 2, "buffer_size": 64, "batch_size": 8, "eps_anneal_steps": 500},
            "run": {"log_every": 160},
        }
    )


# MBVD's own wiring is also checked by test_mbvd_learns_the_coordination_game.
@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
@pytest.mark.parametrize("algo", ["mbvd", "qmix_ls", "qmix_rs"])
def test_aggregating_algorithms_train_with_finite_losses(algo):
    """Guards the wiring of each aggregating algorithm in the compiled program: the
    mixer reads [state, s_roll] (twice the state), the world-model terms the
    algorithm has (and only those) reach the metrics, and two chunks of updates
    through every term keep them finite (a NaN from a masked step or a log of zero
    would show here first; tests/test_imagination.py checks their values)."""
    env = CoordinationGame(episode_limit=4)
    trainer = make_train(cfg_for(algo), env)
    ts = trainer.init()
    mixer_kernel = ts.params["mixer"]["params"]["hyper_w1_0"]["kernel"]
    assert mixer_kernel.shape[-2] == 2 * env.state_size  # mixer sees [state, s_roll]
    for _ in range(2):
        ts, m = trainer.chunk(ts)
    m = jax.device_get(m)
    assert np.isfinite(m["loss_td"][:, -1]).all()
    if algo == "qmix_rs":
        assert "loss_rc" not in m  # no world model to train
    else:
        for key in ("loss_rc", "loss_rc_prior", "loss_kl_prior_std", "loss_kl_balance"):
            assert np.isfinite(m[key][:, -1]).all(), key
    if algo == "mbvd":
        assert {"imagine_err_1", "imagine_err_2", "imagine_err_3"} <= set(m)


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
def test_mbvd_with_several_joints_per_agent():
    """One action decoder and one action code per slot (joint), not per agent."""
    env = CoordinationGame(num_actions=3, episode_limit=4, joints=2, pad_last=True)
    trainer = make_train(cfg_for("mbvd"), env)
    ts = trainer.init()
    wm = ts.params["world_model"]["params"]
    decoders = wm["prior_decoder"]["action_decoders"]
    assert decoders["out"]["kernel"].shape[1] == 4  # [R, m, M, A]: m = 2 agents x 2 joints
    assert decoders["out"]["kernel"].shape[-1] == 3
    for _ in range(2):
        ts, m = trainer.chunk(ts)
    m = jax.device_get(m)
    for key in ("loss_td", "loss_rc_prior", "rc_prior_action", "imagine_err_3"):
        assert np.isfinite(m[key][:, -1]).all(), key


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
def test_adaptive_horizon_trains_and_logs_its_horizon():
    """Rollouts of 4 steps cut per state, the mean horizon swept in one program; the
    horizon's mean and spread, the estimate's correlations and its loss reach the
    per-update metrics (what metrics.csv and TensorBoard write)."""
    cfg = C.replace_dotted(
        cfg_for("mbvd", horizon_mode="adaptive", max_horizon=4),
        "sweep",
        {"mbvd.horizon_target": [1.5, 3.0]},
    )
    trainer = make_train(cfg, CoordinationGame(episode_limit=4))
    ts = trainer.init()
    assert "error_head" in ts.params["world_model"]["params"]
    for _ in range(2):
        ts, m = trainer.chunk(ts)
    m = jax.device_get(m)  # [R, iterations]; R = 2 sweep points x 2 seeds
    for key in ("loss_td", "loss_horizon", "horizon_mean", "horizon_std", "imagine_err_4"):
        assert np.isfinite(m[key][:, -1]).all(), key
    assert {"horizon_corr", "horizon_corr_1", "horizon_corr_4"} <= set(m)
    # 4-step episodes: every state has at most 3 real steps ahead, yet the cut still
    # reaches the target mean over the batch's states.
    np.testing.assert_allclose(m["horizon_mean"][:, -1], [1.5, 1.5, 3.0, 3.0], atol=0.1)


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
def test_loss_weights_scale_their_terms():
    """Total = L_TD + sum of weight x term; w_kl_std scales KL(prior || N(0, I)) alone."""
    trainer = make_train(cfg_for("mbvd"), CoordinationGame(episode_limit=4))
    ts, _ = trainer.chunk(trainer.init())
    one = jax.tree.map(lambda x: x[0], ts)
    batch = time_major(buffer_sample(one.buffer, jax.random.key(0), 8))
    loss = jax.jit(
        lambda hp: loss_fn(
            one.params, one.target_params, batch, one.norm, hp, jax.random.key(1), trainer.learner
        )
    )

    def total(**weights):
        hp = one.hp.replace(**{k: jnp.asarray(v, jnp.float32) for k, v in weights.items()})
        value, metrics = loss(hp)
        return float(value), jax.device_get(metrics)

    base, m = total()
    terms = ("loss_td", "loss_rc", "loss_rc_prior", "loss_kl_prior_std", "loss_kl_balance")
    assert m["loss_kl_prior_std"] > 1e-3 and m["loss_kl_balance"] > 1e-3
    assert base == pytest.approx(sum(m[t] for t in terms), rel=1e-5)
    no_std, _ = total(w_kl_std=0.0)
    assert no_std == pytest.approx(base - m["loss_kl_prior_std"], rel=1e-5)
    half_kl, _ = total(w_kl=0.5, w_kl_std=2.0)
    assert half_kl == pytest.approx(base - 0.5 * m["loss_kl_balance"], rel=1e-5)


def test_mbvd_learns_the_coordination_game():
    """MBVD reaches the joint optimum, and its world model learns to reconstruct.

    The posterior's reconstruction MSE of the agents' hidden states falls from
    0.071 and 0.072 (mean over the first chunk's updates, the two seeds) to 0.030
    and 0.027 in the last of 8 chunks: last/first 0.42 and 0.37 (2-core CPU).
    """
    env = CoordinationGame(episode_limit=4)
    ts, history = test_program.train_to_optimum(env, "mbvd", 8)
    mixer_kernel = ts.params["mixer"]["params"]["hyper_w1_0"]["kernel"]
    assert mixer_kernel.shape[-2] == 2 * env.state_size  # the mixer sees [state, s_roll]
    terms = ("loss_rc_prior", "loss_kl_prior_std", "loss_kl_balance", "imagine_err_3")
    for key in terms:  # every world-model term is trained and stays finite
        assert np.isfinite(np.asarray(history[-1][key])).all(), key
    chunks = [np.asarray(m["loss_rc"]) for m in history]
    assert len(chunks) == 8
    first, last = chunks[0], chunks[-1]  # [R, iterations]; NaN before the first update
    assert np.isnan(first[:, 0]).all() and np.isfinite(first[:, -1]).all()
    assert np.isfinite(last).all()
    assert (last.mean(axis=1) < 0.6 * np.nanmean(first, axis=1)).all()
