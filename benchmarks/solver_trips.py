"""Trips of MJX's constraint solver and line search per step, and whether lower caps change it.

    python benchmarks/solver_trips.py --scenario humanoid_17x1 --batch 16 --steps 60 \
        --compare faithful_ls8 fast

Under uniformly random bins (the trainer's first episodes, epsilon 1), ``--batch``
envs step ``--steps`` times from resets, each ended episode starting again. On the
reference profile (``--reference``, default: the scenario's own) every solve's
iterations and every line search's iterations are recorded per env, and the trips
a batched solve takes (its slowest env's). A substep solves once per integrator
stage: four times under RK4 (the Gymnasium hopper, walker2d and humanoid). From
each visited state, each ``--compare`` profile takes the same step; the JSON gives
how often its observed state differs from the reference's at all, and by more
than 1e-3, and how often the reference's counts passed its caps.

On a GPU a batched solver trip and each of its line-search trips are a chain of
small kernels: the line search runs a fixed ``ls_iterations`` trips (MJX scans it,
masking converged envs), the solver's while loop until its slowest env converges.
So lower caps under which no measured step changes cut work without changing the
physics on those steps (the line search's 8 trips: docs/envs.md).

The counts are read with callbacks on MJX's private solver module
(``mujoco.mjx._src.solver``), only here; the script stops with a one-line error
where this MJX has moved it.
"""

from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
from _args import check_profiles, check_scenarios, device_header, positive_int
from profiles import add_extra_profile_arg, register_extra_profiles

import envs
from envs import solver_loop
from mbvd_jax.cli import OneLineParser, UsageError, run_main


class TripCounter:
    """Records the solver's and the line search's final iteration counts per env.

    Within the block, MJX's solver module sees a `jax` whose `lax.while_loop` (the
    solver's loop) and its own `_while_loop_scan` (the line search's) report their
    counts after each call through `jax.debug.callback`; only counts made while
    ``self.active`` is set are kept, so compiles and resets are left out. Under a
    vmap the solver's loop runs every env's body until the slowest env converges,
    masking the others; a line search is kept only where its env's solve was still
    going (its result is discarded elsewhere).
    """

    def __init__(self):
        self.solver: list[int] = []
        self.line_search: list[int] = []
        self.active = False
        self._going = None  # the traced "this env's solve goes on" of the body being traced

    def __enter__(self):
        mod = solver_loop._solver
        if mod is None or not callable(getattr(mod, "_while_loop_scan", None)):
            raise UsageError("this mujoco-mjx's solver module has moved; trips cannot be counted")
        self._mod, self._scan = mod, mod._while_loop_scan

        def keep_solver(n):
            if self.active:
                self.solver.append(int(n))

        def keep_line_search(n, going):
            if self.active and going:
                self.line_search.append(int(n))

        def while_loop(cond, body, init):
            def counted_body(ctx):
                self._going = cond(ctx)
                try:
                    return body(ctx)
                finally:
                    self._going = None

            out = jax.lax.while_loop(cond, counted_body, init)
            jax.debug.callback(keep_solver, out.solver_niter)
            return out

        def line_search(cond, body, init, max_iter):
            out = self._scan(cond, body, init, max_iter)
            going = jnp.bool_(True) if self._going is None else self._going
            jax.debug.callback(keep_line_search, out.ls_iter, going)
            return out

        delegate = solver_loop._Delegate
        mod.jax = delegate(jax, lax=delegate(jax.lax, while_loop=while_loop))
        mod._while_loop_scan = line_search
        return self

    def __exit__(self, *exc):
        self._mod.jax, self._mod._while_loop_scan = jax, self._scan


def percentiles(x: np.ndarray) -> dict:
    q = np.percentile(x, [50, 90, 99, 100])
    return {"mean": float(x.mean()), "p50": q[0], "p90": q[1], "p99": q[2], "max": q[3]}


