"""Action slots (mbvd_jax/core/slots.py): layout, masks, utilities, by hand."""

import types

import jax.numpy as jnp
import numpy as np

from mbvd_jax.core.slots import ActionSlots


def padded():
    # Agent 0 drives 3 joints, agent 1 drives 2 (its third slot is padding).
    env = types.SimpleNamespace(
        num_agents=2, action_shape=(2, 3), agent_actuators=np.array([[0, 1, 2], [3, 4, -1]])
    )
    return ActionSlots.from_env(env)


def test_one_joint_per_agent_is_the_identity():
    env = types.SimpleNamespace(
        num_agents=3, action_shape=(3,), agent_actuators=np.arange(3).reshape(3, 1)
    )
    slots = ActionSlots.from_env(env)
    q = jnp.arange(12.0).reshape(3, 4)
    assert slots.num_slots == 3 and slots.joints == 1
    np.testing.assert_array_equal(slots.slot_q(q), q)
    assert slots.slot_avail(q) is q
    np.testing.assert_array_equal(slots.utilities(q[:, 0]), q[:, 0])


def test_slot_layout_is_agent_major():
    slots = padded()
    q = jnp.arange(2 * 3 * 2.0).reshape(2, 6)  # agent heads [n, J * A], A = 2
    np.testing.assert_array_equal(slots.slot_q(q), np.arange(12.0).reshape(6, 2))
    np.testing.assert_array_equal(slots.env_actions(jnp.arange(6)), [[0, 1, 2], [3, 4, 5]])


def test_padding_slots_offer_action_zero_only():
    avail = jnp.array([[1, 1, 0], [0, 1, 1]], jnp.float32)  # env masks [n, A]
    out = np.asarray(padded().slot_avail(avail))
    np.testing.assert_array_equal(out[:3], np.tile([1, 1, 0], (3, 1)))
    np.testing.assert_array_equal(out[3:5], np.tile([0, 1, 1], (2, 1)))
    np.testing.assert_array_equal(out[5], [1, 0, 0])


def test_utility_is_the_mean_over_real_joints():
    chosen = jnp.array([[3.0, 6.0, 0.0, 2.0, 4.0, 100.0]])  # [B, m]
    np.testing.assert_allclose(padded().utilities(chosen), [[3.0, 3.0]])
