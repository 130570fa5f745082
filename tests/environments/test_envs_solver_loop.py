"""MJX's solver loop as a fixed-length scan (envs/solver_loop.py): same results, no while."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import solver_loop

pytestmark = pytest.mark.skipif(not solver_loop.AVAILABLE, reason="MJX internals moved")

# A capsule lying in the floor and one across it, pressed into it: several contacts,
# so Newton needs more than one iteration, and envs converge after different counts.
XML = """
<mujoco>
  <option iterations="6" ls_iterations="6"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body pos="0 0 0.04" euler="0 90 0"><freejoint/><geom type="capsule" size="0.05 0.2"/></body>
    <body pos="0.05 0 0.12" euler="90 0 0"><freejoint/><geom type="capsule" size="0.05 0.2"/></body>
  </worldbody>
</mujoco>
"""


def test_bounded_while_loop_by_hand():
    def cond(x):
        return x < 5

    def body(x):
        return x + 2

    # 0 -> 2 -> 4 -> 6 stops after 3 trips; the remaining 7 leave it at 6.
    assert int(solver_loop.bounded_while_loop(cond, body, jnp.int32(0), 10)) == 6
    # Batched: each element stops at its own trip, as vmap of lax.while_loop does.
    starts = jnp.array([0, 3, 4, 7], jnp.int32)
    expected = [6, 5, 6, 7]
    bounded = jax.vmap(lambda x: solver_loop.bounded_while_loop(cond, body, x, 10))(starts)
    reference = jax.vmap(lambda x: jax.lax.while_loop(cond, body, x))(starts)
    assert bounded.tolist() == expected == reference.tolist()


def _batched_step(mx, dx, loop):
    def step(d):
        return mjx.step(mx, d)

    with solver_loop.bounded_solver_loop(6 if loop == "scan" else None):
        # The swap acts while tracing, so each variant gets a fresh trace.
        jaxpr = str(jax.make_jaxpr(jax.vmap(step))(dx))
        out = jax.jit(jax.vmap(step))(dx)
    return out, jaxpr


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
def test_scan_loop_matches_mjx_while_loop_in_contact():
    m = mujoco.MjModel.from_xml_string(XML)
    mx = mjx.put_model(m)
    d0 = mjx.make_data(m)
    # Four envs: the same bodies with different downward speeds (different contact forces).
    vz = jnp.array([0.0, -0.5, -1.0, -2.0])
    qvel = jnp.zeros((4, m.nv)).at[:, 2].set(vz).at[:, 8].set(vz)
    dx = jax.vmap(lambda v: d0.replace(qvel=v))(qvel)
    dx = jax.vmap(lambda d: mjx.forward(mx, d))(dx)
    assert int(np.min(np.sum(np.asarray(dx._impl.contact.dist) < 0, axis=1))) >= 3
    ref, ref_jaxpr = _batched_step(mx, dx, "while")
    out, jaxpr = _batched_step(mx, dx, "scan")
    assert "while[" in ref_jaxpr and "while[" not in jaxpr
    for name in ("qpos", "qvel", "qacc"):
        np.testing.assert_allclose(getattr(out, name), getattr(ref, name), rtol=0, atol=1e-6)
    assert float(jnp.abs(ref.qacc).max()) > 1.0  # the contacts do act
    assert solver_loop._solver.jax is jax  # MJX's module is left as it was


def test_solver_module_restored_after_an_error():
    with pytest.raises(RuntimeError), solver_loop.bounded_solver_loop(4):
        assert solver_loop._solver.jax is not jax
        raise RuntimeError
    assert solver_loop._solver.jax is jax
    with pytest.raises(ValueError, match="max_trips"), solver_loop.bounded_solver_loop(0):
        pass


def test_env_profile_selects_the_loop():
    # Wiring only (no compile): the profile's loop is what the env's step traces.
    # The two loops' results are compared above, on MJX itself.
    jaxprs = {}
    for physics in ("fast", "fast_scan"):
        env = envs.make("halfcheetah_6x1", physics=physics)
        s = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), 2))
        a = jnp.zeros((2, env.num_agents), jnp.int32)
        jaxprs[physics] = str(jax.make_jaxpr(jax.vmap(env.step))(s, a))
    assert "while[" in jaxprs["fast"] and "while[" not in jaxprs["fast_scan"]
    assert solver_loop._solver.jax is jax


def test_profile_rejects_unknown_loop():
    with pytest.raises(ValueError, match="solver_loop 'for'"):
        envs.PhysicsProfile("bad", solver_loop="for")


# A double pendulum under gravity, integrated with RK4: no contacts, small, so the
# two stage variants compile in seconds; its joints swing far in a few steps.
RK4_XML = """
<mujoco>
  <option integrator="RK4" timestep="0.01"/>
  <worldbody>
    <body><joint name="a" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03"/>
      <body pos="0.3 0 0"><joint name="b" type="hinge" axis="0 1 0" damping="0.1"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03"/></body>
    </body>
  </worldbody>
  <actuator><motor joint="a"/><motor joint="b"/></actuator>
