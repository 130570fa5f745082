"""Episode collection: the chunked end check records exactly what a per-step check does."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy_env import CoordinationGame

from mbvd_jax.core.collect import (
    Episode,
    PolicyGroup,
    action_magnitude,
    check_interval,
    collect,
    collect_groups,
    collect_runs,
)
from mbvd_jax.core.networks import AgentRNN, agent_inputs


def test_check_interval_divides_the_limit():
    assert check_interval(1000, backend="gpu") == 10
    assert check_interval(12, backend="gpu") == 6
    assert check_interval(9, backend="gpu") == 9
    assert check_interval(1000, backend="cpu") == 50
    assert check_interval(120, backend="cpu") == 40
    assert check_interval(12, backend="cpu") == 12
    assert check_interval(1000, at_most=20, backend="cpu") == 20
    assert check_interval(1000) == check_interval(1000, backend=jax.default_backend())
    assert check_interval(97) == 1  # a prime limit falls back to checking every step


@pytest.mark.parametrize("terminate_at", [0, 5])
def test_chunked_check_records_the_same_episodes(terminate_at):
    env = CoordinationGame(episode_limit=12, terminate_at=terminate_at)
    agent = AgentRNN(num_actions=env.num_actions, hidden_dim=8)
    x = agent_inputs(jnp.zeros((2, env.obs_size)), jnp.zeros(2, jnp.int32), env.num_actions)
    params = agent.init(jax.random.key(0), jnp.zeros((2, 8)), x)

    def run(check_every):
        fn = jax.jit(
            lambda k: collect(env, agent, params, None, 0.5, k, 3, check_every=check_every)
        )
        return jax.device_get(fn(jax.random.key(7)))

    (ep1, stats1), (ep4, stats4), (ep12, stats12) = run(1), run(4), run(12)
    for a, b, c in zip(
        *(jax.tree.leaves(r) for r in ((ep1, stats1), (ep4, stats4), (ep12, stats12))),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)  # one fixed-length loop, no check
    length = terminate_at or 12
    assert stats4.length.tolist() == [length] * 3
    assert ep4.filled.sum(axis=1).tolist() == [length] * 3
    # Steps after the end are zeros, also those the chunk ran past the end.
    assert not ep4.state[:, length + 1 :].any() and not ep4.reward[:, length:].any()
    # Rewards are the toy's hits under a half-random policy: some, not all.
    assert 0 < ep4.reward.sum() < 3 * length
    np.testing.assert_allclose(stats4.ret, ep4.reward.sum(axis=1))


def test_check_every_must_divide_the_limit():
    env = CoordinationGame(episode_limit=12)
    agent = AgentRNN(num_actions=env.num_actions, hidden_dim=8)
    with pytest.raises(ValueError, match=r"check_every.*12.*\b5$"):
        collect(env, agent, {}, None, 0.0, jax.random.key(0), 2, check_every=5)


class MissEndsGame(CoordinationGame):
    """Terminates when the first agent picks action 0 after step 2: lengths follow the policy."""

    ends_early = True

    def step(self, state, actions):
        nxt = super().step(state, actions)
        end = (actions[0] == 0) & (nxt.step > 2)
        return nxt.replace(terminated=end, truncated=nxt.truncated & ~end)


def test_runs_collected_as_one_batch_match_a_vmap_over_runs():
    """collect_runs (one env batch of R x E) draws what vmap(collect) draws, run by run."""
    env = MissEndsGame(episode_limit=24)
    agent = AgentRNN(num_actions=env.num_actions, hidden_dim=8)
    x = agent_inputs(jnp.zeros((2, env.obs_size)), jnp.zeros(2, jnp.int32), env.num_actions)
    init = jax.vmap(lambda k: agent.init(k, jnp.zeros((2, 8)), x))
    params = init(jax.random.split(jax.random.key(1), 3))  # three runs' own policies
    eps = jnp.array([0.1, 0.5, 1.0])
    keys = jax.random.split(jax.random.key(2), 3)

    def one(p, e, k):
        return collect(env, agent, p, None, e, k, 4, check_every=4)

    nested = jax.device_get(jax.jit(jax.vmap(one))(params, eps, keys))
    batched = jax.device_get(
        jax.jit(lambda p, e, k: collect_runs(env, agent, p, None, e, k, 4, check_every=4))(
            params, eps, keys
        )
    )
    for a, b in zip(jax.tree.leaves(nested), jax.tree.leaves(batched), strict=True):
        assert a.shape == b.shape and a.shape[:2] == (3, 4)
        np.testing.assert_array_equal(a, b)
    lengths = batched[1].length
    # Lengths differ between envs and runs, so the loop ran past some episodes' ends.
    assert len(np.unique(lengths)) > 2 and lengths.max() < 24


def _groups_alone_and_together(env, hidden=8, check_every=None):
    """Two policy groups (3 runs x 4 envs epsilon-greedy, 3 runs x 2 envs greedy, as
    training and its test episodes) collected each on its own and as one env batch."""
    agent = AgentRNN(num_actions=env.num_actions, hidden_dim=hidden)
    n = env.num_agents
    x = agent_inputs(jnp.zeros((n, env.obs_size)), jnp.zeros(n, jnp.int32), env.num_actions)
    params = jax.vmap(lambda k: agent.init(k, jnp.zeros((n, hidden)), x))(
        jax.random.split(jax.random.key(1), 3)
    )
    train = PolicyGroup(
        params, None, jnp.array([0.1, 0.5, 1.0]), jax.random.split(jax.random.key(2), 3), 4
    )
    test = PolicyGroup(params, None, jnp.zeros(3), jax.random.split(jax.random.key(3), 3), 2)

    def alone(g):
        return collect_runs(
            env, agent, g.agent_params, None, g.epsilon, g.keys, g.num_envs, check_every=check_every
        )

    together = jax.jit(
        lambda: collect_groups(env, agent, [train, test], check_every=check_every)[0]
    )
    return [jax.device_get(jax.jit(lambda g=g: alone(g))()) for g in (train, test)], (
        jax.device_get(together())
    )


def test_policy_groups_in_one_batch_collect_what_each_collects_alone():
    """Each group draws from its own keys, so sharing the env batch changes nothing of
    its episodes; the loop runs until the last episode of either group has ended."""
    alone, together = _groups_alone_and_together(MissEndsGame(episode_limit=24), check_every=4)
    for one, joint in zip(alone, together, strict=True):
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(joint), strict=True):
            np.testing.assert_array_equal(a, b)
    train_len, test_len = (stats.length for _, stats in together)
    assert train_len.shape == (3, 4) and test_len.shape == (3, 2)
    # The greedy group outlasted every training episode: the loop ran on for it.
    assert len(np.unique(train_len)) > 2 and test_len.max() > train_len.max()


@pytest.mark.slow
def test_policy_groups_share_the_physics_batch_of_a_mujoco_task():
    """The same on hopper_3x1 (early terminations): the physics of a larger batch."""
    import envs

    alone, together = _groups_alone_and_together(envs.make("hopper_3x1", episode_limit=40))
    for one, joint in zip(alone, together, strict=True):
        np.testing.assert_array_equal(one[1].length, joint[1].length)
        np.testing.assert_array_equal(one[0].actions, joint[0].actions)
        np.testing.assert_allclose(one[0].state, joint[0].state, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(one[1].ret, joint[1].ret, rtol=1e-6)
    assert together[0][1].length.min() < 40  # some episodes terminated


class UnselectableGame(CoordinationGame):
    state_is_selectable = False  # like MJX's Warp data (envs.MultiAgentMujocoEnv)


def test_unselectable_state_is_collected_in_one_fixed_length_loop():
    """Under vmap over seeds a while loop would select between whole env states."""
    agent = AgentRNN(num_actions=4, hidden_dim=8)
    x = agent_inputs(jnp.zeros((2, 4)), jnp.zeros(2, jnp.int32), 4)
    params = agent.init(jax.random.key(0), jnp.zeros((2, 8)), x)
    keys = jax.random.split(jax.random.key(0), 2)

    def run(env):
        return jax.vmap(lambda k: collect(env, agent, params, None, 0.5, k, 3)[1])

    # T = 100: selectable states are checked every 50 steps, in a while loop.
    for env, has_while in (
        (CoordinationGame(episode_limit=100, terminate_at=5), True),
        (UnselectableGame(episode_limit=100, terminate_at=5), False),
    ):
        assert ("while" in str(jax.make_jaxpr(run(env))(keys))) == has_while
        assert jax.device_get(run(env)(keys)).length.tolist() == [[5] * 3] * 2


def _warp_hopper():
    import envs

    env = envs.make("hopper_3x1", physics="warp", episode_limit=8)
    agent = AgentRNN(num_actions=env.num_actions, hidden_dim=8)
    n, m = env.num_agents, env.num_agents
    x = agent_inputs(jnp.zeros((n, env.obs_size)), jnp.zeros(m, jnp.int32), env.num_actions)
    params = agent.init(jax.random.key(0), jnp.zeros((n, 8)), x)
    return env, agent, params, jax.random.split(jax.random.key(0), 2)


def _warp_runs(env, agent, params, keys):
    """As the trainer collects: both runs' envs in one batch, a while loop with end checks."""
    both = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    runs = jax.jit(lambda k: collect_runs(env, agent, both, None, jnp.ones(2), k, 3, check_every=4))
    assert "while" in str(jax.make_jaxpr(runs)(keys))  # its predicate is not batched
    return runs(keys)


