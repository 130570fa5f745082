import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from toy_env import CoordinationGame

from mbvd_jax import config as C
from mbvd_jax.core.collect import Episode
from mbvd_jax.core.learner import loss_fn, resolve_scan_unroll, resolve_target_scan
from mbvd_jax.core.losses import (
    double_q_next_actions,
    gather_q,
    lambda_targets,
    masked_mean,
    td_loss,
    td_targets,
)
from mbvd_jax.core.program import build_learner, init_params
from mbvd_jax.core.state import hyper_from_config

# T = 4 steps, B = 2 episodes.
# Episode b=0 terminates at t=1; t=2,3 are unfilled padding.
# Episode b=1 runs to the time limit: t=3 is truncated, not terminal, so it bootstraps.
REWARDS = jnp.array([[1.0, 0.5], [2.0, 0.5], [9.0, 0.5], [9.0, 1.0]])
TERMINATED = jnp.array([[0, 0], [1, 0], [0, 0], [0, 0]], bool)
FILLED = jnp.array([[1, 1], [1, 1], [0, 1], [0, 1]], bool)
NEXT_Q = jnp.array([[10.0, 4.0], [7.0, 4.0], [5.0, 4.0], [5.0, 2.0]])
GAMMA = 0.5


def test_td_targets_by_hand():
    y = td_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA)
    # b=0: t0 1 + .5*10 = 6; t1 terminal: 2; t2, t3 (unfilled) 9 + .5*5 = 11.5.
    # b=1: .5 + .5*4 = 2.5 for t0..t2; truncated t3: 1 + .5*2 = 2.
    expected = np.array([[6.0, 2.5], [2.0, 2.5], [11.5, 2.5], [11.5, 2.0]])
    np.testing.assert_allclose(y, expected)


def test_td_targets_traced_gamma():
    f = jax.jit(jax.vmap(td_targets, in_axes=(None, None, None, 0)))
    ys = f(REWARDS, TERMINATED, NEXT_Q, jnp.array([0.0, GAMMA]))
    np.testing.assert_allclose(ys[0], REWARDS)
    np.testing.assert_allclose(ys[1], td_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA))


def test_lambda_targets_by_hand():
    """y_t = r_t + .5 (1 - term_t) ((1 - lam) Q'_t + lam y_{t+1}), y_4 = Q'_3."""
    y = lambda_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA, 0.5)
    # b=0: t3 9 + .5 (.5*5 + .5*5) = 11.5; t2 9 + .5 (2.5 + 5.75) = 13.125;
    #      t1 terminal: 2 (the padding after it cannot reach it); t0 1 + .5 (5 + 1) = 4.
    # b=1: t3 1 + .5 (1 + 1) = 2; every earlier step .5 + .5 (.5*4 + .5*2) = 2.
    np.testing.assert_allclose(y, [[4.0, 2.0], [2.0, 2.0], [13.125, 2.0], [11.5, 2.0]])
    # lam = 1: discounted rewards to the end, bootstrapped there (b=1: 2, 1.5, 1.25, 1.125).
    y1 = lambda_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA, 1.0)
    np.testing.assert_allclose(y1[:, 1], [1.125, 1.25, 1.5, 2.0])
    np.testing.assert_allclose(y1[:2, 0], [2.0, 2.0])


def test_lambda_targets_unrolled_are_the_same_numbers():
    # 37 steps: trips of 8 leave a remainder, which the scan runs on its own.
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    rewards = jax.random.normal(k1, (37, 5))
    terminated = (jax.random.uniform(k2, (37, 5)) < 0.1).astype(jnp.float32)
    next_q = 10 * jax.random.normal(k3, (37, 5))
    f = jax.jit(lambda_targets, static_argnums=5)
    base = f(rewards, terminated, next_q, 0.99, 0.8, 1)
    for unroll in (2, 8, 37):
        np.testing.assert_allclose(
            f(rewards, terminated, next_q, 0.99, 0.8, unroll), base, rtol=1e-6, atol=1e-5
        )


def test_lambda_zero_is_the_one_step_target_exactly():
    lams = jnp.array([0.0, 0.5])
    f = jax.jit(jax.vmap(lambda_targets, in_axes=(None, None, None, None, 0)))
    ys = f(REWARDS, TERMINATED, NEXT_Q, GAMMA, lams)  # traced lam, as in a sweep
    np.testing.assert_array_equal(ys[0], td_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA))
    np.testing.assert_allclose(ys[1], lambda_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA, 0.5))


