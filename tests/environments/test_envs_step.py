"""reset / step under jit and vmap, one-step parity with MaMuJoCo v1, episode ends.

MJX compiles each model for 10-60 s on a 2-core CPU, so every scenario's
`jit(vmap(reset))` and `jit(vmap(step))` are built once (batch B) and shared.
Scenarios whose physics and layout are covered elsewhere (same robot as a
default one; layout and routing are checked exactly in test_envs_layout.py)
are slow-marked here.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mamujoco_reference import fast_states, random_states, ref_actions, reference

import envs

B = 2
# The paper's planar three; humanoid_17x1 (2 minutes of compiling) and the other
# partitions run with -m slow.
DEFAULT = ["halfcheetah_6x1", "hopper_3x1", "walker2d_6x1"]
SLOW = [
    "humanoid_17x1",
    "halfcheetah_2x3",
    "walker2d_2x3",
    "ant_2x4",
    "ant_4x2",
    "ant_8x1",
    "humanoid_9|8",
]
ALL = DEFAULT + [pytest.param(name, marks=pytest.mark.slow) for name in SLOW]


class Compiled:
    def __init__(self, name):
        self.env = envs.make(name)
        self.reset = jax.jit(jax.vmap(self.env.reset))
        self.step = jax.jit(jax.vmap(self.env.step))


@pytest.fixture(scope="module")
def compiled():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = Compiled(name)
        return cache[name]

    return get


def stack(states):
    # Host (numpy) leaves are uncommitted like the reset outputs the step was
    # compiled for; stacking device arrays would key a second compilation.
    leaves, treedef = jax.tree.flatten(states[0])
    columns = zip(*(jax.tree.leaves(s) for s in states), strict=True)
    stacked = [
        jnp.stack(col) if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key) else np.stack(col)
        for leaf, col in zip(leaves, columns, strict=True)
    ]
    return jax.tree.unflatten(treedef, stacked)


def from_qpos_qvel(env, pairs):
    """A batched EnvState holding MuJoCo C states given as (qpos, qvel) pairs."""
    return stack([env.from_c_state(jax.random.key(0), qpos, qvel) for qpos, qvel in pairs])


@pytest.mark.parametrize("name", ALL)
def test_reset_and_step_under_jit_and_vmap(compiled, name):
    c = compiled(name)
    env = c.env
    state = c.reset(jax.random.split(jax.random.key(0), B))
    assert state.obs.shape == (B, env.num_agents, env.obs_size)
    assert state.global_state.shape == (B, env.state_size)
    assert not np.allclose(state.global_state[0], state.global_state[1])  # reset noise
    rng = np.random.default_rng(0)
    for t in range(3):
        actions = jnp.asarray(rng.integers(0, env.num_actions, (B, *env.action_shape)), jnp.int32)
        state = c.step(state, actions)
        for leaf in (state.obs, state.global_state, state.reward, state.data.qpos):
            assert np.all(np.isfinite(np.asarray(leaf)))
        np.testing.assert_array_equal(state.obs, env.obs_from_state(state.obs_state))
        np.testing.assert_array_equal(state.global_state, env.global_from_state(state.obs_state))
        np.testing.assert_array_equal(state.data.ctrl, jax.vmap(env.controls)(actions))
        np.testing.assert_array_equal(state.step, t + 1)
    assert state.avail_actions.shape == (B, env.num_agents, env.num_actions)
    assert np.all(np.asarray(state.avail_actions) == 1.0)
    assert state.reward.dtype == jnp.float32 and state.step.dtype == jnp.int32


def test_reset_needs_forward_only_where_derived_physics_is_read():
    # Ant's reward reads the torso's xpos before the step, humanoid's the bodies'
    # xipos, and both states hold contact forces; the planar robots read qpos / qvel.
    names = ["halfcheetah_6x1", "hopper_3x1", "walker2d_6x1", "ant_4x2", "humanoid_17x1"]
    needs = {name: envs.make(name).reset_needs_forward for name in names}
    assert needs == {
        "halfcheetah_6x1": False,
        "hopper_3x1": False,
        "walker2d_6x1": False,
        "ant_4x2": True,
        "humanoid_17x1": True,
    }


@pytest.mark.parametrize("name", ["halfcheetah_6x1", "hopper_3x1", "walker2d_6x1"])
def test_reset_without_forward_pass_steps_the_same(compiled, name):
    c = compiled(name)
    keys = jax.random.split(jax.random.key(3), B)
    full = c.reset(keys)
    lean = jax.jit(jax.vmap(lambda k: c.env.reset(k, forward=False)))(keys)
    # The skipped pass is really skipped: derived fields keep make_data's zeros.
    assert np.all(np.asarray(lean.data.xpos) == 0) and np.any(np.asarray(full.data.xpos) != 0)
    np.testing.assert_array_equal(lean.global_state, full.global_state)
    np.testing.assert_array_equal(lean.obs, full.obs)
    rng = np.random.default_rng(1)
    for _ in range(3):
        actions = jnp.asarray(rng.integers(0, c.env.num_actions, (B, *c.env.action_shape)))
        full, lean = c.step(full, actions), c.step(lean, actions)
        for a, b in [(lean.global_state, full.global_state), (lean.reward, full.reward)]:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
        np.testing.assert_allclose(lean.data.xpos, full.data.xpos, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(lean.terminated, full.terminated)


def assert_one_step_parity(c, pairs, bins, rtol=0.0):
    """One batched step from the C states `pairs` under `bins` against MaMuJoCo's."""
    env = c.env
    ref = reference(env)  # humanoid: Newton instead of the model's PGS
    u = ref.single_agent_env.unwrapped
    out = c.step(from_qpos_qvel(env, pairs), jnp.asarray(bins, jnp.int32))
    for b, (qpos, qvel) in enumerate(pairs):
        ref.reset(seed=0)
        u.set_state(qpos, qvel)
        ctrl = np.asarray(env.controls(bins[b]), np.float64)
        obs, reward, term, _, _ = ref.step(ref_actions(ref, ctrl))
        np.testing.assert_allclose(out.data.qpos[b], u.data.qpos, rtol=0, atol=1e-3)
        np.testing.assert_allclose(out.data.qvel[b], u.data.qvel, rtol=0, atol=1e-3)
        np.testing.assert_allclose(out.global_state[b], ref.state(), rtol=rtol, atol=1e-3)
        for i, agent in enumerate(ref.possible_agents):
            ours = out.obs[b, i, : env.obs_sizes[i]]
            np.testing.assert_allclose(ours, obs[agent], rtol=rtol, atol=1e-3)
        assert abs(float(out.reward[b]) - reward[ref.possible_agents[0]]) < 1e-3
        assert bool(out.terminated[b]) == term[ref.possible_agents[0]]
    return out


