"""MJX's Warp backend (`PhysicsProfile(impl="warp")`): runs only where warp-lang is installed.

warp-lang is not a dependency (MJX's `warp` extra); Warp also runs its kernels on
the CPU, so these tests check the backend's wiring and one-step parity here too.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mamujoco_reference import random_states, ref_actions, reference
from test_envs_autoreset import autoreset_real_env

import envs

pytest.importorskip("warp")

B = 2


@pytest.fixture
def warp_env():
    return envs.make("hopper_3x1", physics="warp")


def test_warp_backend_resets_and_steps_under_jit_and_vmap(warp_env):
    env = warp_env
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), B))
    assert not np.allclose(state.global_state[0], state.global_state[1])
    actions = jnp.full((B, *env.action_shape), env.num_actions - 1, jnp.int32)
    out = jax.jit(jax.vmap(env.step))(state, actions)
    assert np.all(np.isfinite(np.asarray(out.global_state)))
    np.testing.assert_array_equal(out.data.ctrl, jax.vmap(env.controls)(actions))
    assert not np.allclose(out.global_state, state.global_state)


def test_warp_backend_one_step_parity_with_mamujoco(warp_env):
    env = warp_env
    ref = reference(env)
    u = ref.single_agent_env.unwrapped
    pairs = random_states(ref, B, seed=2)
    bins = np.random.default_rng(0).integers(0, env.num_actions, (B, *env.action_shape))
    step = jax.jit(env.step)
    for b, (qpos, qvel) in enumerate(pairs):
        # One state at a time: Warp data from `put_data` does not stack like reset's.
        out = step(env.from_c_state(jax.random.key(0), qpos, qvel), jnp.asarray(bins[b], jnp.int32))
        ref.reset(seed=0)
        u.set_state(qpos, qvel)
        _, reward, _, _, _ = ref.step(ref_actions(ref, np.asarray(env.controls(bins[b]))))
        np.testing.assert_allclose(out.global_state, ref.state(), rtol=0, atol=1e-3)
        assert abs(float(out.reward) - reward[ref.possible_agents[0]]) < 1e-3


def test_autoreset_merges_warp_data():
    # A leaf-by-leaf where breaks Warp data (contacts shared by all worlds).
    autoreset_real_env("warp")
