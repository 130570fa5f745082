"""The multi-agent discrete MuJoCo env on MJX: pure `reset` / `step`.

Shapes: n agents, J joints per agent (max), K bins per joint, O padded
observation size, S global state size, nu actuators.

Every step yields one vector, the observed state [S] (envs/layout.py): the
observations are gathers of it and the global state is a clip of it, so a
caller may store it alone and rebuild both (`obs_from_state`, `global_from_state`).
"""

import contextlib
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs.contact import c_capsule_frames
from envs.layout import StateLayout
from envs.obs_index import actuator_of, build_obs_index
from envs.physics import PROFILES, apply_profile, load_model, prune_to_foot_contacts
from envs.robots import ROBOTS
from envs.scenarios import Overrides, Scenario
from envs.solver_loop import bounded_solver_loop, looped_rk4_stages
from envs.tasks import PREV_FIELDS, TASKS, TERMINATES

ASSETS = Path(__file__).parent / "assets"


@struct.dataclass
class EnvState:
    """State of one env after a reset or a step.

    obs: float32 [n, O], per-agent observations (zero padded), MaMuJoCo v1's;
        equal to `env.obs_from_state(obs_state)`.
    global_state: float32 [S], the Gymnasium v5 observation; equal to
        `env.global_from_state(obs_state)`.
    obs_state: float32 [S], the observed state: the global state's layout,
        clipped only where the observations clip too (walker2d's qvel is not;
        equal to `global_state` on the other robots). What to store per step.
    avail_actions: float32 [n, K], all ones on these tasks.
    reward: float32 [], shared by all agents, earned by the last step.
    terminated: bool [], the last step ended the episode (unhealthy robot).
    truncated: bool [], the last step reached episode_limit without terminating.
    data: mjx.Data; its ctrl is the control vector applied in the last step.
    step: int32 [], env steps since reset.
    key: PRNG key (used by AutoReset to draw the next reset).
    episode_return: float32 [], sum of rewards of the episode so far.
    episode_length: int32 [], steps of the episode so far.
    final_obs: float32 [n, O], observation reached by the last step. Equal to
        `obs` except after an AutoReset, where `obs` is the fresh episode's.
    final_global_state: float32 [S], likewise for the global state.
    final_obs_state: float32 [S], likewise for the observed state.
    """

    obs: jax.Array
    global_state: jax.Array
    obs_state: jax.Array
    avail_actions: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    data: mjx.Data
    step: jax.Array
    key: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    final_obs: jax.Array
    final_global_state: jax.Array
    final_obs_state: jax.Array


