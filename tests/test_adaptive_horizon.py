"""Adaptive rollout horizon: the cut, its threshold, its estimators, and fixed mode untouched."""

import functools
import hashlib
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_imagination import A, B, M, S, T, Z, call_forward, make_batch, make_wm, rand

from mbvd_jax.config import MBVDConfig
from mbvd_jax.core.horizon import (
    ESTIMATORS,
    AdaptiveHorizon,
    Rollout,
    choose_horizon,
    disagreement,
    ensemble_estimate,
    masked_aggregate,
    threshold,
)
from mbvd_jax.core.imagination import WorldModel
from mbvd_jax.core.model_terms import RolloutSpec

K = 4  # max_horizon of these tests
MBVD = MBVDConfig(horizon_mode="adaptive", max_horizon=K, horizon_target=2.0, ensemble_size=3)


@functools.partial(jax.jit, static_argnums=(0, 3, 4))
def _forward(wm, params, batch, horizon, adaptive, target=2.0):
    spec = RolloutSpec("imagine", horizon, adaptive=adaptive)
    return call_forward(wm, params, batch, spec, horizon_target=target)


def fixed_forward(wm, params, batch, horizon):
    return _forward(wm, params, batch, horizon, None)


def adaptive_forward(wm, params, batch, estimate="error", target=2.0):
    return _forward(wm, params, batch, K, AdaptiveHorizon(estimate), target)


@functools.partial(jax.jit, static_argnums=0)
def _aggregate(wm, params, seq):
    return wm.apply(params, seq, method=WorldModel.aggregate)


@jax.jit
def _masked(cell_params, seq, keep):
    return masked_aggregate(cell_params, S, seq, keep)


def keep_of(horizon, steps=K):
    """``keep [steps+1, ...]`` of per-state horizons: latents 0..j."""
    return jnp.arange(steps + 1).reshape((-1,) + (1,) * horizon.ndim) <= horizon


def test_cut_at_j_is_the_fixed_aggregate_of_the_first_j_steps():
    """Per (episode, step), each with its own j: the masked GRU over K+1 latents is the
    plain aggregator over the first j+1 (what a fixed k = j rollout feeds it)."""
    wm, p = make_wm()
    seq = rand(K + 1, T + 1, B, Z)
    horizon = jnp.asarray(np.random.default_rng(3).integers(1, K + 1, (T + 1, B)))
    assert len(set(np.asarray(horizon).ravel())) == K  # every j in one batch
    got = _masked(p["params"]["aggregator"], seq, keep_of(horizon))
    for j in range(1, K + 1):
        want = _aggregate(wm, p, seq[: j + 1])
        at = horizon == j
        np.testing.assert_array_equal(got[at], want[at])
    # Nothing cut: the plain aggregator over all K+1 latents.
    full = _masked(p["params"]["aggregator"], seq, jnp.ones((K + 1, T + 1, B), bool))
    np.testing.assert_array_equal(full, _aggregate(wm, p, seq))


def test_adaptive_forward_aggregates_each_state_as_its_fixed_rollout():
    """Through ``world_model_forward``: the adaptive s_roll of every state is the fixed
    k = j one of some j, the j's found so give the logged mean and spread, and they vary."""
    wm, p = make_wm(error_head_steps=K)
    batch = make_batch()
    s_ad, aux, m = adaptive_forward(wm, p, batch)
    fixed = np.stack([fixed_forward(wm, p, batch, j)[0] for j in range(1, K + 1)])
    valid = np.asarray(batch["valid"])
    found = []
    for t, b in zip(*np.nonzero(valid), strict=True):
        gap = np.abs(fixed[:, t, b] - np.asarray(s_ad[t, b])).max(axis=-1)
        j = int(np.argmin(gap))
        assert gap[j] <= 1e-6 and np.delete(gap, j).min() > 1e-3, (t, b, gap)
        found.append(j + 1)
    assert len(set(found)) >= 3, found
    np.testing.assert_allclose(m["horizon_mean"], np.mean(found), rtol=1e-6)
    np.testing.assert_allclose(m["horizon_std"], np.std(found), rtol=1e-5)
    # The world-model losses are those of a fixed rollout; the estimator's is its own term.
    _, aux_fixed, m_fixed = fixed_forward(wm, p, batch, K)
    assert set(aux) == {*aux_fixed, "horizon"} and aux["horizon"] > 0
    for name, value in aux_fixed.items():
        np.testing.assert_array_equal(aux[name], value, err_msg=name)
    for i in range(1, K + 1):
        np.testing.assert_array_equal(m[f"imagine_err_{i}"], m_fixed[f"imagine_err_{i}"])
        assert -1.0 <= m[f"horizon_corr_{i}"] <= 1.0 or np.isnan(m[f"horizon_corr_{i}"])
    assert not any(k.startswith("horizon") for k in m_fixed)