def test_td_loss_by_hand():
    q_tot = jnp.array([[5.0, 2.5], [3.0, 0.5], [100.0, 1.5], [-100.0, 2.0]])
    y = td_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA)
    mask = FILLED.astype(jnp.float32)  # the learner's mask: steps really taken
    # Squared errors on the 6 counted steps: (6-5)^2=1, (2-3)^2=1, 0, 4, 1, 0.
    np.testing.assert_allclose(td_loss(q_tot, y, mask), 7.0 / 6.0, rtol=1e-6)


def test_learner_td_loss_counts_filled_steps_only():
    """The learner's TD loss through its networks, masked by ``batch.filled``.

    VDN with an agent whose weights are all zero except the Q head's bias
    b = (0, 1, 3): every agent's Q is b whatever it observes, the double-Q next
    action is 2 and the target q_tot is 2 * 3 = 6, so each term is by hand.
    """
    env = CoordinationGame(num_actions=3, episode_limit=3)
    cfg = C.from_dict({"algo": "vdn", "train": {"gamma": 0.5}})
    learner = build_learner(cfg, env)
    params = jax.tree.map(jnp.zeros_like, init_params(learner, env, jax.random.key(0)))
    params["agent"]["params"]["head"]["bias"] = jnp.array([0.0, 1.0, 3.0])
    # T = 3, B = 2. Episode 0 terminates at t = 1; t = 2 is padding whose reward
    # (100, target 103 against q_tot 0) would dominate the loss were it counted.
    # Episode 1 is truncated at t = 2 and bootstraps.
    batch = Episode(
        state=jnp.asarray(np.random.default_rng(0).standard_normal((4, 2, 3)), jnp.float32),
        actions=jnp.array([[[0, 1], [1, 1]], [[2, 2], [0, 2]], [[0, 0], [2, 0]]], jnp.uint8),
        reward=jnp.array([[1.0, 0.0], [2.0, 0.0], [100.0, 1.0]]),
        terminated=jnp.array([[0, 0], [1, 0], [0, 0]], bool),
        filled=jnp.array([[1, 1], [1, 1], [0, 1]], bool),
    )
    loss, metrics = jax.jit(
        lambda p, b: loss_fn(p, p, b, None, hyper_from_config(cfg), jax.random.key(1), learner)
    )(params, batch)
    # q_tot = b[a1] + b[a2]: episode 0 (1, 6), episode 1 (2, 3, 3).
    # y = r + 0.5 * 6 unless terminal: episode 0 (4, 2), episode 1 (3, 3, 4).
    # Squared errors 9, 16, 1, 0, 1 over the 5 filled steps.
    assert float(metrics["loss_td"]) == pytest.approx(27.0 / 5.0, rel=1e-6)
    assert float(loss) == pytest.approx(27.0 / 5.0, rel=1e-6)  # VDN: no other terms
    assert float(metrics["q_tot_mean"]) == pytest.approx(15.0 / 5.0, rel=1e-6)
    assert float(metrics["q_tot_agent_slope"]) == pytest.approx(1.0)  # VDN's sum
    # train.td_lambda = 1: targets are the discounted rewards to the episode's end,
    # bootstrapped there: episode 0 (1 + .5 * 2, 2) = (2, 2), episode 1 (1, 2, 4).
    # Squared errors 1, 16, 1, 1, 1.
    lam_cfg = C.replace_dotted(cfg, "train.td_lambda", 1.0)
    lam_learner = build_learner(lam_cfg, env)
    assert lam_learner.td_lambda and not learner.td_lambda  # the scan only where asked
    hp = hyper_from_config(lam_cfg)
    _, metrics = loss_fn(params, params, batch, None, hp, jax.random.key(1), lam_learner)
    assert float(metrics["loss_td"]) == pytest.approx(20.0 / 5.0, rel=1e-6)
    # A sweep with a lambda above 0 builds the lambda program for all of its runs.
    swept = C.from_dict({"algo": "vdn", "sweep": {"train.td_lambda": [0.0, 0.5]}})
    assert build_learner(swept, env).td_lambda


