"""make(), overrides and the bin-to-control map (no MJX compilation)."""

import numpy as np
import pytest

import envs


def test_list_scenarios_and_alias():
    assert set(envs.list_scenarios()) == {
        "halfcheetah_6x1",
        "hopper_3x1",
        "walker2d_6x1",
        "humanoid_17x1",
        "halfcheetah_2x3",
        "walker2d_2x3",
        "ant_2x4",
        "ant_4x2",
        "ant_8x1",
        "humanoid_9|8",
    }
    assert envs.make("humanoid_9_8").name == "humanoid_9|8"


def test_unknown_scenario_lists_valid_names():
    with pytest.raises(ValueError, match=r"unknown scenario 'cheetah'.*halfcheetah_6x1"):
        envs.make("cheetah")


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"num_bins": 1}, "num_bins"),
        ({"num_bins": 3.0}, "num_bins"),
        ({"obs_k": -1}, "obs_k"),
        ({"episode_limit": 0}, "episode_limit"),
        ({"episode_limit": True}, "episode_limit"),
        ({"physics": "turbo"}, "physics must be one of default, faithful, fast"),
        ({"prune_contacts": "yes"}, "prune_contacts"),
        ({"prune_contacts": True}, "prune_contacts is only offered for robots: humanoid"),
        ({"bins": 31}, "unknown override 'bins'; valid overrides: episode_limit"),
    ],
)
def test_bad_overrides_name_the_field(overrides, field):
    with pytest.raises(ValueError, match=field):
        envs.make("halfcheetah_6x1", **overrides)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"impl": "cuda"}, "impl 'cuda': choose 'jax' or 'warp'"),
        ({"solver_loop": "for"}, "solver_loop 'for': choose 'while' or 'scan'"),
    ],
)
def test_profile_rejects_unknown_choices(fields, message):
    with pytest.raises(ValueError, match=message):
        envs.PhysicsProfile("x", **fields)


def test_overrides_are_applied():
    env = envs.make("hopper_3x1", episode_limit=7, num_bins=5, obs_k=0, physics="faithful")
    assert (env.episode_limit, env.num_actions, env.obs_k) == (7, 5, 0)
    assert env.physics.name == "faithful"
    assert env.obs_sizes == (7, 7, 7)  # own qpos, qvel + 5 global items


def test_bins_map_onto_ctrlrange_with_zero_mid_bin():
    env = envs.make("humanoid_17x1")  # ctrlrange +-0.4
    k = env.num_actions
    assert k == 31
    n = env.num_agents
    for j in range(k):
        ctrl = np.asarray(env.controls(np.full(n, j)))
        # a = 2j/(K-1) - 1, times the half range 0.4; j = 15 is a = 0 exactly.
        np.testing.assert_allclose(ctrl, 0.4 * (2 * j / 30 - 1), atol=1e-7)
    assert np.all(np.asarray(env.controls(np.full(n, 15))) == 0.0)
    assert np.all(np.asarray(env.controls(np.zeros(n, int))) == -0.4)
    assert np.all(np.asarray(env.controls(np.full(n, k - 1))) == np.float32(0.4))


def test_two_bins_are_the_ends_of_the_range():
    env = envs.make("ant_4x2", num_bins=2)
    assert env.action_shape == (4, 2)
    ctrl = np.asarray(env.controls(np.array([[0, 1], [1, 0], [0, 0], [1, 1]])))
    low, high = env.mj_model.actuator_ctrlrange.T
    expected = np.empty(8)
    for i, row in enumerate([[0, 1], [1, 0], [0, 0], [1, 1]]):
        for j, b in enumerate(row):
            act = env.agent_actuators[i, j]
            expected[act] = high[act] if b else low[act]
    np.testing.assert_array_equal(ctrl, expected)


def test_every_obs_entry_is_a_state_entry():
    for name in envs.list_scenarios():
        env = envs.make(name)
        assert env.obs_index.min() >= 0 and env.obs_index.max() < env.state_size
        state = np.arange(env.state_size, dtype=np.float32) + 1
        batch = env.obs_from_state(np.stack([state, 2 * state]))
        assert batch.shape == (2, env.num_agents, env.obs_size)
        np.testing.assert_array_equal(batch[1], 2 * batch[0])


def test_hopper_observations_by_hand():
    """hopper_3x1 (thigh, leg, foot), obs_k = 1. The state is qpos without rootx
    (0 rootz, 1 rooty, 2 thigh, 3 leg, 4 foot), then qvel (5, 6, 7 root, 8 thigh,
    9 leg, 10 foot). An agent sees its joint's qpos and qvel, its neighbours' qpos,
    then rootz, rooty and the root velocities; the two 8-entry agents pad with 0."""
    env = envs.make("hopper_3x1")
    state = np.arange(11, dtype=np.float32) + 1  # entry i holds i + 1: padding 0 is apart
    expected = [
        [3, 9, 4, 1, 2, 6, 7, 8, 0],  # thigh: neighbour leg
        [4, 10, 5, 3, 1, 2, 6, 7, 8],  # leg: neighbours foot, thigh
        [5, 11, 4, 1, 2, 6, 7, 8, 0],  # foot: neighbour leg
    ]
    np.testing.assert_array_equal(env.obs_from_state(state), expected)


def test_agent_actuators_cover_each_actuator_once():
    for name in envs.list_scenarios():
        env = envs.make(name)
        used = env.agent_actuators[env.agent_actuators >= 0]
        assert sorted(used.tolist()) == list(range(env.mj_model.nu))
        assert env.has_action_masks is False


def test_warp_profile_without_warp_lang_says_what_to_install(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "warp" else real(name, *a)
    )
    with pytest.raises(ValueError, match=r"physics 'warp' runs on MJX's Warp backend.*warp-lang"):
        envs.make("hopper_3x1", physics="warp")


def test_mujoco_compile_warnings_become_python_warnings(monkeypatch):
    import mujoco

    from envs.physics import load_model

    real = mujoco.MjModel.from_xml_path

    def compile_with_notes(path):
        # What MuJoCo's compiler does on a warning: call the user handler.
        handler = mujoco.get_mju_user_warning()
        handler("compiler attribute 'settotalmass' is deprecated and will be removed")
        handler("something new")
        return real(path)

    monkeypatch.setattr(mujoco.MjModel, "from_xml_path", compile_with_notes)
    with pytest.warns(UserWarning, match="MuJoCo: something new") as record:
        model = load_model(envs.env.ASSETS / "hopper.xml")
    assert len(record) == 1  # the known deprecation is dropped
    assert model.nu == 3
    assert mujoco.get_mju_user_warning() is None  # MuJoCo's own handler is back


def test_only_the_halfcheetah_never_ends_early():
    """``ends_early``: which tasks have a termination condition (Gymnasium v5's
    healthy checks); the trainer compiles shorter updates for them."""
    ends = {name: envs.make(name).ends_early for name in envs.list_scenarios()}
    assert {name for name, early in ends.items() if not early} == {
        "halfcheetah_6x1",
        "halfcheetah_2x3",
    }
