"""Physics profiles: solver settings applied to the Gymnasium model before MJX.

`faithful` keeps the model's own solver settings; `fast` cuts solver and
line-search iterations, the lever that sets MJX's per-step latency at small
batch (docs/envs.md has the parity each costs). A profile is data; add one by
adding an entry to `PROFILES`.

Always changed, whatever the profile: MJX has no PGS solver, so a model that
asks for PGS (the humanoid) runs Newton. Plane/capsule contacts take MuJoCo
C's tangent frames unless a profile asks for MJX's (envs/contact.py).
"""

import copy
import warnings
from dataclasses import dataclass
from pathlib import Path

import mujoco


@dataclass(frozen=True)
class PhysicsProfile:
    """Solver overrides; None keeps the model's value.

    iterations: constraint solver iterations (model default 100; humanoid 50).
    ls_iterations: line-search iterations of the Newton/CG solver (default 50).
    tolerance: early-exit tolerance of the solver (default 1e-8).
    impl: MJX's backend: "jax", or "warp" (MuJoCo Warp; needs warp-lang, the
      `warp` extra; docs/envs.md).
    capsule_frames: tangent frames of plane/capsule contacts on the JAX backend:
      "c" (MuJoCo C's, the reference; envs/contact.py) or "mjx" (MJX's own).
    solver_loop: how the JAX backend's solver iterates: "while" (MJX's loop,
      which stops at convergence but syncs the GPU with the host every trip)
      or "scan" (a fixed `iterations` trips, masked after convergence, no
      syncs; same results, envs/solver_loop.py).
    rk4_stages: for models that integrate with RK4 (hopper, walker2d), MJX's
      three inner stages "unrolled" (MJX's way: four forward passes traced per
      substep) or as a "loop" (one traced; same results, a smaller program
      that compiles faster; envs/solver_loop.py). JAX backend only.
    """

    name: str
    iterations: int | None = None
    ls_iterations: int | None = None
    tolerance: float | None = None
    impl: str = "jax"
    capsule_frames: str = "c"
    solver_loop: str = "while"
    rk4_stages: str = "unrolled"

    def __post_init__(self):
        if self.impl not in ("jax", "warp"):
            raise ValueError(f"impl {self.impl!r}: choose 'jax' or 'warp'")
        if self.capsule_frames not in ("c", "mjx"):
            raise ValueError(f"capsule_frames {self.capsule_frames!r}: choose 'c' or 'mjx'")
        if self.solver_loop not in ("while", "scan"):
            raise ValueError(f"solver_loop {self.solver_loop!r}: choose 'while' or 'scan'")
        if self.rk4_stages not in ("unrolled", "loop"):
            raise ValueError(f"rk4_stages {self.rk4_stages!r}: choose 'unrolled' or 'loop'")


PROFILES: dict[str, PhysicsProfile] = {
    p.name: p
    for p in (
        PhysicsProfile("faithful"),
        # Close to Brax / MuJoCo Playground's MJX settings (1-4 iterations,
        # 4-8 line-search steps); 4/8 keeps one-step parity within 1e-3.
        PhysicsProfile("fast", iterations=4, ls_iterations=8),
        # `fast` with the solver's loop as a scan: the same results; on an H200, 9%
        # quicker at batch 128 and 5% slower at batch 8 (docs/benchmarks.md).
        PhysicsProfile("fast_scan", iterations=4, ls_iterations=8, solver_loop="scan"),
        # `fast` with RK4's stages as a loop (hopper, walker2d; the same as `fast`
        # elsewhere): the same results; on the 2-core CPU the hopper's step compiled in
        # 10.9 s instead of 18.4 and stepped in 1.97 ms instead of 2.23; not yet
        # measured on a GPU, where the loop's trips may cost latency.
        PhysicsProfile("fast_rk4loop", iterations=4, ls_iterations=8, rk4_stages="loop"),
        # The model's solver with 8 line-search trips instead of its 50: MJX's line search
        # runs all `ls_iterations` trips under a vmap, masked once converged, and on
        # the humanoid's and the ant's random-policy steps the searches past 8 trips
        # changed nothing: every step bit for bit the model's (docs/envs.md,
        # benchmarks/solver_trips.py). Their solves need up to 7 and 8 iterations, which
        # is where `fast` (4) departs. The humanoid's and the ant's default.
        PhysicsProfile("faithful_ls8", ls_iterations=8),
        # `fast` on MJX's MuJoCo Warp backend (opt-in: needs warp-lang; docs/envs.md).
        PhysicsProfile("warp", iterations=4, ls_iterations=8, impl="warp"),
    )
}


# Gymnasium's half_cheetah.xml sets its mass with `settotalmass`, which this MuJoCo
# still compiles but reports as deprecated through its default warning handler: a
# line on stderr (breaking one-line CLI errors) and a MUJOCO_LOG.TXT in the user's
# working directory. The asset stays Gymnasium's, so that one known note is dropped.
_KNOWN_NOTES = ("compiler attribute 'settotalmass' is deprecated",)


def load_model(path: str | Path) -> mujoco.MjModel:
    """Compile an MJCF file; MuJoCo's warnings become Python warnings, no log file."""

    def on_warning(message: str) -> None:
        if not message.startswith(_KNOWN_NOTES):
            warnings.warn(f"MuJoCo: {message}", stacklevel=2)

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(on_warning)
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    finally:
        mujoco.set_mju_user_warning(previous)


def apply_profile(model: mujoco.MjModel, profile: PhysicsProfile) -> mujoco.MjModel:
    """A copy of `model` with the profile's solver settings (and Newton for PGS)."""
    model = copy.copy(model)
    if model.opt.solver == mujoco.mjtSolver.mjSOL_PGS:
        model.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    if profile.iterations is not None:
        model.opt.iterations = profile.iterations
    if profile.ls_iterations is not None:
        model.opt.ls_iterations = profile.ls_iterations
    if profile.tolerance is not None:
        model.opt.tolerance = profile.tolerance
    return model


def prune_to_foot_contacts(
    model: mujoco.MjModel, floor: str, feet: tuple[str, ...]
) -> mujoco.MjModel:
    """A copy of `model` in which only foot geoms collide, and only with the floor.

    Bit 1 is the floor's type and bit 2 its affinity; feet are the reverse, so
    foot/floor pairs pass MuJoCo's contype/conaffinity filter and foot/foot,
    body/body and body/floor pairs do not.
    """
    model = copy.copy(model)
    model.geom_contype[:] = 0
    model.geom_conaffinity[:] = 0
    floor_id = model.geom(floor).id
    model.geom_contype[floor_id], model.geom_conaffinity[floor_id] = 1, 2
    for name in feet:
        gid = model.geom(name).id
        model.geom_contype[gid], model.geom_conaffinity[gid] = 2, 1
    return model
