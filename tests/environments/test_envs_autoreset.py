"""AutoReset semantics on a stub env (pure JAX, compiles in milliseconds)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.env import EnvState


class CountingEnv:
    """One agent; obs = [episode id, step]; episodes end after 3 steps (truncated).

    The observed state is the observation + 10, so that a mix-up of the state
    fields would show.
    """

    num_agents, num_actions, episode_limit = 1, 2, 3

    def reset(self, key, forward=True):  # no physics: nothing to skip
        key, sub = jax.random.split(key)
        episode = jax.random.uniform(sub)  # a fresh draw per reset
        obs = jnp.array([[episode, 0.0]])
        zero = jnp.zeros((), jnp.int32)
        return EnvState(
            obs=obs,
            global_state=obs[0],
            obs_state=obs[0] + 10.0,
            avail_actions=jnp.ones((1, 2)),
            reward=jnp.zeros(()),
            terminated=jnp.array(False),
            truncated=jnp.array(False),
            data=obs[0],
            step=zero,
            key=key,
            episode_return=jnp.zeros(()),
            episode_length=zero,
            final_obs=obs,
            final_global_state=obs[0],
            final_obs_state=obs[0] + 10.0,
        )

    def step(self, state, actions):
        step = state.step + 1
        obs = state.obs.at[0, 1].set(step)
        ended = state.terminated | state.truncated
        return state.replace(
            obs=obs,
            global_state=obs[0],
            obs_state=obs[0] + 10.0,
            reward=jnp.ones(()),
            truncated=step >= self.episode_limit,
            step=step,
            episode_return=jnp.where(ended, 0.0, state.episode_return) + 1.0,
            episode_length=jnp.where(ended, 0, state.episode_length) + 1,
            final_obs=obs,
            final_global_state=obs[0],
            final_obs_state=obs[0] + 10.0,
        )


def test_autoreset_keeps_final_obs_and_starts_a_new_episode():
    env = envs.AutoReset(CountingEnv())
    assert env.num_agents == 1  # attributes pass through
    step = jax.jit(env.step)
    state = env.reset(jax.random.key(0))
    first_episode = float(state.obs[0, 0])
    for _ in range(2):
        state = step(state, jnp.zeros(1, jnp.int32))
        assert not state.truncated
    state = step(state, jnp.zeros(1, jnp.int32))
    assert state.truncated and not state.terminated
    np.testing.assert_allclose(state.final_obs, [[first_episode, 3.0]])
    np.testing.assert_allclose(state.final_global_state, [first_episode, 3.0])
    np.testing.assert_allclose(state.final_obs_state, [first_episode + 10.0, 13.0])
    # obs is the new episode's first observation, from a new random reset.
    assert float(state.obs[0, 1]) == 0.0 and int(state.step) == 0
    np.testing.assert_allclose(state.obs_state, state.obs[0] + 10.0)
    assert float(state.obs[0, 0]) != first_episode
    assert float(state.episode_return) == 3.0 and int(state.episode_length) == 3
    state = step(state, jnp.zeros(1, jnp.int32))
    assert float(state.episode_return) == 1.0 and int(state.episode_length) == 1
    np.testing.assert_array_equal(state.final_obs, state.obs)


def test_autoreset_under_vmap_resets_only_ended_envs():
    env = envs.AutoReset(CountingEnv())
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 2))
    # Put the second env one step from its end.
    states = states.replace(step=jnp.array([0, 2]), episode_length=jnp.array([0, 2]))
    out = jax.jit(jax.vmap(env.step))(states, jnp.zeros((2, 1), jnp.int32))
    np.testing.assert_array_equal(out.truncated, [False, True])
    np.testing.assert_array_equal(out.step, [1, 0])
    np.testing.assert_array_equal(out.final_obs[:, 0, 1], [1.0, 3.0])


def autoreset_real_env(physics):
    """Two hopper envs, the second one step from its limit: only it starts anew."""
    env = envs.AutoReset(envs.make("hopper_3x1", episode_limit=3, physics=physics))
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 2))
    states = states.replace(step=jnp.array([0, 2], jnp.int32))
    out = jax.jit(jax.vmap(env.step))(states, jnp.full((2, env.num_agents), 15, jnp.int32))
    np.testing.assert_array_equal(out.truncated, [False, True])
    np.testing.assert_array_equal(out.step, [1, 0])
    # The ended env holds a fresh reset's physics (its state is not the final
    # one it reached); the other one moved on from where it was.
    assert not np.allclose(out.final_global_state[1], out.global_state[1])
    np.testing.assert_array_equal(out.final_global_state[0], out.global_state[0])
    np.testing.assert_array_equal(out.final_obs_state, out.final_global_state)  # hopper
    assert not np.allclose(out.data.qpos[0], states.data.qpos[0])
    assert np.isfinite(np.asarray(out.data.qvel)).all()


@pytest.mark.slow  # two MJX compilations (~80 s on 2 cores); Warp: test_envs_warp.py
def test_autoreset_of_a_real_env_merges_mjx_data():
    autoreset_real_env("fast")
