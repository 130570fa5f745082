"""JaxMARL's SMAX (SMAC-like StarCraft micromanagement, pure JAX) as an `envs` env.

Build with ``envs.make("smax_3m")``; needs the ``smax`` extra (jaxmarl), which
is imported here only when an env is built, so ``import envs`` stays light.

Shapes: n allied agents, m enemies, K = m + 5 actions per agent, O SMAX's
per-agent observation size, W its world-state size, S = n * O + W.

What is wrapped is the setup JaxMARL's own QMIX / VDN baselines train on:
``HeuristicEnemySMAX(scenario=map_name_to_scenario(map), see_enemy_actions=True,
walls_cause_death=True, attack_mode="closest")`` (their ``config/env/smax.yaml``),
with every other argument at SMAX's default (``max_steps=100``, overridable as
``episode_limit``; a 32 x 32 map, 8 world steps of 1/16 s per env step,
``won_battle_bonus=1.0``, ``use_self_play_reward=False``, ``enemy_shoots=True``,
``observation_type="unit_list"``, ``action_type="discrete"``). See docs/envs.md.
"""

from __future__ import annotations

import importlib
import io
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.scenarios import SMAX_INSTALL, SmaxOverrides, SmaxScenario

# HeuristicEnemySMAX's arguments besides the scenario and max_steps: those of
# JaxMARL's QMIX / VDN baselines on SMAX (baselines/QLearning/config/env/smax.yaml).
SMAX_KWARGS = {"see_enemy_actions": True, "walls_cause_death": True, "attack_mode": "closest"}

# What jaxmarl prints to stdout when it is imported (about optional environments).
_IMPORT_NOTES = ("Importing submoduled environments", "Submoduled environments")


def import_smax():
    """``jaxmarl.environments.smax``, imported without touching the caller's stdout.

    jaxmarl's package import prints two notes about optional environments to
    stdout, which stays for results, and its MABrax module sets ``sys.stdout``
    and ``sys.stderr`` to ``sys.__stdout__`` and ``sys.__stderr__`` (undoing any
    redirection). Here the import runs with both pointed at a buffer or the
    caller's stderr, and all four are put back after; what it prints besides
    the notes goes to stderr. ValueError (one line, naming the extra) when jaxmarl
    or one of its dependencies is missing.
    """
    saved = sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__
    out = io.StringIO()
    try:
        sys.stdout = sys.__stdout__ = out
        sys.__stderr__ = sys.stderr
        module = importlib.import_module("jaxmarl.environments.smax")
    except ImportError as err:
        raise ValueError(
            f"SMAX scenarios need JaxMARL ({err}): {SMAX_INSTALL} (this package's 'smax' extra)"
        ) from None
    finally:
        sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__ = saved
    other = [ln for ln in out.getvalue().splitlines() if not ln.startswith(_IMPORT_NOTES)]
    if other:
        print("\n".join(other), file=sys.stderr)
    return module


@struct.dataclass
class SmaxState:
    """State of one SMAX env after a reset or a step.

    env_state: the wrapped HeuristicEnemySMAX's state (SMAX's game state and the
        enemies' heuristic-policy state).
    key: PRNG key drawn at the reset; step t runs SMAX's step under
        ``fold_in(key, t)`` (SMAX's step is stochastic: weapon cooldowns, the
        heuristic's random choices), so the key itself stays as it is.
    obs_state: float32 [S], the observed state: every agent's observation [n, O]
        flattened, then SMAX's world state [W]. What to store per step.
    avail_actions: bool [n, K], SMAX's action masks (stop is always available).
    reward: float32 [], the allies' team reward earned by the last step (SMAX
        gives every ally the same reward).
    terminated: bool [], a team is eliminated (either or both).
    truncated: bool [], the step count reached episode_limit and no team is eliminated
        (SMAX's own time limit ends an episode one step later: see `SmaxEnv.step`).
    won: bool [], every enemy is dead and an ally alive (the condition of SMAX's
        win bonus); with ``terminated``, on the step that ends the episode.
    episode_return: float32 [], sum of rewards of the episode so far.
    episode_length: int32 [], steps of the episode so far.
    step: int32 [], env steps since reset (SMAX's counter).
    """

    env_state: object
    key: jax.Array
    obs_state: jax.Array
    avail_actions: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    won: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    step: jax.Array