def test_td_loss_stops_gradient_on_targets():
    q = jnp.array([[1.0]])
    grad_y = jax.grad(lambda y: td_loss(q, y, jnp.ones((1, 1))))(jnp.array([[3.0]]))
    grad_q = jax.grad(lambda q: td_loss(q, jnp.array([[3.0]]), jnp.ones((1, 1))))(q)
    np.testing.assert_allclose(grad_y, 0.0)
    np.testing.assert_allclose(grad_q, [[-4.0]])  # d/dq (3 - q)^2 at q=1


def test_masked_mean_empty_and_nonfinite():
    assert float(masked_mean(jnp.arange(3.0), jnp.zeros(3))) == 0.0
    x = jnp.array([1.0, 3.0, jnp.inf, jnp.nan])
    assert float(masked_mean(x, jnp.array([1, 1, 0, 0]))) == pytest.approx(2.0)
    # A [T, 1] mask broadcasts over the trailing axis.
    assert float(masked_mean(jnp.ones((2, 3)), jnp.array([[1.0], [0.0]]))) == 1.0


def test_double_q_respects_availability():
    qs = jnp.array([[[[1.0, 5.0, 3.0], [-2.0, -1.0, -3.0]]]])  # [1, 1, 2, 3]
    avail = jnp.array([[[[1, 0, 1], [1, 0, 1]]]])
    acts = double_q_next_actions(qs, avail)
    np.testing.assert_array_equal(acts, [[[2, 0]]])
    assert acts.dtype == jnp.int32
    np.testing.assert_array_equal(double_q_next_actions(qs, jnp.ones_like(avail)), [[[1, 1]]])


def test_gather_q():
    qs = jnp.arange(12.0).reshape(2, 2, 3)  # [B, n, A]
    acts = jnp.array([[0, 2], [1, 1]], jnp.uint8)
    np.testing.assert_array_equal(gather_q(qs, acts), [[0.0, 5.0], [7.0, 10.0]])


def test_auto_target_scan_is_paired_on_cpu_and_stacked_elsewhere():
    assert resolve_target_scan("auto", "cpu") == "paired"
    assert resolve_target_scan("auto", "gpu") == "stacked"
    assert resolve_target_scan("auto", "tpu") == "stacked"
    for choice in ("stacked", "paired"):  # an explicit choice holds on every backend
        assert resolve_target_scan(choice, "cpu") == resolve_target_scan(choice, "gpu") == choice
    env = CoordinationGame(num_actions=3, episode_limit=5)
    learner = build_learner(C.from_dict({"algo": "qmix"}), env)
    assert learner.target_scan == resolve_target_scan("auto", jax.default_backend())


def test_auto_scan_unroll_is_one_on_cpu_and_eight_elsewhere():
    assert resolve_scan_unroll(0, "cpu") == 1
    assert resolve_scan_unroll(0, "gpu") == resolve_scan_unroll(0, "tpu") == 8
    for choice in (1, 4, 8):  # an explicit choice holds on every backend
        assert resolve_scan_unroll(choice, "cpu") == resolve_scan_unroll(choice, "gpu") == choice
    env = CoordinationGame(num_actions=3, episode_limit=5)
    assert C.from_dict({}).train.scan_unroll == 0
    learner = build_learner(C.from_dict({"algo": "qmix"}), env)
    assert learner.scan_unroll == resolve_scan_unroll(0, jax.default_backend())
    assert build_learner(C.from_dict({"train": {"scan_unroll": 4}}), env).scan_unroll == 4


# Each knob alone and four combinations; the default suite runs two combinations (an
# MBVD loss compiles in ~20 s on 2 cores), which change the result if any one knob does.
# The reference: the cell's stacked scan without remat or unroll.
REFERENCE_KNOBS = {"target_scan": "stacked", "agent_scan": "cell"}
HOISTED = {"agent_scan": "hoisted"}
SPEED_KNOBS = [
    pytest.param({"target_scan": "stacked", "remat": True}, marks=pytest.mark.slow),
    pytest.param({"target_scan": "stacked", "scan_unroll": 4}, marks=pytest.mark.slow),
    pytest.param({"target_scan": "paired"}, marks=pytest.mark.slow),
    pytest.param({"target_scan": "stacked", **HOISTED}, marks=pytest.mark.slow),
    pytest.param({"target_scan": "paired", **HOISTED}, marks=pytest.mark.slow),
    pytest.param(
        {"target_scan": "stacked", "remat": True, "scan_unroll": 4}, marks=pytest.mark.slow
    ),
    pytest.param(
        {"target_scan": "paired", "remat": True, "scan_unroll": 4, **HOISTED},
        marks=pytest.mark.slow,
    ),
    # By default two combinations that between them set every knob against the
    # reference: the paired target scan, remat, an unroll of 4 (which does not divide
    # T + 1) and the hoisted agent scan.
    {"target_scan": "stacked", "remat": True, "scan_unroll": 4, **HOISTED},
    {"target_scan": "paired", "remat": True, "scan_unroll": 4},
]


