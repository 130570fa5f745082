"""A sweep of the fixed horizon in one program: each run aggregates its own first k steps."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_imagination import S, Z, call_forward, make_batch, make_wm, rand
from toy_env import CoordinationGame

from mbvd_jax import config as C
from mbvd_jax.core.model_terms import RolloutSpec, first_steps_aggregate
from mbvd_jax.core.program import make_train

K = 4  # the sweep's largest horizon: every run imagines this many steps


@functools.partial(jax.jit, static_argnums=(0, 3, 4, 5))
def _forward(wm, params, batch, mode, horizon, per_run, fixed_horizon=None):
    spec = RolloutSpec(mode, horizon, per_run_horizon=per_run)
    return call_forward(wm, params, batch, spec, fixed_horizon=fixed_horizon)


def fixed(wm, params, batch, mode, k):
    """The paper's fixed rollout of k steps."""
    return _forward(wm, params, batch, mode, k, False)


def swept(wm, params, batch, mode, k):
    """A run of a horizon sweep: K steps imagined, its own k aggregated (k traced)."""
    return _forward(wm, params, batch, mode, K, True, jnp.asarray(k, jnp.int32))


MODES = ["imagine", "real_latents", "real_states"]


def wm_for(mode):
    return make_wm(aggregate_states=mode == "real_states")


@pytest.mark.parametrize("mode", MODES)
def test_a_swept_run_aggregates_as_the_fixed_rollout_of_its_k(mode):
    """s_roll, every loss term and the imagination errors of steps 1..k are those of a
    fixed k rollout: the steps past k change nothing the run trains on."""
    wm, p = wm_for(mode)
    batch = make_batch()
    # The shortest, one between, and every step kept (the plain aggregator).
    for k in (1, 2, K) if mode == "imagine" else (1, K):
        s_want, aux_want, m_want = fixed(wm, p, batch, mode, k)
        s_got, aux_got, m_got = swept(wm, p, batch, mode, k)
        np.testing.assert_allclose(s_got, s_want, rtol=1e-6, atol=1e-7, err_msg=f"k={k}")
        assert set(aux_got) == set(aux_want)
        for name, value in aux_want.items():
            np.testing.assert_allclose(aux_got[name], value, rtol=1e-6, err_msg=name)
        for name, value in m_want.items():  # imagine_err_1..k among them
            np.testing.assert_allclose(m_got[name], value, rtol=1e-6, err_msg=name)
        if mode == "imagine" and k < K:
            # The swept run still measures the steps past its own k, up to K.
            assert f"imagine_err_{K}" in m_got and f"imagine_err_{k + 1}" not in m_want


@pytest.mark.parametrize("mode", ["imagine", pytest.param("real_latents", marks=pytest.mark.slow)])
def test_a_swept_run_has_the_gradient_of_the_fixed_rollout(mode):
    """The TD side's gradient through s_roll (the prior's weights included, in imagine
    mode) and the world-model losses' gradient match the fixed k rollout's."""
    wm, p = wm_for(mode)
    batch = make_batch()
    w = rand(S)

    def objective(params, forward, k):
        s_roll, aux, _ = forward(wm, params, batch, mode, k)
        return jnp.sum(jnp.tanh(s_roll) @ w) + sum(aux.values())

    # k = 1, the most steps masked (tests/test_adaptive_horizon.py: no gradient reaches them).
    for k in (1,):
        g_want = jax.grad(objective)(p, fixed, k)
        g_got = jax.grad(objective)(p, swept, k)
        flat_want = dict(jax.tree_util.tree_leaves_with_path(g_want))
        for path, got in jax.tree_util.tree_leaves_with_path(g_got):
            np.testing.assert_allclose(
                got, flat_want[path], rtol=1e-5, atol=1e-7, err_msg=jax.tree_util.keystr(path)
            )
        prior = g_got["params"]["prior_net"] if mode == "imagine" else None
        if prior is not None:  # the rollout's gradient reaches the prior
            assert any(np.abs(x).sum() > 0 for x in jax.tree.leaves(prior))


def test_runs_of_other_horizons_share_one_program():
    """The horizon is a traced value: one jitted function, vmapped over the runs' k,
    gives every fixed rollout's aggregate."""
    wm, p = wm_for("imagine")
    batch = make_batch()
    ks = jnp.asarray([1, K, 1], jnp.int32)
    spec = RolloutSpec("imagine", K, per_run_horizon=True)
    many = jax.jit(jax.vmap(lambda k: call_forward(wm, p, batch, spec, fixed_horizon=k)[0]))(ks)
    for i, k in enumerate([1, K, 1]):
        np.testing.assert_allclose(
            many[i], fixed(wm, p, batch, "imagine", k)[0], rtol=1e-5, atol=1e-6
        )