def run(scenario: str, reference: str | None, compare: list[str], batch: int, steps: int, seed):
    ref = envs.make(scenario, **({"physics": reference} if reference else {}))
    others = {name: envs.make(scenario, physics=name) for name in compare}
    reset = jax.jit(jax.vmap(ref.reset))  # traced here, outside the counter: no callbacks
    key = jax.random.key(seed)
    key, k0 = jax.random.split(key)
    state = reset(jax.random.split(k0, batch))
    counter = TripCounter()
    with counter:
        # Traced inside the block: the callbacks are part of the compiled step.
        step_ref = jax.jit(jax.vmap(ref.step))
        jax.block_until_ready(step_ref(state, jnp.zeros((batch, *ref.action_shape), jnp.int32)))
    step_other = {k: jax.jit(jax.vmap(e.step)) for k, e in others.items()}
    diffs = {k: [] for k in others}
    lengths = []
    for _ in range(steps):
        key, ka, kr = jax.random.split(key, 3)
        acts = jax.random.randint(ka, (batch, *ref.action_shape), 0, ref.num_actions)
        counter.active = True
        nxt = jax.block_until_ready(step_ref(state, acts))
        counter.active = False
        x = np.asarray(nxt.obs_state)
        for k, f in step_other.items():
            diffs[k].append(np.abs(np.asarray(f(state, acts).obs_state) - x).max(-1))
        # Ended envs start again here, outside the counted step: envs.AutoReset would
        # reset inside it, and its resets' solves would be counted with the steps'.
        ended = np.asarray(nxt.terminated | nxt.truncated)
        if ended.any():
            lengths += np.asarray(nxt.episode_length)[ended].tolist()
            fresh = reset(jax.random.split(kr, batch))
            mask = jnp.asarray(ended)
            nxt = jax.tree.map(
                lambda a, b, m=mask: jnp.where(m.reshape((batch,) + (1,) * (a.ndim - 1)), b, a),
                nxt,
                fresh,
            )
        state = nxt
    # A vmapped callback runs once per env, in env order, after each batched loop:
    # rows are solves, columns envs.
    solver = np.asarray(counter.solver).reshape(-1, batch)
    line = np.asarray(counter.line_search)
    opt = ref.mj_model.opt
    out = {
        "scenario": scenario,
        "reference": ref.physics.name,
        "iterations": int(opt.iterations),
        "ls_iterations": int(opt.ls_iterations),
        "batch": batch,
        "steps": steps,
        "solves_per_env": int(solver.shape[0]),
        "episodes_ended": len(lengths),
        "mean_episode_length": float(np.mean(lengths)) if lengths else None,
        "solver_iterations": percentiles(solver),
        "solver_at_cap": float((solver >= opt.iterations).mean()),
        "solver_trips_per_solve": percentiles(solver.max(1)),
        "line_search_iterations": percentiles(line),
        "line_search_at_cap": float((line >= opt.ls_iterations).mean()),
        "line_searches": int(line.size),
        "compare": {},
    }
    for k, d in diffs.items():
        d = np.concatenate(d)
        e = others[k].mj_model.opt
        out["compare"][k] = {
            "iterations": int(e.iterations),
            "ls_iterations": int(e.ls_iterations),
            "steps_differing": float((d > 0).mean()),
            "steps_over_1e-3": float((d > 1e-3).mean()),
            "max_abs_diff": float(d.max()),
            "solver_over_its_cap": float((solver > e.iterations).mean()),
            "line_search_over_its_cap": float((line > e.ls_iterations).mean()),
        }
    return out


def main(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="humanoid_17x1")
    p.add_argument("--reference", default=None, help="profile counted (default: the scenario's)")
    p.add_argument("--compare", nargs="*", default=["faithful_ls8", "fast"])
    p.add_argument("--batch", type=positive_int, default=16)
    p.add_argument("--steps", type=positive_int, default=60)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    add_extra_profile_arg(p)
    args = p.parse_args(argv)
    register_extra_profiles(args.extra_profile)
    check_scenarios(p, "--scenario", [args.scenario])
    check_profiles(p, "--reference", [args.reference])
    check_profiles(p, "--compare", args.compare)
    result = run(args.scenario, args.reference, args.compare, args.batch, args.steps, args.seed)
    result = {**device_header(), **result}
    print(json.dumps(result, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    sys.exit(run_main(main))