@pytest.fixture(scope="module")
def knob_loss_and_grad():
    env = CoordinationGame(num_actions=3, episode_limit=5)
    rng = np.random.default_rng(0)
    batch = Episode(
        state=jnp.asarray(rng.standard_normal((6, 4, 3)), jnp.float32),
        actions=jnp.asarray(rng.integers(0, 3, (5, 4, 2)), jnp.uint8),
        reward=jnp.asarray(rng.standard_normal((5, 4)), jnp.float32),
        terminated=jnp.zeros((5, 4), bool).at[4, 1].set(True),
        filled=jnp.ones((5, 4), bool),
    )
    cache = {}

    def loss_and_grad(train):
        key = tuple(sorted(train.items()))
        if key not in cache:
            cfg = C.from_dict({"algo": "mbvd", "train": train})
            learner = build_learner(cfg, env)
            params = init_params(learner, env, jax.random.key(0))
            # A target unlike the online net, so that mixing up their outputs would show.
            target = jax.tree.map(lambda x: 0.9 * x + 0.01, params)
            hp = hyper_from_config(cfg)
            f = lambda p: loss_fn(p, target, batch, None, hp, jax.random.key(1), learner)
            cache[key] = jax.jit(jax.value_and_grad(f, has_aux=True))(params)
        return cache[key]

    return loss_and_grad


@pytest.mark.parametrize("knobs", SPEED_KNOBS, ids=str)
def test_speed_knobs_keep_loss_and_gradients(knob_loss_and_grad, knobs):
    """Rematerialising the agent scan, unrolling it, pairing the target's carry with
    the online one or hoisting all but the recurrence out of it changes memory and
    speed only."""
    (loss0, _), grads0 = knob_loss_and_grad(REFERENCE_KNOBS)
    assert float(optax.tree.norm(grads0)) > 0  # a gradient that is not trivially zero
    (loss1, _), grads1 = knob_loss_and_grad(knobs)
    np.testing.assert_allclose(loss1, loss0, rtol=1e-5, err_msg=str(knobs))
    for a, b in zip(jax.tree.leaves(grads1), jax.tree.leaves(grads0), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, err_msg=str(knobs))


@pytest.mark.parametrize("algo", ["qmix", "qmix_rs"])
def test_mixer_reads_the_global_state_and_agents_the_observed_state(algo):
    """The stored vector is the observed state; the global state clips it to +-1 here.

    With agent Qs that ignore the observation (zero weights, a bias), the loss
    depends on the state only through the mixer (and, for qmix_rs, the real
    next-k states it aggregates): moving entries beyond the clip leaves it
    exactly unchanged, moving one within the clip does not. With real agent
    weights the same move beyond the clip changes the loss: agents read it raw.
    State statistics that are not the identity check that the clip comes before
    the normalisation, the mixer's input being ``normalize(clip(stored))``.
    """
    from mbvd_jax.core.normalize import NormStats

    env = CoordinationGame(num_actions=3, episode_limit=3, observed_scale=3.0)
    cfg = C.from_dict({"algo": algo, "mbvd": {"horizon": 2}})
    learner = build_learner(cfg, env)
    params = init_params(learner, env, jax.random.key(0))
    flat = jax.tree.map(jnp.zeros_like, params["agent"])
    flat["params"]["head"]["bias"] = jnp.array([0.0, 1.0, 3.0])
    rng = np.random.default_rng(0)
    state = rng.uniform(-4.0, 4.0, (4, 2, 3)).astype(np.float32)
    outside = np.abs(state) > 1.0
    assert outside.any() and (~outside).any()
    moved_outside = np.where(outside, state * 1.5, state)  # same clip
    moved_inside = state.copy()
    moved_inside[tuple(np.argwhere(~outside)[0])] += 0.5
    norm = NormStats(mean=jnp.array([0.5, -1.0, 2.0]), var=jnp.array([4.0, 0.25, 9.0]), count=10.0)
    hp = hyper_from_config(cfg)
    batch = Episode(
        state=jnp.zeros((4, 2, 3)),
        actions=jnp.array([[[0, 1], [1, 1]], [[2, 2], [0, 2]], [[0, 0], [2, 0]]], jnp.uint8),
        reward=jnp.array([[1.0, 0.0], [2.0, 0.0], [0.5, 1.0]]),
        terminated=jnp.zeros((3, 2), bool),
        filled=jnp.ones((3, 2), bool),
    )

    @jax.jit
    def loss(agent_params, s):
        p = {**params, "agent": agent_params}
        b = batch.replace(state=s)
        return loss_fn(p, p, b, norm, hp, jax.random.key(1), learner)[0]

    base = float(loss(flat, state))
    assert float(loss(flat, moved_outside)) == base
    assert float(loss(flat, moved_inside)) != base
    assert float(loss(params["agent"], moved_outside)) != float(loss(params["agent"], state))