def sweep_config(horizons, **mbvd):
    cfg = C.from_dict(
        {
            "algo": "mbvd",
            "mbvd": mbvd,
            "train": {"seeds": 2, "buffer_size": 16, "batch_size": 4},
        }
    )
    return C.replace_dotted(cfg, "sweep", {"mbvd.horizon": horizons}) if horizons else cfg


def test_the_program_imagines_the_largest_horizon_and_gives_each_run_its_own():
    env = CoordinationGame(episode_limit=4)
    trainer = make_train(sweep_config([1, 5, 3]), env)
    assert trainer.learner.horizon == 5 and trainer.learner.per_run_horizon
    # The runs' hyperparameters, those init gives them (tests/test_program.py).
    got = [int(h) for h in np.asarray(trainer.hypers.horizon)]
    assert got == [run.point["mbvd.horizon"] for run in trainer.runs]
    assert sorted(got) == [1, 1, 3, 3, 5, 5]
    # Unswept, and a sweep of one value: the paper's rollout, as before.
    for cfg in (sweep_config(None, horizon=4), sweep_config([4])):
        learner = make_train(cfg, env).learner
        assert learner.horizon == 4 and not learner.per_run_horizon


def test_adaptive_mode_refuses_a_sweep_of_the_fixed_horizon():
    with pytest.raises(
        C.ConfigError, match=r"^sweep mbvd\.horizon: .*\(sweep mbvd\.horizon_target instead\)$"
    ):
        C.validate(sweep_config([1, 3], horizon_mode="adaptive"))
    # Without an imagination module the runs would differ only by label.
    qmix = C.replace_dotted(sweep_config([1, 3]), "algo", "qmix")
    with pytest.raises(C.ConfigError, match=r"^sweep mbvd\.horizon: algo qmix has no imagination"):
        C.validate(qmix)
    C.validate(C.replace_dotted(sweep_config([1, 3]), "algo", "qmix_rs"))  # it aggregates states


def test_an_infinite_step_past_k_leaves_the_gradient_finite():
    """A rollout that blows up past a run's k (nothing trains those steps for it) gives
    the finite gradient of the fixed k rollout, which never computes them."""
    wm, p = wm_for("imagine")
    seq = rand(K + 1, 3, 2, Z).at[K].set(jnp.inf)
    w = rand(S)

    def objective(params, x):
        return jnp.sum(jnp.tanh(first_steps_aggregate(wm, params, x, jnp.int32(1))) @ w)

    g_params, g_seq = jax.jit(jax.grad(objective, argnums=(0, 1)))(p, seq)
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(g_params))
    assert np.isfinite(g_seq).all() and (np.asarray(g_seq[2:]) == 0).all()


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
def test_a_swept_program_trains_each_run_as_its_own_program():
    """Two chunks of a sweep over k in {1, 3}: each run's parameters and losses are those
    of the program of its k alone, same seed (to float32 rounding of other shapes)."""
    env = CoordinationGame(episode_limit=4)
    base = {"train": {"seeds": 1, "buffer_size": 32, "batch_size": 8}, "run": {"log_every": 80}}

    def train(cfg):
        trainer = make_train(cfg, env)
        ts = trainer.init()
        for _ in range(2):
            ts, m = trainer.chunk(ts)
        return trainer, jax.device_get(ts.params), jax.device_get(m)

    sweep = C.replace_dotted(
        C.from_dict({"algo": "mbvd", **base}), "sweep", {"mbvd.horizon": [1, 3]}
    )
    trainer, params, metrics = train(sweep)
    for r, run in enumerate(trainer.runs):
        k = run.point["mbvd.horizon"]
        _, alone, m_alone = train(C.from_dict({"algo": "mbvd", "mbvd": {"horizon": k}, **base}))
        for path, want in jax.tree_util.tree_leaves_with_path(alone):
            got = dict(jax.tree_util.tree_leaves_with_path(params))[path][r]
            np.testing.assert_allclose(got, want[0], rtol=2e-4, atol=2e-5, err_msg=f"k={k}")
        for name in ("loss_td", "loss_rc", "loss_kl_balance"):
            np.testing.assert_allclose(metrics[name][r], m_alone[name][0], rtol=2e-4, err_msg=name)
