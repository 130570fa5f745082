"""What the trainer reads of an env: the contract every env of the suite keeps.

`MultiAgentEnv` names each member; `check_env` checks an env against it once,
where a program is built, so the code that runs the env reads its members
directly. An env of one's own (a test's toy game, another simulator) is
trained on when it has all of them.

States always carry ``obs_state``, ``avail_actions``, ``reward``, ``terminated``
and ``truncated``, read after every step; where ``reports_wins``, ``won`` too.
An env that can be rendered (the MuJoCo tasks: evaluate's ``--video``) is also a
:class:`RenderableEnv`.

Shapes: n agents, K actions (bins) per joint, O padded observation size, S
state size, J joints per agent. Replay stores the observed state [S] alone; the
agents' observations and the mixer's global state are the env's own maps of it.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class MultiAgentEnv(Protocol):
    """The members of an env that the trainer uses.

    Attributes:
      num_agents: n.
      num_actions: K, actions per joint.
      obs_size: O, per-agent observation size (padded).
      state_size: S, size of the observed and of the global state.
      episode_limit: T, steps before an episode is truncated.
      action_shape: (n,) with one joint per agent, else (n, J).
      agent_actuators: int32 [n, J], each slot's actuator, -1 for padding slots.
      has_action_masks: whether ``avail_actions`` can hold zeros.
      state_is_selectable: whether ``jnp.where(done, a, b)`` merges two batched
        states leaf by leaf (False on MJX's Warp backend).
      ends_early: whether an episode can terminate before ``episode_limit`` (the
        trainer may then compile shorter updates for short batches,
        ``train.length_buckets``).
      reports_wins: whether an episode can be won (SMAX); its states then carry
        ``won`` (bool [], the step that won), and the trainer logs win rates.
    """

    num_agents: int
    num_actions: int
    obs_size: int
    state_size: int
    episode_limit: int
    action_shape: tuple[int, ...]
    agent_actuators: np.ndarray
    has_action_masks: bool
    state_is_selectable: bool
    ends_early: bool
    reports_wins: bool

    def reset(self, key, forward: bool = True) -> Any:
        """A fresh state; ``forward=False`` may skip work nothing reads (collection's)."""

    def step(self, state, actions) -> Any:
        """The next state under int32 ``actions`` of ``action_shape``."""

    def obs_from_state(self, obs_state):
        """Observations [..., n, O] of observed states [..., S]; jittable, and linear
        entry by entry (a gather), so normalised states give normalised observations."""

    def global_from_state(self, obs_state):
        """Global states [..., S] of observed states [..., S]; jittable. Where the two
        are the same it returns its input itself (the learner then normalises once)."""


@runtime_checkable
class RenderableEnv(Protocol):
    """What rendering a policy's episode reads beside :class:`MultiAgentEnv`.

    Attributes:
      mj_model: the MuJoCo model (``mujoco.MjModel``) that the frames are drawn from.
      dt: seconds of simulated time per env step (the video's frame interval).
    """

    mj_model: Any
    dt: float


MEMBERS = (
    *MultiAgentEnv.__annotations__,
    "reset",
    "step",
    "obs_from_state",
    "global_from_state",
)


def check_env(env) -> None:
    """TypeError naming every member of :class:`MultiAgentEnv` that ``env`` lacks."""
    missing = [name for name in MEMBERS if not hasattr(env, name)]
    if missing:
        raise TypeError(
            f"{type(env).__name__} is not an envs.MultiAgentEnv: it has no " + ", ".join(missing)
        )
