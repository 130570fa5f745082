"""Observation / state layout and action routing against MaMuJoCo v1 (MuJoCo C, float64).

No MJX physics here: the C data of a reference state is read through our state
layout and observation index tables (or copied into an EnvState by
`from_c_state`, which runs no MJX pass), so these tests are fast and exact.
"""

import jax
import numpy as np
import pytest
from gymnasium_robotics.envs.multiagent_mujoco import obsk
from mamujoco_reference import (
    BUILT_IN,
    REFERENCE_NAME,
    fast_states,
    observe,
    random_states,
    ref_actions,
    reference,
)

import envs
from envs.scenarios import resolve

SCENARIOS = envs.list_scenarios()


@pytest.fixture(scope="module")
def built():
    return {name: envs.make(name) for name in SCENARIOS}


def test_sizes_listed_in_the_spec(built):
    assert built["halfcheetah_6x1"].obs_sizes == (9, 9, 8, 9, 9, 8)
    assert built["hopper_3x1"].obs_sizes == (8, 9, 8)
    assert built["ant_4x2"].obs_sizes == (42,) * 4
    assert built["ant_2x4"].obs_sizes == (63,) * 2
    sizes = {name: env.state_size for name, env in built.items()}
    assert sizes["halfcheetah_6x1"] == 17
    assert sizes["hopper_3x1"] == 11
    assert sizes["walker2d_6x1"] == 17
    assert sizes["ant_8x1"] == 105
    assert sizes["humanoid_17x1"] == 348
    for env in built.values():
        assert env.obs_size == max(env.obs_sizes)
        assert env.obs_index.shape == env.obs_mask.shape == (env.num_agents, env.obs_size)
        assert env.obs_mask.sum(1).tolist() == list(env.obs_sizes)


@pytest.mark.parametrize("name", sorted(BUILT_IN))
def test_partitions_equal_mamujoco_built_in(name):
    scenario = resolve(name)
    parts, _, _ = obsk.get_parts_and_edges(REFERENCE_NAME[scenario.robot], BUILT_IN[name])
    assert [tuple(n.label for n in p) for p in parts] == list(scenario.partition)


@pytest.mark.parametrize("name", SCENARIOS)
def test_index_tables_equal_mamujoco_factorization(built, name):
    env = built[name]
    ref = reference(env)
    for i, agent in enumerate(ref.possible_agents):
        size = env.obs_sizes[i]
        np.testing.assert_array_equal(env.obs_index[i, :size], ref.observation_factorization[agent])


@pytest.mark.parametrize("name", SCENARIOS)
def test_obs_and_state_equal_mamujoco(built, name):
    env = built[name]
    ref = reference(env)
    u = ref.single_agent_env.unwrapped
    rng = np.random.default_rng(0)
    for qpos, qvel in random_states(ref, 3, seed=1):
        ref.reset(seed=0)
        u.set_state(qpos, qvel)
        low, high = u.model.actuator_ctrlrange.T
        obs, *_ = ref.step(ref_actions(ref, rng.uniform(low, high)))
        state = env.state_from_mujoco(u.data)
        np.testing.assert_allclose(state, ref.state(), rtol=0, atol=1e-12)
        ours = env.obs_from_state(env.obs_state_from_mujoco(u.data))
        for i, agent in enumerate(ref.possible_agents):
            size = env.obs_sizes[i]
            np.testing.assert_allclose(ours[i, :size], obs[agent], rtol=0, atol=1e-12)
            assert not ours[i, size:].any()


# Where each robot's clips bite in fast-joint states, as MaMuJoCo v1 / Gymnasium v5
# define them: walker2d's state clips qvel to +-10 and its observations do not;
# the hopper clips qvel in both; the ant clips cfrc_ext to +-1 in both (these
# states touch the floor hard enough); halfcheetah and humanoid clip nothing.
CLIPPED_IN_STATE_ONLY = {"walker2d"}
CLIPPED_IN_BOTH = {"hopper": 10.0, "ant": 1.0}


@pytest.mark.parametrize("name", SCENARIOS)
def test_fast_joints_obs_and_state_equal_mamujoco(built, name):
    """From states with |qvel| > 10 in half the dofs: observations and state exact.

    The observed state gathers to MaMuJoCo's observations and clips to its state
    (`global_from_state`); the C data is the reference's own (`observe`).
    """
    env = built[name]
    ref = reference(env)
    u = ref.single_agent_env.unwrapped
    robot = env.robot.name
    unclipped_seen = clipped_seen = 0
    for qpos, qvel in fast_states(ref, 3, seed=4):
        obs, state = observe(ref, qpos, qvel)
        np.testing.assert_allclose(env.state_from_mujoco(u.data), state, rtol=0, atol=1e-12)
        observed = env.obs_state_from_mujoco(u.data)
        ours = env.obs_from_state(observed)
        # The clip on the float32 state the env holds: exact.
        glob = env.global_from_state(observed.astype(np.float32))
        np.testing.assert_array_equal(glob, state.astype(np.float32))
        for i, agent in enumerate(ref.possible_agents):
            size = env.obs_sizes[i]
            np.testing.assert_allclose(ours[i, :size], obs[agent], rtol=0, atol=1e-12)
            gathered = state[ref.observation_factorization[agent]]  # the clipped state's
            unclipped_seen += int((obs[agent] != gathered).sum())
            if robot in CLIPPED_IN_BOTH:
                clipped_seen += int((np.abs(obs[agent]) == CLIPPED_IN_BOTH[robot]).sum())
    if robot in CLIPPED_IN_STATE_ONLY:
        # Entries where our observations read the raw velocity (e.g. -12.4, not -10).
        assert unclipped_seen > 0
        assert np.isfinite(env.state_clip).any()
    else:
        assert unclipped_seen == 0
        assert np.isinf(env.state_clip).all()
        np.testing.assert_array_equal(env.state_from_mujoco(u.data), observed)
    if robot in CLIPPED_IN_BOTH:
        assert clipped_seen > 0  # the observations clip too, and the clip bites