def test_collect_runs_on_the_warp_backend():
    pytest.importorskip("warp")
    ep, stats = _warp_runs(*_warp_hopper())
    assert stats.length.shape == (2, 3) and 1 <= stats.length.min() <= stats.length.max() <= 8
    np.testing.assert_array_equal(ep.filled.sum(-1), stats.length)
    state, filled = np.asarray(ep.state), np.asarray(ep.filled)
    assert np.isfinite(state).all() and state[:, :, 1].any()
    assert not state[:, :, 1:][~filled].any()  # steps after each episode's end are zeros


@pytest.mark.slow
def test_warp_episodes_under_a_seed_vmap_match_one_batch():
    """vmap(collect) on Warp data (one fixed-length loop: the state cannot be selected)
    records the episodes that collect_runs does."""
    pytest.importorskip("warp")
    env, agent, params, keys = _warp_hopper()
    ep, stats = jax.jit(jax.vmap(lambda k: collect(env, agent, params, None, 1.0, k, 3)))(keys)
    ep2, stats2 = _warp_runs(env, agent, params, keys)
    np.testing.assert_array_equal(stats2.length, stats.length)
    np.testing.assert_array_equal(ep2.actions, ep.actions)
    np.testing.assert_allclose(ep2.state, ep.state, atol=1e-5)