</mujoco>
"""


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
@pytest.mark.skipif(not solver_loop.RK4_LOOP_AVAILABLE, reason="MJX internals moved")
def test_rk4_stages_as_a_loop_match_mjx_unrolled_stages():
    # 20 steps of 2 envs under varied controls, MJX's unrolled stages against the loop.
    m = mujoco.MjModel.from_xml_string(RK4_XML)
    mx = mjx.put_model(m)
    d0 = mjx.make_data(m)
    ctrl = jax.random.uniform(jax.random.PRNGKey(4), (20, 2, m.nu), minval=-1.0, maxval=1.0)
    d0 = jax.vmap(lambda q: d0.replace(qpos=q))(jnp.array([[0.3, -0.2], [1.0, 0.5]]))

    def make_rollout():
        def body(d, u):
            return jax.vmap(lambda di, ui: mjx.step(mx, di.replace(ctrl=ui)))(d, u), None

        return lambda d: jax.lax.scan(body, d, ctrl)[0]

    results, texts = {}, {}
    for loop in (False, True):
        with solver_loop.looped_rk4_stages(loop):
            # The swap acts while tracing: each variant gets a fresh function, so jit's
            # trace cache cannot hand one variant the other's trace.
            compiled = jax.jit(make_rollout()).lower(d0).compile()
            texts[loop] = compiled.as_text()
            results[loop] = compiled(d0)
    # Unrolled, XLA's program holds three more copies of a forward pass.
    assert len(texts[True]) < 0.7 * len(texts[False])
    ref, out = results[False], results[True]
    assert float(jnp.abs(ref.qpos - d0.qpos).max()) > 0.1  # the pendulums swung
    for name in ("qpos", "qvel"):
        np.testing.assert_allclose(getattr(out, name), getattr(ref, name), rtol=0, atol=1e-5)
    assert solver_loop._forward.jax is jax  # MJX's module is left as it was


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
@pytest.mark.skipif(not solver_loop.RK4_LOOP_AVAILABLE, reason="MJX internals moved")
def test_env_profile_selects_the_rk4_loop():
    # Wiring only (a trace, no compile): the hopper's step on fast_rk4loop has no
    # unrolled RK4 stage scan; on fast it does.
    jaxprs = {}
    for physics in ("fast", "fast_rk4loop"):
        env = envs.make("hopper_3x1", physics=physics)
        assert env.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
        s = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), 2))
        a = jnp.zeros((2, env.num_agents), jnp.int32)
        jaxprs[physics] = str(jax.make_jaxpr(jax.vmap(env.step))(s, a))
    assert "unroll=3" in jaxprs["fast"] and "unroll=3" not in jaxprs["fast_rk4loop"]
    assert solver_loop._forward.jax is jax


def test_profile_rejects_unknown_rk4_stages():
    with pytest.raises(ValueError, match=r"rk4_stages.*'rolled'.*'unrolled'.*'loop'"):
        envs.PhysicsProfile("bad", rk4_stages="rolled")