def test_walker_observes_raw_joint_velocity(built):
    """By hand: right thigh at -12.364 rad/s, root x at 11.5 m/s, at rest otherwise.

    MaMuJoCo's agents read both raw (joint and root, a global item); the v5
    state reads -10 and 10. As the thigh agent of walker2d_6x1 observes it:
    own qpos, own qvel, then its neighbours' qpos, then root qpos z, angle and
    root qvel x, z, angle.
    """
    env = built["walker2d_6x1"]
    ref = reference(env)
    m = env.mj_model
    thigh = m.jnt_dofadr[m.joint("thigh_joint").id]
    qpos, qvel = m.qpos0.copy(), np.zeros(m.nv)
    qvel[thigh], qvel[0] = -12.364, 11.5
    obs, state = observe(ref, qpos, qvel)
    agent = resolve("walker2d_6x1").partition.index(("thigh_joint",))
    size = env.obs_sizes[agent]
    expected = np.zeros(size)
    expected[1], expected[size - 3] = -12.364, 11.5
    expected[size - 5] = m.qpos0[1]  # root z; every other qpos is 0 at qpos0
    np.testing.assert_array_equal(obs[f"agent_{agent}"], expected)
    s = env.from_c_state(jax.random.key(0), qpos, qvel)
    np.testing.assert_array_equal(s.obs[agent, :size], expected.astype(np.float32))
    qvel_at = m.nq - 1  # the state is qpos[1:], then qvel
    np.testing.assert_array_equal(
        np.asarray(s.global_state)[qvel_at + np.array([thigh, 0])], [-10, 10]
    )
    np.testing.assert_array_equal(s.global_state, state.astype(np.float32))


@pytest.mark.parametrize("name", SCENARIOS)
def test_env_states_from_fast_joints_equal_mamujoco(built, name):
    """`from_c_state` (and, for the planar robots, `reset_to`) from fast-joint states:
    the EnvState's observations, global and observed states against MaMuJoCo's."""
    env = built[name]
    ref = reference(env)
    u = ref.single_agent_env.unwrapped
    key = jax.random.key(0)
    for qpos, qvel in fast_states(ref, 2, seed=5):
        obs, state = observe(ref, qpos, qvel)
        starts = [env.from_c_state(key, qpos, qvel)]
        if not env.reset_needs_forward:  # no MJX forward pass: as cheap as from_c_state
            starts.append(env.reset_to(key, qpos, qvel, forward=False))
        for s in starts:
            # float32 rounding of the C data (humanoid's body entries reach thousands).
            np.testing.assert_allclose(s.global_state, state, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(
                s.obs_state, env.obs_state_from_mujoco(u.data), rtol=1e-6, atol=1e-6
            )
            for i, agent in enumerate(ref.possible_agents):
                size = env.obs_sizes[i]
                np.testing.assert_allclose(s.obs[i, :size], obs[agent], rtol=1e-6, atol=1e-6)
            np.testing.assert_array_equal(s.obs, env.obs_from_state(s.obs_state))
            np.testing.assert_array_equal(s.global_state, env.global_from_state(s.obs_state))
            np.testing.assert_array_equal(s.final_obs_state, s.obs_state)


@pytest.mark.parametrize(
    ("name", "k"), [("halfcheetah_6x1", 0), ("ant_4x2", 2), ("humanoid_9|8", 0)]
)
def test_other_obs_k_equal_mamujoco(name, k):
    env = envs.make(name, obs_k=k)
    ref = reference(env)
    for i, agent in enumerate(ref.possible_agents):
        size = env.obs_sizes[i]
        np.testing.assert_array_equal(env.obs_index[i, :size], ref.observation_factorization[agent])


def test_humanoid_abdomen_labels_differ_from_mamujoco(built):
    """MaMuJoCo's abdomen_y node observes the model's abdomen_z joint; ours does not."""
    env = built["humanoid_17x1"]
    unfixed = reference(env, fix_labels=False)
    agent_y = resolve("humanoid_17x1").partition.index(("abdomen_y",))
    qpos_z = env.mj_model.jnt_qposadr[env.mj_model.joint("abdomen_z").id]
    qpos_y = env.mj_model.jnt_qposadr[env.mj_model.joint("abdomen_y").id]
    # First entry of an agent's observation: qpos of its own joint (state drops x, y).
    assert unfixed.observation_factorization[f"agent_{agent_y}"][0] == qpos_z - 2
    assert env.obs_index[agent_y, 0] == qpos_y - 2


@pytest.mark.parametrize("name", SCENARIOS)
def test_actions_routed_by_actuator_id(built, name):
    env = built[name]
    ref = reference(env)
    rng = np.random.default_rng(0)
    bins = rng.integers(0, env.num_actions, env.action_shape)
    ctrl = np.asarray(env.controls(bins))
    # Per-agent action vectors in MaMuJoCo's slot order, from the same bins.
    per_slot = bins.reshape(env.num_agents, -1)
    local = {}
    for i, (agent, part) in enumerate(
        zip(ref.possible_agents, ref.agent_action_partitions, strict=True)
    ):
        high = env.mj_model.actuator_ctrlrange[[n.act_ids for n in part], 1]
        a = 2.0 * per_slot[i, : len(part)] / (env.num_actions - 1) - 1.0
        local[agent] = a * high
    np.testing.assert_allclose(ctrl, ref.map_local_actions_to_global_action(local), atol=1e-6)