@pytest.mark.parametrize("estimate", ["error", "ensemble"])
def test_padding_does_not_reach_the_cut(estimate):
    """Unfilled steps change no horizon, loss or metric: the threshold pools filled
    states only, the losses and correlations their measured pairs."""
    wm, p = make_wm(**ESTIMATORS[estimate].world_model_fields(MBVD))
    batch = make_batch()
    pad = ~batch["valid"]
    noisy = dict(batch)
    for name in ("h_post", "h_online"):
        noisy[name] = jnp.where(pad[..., None, None], batch[name] + 3.0, batch[name])
    noisy["actions"] = jnp.where(pad[1:, :, None], (batch["actions"] + 1) % A, batch["actions"])
    s0, aux0, m0 = adaptive_forward(wm, p, batch, estimate)
    s1, aux1, m1 = adaptive_forward(wm, p, noisy, estimate)
    np.testing.assert_allclose(aux0["horizon"], aux1["horizon"], rtol=1e-6)
    for name in m0:
        np.testing.assert_allclose(m0[name], m1[name], rtol=1e-6, err_msg=name)
    np.testing.assert_allclose(s0[batch["valid"]], s1[batch["valid"]], rtol=1e-6)


def test_the_mask_leaks_no_gradient_from_steps_past_the_horizon():
    _, p = make_wm()
    seq = rand(K + 1, T + 1, B, Z)
    horizon = jnp.asarray(np.random.default_rng(4).integers(1, K + 1, (T + 1, B)))
    w = rand(S)
    loss = lambda x: jnp.sum(jnp.tanh(masked_aggregate(p["params"]["aggregator"], S, x, keep)) @ w)
    keep = keep_of(horizon)
    g = np.asarray(jax.jit(jax.grad(loss))(seq))
    past = ~np.asarray(keep)
    assert past.any() and (g[past] == 0.0).all()
    assert (np.abs(g[~past]).sum(axis=-1) > 0).all()


def test_threshold_rule_by_hand():
    # K = 4 steps, 3 steps t x 1 episode; t = 2 is padding. Estimates u_i(t), i = 1..4:
    #   t = 0: 1, 2, 5, 3 -> running max 1, 2, 5, 5
    #   t = 1: 9, 1, 4, 6 -> running max 9, 9, 9, 9
    #   t = 2 (padding): 0, 0, 0, 0
    u = jnp.array([[1, 9, 0], [2, 1, 0], [5, 4, 0], [3, 6, 0]], jnp.float32)[..., None]
    valid = jnp.array([True, True, False])[:, None]
    # target 2: a share (2 - 1) / (4 - 1) = 1/3 of the 2 x 3 valid running maxima of steps
    # 2..4 {2, 5, 5, 9, 9, 9}, i.e. round(2) = 2 of them, lie at or below the threshold:
    # the 2nd smallest, 5. t = 0 keeps steps 2, 3, 4 (2, 5, 5 <= 5): j = 4; t = 1 only
    # step 1: j = 1. Mean 2.5, not 2: the tie at 5 keeps both.
    rule = jax.jit(choose_horizon)
    assert float(threshold(jax.lax.cummax(u, axis=0)[1:], valid, 1 / 3)) == 5.0
    horizon, keep = rule(u, valid, 2.0)
    np.testing.assert_array_equal(horizon[:2, 0], [4, 1])
    np.testing.assert_array_equal(keep[:, 0, 0], [1, 1, 1, 1, 1])
    np.testing.assert_array_equal(keep[:, 1, 0], [1, 1, 0, 0, 0])
    # Break the tie (u_4(0) = 6 -> running max 2, 5, 6): threshold 5 still, t = 0 stops
    # before step 4 (j = 3) and the mean is 2 = target.
    horizon, _ = rule(u.at[3, 0, 0].set(6.0), valid, 2.0)
    np.testing.assert_array_equal(horizon[:2, 0], [3, 1])
    # target 1: nothing beyond step 1; target K: everything; one step: nothing to choose.
    np.testing.assert_array_equal(rule(u, valid, 1.0)[0][:2, 0], [1, 1])
    np.testing.assert_array_equal(rule(u, valid, 4.0)[0][:2, 0], [4, 4])
    np.testing.assert_array_equal(rule(u[:1], valid, 1.0)[0][:2, 0], [1, 1])
    # The rule only ranks: a monotone rescaling of the estimate picks the same horizons.
    np.testing.assert_array_equal(rule(100.0 * u**3, valid, 2.0)[0], rule(u, valid, 2.0)[0])