class MultiAgentMujocoEnv:
    """A scenario compiled for MJX. Build with `envs.make`."""

    has_action_masks = False
    reports_wins = False

    def __init__(self, scenario: Scenario, options: Overrides):
        robot = ROBOTS[scenario.robot]
        self.name = scenario.name
        self.robot = robot
        self.physics = PROFILES[options.physics or robot.default_physics]
        self.episode_limit = options.episode_limit
        self.num_actions = options.num_bins
        self.obs_k = options.obs_k

        model = load_model(ASSETS / robot.xml)
        if options.prune_contacts:
            model = prune_to_foot_contacts(model, "floor", robot.feet)
        # The MuJoCo C model that MJX runs (profile applied), for parity checks.
        self.mj_model = apply_profile(model, self.physics)
        self.mjx_model = mjx.put_model(self.mj_model, impl=self.physics.impl)
        self.dt = float(self.mj_model.opt.timestep) * robot.frame_skip

        self._layout = StateLayout.build(robot.state, self.mj_model)
        index = build_obs_index(
            self.mj_model,
            robot.graph,
            self._layout,
            scenario.partition,
            robot.categories,
            options.obs_k,
        )
        self.obs_index = index.index
        self.obs_mask = index.mask
        self.obs_sizes = index.sizes
        self.num_agents = len(scenario.partition)
        self.obs_size = int(index.index.shape[1])
        self.state_size = self._layout.size
        # float32 [S]: the clip the global state adds to the observed state (+inf
        # where they agree); finite only for walker2d's qvel (envs/robots.py).
        self.state_clip = self._layout.state_clip()
        self._build_action_tables(scenario)
        # MJX's Warp backend builds its data from the C model only.
        self._data0 = mjx.make_data(
            self.mj_model if self.physics.impl == "warp" else self.mjx_model,
            impl=self.physics.impl,
        )
        self._task = TASKS[robot.name]
        # An unhealthy robot ends its episode before the limit (all but halfcheetah).
        self.ends_early = TERMINATES[robot.name]
        # Whether a reset must run MJX's forward pass: the state, the observations or
        # the first step's reward read what it computes (a step runs its own first).
        reads = {block.field for block in self._layout.blocks} | PREV_FIELDS[robot.name]
        self.reset_needs_forward = bool(reads - {"qpos", "qvel"})

    def _build_action_tables(self, scenario: Scenario) -> None:
        m = self.mj_model
        joints = max(len(p) for p in scenario.partition)
        self.joints_per_agent = joints
        # int32 [n, J]: actuator driven by each agent's action slot (-1: no joint).
        self.agent_actuators = np.full((self.num_agents, joints), -1, np.int32)
        for i, part in enumerate(scenario.partition):
            for j, label in enumerate(part):
                joint = self.robot.graph.node(label).joint
                self.agent_actuators[i, j] = actuator_of(m, joint)
        used = np.sort(self.agent_actuators[self.agent_actuators >= 0])
        if not np.array_equal(used, np.arange(m.nu)):
            raise ValueError(f"{scenario.name}: every actuator must be driven exactly once")
        # Gather tables (ctrl[u] = f(actions[agent[u], slot[u]])): no scatter in step.
        agent, slot = np.nonzero(self.agent_actuators >= 0)
        order = np.argsort(self.agent_actuators[agent, slot])
        self._ctrl_agent = agent[order].astype(np.int32)
        self._ctrl_slot = slot[order].astype(np.int32)
        # float32 [nu, K]: control of each bin, computed in float64 once so that
        # XLA's rewrites of the arithmetic cannot move the zero bin off zero.
        k = self.num_actions
        a = 2.0 * np.arange(k) / (k - 1) - 1.0
        low, high = m.actuator_ctrlrange[:, :1], m.actuator_ctrlrange[:, 1:]
        self._ctrl_table = ((high + low) / 2 + a * (high - low) / 2).astype(np.float32)

    @property
    def action_shape(self) -> tuple[int, ...]:
        """(n,) when every agent drives one joint, else (n, J)."""
        if self.joints_per_agent == 1:
            return (self.num_agents,)
        return (self.num_agents, self.joints_per_agent)

    def controls(self, actions: jax.Array) -> jax.Array:
        """Bins int32 `action_shape` -> controls float32 [nu], routed by actuator id.

        Bin j means a = 2j/(K-1) - 1 in [-1, 1], mapped linearly onto the
        actuator's ctrlrange; with odd K the middle bin is exactly zero.
        """
        bins = jnp.reshape(actions, (self.num_agents, self.joints_per_agent))
        bins = jnp.clip(bins, 0, self.num_actions - 1)[self._ctrl_agent, self._ctrl_slot]
        return jnp.asarray(self._ctrl_table)[np.arange(self.mj_model.nu), bins]

    @property
    def state_is_selectable(self) -> bool:
        """Whether ``jnp.where(done, a, b)`` leaf by leaf merges two batched EnvStates.

        False on MJX's Warp backend, whose batched data holds contact arrays
        shared by all worlds (MJX's `Data.where` merges those); loops that carry
        the state under a batched predicate then need a fixed trip count.
        """
        return self.physics.impl == "jax"

    def obs_from_state(self, obs_state: jax.Array) -> jax.Array:
        """Per-agent observations [..., n, O] from observed states [..., S] (`obs_state`).

        A gather, so it also maps normalised observed states to normalised
        observations, entry by entry.
        """
        return obs_state[..., self.obs_index] * self.obs_mask

    def global_from_state(self, obs_state: jax.Array) -> jax.Array:
        """Global states [..., S] (Gymnasium v5's) from observed states [..., S].

        `clip(obs_state, -state_clip, state_clip)` in the input's dtype; the input
        itself where nothing is clipped (every robot but walker2d), so those
        programs hold no clip.
        """
        if np.isinf(self.state_clip).all():
            return obs_state
        bound = self.state_clip.astype(obs_state.dtype)
        return jnp.clip(obs_state, -bound, bound)

    def reset(self, key: jax.Array, forward: bool = True) -> EnvState:
        """A new episode from the model's qpos0 with Gymnasium v5 reset noise.

        ``forward=False`` skips MJX's forward pass where nothing before the first
        step reads its results (``reset_needs_forward`` is False: halfcheetah,
        hopper, walker2d). Observations, state and every later step are the same
        (a step computes its own forward pass from qpos, qvel and the controls), but
        ``data``'s derived fields (``xpos``, contacts, ...) stay ``make_data``'s
        until the first step. A compiled program that resets then holds one forward
        pass fewer: collection and the auto-reset wrapper use it.
        """
        key, key_qpos, key_qvel = jax.random.split(key, 3)
        m, scale = self.mj_model, self.robot.reset_noise
        qpos = m.qpos0 + jax.random.uniform(key_qpos, (m.nq,), minval=-scale, maxval=scale)
        if self.robot.qvel_noise == "normal":
            qvel = scale * jax.random.normal(key_qvel, (m.nv,))
        else:
            qvel = jax.random.uniform(key_qvel, (m.nv,), minval=-scale, maxval=scale)
        return self.reset_to(key, qpos, qvel, forward)

    def reset_to(
        self, key: jax.Array, qpos: jax.Array, qvel: jax.Array, forward: bool = True
    ) -> EnvState:
        """A new episode from the given physics state (qpos [nq], qvel [nv]); see `reset`."""
        data = self._data0.replace(
            qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32)
        )
        if forward or self.reset_needs_forward:
            with self._physics_tracing():
                data = self._forward(mjx.forward(self.mjx_model, data))
        return self._initial_state(key, data)

    def from_mujoco(self, key: jax.Array, data: mujoco.MjData) -> EnvState:
        """A new episode from a MuJoCo C MjData of `mj_model` (after mj_forward).

        No MJX forward pass runs: the C-computed quantities are copied, which
        makes this the way to start MJX from exactly the state of a C reference.
        """
        return self._initial_state(key, mjx.put_data(self.mj_model, data, impl=self.physics.impl))

    def from_c_state(self, key: jax.Array, qpos, qvel) -> EnvState:
        """A new episode at MuJoCo C's forward pass of the physics state (qpos, qvel).

        The way to start from exactly the state of a C reference (parity checks):
        contact forces are computed as C computes them for the robots whose
        state includes them.
        """
        data = mujoco.MjData(self.mj_model)
        data.qpos[:], data.qvel[:] = qpos, qvel
        mujoco.mj_forward(self.mj_model, data)
        if self.robot.contact_forces:
            mujoco.mj_rnePostConstraint(self.mj_model, data)
        return self.from_mujoco(key, data)

    def _initial_state(self, key: jax.Array, data: mjx.Data) -> EnvState:
        obs_state = self._layout.observed(data)
        obs, global_state = self.obs_from_state(obs_state), self.global_from_state(obs_state)
        return EnvState(
            obs=obs,
            global_state=global_state,
            obs_state=obs_state,
            avail_actions=jnp.ones((self.num_agents, self.num_actions), jnp.float32),
            reward=jnp.zeros((), jnp.float32),
            terminated=jnp.array(False),
            truncated=jnp.array(False),
            data=data,
            step=jnp.zeros((), jnp.int32),
            key=key,
            episode_return=jnp.zeros((), jnp.float32),
            episode_length=jnp.zeros((), jnp.int32),
            final_obs=obs,
            final_global_state=global_state,
            final_obs_state=obs_state,
        )

    @contextlib.contextmanager
    def _physics_tracing(self):
        # MJX internals swapped in while this env's physics is traced; all are
        # JAX-backend only (envs/contact.py, envs/solver_loop.py).
        jax_impl = self.physics.impl == "jax"
        use_c = self.physics.capsule_frames == "c" and jax_impl
        scan = self.physics.solver_loop == "scan" and jax_impl
        with (
            c_capsule_frames(use_c),
            bounded_solver_loop(int(self.mj_model.opt.iterations) if scan else None),
            looped_rk4_stages(self.physics.rk4_stages == "loop" and jax_impl),
        ):
            yield

    def _forward(self, data: mjx.Data) -> mjx.Data:
        # cfrc_ext is only computed by rne_postconstraint (as in Gymnasium's
        # MujocoEnv, which calls mj_rnePostConstraint after mj_step).
        if self.robot.contact_forces:
            data = mjx.rne_postconstraint(self.mjx_model, data)
        return data

    def step(self, state: EnvState, actions: jax.Array) -> EnvState:
        """One env step: frame_skip MJX substeps under the agents' bins `action_shape`."""
        return self.step_controls(state, self.controls(actions))

    def step_controls(self, state: EnvState, ctrl: jax.Array) -> EnvState:
        """One env step under raw controls float32 [nu] (actuator order)."""
        prev = state.data
        data = prev.replace(ctrl=jnp.asarray(ctrl, jnp.float32))
        with self._physics_tracing():
            data = jax.lax.fori_loop(
                0, self.robot.frame_skip, lambda _, d: mjx.step(self.mjx_model, d), data
            )
        data = self._forward(data)
        reward, terminated = self._task(self.mjx_model, prev, data, self.dt)
        reward = reward.astype(jnp.float32)
        obs_state = self._layout.observed(data)
        obs, global_state = self.obs_from_state(obs_state), self.global_from_state(obs_state)
        step = state.step + 1
        # A step taken from an ended episode starts counting a new one.
        ended = state.terminated | state.truncated
        episode_return = jnp.where(ended, 0.0, state.episode_return) + reward
        episode_length = jnp.where(ended, 0, state.episode_length) + 1
        return state.replace(
            obs=obs,
            global_state=global_state,
            obs_state=obs_state,
            reward=reward,
            terminated=terminated,
            truncated=(step >= self.episode_limit) & ~terminated,
            data=data,
            step=step,
            episode_return=episode_return,
            episode_length=episode_length,
            final_obs=obs,
            final_global_state=global_state,
            final_obs_state=obs_state,
        )

    def state_from_mujoco(self, data: mujoco.MjData) -> np.ndarray:
        """Global state [S] (float64) of a MuJoCo C MjData of the same model."""
        return self._layout.state_np(data)

    def obs_state_from_mujoco(self, data: mujoco.MjData) -> np.ndarray:
        """Observed state [S] (float64) of a MuJoCo C MjData of the same model."""
        return self._layout.observed_np(data)

    def __repr__(self) -> str:
        return (
            f"MultiAgentMujocoEnv({self.name!r}, agents={self.num_agents}, "
            f"K={self.num_actions}, physics={self.physics.name!r})"
        )
