"""A tiny cooperative task with the ``envs`` contract, for learner tests.

Two agents see a target symbol (one-hot) and are paid 1 only when both pick
it: the joint optimum is the only rewarded joint action, so independent random
play earns 1/K^2 per step. The target is redrawn every step, so the policy
must read its observation; episodes last ``episode_limit`` steps.

With ``joints > 1`` each agent drives that many joints (``action_shape`` (2, J),
as the envs' multi-joint partitions) and all real joints must pick the target;
``pad_last`` gives the second agent one joint fewer (a padding slot, -1 in
``agent_actuators``, whose action is ignored).

The observed state (what agents gather from, and what replay stores) is
``observed_scale`` times the one-hot; with ``observed_scale != 1`` the global
state clips it to +-1 (``state_clip``), as walker2d's global state clips joint
velocities its agents observe raw: agents then read the scale, the mixer 1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class ToyState:
    obs: jnp.ndarray
    global_state: jnp.ndarray
    obs_state: jnp.ndarray
    avail_actions: jnp.ndarray
    reward: jnp.ndarray
    terminated: jnp.ndarray
    truncated: jnp.ndarray
    step: jnp.ndarray
    key: jnp.ndarray
    data: None = None


class CoordinationGame:
    has_action_masks = False
    state_is_selectable = True
    reports_wins = False

    def __init__(
        self,
        num_actions: int = 4,
        episode_limit: int = 4,
        terminate_at: int = 0,
        joints: int = 1,
        pad_last: bool = False,
        observed_scale: float = 1.0,
    ):
        self.num_agents = 2
        self.action_shape = (2,) if joints == 1 else (2, joints)
        self.agent_actuators = np.arange(2 * joints, dtype=np.int32).reshape(2, joints)
        if pad_last:
            self.agent_actuators[1, -1] = -1
        self.num_actions = num_actions
        self.episode_limit = episode_limit
        self.state_size = num_actions
        self.obs_size = num_actions
        self.obs_index = np.tile(np.arange(num_actions, dtype=np.int32), (2, 1))
        self.obs_mask = np.ones((2, num_actions), np.float32)
        self.observed_scale = observed_scale
        bound = np.inf if observed_scale == 1.0 else 1.0
        self.state_clip = np.full(num_actions, bound, np.float32)
        # Terminate (not truncate) after this many steps when > 0.
        self.terminate_at = terminate_at
        self.ends_early = terminate_at > 0

    def obs_from_state(self, s):
        return s[..., self.obs_index] * self.obs_mask

    def global_from_state(self, s):
        if np.isinf(self.state_clip).all():
            return s
        return jnp.clip(s, -self.state_clip, self.state_clip)

    def _state(self, key, step, reward, terminated, truncated):
        key, k = jax.random.split(key)
        target = jax.random.randint(k, (), 0, self.num_actions)
        s = self.observed_scale * jax.nn.one_hot(target, self.num_actions)
        return ToyState(
            self.obs_from_state(s),
            self.global_from_state(s),
            s,
            jnp.ones((2, self.num_actions)),
            reward,
            terminated,
            truncated,
            step,
            key,
        )

    def reset(self, key, forward=True):  # no physics: nothing to skip
        return self._state(key, jnp.int32(0), jnp.float32(0), jnp.bool_(False), jnp.bool_(False))

    def step(self, state, actions):
        target = jnp.argmax(state.global_state)
        hit = actions.reshape(self.agent_actuators.shape) == target
        reward = jnp.all(hit | (self.agent_actuators < 0)).astype(jnp.float32)
        step = state.step + 1
        terminated = (self.terminate_at > 0) & (step >= self.terminate_at)
        truncated = (step >= self.episode_limit) & ~terminated
        return self._state(state.key, step, reward, terminated, truncated)


@struct.dataclass
class DuelState:
    obs_state: jnp.ndarray
    avail_actions: jnp.ndarray
    reward: jnp.ndarray
    terminated: jnp.ndarray
    truncated: jnp.ndarray
    won: jnp.ndarray
    hits: jnp.ndarray
    step: jnp.ndarray
    key: jnp.ndarray


class MaskedDuel:
    """Masks and wins, as SMAX has them, in a toy: two agents see a target symbol and
    a random mask of available actions (the target always among them); a step where
    both pick the target pays 1, and ``win_hits`` such steps win the episode (it
    terminates, ``won``). An episode that reaches ``episode_limit`` first is lost
    (truncated). The observed state is the target one-hot then the two masks."""

    has_action_masks = True
    state_is_selectable = True
    reports_wins = True
    ends_early = True  # a win ends the episode

    def __init__(self, num_actions: int = 4, episode_limit: int = 6, win_hits: int = 3):
        self.num_agents = 2
        self.action_shape = (2,)
        self.agent_actuators = np.arange(2, dtype=np.int32).reshape(2, 1)
        self.num_actions = K = num_actions
        self.episode_limit = episode_limit
        self.win_hits = win_hits
        self.state_size = 3 * K
        self.obs_size = 2 * K  # the target and the agent's own mask
        index = [np.r_[np.arange(K), K + a * K + np.arange(K)] for a in range(2)]
        self.obs_index = np.stack(index).astype(np.int32)

    def obs_from_state(self, s):
        return s[..., self.obs_index]

    def global_from_state(self, s):
        return s

    def _draw(self, key):
        k_target, k_mask = jax.random.split(key)
        target = jax.random.randint(k_target, (), 0, self.num_actions)
        avail = jax.random.bernoulli(k_mask, 0.5, (2, self.num_actions))
        avail = avail.at[:, target].set(True)
        onehot = jax.nn.one_hot(target, self.num_actions)
        return jnp.concatenate([onehot, avail.reshape(-1).astype(jnp.float32)]), avail

    def reset(self, key, forward=True):
        key, k = jax.random.split(key)
        s, avail = self._draw(k)
        false = jnp.bool_(False)
        return DuelState(
            s, avail, jnp.float32(0), false, false, false, jnp.int32(0), jnp.int32(0), key
        )

    def step(self, state, actions):
        target = jnp.argmax(state.obs_state[: self.num_actions])
        hit = jnp.all(actions == target)
        hits = state.hits + hit.astype(jnp.int32)
        step = state.step + 1
        won = hits >= self.win_hits
        key, k = jax.random.split(state.key)
        s, avail = self._draw(k)
        return DuelState(
            obs_state=s,
            avail_actions=avail,
            reward=hit.astype(jnp.float32),
            terminated=won,
            truncated=(step >= self.episode_limit) & ~won,
            won=won,
            hits=hits,
            step=step,
            key=key,
        )
