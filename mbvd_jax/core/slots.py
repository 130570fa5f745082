"""Action slots: agents that drive several joints, with one discrete choice per joint.

On the paper's tasks every agent drives one joint and picks one of K bins. On
the standard MaMuJoCo partitions (halfcheetah_2x3, ant_4x2, humanoid_9|8, ...)
agent i drives J_i joints; its K^J_i joint actions are too many to enumerate,
so its action factorises into one K-way choice per joint ("slot"), and its
utility is the mean of its slots' Qs:

    Q_i(u_i) = (1 / J_i) * sum_j Q_ij(u_ij)

A separable utility is maximised slot by slot, so greedy actions, epsilon-
greedy exploration and double-Q targets stay per-slot argmaxes, and the mixer
sees one utility per agent as before. The mean (not the sum) keeps a utility's
scale independent of J_i. With one joint per agent a slot is an agent and
every function here is the identity.

Layout: slots are agent-major, ``m = n * J`` with J the largest J_i; agent i's
slot j is flat index ``i * J + j``. An agent with fewer joints has padding
slots: only action 0 is available there, they weigh 0 in its utility, and the
env ignores them.

Shapes: ``[..., n, J * A]`` agent-network Q heads, ``[..., m, A]`` slot Qs,
``[..., m]`` slot actions, ``[..., n]`` agent utilities.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True, eq=False)
class ActionSlots:
    """Static slot layout of an env.

    Attributes:
      num_agents: n.
      joints: J, slots per agent.
      valid: bool [n, J], False for padding slots.
    """

    num_agents: int
    joints: int
    valid: np.ndarray

    @classmethod
    def from_env(cls, env) -> ActionSlots:
        """From ``env.action_shape`` ((n,) or (n, J)) and ``env.agent_actuators`` (-1: pad)."""
        n = env.num_agents
        shape = tuple(env.action_shape)
        joints = 1 if len(shape) == 1 else int(shape[1])
        valid = np.asarray(env.agent_actuators).reshape(n, joints) >= 0
        return cls(n, joints, valid)

    @property
    def num_slots(self) -> int:
        return self.num_agents * self.joints

    @property
    def weights(self) -> np.ndarray:
        """float32 [n, J]: 1 / J_i on agent i's real slots, 0 on padding."""
        valid = self.valid.astype(np.float32)
        return valid / valid.sum(axis=1, keepdims=True)

    def slot_q(self, q: jnp.ndarray) -> jnp.ndarray:
        """Agent heads ``[..., n, J * A]`` -> slot Qs ``[..., m, A]``."""
        return q.reshape(*q.shape[:-2], self.num_slots, q.shape[-1] // self.joints)

    def slot_avail(self, avail: jnp.ndarray) -> jnp.ndarray:
        """Env masks ``[..., n, A]`` -> slot masks ``[..., m, A]`` (same dtype).

        Each joint of an agent gets the agent's mask; padding slots get action 0 only.
        """
        if self.joints == 1:
            return avail
        a = avail.shape[-1]
        per_slot = jnp.repeat(avail[..., :, None, :], self.joints, axis=-2)
        only_first = jnp.asarray(np.arange(a) == 0, avail.dtype)
        per_slot = jnp.where(self.valid[..., None], per_slot, only_first)
        return per_slot.reshape(*avail.shape[:-2], self.num_slots, a)

    def utilities(self, slot_values: jnp.ndarray) -> jnp.ndarray:
        """Chosen slot Qs ``[..., m]`` -> agent utilities ``[..., n]`` (weighted mean)."""
        if self.joints == 1:
            return slot_values
        per_agent = slot_values.reshape(*slot_values.shape[:-1], self.num_agents, self.joints)
        return jnp.sum(per_agent * jnp.asarray(self.weights), axis=-1)

    def env_actions(self, slot_actions: jnp.ndarray) -> jnp.ndarray:
        """Slot actions ``[..., m]`` -> the env's action shape, ``[..., n]`` or ``[..., n, J]``."""
        if self.joints == 1:
            return slot_actions
        return slot_actions.reshape(*slot_actions.shape[:-1], self.num_agents, self.joints)