def test_the_target_is_a_traced_hyperparameter():
    """A sweep over horizon_target is one program: vmap the rule over its values.

    The mean horizon is the target but for ties: running maxima repeat a value
    where a step's estimate falls, and the state at the threshold keeps its ties,
    at most K - 2 steps beyond the count, so the mean exceeds it by <= (K - 2) / 200.
    """
    u = jnp.asarray(np.random.default_rng(5).uniform(size=(K, 50, 4)), jnp.float32)
    valid = jnp.ones((50, 4), bool)
    targets = jnp.array([1.0, 2.0, 2.5, 4.0])
    horizons = jax.jit(jax.vmap(choose_horizon, in_axes=(None, None, 0)))(u, valid, targets)[0]
    over = np.asarray(horizons.mean(axis=(1, 2))) - np.asarray(targets)
    assert (over >= 0).all() and (over <= (K - 2) / 200 + 1e-6).all(), over
    assert horizons.std(axis=(1, 2))[1] > 0.3  # the states differ


def test_disagreement_by_hand():
    # Two heads, Z = 2: (0, 1) and (2, 1). Per dimension the std over the heads is 1 and 0.
    means = jnp.array([[[0.0, 1.0]], [[2.0, 1.0]]])
    np.testing.assert_allclose(disagreement(means), [1.0])
    # Three heads 0, 1, 5 on one dimension: variance (0 + 1 + 25) / 3 - 2^2 = 14/3.
    three = jnp.array([[[0.0]], [[1.0]], [[5.0]]])
    np.testing.assert_allclose(disagreement(three), [np.sqrt(14 / 3)], rtol=1e-6)


def _rollout_for_ensemble():
    rng = np.random.default_rng(6)
    valid = jnp.asarray(np.arange(T + 1)[:, None] < np.array([T + 1, 4]))
    return Rollout(
        seq=rand(K + 1, T + 1, B, Z, rng=rng),
        err=jnp.abs(rand(K + 1, T + 1, B, rng=rng)),
        pair=jnp.broadcast_to(valid, (K + 1, T + 1, B)),
        valid=valid,
        features=jax.nn.relu(rand(K, T + 1, B, M, rng=rng)),
        real_features=jax.nn.relu(rand(T + 1, B, M, rng=rng)),
        real_target=rand(T + 1, B, Z, rng=rng),
        real_mask=valid,
    )


def test_identical_ensemble_heads_give_zero_disagreement():
    wm, p = make_wm(prior_heads=3)
    heads = p["params"]["prior_ensemble"]["heads"]
    assert heads["kernel"].shape == (3, M, Z)
    same = jax.tree.map(lambda x: x, p)
    same["params"]["prior_ensemble"]["heads"] = jax.tree.map(
        lambda x: jnp.broadcast_to(x[:1], x.shape), heads
    )
    estimate = jax.jit(ensemble_estimate, static_argnums=0)
    r = _rollout_for_ensemble()
    u_same, _ = estimate(wm, same, r)
    u, loss = estimate(wm, p, r)
    assert u_same.shape == (K, T + 1, B) and (np.asarray(u_same) == 0.0).all()
    assert (np.asarray(u) > 0).all() and loss > 0
    # Errors of successive steps add: the estimate never falls with the step.
    assert (np.diff(np.asarray(u), axis=0) >= 0).all()


ESTIMATOR_HEADS = [("error", "error_head"), ("ensemble", "prior_ensemble")]


@pytest.mark.parametrize(("estimate", "head"), ESTIMATOR_HEADS)
def test_estimator_loss_trains_its_head_alone(estimate, head):
    """The estimator's loss reaches its own head only; the TD path never reaches the head."""
    wm, p = make_wm(**ESTIMATORS[estimate].world_model_fields(MBVD))
    batch = make_batch()
    w = rand(2 * S)

    def terms(params):
        spec = RolloutSpec("imagine", K, adaptive=AdaptiveHorizon(estimate))
        s_roll, aux, _ = call_forward(wm, params, batch, spec, horizon_target=2.0)
        td = jnp.sum(jnp.tanh(jnp.concatenate([batch["states"], s_roll], -1) @ w))
        return aux["horizon"], td

    g_est, g_td = jax.jit(jax.jacrev(terms))(p)
    for group, grads in g_est["params"].items():
        zero = all((np.asarray(x) == 0).all() for x in jax.tree.leaves(grads))
        assert zero == (group != head), group
    assert all((np.asarray(x) == 0).all() for x in jax.tree.leaves(g_td["params"][head]))
    assert any((np.asarray(x) != 0).any() for x in jax.tree.leaves(g_td["params"]["prior_net"]))