def test_collect_stores_the_observed_state_the_agents_act_on():
    """Replay holds the observed state (3 x one-hot here), not the global state that
    clips it (to 1, as walker2d's clips joint velocities): the stored rows are the
    env's ``obs_state`` and the greedy actions are the learner's agent pass over them."""
    from mbvd_jax import config as C
    from mbvd_jax.core.learner import agent_forward
    from mbvd_jax.core.program import build_learner, init_params

    env = CoordinationGame(num_actions=4, episode_limit=6, observed_scale=3.0)
    learner = build_learner(C.from_dict({"algo": "vdn"}), env)
    global_states = learner.global_from_state
    probe = jnp.array([3.0, -3.0, 0.5, 0.0])
    np.testing.assert_array_equal(global_states(probe), [1.0, -1.0, 0.5, 0.0])
    # Where nothing clips, the stored state is the global state, as it is.
    unclipped = build_learner(C.from_dict({"algo": "vdn"}), CoordinationGame())
    assert unclipped.global_from_state(probe) is probe
    params = init_params(learner, env, jax.random.key(3))["agent"]
    ep, _ = jax.jit(lambda k: collect(env, learner.agent, params, None, 0.0, k, 4))(
        jax.random.key(5)
    )
    state = np.asarray(ep.state)  # [E, T+1, S]; every step is filled (no termination)
    np.testing.assert_array_equal(np.sort(state, axis=-1)[..., -2:], [[[0.0, 3.0]] * 7] * 4)
    np.testing.assert_array_equal(global_states(ep.state), state / 3.0)

    def greedy(states):  # [E, T+1, S] -> greedy slot actions [E, T, m] of the agent pass
        tm = jnp.swapaxes(states, 0, 1)
        actions = jnp.swapaxes(ep.actions, 0, 1).astype(jnp.int32)
        _, qs, _, _ = agent_forward(learner, params, params, tm, actions)
        return np.swapaxes(np.asarray(jnp.argmax(qs[:-1], -1)), 0, 1)

    np.testing.assert_array_equal(greedy(ep.state), ep.actions)
    # The clipped state would have given other actions: the check can tell them apart.
    assert (greedy(global_states(ep.state)) != ep.actions).any()


