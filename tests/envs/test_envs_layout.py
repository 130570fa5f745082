"""Observation / state layout and action routing against MaMuJoCo v1 (MuJoCo C, float64).

No MJX here: the C data after a reference step is read through our state
layout and observation index tables, so these tests are fast and exact.
"""

import numpy as np
import pytest
from gymnasium_robotics.envs.multiagent_mujoco import obsk
from mamujoco_reference import (
    BUILT_IN,
    REFERENCE_NAME,
    expected_obs,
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
        ours = env.obs_from_state(state)
        for i, agent in enumerate(ref.possible_agents):
            size = env.obs_sizes[i]
            expected = expected_obs(env, i, obs[agent])
            np.testing.assert_allclose(ours[i, :size], expected, rtol=0, atol=1e-12)
            assert not ours[i, size:].any()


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