# Fixed mode as it was: a loss of the whole learner computed on the code before the
# adaptive horizon existed (commit ec5d0de), by `fixed_mode_case` below, with XLA's CPU
# backend at the test suite's optimisation level.
GOLDEN_TREE = ("cfba42729895a983", 70)  # sha256 of the sorted "path:shape" lines, leaves
GOLDEN = {
    "loss": 34.18886947631836,
    "grad_sq": 36826.73565959106,
    "imagine_err_1": 1.0383000373840332,
    "imagine_err_2": 0.8533409833908081,
    "imagine_err_3": 0.8961468935012817,
    "imagine_rel_err_1": 1.5107089281082153,
    "imagine_rel_err_2": 1.1768319606781006,
    "imagine_rel_err_3": 1.2272690534591675,
    "imagine_still_1": 0.35965201258659363,
    "imagine_still_2": 0.4865126609802246,
    "imagine_still_3": 0.5914227366447449,
    "latent_norm": 0.6477075219154358,
    "loss_fa": 0.0,
    "loss_kl_balance": 0.2583256959915161,
    "loss_kl_prior_std": 0.26964324712753296,
    "loss_rc": 0.33629685640335083,
    "loss_rc_prior": 3.643193006515503,
    "loss_td": 29.681411743164062,
    "post_std": 1.0078498125076294,
    "prior_err": 2.032106637954712,
    "prior_std": 1.14306640625,
    "q_tot_mean": 3.090346336364746,
    "rc_prior_action": 1.5148074626922607,
    "rc_prior_latent": 2.128385543823242,
}


def fixed_mode_case():
    """Loss, metrics, squared gradient norm and parameter tree of MBVD's default config on
    a toy batch; uses only what existed before the adaptive horizon."""
    sys.path.insert(0, str(Path(__file__).parent))
    from toy_env import CoordinationGame

    from mbvd_jax import config as C
    from mbvd_jax.core.collect import Episode
    from mbvd_jax.core.learner import loss_fn
    from mbvd_jax.core.program import build_learner, init_params
    from mbvd_jax.core.state import hyper_from_config

    env = CoordinationGame(num_actions=4, episode_limit=5)
    cfg = C.from_dict({"algo": "mbvd"})
    learner = build_learner(cfg, env)
    shapes = jax.eval_shape(lambda k: init_params(learner, env, k), jax.random.key(0))
    rng = np.random.default_rng(0)
    scale = lambda x: x.shape[-2] ** -0.5 if x.ndim >= 2 else 0.1
    params = jax.tree.map(
        lambda x: jnp.asarray(rng.standard_normal(x.shape) * scale(x), jnp.float32), shapes
    )
    target = jax.tree.map(lambda x: 0.9 * x, params)
    batch = Episode(
        state=jnp.asarray(rng.standard_normal((6, 3, 4)), jnp.float32),
        actions=jnp.asarray(rng.integers(0, 4, (5, 3, 2)), jnp.uint8),
        reward=jnp.asarray(rng.standard_normal((5, 3)), jnp.float32),
        terminated=jnp.zeros((5, 3), bool).at[2, 1].set(True),
        filled=jnp.asarray(np.arange(5)[:, None] < np.array([5, 3, 4])),
    )
    hp = hyper_from_config(cfg)
    f = lambda p: loss_fn(p, target, batch, None, hp, jax.random.key(3), learner)
    (loss, metrics), grads = jax.jit(jax.value_and_grad(f, has_aux=True))(params)
    leaves = jax.tree_util.tree_leaves_with_path(shapes)
    tree = sorted(f"{jax.tree_util.keystr(k)}:{v.shape}" for k, v in leaves)
    digest = hashlib.sha256("\n".join(tree).encode()).hexdigest()[:16]
    grad_sq = sum(
        float(np.sum(np.square(np.asarray(g, np.float64)))) for g in jax.tree.leaves(grads)
    )
    values = {"loss": float(loss), "grad_sq": grad_sq, **{k: float(v) for k, v in metrics.items()}}
    return (digest, len(tree)), values


# Diagnostics added since, outside the loss (tests/test_losses.py checks their values).
DIAGNOSTICS_SINCE = {"q_tot_agg_swap", "q_tot_state_swap", "q_tot_agent_slope"}


def test_fixed_mode_is_unchanged():
    """Same parameter tree, loss, metrics (no new ones but diagnostics) and gradient."""
    tree, values = fixed_mode_case()
    assert tree == GOLDEN_TREE
    assert set(values) == set(GOLDEN) | DIAGNOSTICS_SINCE
    for name, want in GOLDEN.items():
        np.testing.assert_allclose(values[name], want, rtol=1e-6, err_msg=name)