class SmaxEnv:
    """A SMAX map against SMAX's heuristic enemies, with the ``envs`` contract.

    Agents are the allied units, an array axis (JaxMARL's per-agent dicts stay
    inside ``reset`` and ``step``). ``obs_state`` is every agent's observation
    (flattened, agent by agent) followed by SMAX's world state, so that
    ``obs_from_state`` gathers agent i's observation from entries
    ``i * O .. i * O + O - 1``, and ``global_from_state`` is the whole observed
    state: the mixer sees every agent's observation plus the world state.

    After an episode ends (``terminated | truncated``) call ``reset``; stepping on
    continues the wrapped game without a reset: the values stay finite, the
    flags stay set, and ``reward`` can keep paying SMAX's win bonus.
    """

    reports_wins = True
    has_action_masks = True
    ends_early = True  # a team's elimination ends the episode
    state_is_selectable = True

    def __init__(self, scenario: SmaxScenario, options: SmaxOverrides):
        smax = import_smax()
        self.name = scenario.name
        self.map_name = scenario.map_name
        self.episode_limit = options.episode_limit
        # The exact constructor arguments of the wrapped env.
        self.smax_kwargs = {
            "scenario": smax.map_name_to_scenario(scenario.map_name),
            "max_steps": options.episode_limit,
            **SMAX_KWARGS,
        }
        self.smax = smax.HeuristicEnemySMAX(**self.smax_kwargs)
        self.agents = tuple(self.smax.agents)  # JaxMARL's names of the agents' dict keys
        self.num_agents = len(self.agents)
        self.num_enemies = int(self.smax.num_enemies)
        self.num_actions = int(self.smax.num_ally_actions)
        self.obs_size = int(self.smax.obs_size)
        self.world_state_size = int(self.smax.state_size)
        n, o = self.num_agents, self.obs_size
        self.state_size = n * o + self.world_state_size
        self.action_shape = (n,)
        self.agent_actuators = np.arange(n, dtype=np.int32)[:, None]
        self.obs_index = (np.arange(n)[:, None] * o + np.arange(o)[None, :]).astype(np.int32)
        self.obs_mask = np.ones((n, o), np.float32)
        self.state_clip = np.full(self.state_size, np.inf, np.float32)

    def obs_from_state(self, obs_state: jax.Array) -> jax.Array:
        """Per-agent observations [..., n, O] from observed states [..., S] (a gather)."""
        return obs_state[..., self.obs_index] * self.obs_mask

    def global_from_state(self, obs_state: jax.Array) -> jax.Array:
        """Global states [..., S]: the observed state itself (observations + world state)."""
        return obs_state

    def world_state(self, obs_state: jax.Array) -> jax.Array:
        """SMAX's world state [..., W] within observed states [..., S]."""
        return obs_state[..., self.num_agents * self.obs_size :]

    def _observed(self, obs: dict) -> jax.Array:
        per_agent = jnp.stack([obs[a] for a in self.agents])
        return jnp.concatenate([per_agent.reshape(-1), obs["world_state"]]).astype(jnp.float32)

    def _avail(self, env_state) -> jax.Array:
        masks = self.smax.get_avail_actions(env_state)
        return jnp.stack([masks[a] for a in self.agents]) > 0

    def reset(self, key: jax.Array, forward: bool = True) -> SmaxState:
        """A new episode (SMAX's random start positions). ``forward`` is ignored."""
        key, reset_key = jax.random.split(key)
        obs, env_state = self.smax.reset(reset_key)
        zero = jnp.zeros((), jnp.float32)
        false = jnp.zeros((), jnp.bool_)
        return SmaxState(
            env_state=env_state,
            key=key,
            obs_state=self._observed(obs),
            avail_actions=self._avail(env_state),
            reward=zero,
            terminated=false,
            truncated=false,
            won=false,
            episode_return=zero,
            episode_length=jnp.zeros((), jnp.int32),
            step=jnp.zeros((), jnp.int32),
        )

    def step(self, state: SmaxState, actions: jax.Array) -> SmaxState:
        """One env step under int32 ``actions`` [n] (SMAX's: 0-3 move, 4 stop, 5 + j attack j)."""
        # The step's randomness: the held key folded with the step count (rather than a
        # split carried from step to step, which makes a small batch's step 1.5x slower
        # on CPU: benchmarks/smax_env.py).
        step_key = jax.random.fold_in(state.key, state.step)
        actions = jnp.clip(jnp.asarray(actions, jnp.int32), 0, self.num_actions - 1)
        obs, env_state, rewards, _, _ = self.smax.step_env(
            step_key, state.env_state, {a: actions[i] for i, a in enumerate(self.agents)}
        )
        alive = env_state.state.unit_alive
        allies_out = ~jnp.any(alive[: self.num_agents])
        enemies_out = ~jnp.any(alive[self.num_agents :])
        terminated = allies_out | enemies_out
        step = env_state.state.step.astype(jnp.int32)
        reward = rewards[self.agents[0]].astype(jnp.float32)
        # A step taken from an ended episode starts counting a new one.
        ended = state.terminated | state.truncated
        return SmaxState(
            env_state=env_state,
            key=state.key,
            obs_state=self._observed(obs),
            avail_actions=self._avail(env_state),
            reward=reward,
            terminated=terminated,
            # SMAX's own done comes a step later (its time test reads the step count
            # before the step's increment): episode_limit steps here, max_steps + 1 there.
            truncated=(step >= self.episode_limit) & ~terminated,
            won=enemies_out & ~allies_out,
            episode_return=jnp.where(ended, 0.0, state.episode_return) + reward,
            episode_length=jnp.where(ended, 0, state.episode_length) + 1,
            step=step,
        )

    def __repr__(self) -> str:
        return (
            f"SmaxEnv({self.name!r}, agents={self.num_agents}, enemies={self.num_enemies}, "
            f"K={self.num_actions}, episode_limit={self.episode_limit})"
        )
