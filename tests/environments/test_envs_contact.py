"""C's plane/capsule contact frames in MJX (envs/contact.py), against MuJoCo C."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import contact

pytestmark = pytest.mark.skipif(not contact.AVAILABLE, reason="MJX internals moved")

# A capsule 20 degrees off vertical, resting on the floor: its axis projects onto
# the floor with length sin(20 deg) = 0.34 < 0.5, where MJX's own frame falls back.
XML = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body pos="0 0 0.25" euler="{rx} {ry} 0">
      <freejoint/>
      <geom type="capsule" size="0.05 0.2"/>
    </body>
  </worldbody>
</mujoco>
"""


def c_and_mjx_frames(rx, ry):
    m = mujoco.MjModel.from_xml_string(XML.format(rx=rx, ry=ry))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    # Lower the capsule until its lower end is 5 mm into the floor.
    axis_z = abs(d.geom_xmat[1][8])
    d.qpos[2] = 0.2 * axis_z + 0.05 - 0.005
    mujoco.mj_forward(m, d)
    c_frames = np.array([d.contact[i].frame.reshape(3, 3) for i in range(d.ncon)])
    mx = mjx.put_model(m)
    dx = mjx.make_data(m).replace(qpos=jnp.asarray(d.qpos, jnp.float32))

    def frames(use_c):
        # The swap acts while tracing: a fresh function, so no cached trace is reused.
        with contact.c_capsule_frames(use_c):
            out = jax.jit(lambda m, d: mjx.forward(m, d))(mx, dx)
        active = np.asarray(out._impl.contact.dist) < 0
        return np.asarray(out._impl.contact.frame)[active]

    return c_frames, frames(True), frames(False)


def test_capsule_frame_by_hand():
    n = jnp.array([0.0, 0.0, 1.0])
    s, co = np.sin(np.radians(20)), np.cos(np.radians(20))
    axis = jnp.array([s * np.cos(0.3), s * np.sin(0.3), co])
    frame = np.asarray(contact.capsule_frame(n, axis))
    t = np.array([np.cos(0.3), np.sin(0.3), 0.0])  # the projected axis, normalised
    np.testing.assert_allclose(frame, [n, t, np.cross(n, t)], atol=1e-6)
    # An axis along the normal has no projection: +y, as MuJoCo C's mju_makeFrame.
    np.testing.assert_allclose(contact.capsule_frame(n, n), [n, [0, 1, 0], [-1, 0, 0]])


@pytest.mark.parametrize(("rx", "ry"), [(0, 20), (14, 14), (60, 30)])
def test_frames_equal_mujoco_c(rx, ry):
    c_frames, ours, _ = c_and_mjx_frames(rx, ry)
    assert len(c_frames) >= 1 and len(ours) == len(c_frames)
    np.testing.assert_allclose(ours, c_frames, atol=1e-5)


def test_mjx_own_frames_differ_for_steep_capsules_and_are_restored():
    c_frames, _, mjx_frames = c_and_mjx_frames(14, 14)
    assert np.abs(mjx_frames - c_frames).max() > 0.1
    # Outside the block MJX's table holds its own function again.
    assert contact._TABLE[contact._KEY] is not contact._plane_capsule


def test_profile_rejects_unknown_frames():
    import envs

    with pytest.raises(ValueError, match=r"capsule_frames.*'z'.*'c'.*'mjx'"):
        envs.PhysicsProfile("x", capsule_frames="z")
