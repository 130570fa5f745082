"""MuJoCo C's tangent frame for plane/capsule contacts, inside MJX.

Both MuJoCo C and MJX align a plane/capsule contact's first tangent with the
capsule axis projected onto the plane. C falls back to a fixed tangent only
when the axis is (numerically) normal to the plane; MJX (mujoco-mjx 3.17, JAX backend)
falls back as soon as the projection is shorter than 0.5, i.e. for every
capsule within 30 degrees of the plane normal. With a pyramidal friction cone
the tangent frame orients the pyramid, so a foot at its friction limit gets a
different force: on the ant (diagonal legs, feet often steep) one env step
from the same state differed from C by up to 1.0 in the state before this
fix, and within 1.5e-3 on 48 sampled states after, barring a contact that
switches on within the step on one side only (docs/envs.md). Planar robots
are unaffected in effect: their capsules lie in one plane, and the two frames differ by a
quarter turn, a symmetry of the four-sided pyramid.

MJX picks collision functions from a table while tracing, so `c_capsule_frames`
swaps our function in only while the env's own physics is traced, and puts
MJX's back afterwards: other MJX code in the process is not changed. The
choice is made at trace time, so a jitted function keeps the frames it was
traced with.
"""

import contextlib
import warnings
from collections.abc import Iterator

import jax
import jax.numpy as jnp

try:  # MJX internals: if they move, the env keeps MJX's own frames.
    from mujoco.mjx._src import collision_driver as _driver
    from mujoco.mjx._src import collision_primitive as _primitive
    from mujoco.mjx._src.types import GeomType as _GeomType

    _KEY = (_GeomType.PLANE, _GeomType.CAPSULE)
    _TABLE = getattr(_driver, "_COLLISION_FUNC", None)
    if not isinstance(_TABLE, dict) or _KEY not in _TABLE:
        _TABLE = None
except ImportError:  # pragma: no cover - depends on the installed MJX
    _TABLE = None
if _TABLE is None:  # pragma: no cover - depends on the installed MJX
    warnings.warn(
        "envs: this mujoco-mjx has no plane/capsule entry in its collision table; "
        "contacts keep MJX's tangent frames (ant parity in contact is then off, docs/envs.md)",
        stacklevel=2,
    )

# Below this length the projected axis has no direction; C's fallback applies.
_DEGENERATE = 1e-6


def capsule_frame(normal: jax.Array, axis: jax.Array) -> jax.Array:
    """Contact frame float [3, 3] (rows: normal, tangent 1, tangent 2), as MuJoCo C.

    normal: float [3], unit plane normal; axis: float [3], unit capsule axis.
    """
    tangent = axis - normal * jnp.dot(normal, axis)
    length = jnp.linalg.norm(tangent)
    # C's mju_makeFrame fallback: +y unless the normal is close to it, then +z.
    fallback = jnp.where(
        jnp.abs(normal[1]) < 0.5, jnp.array([0.0, 1.0, 0.0]), jnp.array([0.0, 0.0, 1.0])
    )
    fallback = fallback - normal * jnp.dot(normal, fallback)
    tangent = jnp.where(length < _DEGENERATE, fallback, tangent)
    tangent = tangent / jnp.linalg.norm(tangent)
    return jnp.stack([normal, tangent, jnp.cross(normal, tangent)])


def _plane_capsule(plane, cap):
    # Same contacts as MJX's plane_capsule (one sphere test per capsule end);
    # only the frame differs.
    normal, axis = plane.mat[:, 2], cap.mat[:, 2]
    frame = capsule_frame(normal, axis)[None]
    segment = axis * cap.size[1]
    contacts = []
    for offset in (segment, -segment):
        dist, pos = _primitive._plane_sphere(normal, plane.pos, cap.pos + offset, cap.size[0])
        contacts.append((dist[None], pos[None], frame))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *contacts)


if _TABLE is not None:
    _plane_capsule = _primitive.collider(ncon=_TABLE[_KEY].ncon)(_plane_capsule)

AVAILABLE = _TABLE is not None
"""Whether the installed MJX can take C's frames (False: MJX's own are used)."""


@contextlib.contextmanager
def c_capsule_frames(enabled: bool = True) -> Iterator[None]:
    """Within the block, MJX traces plane/capsule contacts with C's frames."""
    if not enabled or _TABLE is None:
        yield
        return
    previous = _TABLE[_KEY]
    _TABLE[_KEY] = _plane_capsule
    try:
        yield
    finally:
        _TABLE[_KEY] = previous