@pytest.mark.parametrize("name", DEFAULT)
def test_one_step_parity_with_mamujoco(compiled, name):
    c = compiled(name)
    env = c.env
    rng = np.random.default_rng(0)
    pairs = random_states(reference(env), B, seed=2)
    if env.robot.name == "ant":
        # Off the floor, so that the 1e-3 absolute tolerance holds (in contact:
        # test_ant_in_contact_one_step_parity).
        pairs = [(np.concatenate([q[:2], [q[2] + 1.0], q[3:]]), v) for q, v in pairs]
    bins = rng.integers(0, env.num_actions, (B, *env.action_shape))
    # Humanoid's state holds cinert / cfrc_ext entries in the hundreds, where
    # float32 rounding alone exceeds 1e-3 absolute: allow 1e-4 relative there.
    rtol = 1e-4 if env.robot.name == "humanoid" else 0.0
    assert_one_step_parity(c, pairs, bins, rtol)


@pytest.mark.parametrize("name", ["hopper_3x1", "walker2d_6x1"])
def test_one_step_parity_from_fast_joints(compiled, name):
    """From states with |qvel| in (12, 30) in half the dofs, where the +-10 clip of
    the v5 state bites also after the step: walker2d's observations read the raw
    velocities (MaMuJoCo's) while its state clips them; the hopper clips both."""
    c = compiled(name)
    env = c.env
    # Root z (qpos[1]) 0.5 higher, off the floor: on it, contacts that such speeds
    # make mid-step leave one of these states 8.2e-3 apart in qvel.
    pairs = [(q + 0.5 * (np.arange(len(q)) == 1), v) for q, v in fast_states(reference(env), B, 3)]
    bins = np.random.default_rng(1).integers(0, env.num_actions, (B, *env.action_shape))
    out = assert_one_step_parity(c, pairs, bins)
    qvel = np.asarray(out.data.qvel)
    assert (np.abs(qvel) > 10).any()  # still fast after the step
    observed = np.asarray(out.obs_state)[:, env.mj_model.nq - 1 :]  # the qvel block
    if env.robot.name == "walker2d":
        np.testing.assert_array_equal(observed, qvel)
    else:
        np.testing.assert_array_equal(observed, np.clip(qvel, -10, 10))
    np.testing.assert_array_equal(
        out.global_state[:, env.mj_model.nq - 1 :], np.clip(qvel, -10, 10)
    )


