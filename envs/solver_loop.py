"""MJX's loops as this suite wants them traced: the constraint solver's as a fixed-length
scan (no per-iteration host sync), RK4's stages as a loop (a smaller program).

MJX's Newton/CG solver iterates in a `lax.while_loop` that stops at the
iteration cap or once the cost stops improving. On a GPU, XLA runs a
while loop whose trip count is unknown by copying its predicate to the host
after every trip and waiting for it: one device-to-host sync per solver
iteration, per substep, per env step. At small batch, where a substep is a
few hundred microseconds of small kernels, those syncs are expected to be a
visible share of the step's latency (not yet measured; docs/benchmarks.md).

Under `vmap` (every batched env here) MJX's loop already runs until the
slowest env of the batch stops and keeps each env's state where its own
condition said stop, by a select. `bounded_solver_loop` traces the same
condition and body as a scan of exactly `iterations` trips, applying the same
select: the result is the same function of the inputs (up to XLA's
reassociation), and XLA knows the trip count, so no predicate leaves the GPU.
The price: converged envs keep computing (masked) until the cap, which is
cheap at small batch and bounded by the profile's iteration cap.

Only MJX's solver module sees the change, and only while the env's physics
is traced (like envs/contact.py); a jitted function keeps the loop it was
traced with.

RK4 (the Gymnasium hopper's and walker2d's integrator): MJX scans the
integrator's three inner stages with `unroll=3`, so each substep traces four
whole forward passes. `looped_rk4_stages` traces that scan as a loop of three
trips (one forward pass in the loop body): the same results, a smaller
program for these robots, so a shorter compile (docs/benchmarks.md).
"""

import contextlib
import importlib
import warnings
from collections.abc import Iterator

import jax
import jax.numpy as jnp


def _mjx_internal(module: str, entry: str, fallback: str):
    """MJX's private module ``module`` if it still calls this `jax` and has ``entry``.

    Otherwise None, with a warning saying what runs instead (``fallback``): the
    swaps below rely on MJX internals that a new release may move.
    """
    try:
        mod = importlib.import_module(f"mujoco.mjx._src.{module}")
    except ImportError:  # pragma: no cover - depends on the installed MJX
        mod = None
    if mod is not None and (
        getattr(mod, "jax", None) is not jax or not callable(getattr(mod, entry, None))
    ):
        mod = None  # pragma: no cover - depends on the installed MJX
    if mod is None:  # pragma: no cover - depends on the installed MJX
        warnings.warn(
            f"envs: this mujoco-mjx's {module} module has moved; {fallback}", stacklevel=3
        )
    return mod


_solver = _mjx_internal("solver", "solve", "solver_loop='scan' runs MJX's while loop instead")
_forward = _mjx_internal("forward", "rungekutta4", "rk4_stages='loop' leaves RK4 unrolled")

AVAILABLE = _solver is not None
"""Whether the installed MJX can take the scan loop (False: its while loop runs)."""

RK4_LOOP_AVAILABLE = _forward is not None
"""Whether the installed MJX can take RK4's stages as a loop."""


def bounded_while_loop(cond_fun, body_fun, init_val, max_trips: int):
    """`lax.while_loop(cond_fun, body_fun, init_val)` for loops that stop within `max_trips`.

    Each of the `max_trips` trips computes the body and keeps it only where
    the condition holds, so a loop that would stop earlier is left unchanged
    from then on. Correct only when the condition is false after `max_trips`
    trips (MJX's solver: its iteration cap).
    """

    def trip(val, _):
        go = cond_fun(val)
        new = body_fun(val)
        return jax.tree.map(lambda n, o: jnp.where(go, n, o), new, val), None

    return jax.lax.scan(trip, init_val, None, length=max_trips)[0]


class _Delegate:
    """Attribute access falls through to `target` unless overridden here."""

    def __init__(self, target, **overrides):
        self._target = target
        self.__dict__.update(overrides)

    def __getattr__(self, name):
        return getattr(self._target, name)


def _jax_with_bounded_while(max_trips: int) -> _Delegate:
    """A stand-in for the `jax` module whose `lax.while_loop` is bounded."""

    def while_loop(cond_fun, body_fun, init_val):
        return bounded_while_loop(cond_fun, body_fun, init_val, max_trips)

    return _Delegate(jax, lax=_Delegate(jax.lax, while_loop=while_loop))


@contextlib.contextmanager
def bounded_solver_loop(max_trips: int | None) -> Iterator[None]:
    """Within the block, MJX's solver loop traces as a scan of `max_trips` trips.

    max_trips: the model's `opt.iterations` (the solver's own cap); None
    leaves MJX's while loop in place.
    """
    if max_trips is None or _solver is None:
        yield
        return
    if max_trips < 1:
        raise ValueError(f"max_trips must be >= 1, got {max_trips}")
    _solver.jax = _jax_with_bounded_while(max_trips)
    try:
        yield
    finally:
        _solver.jax = jax


def _jax_with_rolled_scan() -> _Delegate:
    """A stand-in for the `jax` module whose `lax.scan` ignores `unroll` (one step a trip).

    MJX's forward module has one scan, RK4's stages; nothing else there sees it.
    """

    def scan(f, init, xs=None, length=None, reverse=False, unroll=1, **kwargs):
        del unroll
        return jax.lax.scan(f, init, xs, length=length, reverse=reverse, **kwargs)

    return _Delegate(jax, lax=_Delegate(jax.lax, scan=scan))


@contextlib.contextmanager
def looped_rk4_stages(active: bool) -> Iterator[None]:
    """Within the block (if ``active``), MJX's RK4 traces its inner stages as a loop."""
    if not active or _forward is None:
        yield
        return
    _forward.jax = _jax_with_rolled_scan()
    try:
        yield
    finally:
        _forward.jax = jax