class _LinearMixer:
    """Q_tot = sum of utilities + input . w: a mixer whose dependence on each input is w."""

    def apply(self, params, chosen, mixer_in):
        return chosen.sum(-1) + mixer_in @ params["w"]


def test_mixer_input_effect_by_hand():
    from mbvd_jax.core.learner import mixer_input_effect

    # T = 2, B = 3, a state of 1 feature and an aggregate of 1; w: state 1, aggregate 2.
    params = {"w": jnp.array([1.0, 2.0])}
    chosen = jnp.zeros((2, 3, 2))
    states = jnp.array([[[0.0], [1.0], [3.0]], [[0.0], [2.0], [2.0]], [[9.0], [9.0], [9.0]]])
    agg = jnp.array([[[1.0], [0.0], [0.0]], [[0.0], [1.0], [4.0]], [[9.0], [9.0], [9.0]]])
    mixer = _LinearMixer()
    q_tot = mixer.apply(params, chosen, jnp.concatenate([states[:-1], agg[:-1]], -1))
    # Episode 2 ends after t = 0: its t = 1 is padding, so it and its neighbour
    # (episode 0, which reads episode 2's inputs when rolled) count only at t = 0.
    mask = jnp.array([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    out = mixer_input_effect(mixer, params, chosen, states, agg, q_tot, mask)
    # Rolled by one: episode b reads episode b-1's (b = 0 reads episode 2's).
    # t = 0, aggregates (1, 0, 0) -> (0, 1, 0): changes 2 * (1, 1, 0);
    # t = 1, (0, 1, .) -> (., 0, .): episode 1 only, 2 * 1. Mean over 4 steps: 6 / 4.
    assert float(out["q_tot_agg_swap"]) == pytest.approx(6.0 / 4.0)
    # t = 0, states (0, 1, 3) -> (3, 0, 1): changes 3, 1, 2; t = 1, episode 1: 2 -> 0.
    assert float(out["q_tot_state_swap"]) == pytest.approx(8.0 / 4.0)
    # An aggregate the mixer ignores moves nothing, whatever the state does.
    blind = {"w": jnp.array([1.0, 0.0])}
    q_blind = mixer.apply(blind, chosen, jnp.concatenate([states[:-1], agg[:-1]], -1))
    out = mixer_input_effect(mixer, blind, chosen, states, agg, q_blind, mask)
    assert float(out["q_tot_agg_swap"]) == 0.0 and float(out["q_tot_state_swap"]) > 0


def test_mixer_agent_slope_by_hand_and_against_a_finite_difference():
    from mbvd_jax.core.learner import mixer_agent_slope
    from mbvd_jax.core.networks import QMixer

    class Weighted:  # Q_tot = chosen . v + state: the slope is mean(v) everywhere, not 1
        def apply(self, params, chosen, mixer_in):
            return chosen @ params["v"] + mixer_in.sum(-1)

    chosen = jnp.asarray(np.random.default_rng(0).standard_normal((3, 2, 4)), jnp.float32)
    states = jnp.ones((3, 2, 5))
    mask = jnp.array([[1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    v = {"v": jnp.array([0.5, 1.0, 3.0, 0.5])}
    assert float(mixer_agent_slope(Weighted(), v, chosen, states, mask)) == pytest.approx(1.25)
    # QMIX's mixer: the slope is the directional derivative along (1/n, ..., 1/n) on the
    # filled steps only, and never negative (monotonic).
    mixer = QMixer(embed_dim=8, hypernet_dim=16)
    params = mixer.init(jax.random.key(0), chosen, states)
    states = jnp.asarray(np.random.default_rng(1).standard_normal((3, 2, 5)), jnp.float32)
    got = float(mixer_agent_slope(mixer, params, chosen, states, mask))
    eps = 1e-3
    up = mixer.apply(params, chosen + eps / 4, states)
    down = mixer.apply(params, chosen - eps / 4, states)
    numeric = np.asarray((up - down) / (2 * eps), np.float64)
    want = float((numeric * np.asarray(mask)).sum() / np.asarray(mask).sum())
    assert got == pytest.approx(want, rel=1e-3) and got > 0
    # Padding counts for nothing: a different value there leaves the slope as it is.
    padded = states.at[2].set(100.0)
    assert float(mixer_agent_slope(mixer, params, chosen, padded, mask)) == pytest.approx(got)


@pytest.mark.parametrize("algo", ["mbvd", "qmix_rs", "qmix"])
def test_the_mixer_input_effect_is_logged_where_there_is_an_aggregate(algo):
    env = CoordinationGame(num_actions=4, episode_limit=4)
    cfg = C.from_dict({"algo": algo})
    learner = build_learner(cfg, env)
    params = init_params(learner, env, jax.random.key(0))
    rng = np.random.default_rng(0)
    batch = Episode(
        state=jnp.asarray(rng.standard_normal((5, 4, 4)), jnp.float32),
        actions=jnp.asarray(rng.integers(0, 4, (4, 4, 2)), jnp.uint8),
        reward=jnp.asarray(rng.standard_normal((4, 4)), jnp.float32),
        terminated=jnp.zeros((4, 4), bool),
        filled=jnp.ones((4, 4), bool),
    )
    hp = hyper_from_config(cfg)
    _, metrics = jax.jit(lambda p: loss_fn(p, p, batch, None, hp, jax.random.key(1), learner))(
        params
    )
    assert float(metrics["q_tot_agent_slope"]) > 0  # every algorithm's, monotonic
    if algo == "qmix":
        assert "q_tot_agg_swap" not in metrics
    else:
        # Untrained mixers read both halves of their input.
        assert float(metrics["q_tot_agg_swap"]) > 0 and float(metrics["q_tot_state_swap"]) > 0


def test_reward_scale_scales_the_rewards_in_the_targets_only():
    # VDN with every parameter zero: Q_tot and its bootstrapped values are 0, so the
    # targets are the scaled rewards alone.
    env = CoordinationGame(num_actions=3, episode_limit=2)
    losses = {}
    for scale in (1.0, 0.1):
        cfg = C.from_dict({"algo": "vdn", "train": {"gamma": 0.5, "reward_scale": scale}})
        learner = build_learner(cfg, env)
        params = jax.tree.map(jnp.zeros_like, init_params(learner, env, jax.random.key(0)))
        batch = Episode(
            state=jnp.zeros((3, 1, 4)),
            actions=jnp.zeros((2, 1, 2), jnp.uint8),
            reward=jnp.array([[10.0], [20.0]]),
            terminated=jnp.array([[0], [1]], bool),
            filled=jnp.ones((2, 1), bool),
        )
        hp = hyper_from_config(cfg)
        _, metrics = jax.jit(
            lambda p, b, hp=hp, learner=learner: loss_fn(
                p, p, b, None, hp, jax.random.key(1), learner
            )
        )(params, batch)
        losses[scale] = float(metrics["loss_td"])
    # Zero parameters: every Q is 0, so the targets are the scaled rewards and the TD
    # loss their mean square: (10^2 + 20^2) / 2 unscaled, (1^2 + 2^2) / 2 at 0.1.
    assert losses[1.0] == pytest.approx(250.0)
    assert losses[0.1] == pytest.approx(2.5)