def test_action_magnitude_by_hand():
    """K = 5 bins sit at u = -1, -0.5, 0, 0.5, 1. Episode 0 takes 2 steps of 2 slots,
    the second slot padding: bins 0 and 3 on the valid slot, u^2 = 1 and 0.25, mean
    0.625; its third step is not taken and its padding slot holds end bins that must
    not count. Episode 1 takes no step: 0, not NaN."""
    actions = jnp.array([[[0, 4], [3, 4], [4, 4]], [[4, 4], [4, 4], [4, 4]]], jnp.uint8)
    filled = jnp.array([[True, True, False], [False, False, False]])
    ep = Episode(
        state=jnp.zeros((2, 4, 1)),
        actions=actions,
        reward=jnp.zeros((2, 3)),
        terminated=jnp.zeros((2, 3), bool),
        filled=filled,
    )
    valid = np.array([[True, False]])  # one agent, a real joint and a padding slot
    np.testing.assert_allclose(action_magnitude(ep, valid, 5), [0.625, 0.0])
    # Uniform bins average to 1/3 in the limit; exactly (K + 1) / (3 (K - 1)) over
    # one of each: 0.5 for K = 5.
    every = Episode(
        state=jnp.zeros((1, 6, 1)),
        actions=jnp.arange(5, dtype=jnp.uint8)[None, :, None],
        reward=jnp.zeros((1, 5)),
        terminated=jnp.zeros((1, 5), bool),
        filled=jnp.ones((1, 5), bool),
    )
    np.testing.assert_allclose(action_magnitude(every, np.ones((1, 1), bool), 5), [0.5])


def test_an_inactive_group_plays_nothing_and_holds_nothing_open():
    """active=False: the group's envs start as ended (no step recorded, no return),
    and the other group's episodes are what it collects alone."""
    env = MissEndsGame(episode_limit=24)
    agent = AgentRNN(num_actions=env.num_actions, hidden_dim=8)
    x = agent_inputs(jnp.zeros((2, env.obs_size)), jnp.zeros(2, jnp.int32), env.num_actions)
    params = jax.vmap(lambda k: agent.init(k, jnp.zeros((2, 8)), x))(
        jax.random.split(jax.random.key(1), 3)
    )
    keys = jax.random.split(jax.random.key(2), 3)
    train = PolicyGroup(params, None, jnp.full(3, 0.5), keys, 4)
    idle = PolicyGroup(params, None, jnp.zeros(3), keys, 2, active=jnp.bool_(False))
    alone, alone_steps = jax.device_get(
        jax.jit(lambda: collect_groups(env, agent, [train], check_every=4))()
    )
    both, both_steps = jax.device_get(
        jax.jit(lambda: collect_groups(env, agent, [train, idle], check_every=4))()
    )
    for a, b in zip(jax.tree.leaves(alone[0]), jax.tree.leaves(both[0]), strict=True):
        np.testing.assert_array_equal(a, b)
    # The idle group adds no steps: the loop ends at the first check past train's longest.
    longest = int(np.asarray(alone[0][1].length).max())
    assert int(alone_steps) == int(both_steps) == -(-longest // 4) * 4
    ep, stats = both[1]
    assert not ep.filled.any() and not stats.length.any() and not stats.ret.any()


def test_policy_groups_must_act_for_the_same_runs():
    env = CoordinationGame(episode_limit=4)
    agent = AgentRNN(num_actions=env.num_actions, hidden_dim=8)
    two = PolicyGroup(None, None, jnp.zeros(2), jax.random.split(jax.random.key(0), 2), 1)
    three = PolicyGroup(None, None, jnp.zeros(3), jax.random.split(jax.random.key(0), 3), 1)
    with pytest.raises(ValueError, match=r"same runs; got run counts \[2, 3\]"):
        collect_groups(env, agent, [two, three])