def test_truncation_at_episode_limit_is_not_termination(compiled):
    c = compiled("halfcheetah_6x1")
    state = c.reset(jax.random.split(jax.random.key(0), B))
    limit = c.env.episode_limit
    state = state.replace(step=jnp.array([limit - 1, limit - 2], jnp.int32))
    out = c.step(state, jnp.zeros((B, *c.env.action_shape), jnp.int32))
    np.testing.assert_array_equal(out.truncated, [True, False])
    np.testing.assert_array_equal(out.terminated, [False, False])


def _states(env, changes):
    """(qpos, qvel) pairs: the model's qpos0 at rest with the given entries changed."""
    pairs = []
    for qpos_changes, qvel_changes in changes:
        qpos, qvel = env.mj_model.qpos0.copy(), np.zeros(env.mj_model.nv)
        for i, v in qpos_changes.items():
            qpos[i] = v
        for i, v in qvel_changes.items():
            qvel[i] = v
        pairs.append((qpos, qvel))
    return pairs


@pytest.mark.parametrize(
    ("name", "changes", "expected"),
    [
        # hopper: z = qpos[1] <= 0.7, |angle = qpos[2]| >= 0.2, |state| >= 100.
        ("hopper_3x1", [({}, {}), ({1: 0.6}, {})], [False, True]),
        ("hopper_3x1", [({2: 0.3}, {}), ({}, {0: 150.0})], [True, True]),
        # walker2d: z not in (0.8, 2.0), angle not in (-1, 1).
        ("walker2d_6x1", [({}, {}), ({1: 0.7}, {})], [False, True]),
        ("walker2d_6x1", [({1: 2.2}, {}), ({2: -1.2}, {})], [True, True]),
    ],
)
def test_planar_walkers_terminate_when_unhealthy(compiled, name, changes, expected):
    c = compiled(name)
    state = from_qpos_qvel(c.env, _states(c.env, changes))
    # At the episode limit too: termination wins, truncated stays False.
    state = state.replace(step=jnp.full(B, c.env.episode_limit - 1, jnp.int32))
    out = c.step(state, jnp.full((B, *c.env.action_shape), c.env.num_actions // 2, jnp.int32))
    np.testing.assert_array_equal(out.terminated, expected)
    np.testing.assert_array_equal(out.truncated, ~np.array(expected))
    healthy = 1.0 - np.array(expected, np.float32)
    # reward = dx/dt + healthy - ctrl cost (zero controls at the mid bin)
    x_velocity = (np.asarray(out.data.qpos[:, 0]) - 0.0) / c.env.dt
    np.testing.assert_allclose(out.reward, x_velocity + healthy, atol=1e-4)


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
def test_ant_in_contact_one_step_parity(compiled):
    # In contact the ant needs MuJoCo C's capsule frames (envs/contact.py); with
    # MJX's own frames about a third of such states differ by 0.1 to 1.0.
    c = compiled("ant_4x2")
    env = c.env
    ref = reference(env)
    u = ref.single_agent_env.unwrapped
    rng = np.random.default_rng(0)
    in_contact, errors = 0, []
    for seed in range(2, 10):
        pairs = random_states(ref, B, seed=seed, steps=40)  # landed
        bins = rng.integers(0, env.num_actions, (B, *env.action_shape))
        out = c.step(from_qpos_qvel(env, pairs), jnp.asarray(bins, jnp.int32))
        for b, (qpos, qvel) in enumerate(pairs):
            ref.reset(seed=0)
            u.set_state(qpos, qvel)  # runs mj_forward: ncon is this state's
            touching = u.data.ncon > 0
            ctrl = np.asarray(env.controls(bins[b]), np.float64)
            _, reward, *_ = ref.step(ref_actions(ref, ctrl))
            in_contact += touching or u.data.ncon > 0
            reward_error = abs(float(out.reward[b]) - reward[ref.possible_agents[0]])
            errors.append(max(np.abs(out.global_state[b] - ref.state()).max(), reward_error))
    errors = np.array(errors)
    assert in_contact >= 6, in_contact  # the floor is really touched
    # 15 of 16 within 1e-3 here; with MJX's frames 12. One state differs by 0.13
    # while each of its substeps, re-synced to C, stays within 4.1e-4: most likely
    # a contact at its switching distance mid-step (docs/envs.md), so one is allowed.
    assert (errors < 1e-3).sum() >= 14, errors
    assert (errors > 1e-2).sum() <= 1, errors
