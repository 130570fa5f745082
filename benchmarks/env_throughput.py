"""Env steps/s of the suite against a raw ``mjx.step`` loop of the same model and batch.

    python benchmarks/env_throughput.py --scenarios halfcheetah_6x1 --profiles faithful fast \
        --batches 8 32 128 1024 8192 65536 --json out.json [--mamujoco]

For each (scenario, profile, batch): one jitted ``lax.scan`` of ``steps`` env
steps over a vmapped batch with random actions, timed as the faster of two calls
after the first (compile excluded). "raw" is ``frame_skip`` x ``mjx.step`` on the same MJX
model with random controls and nothing else (no observations, reward or
termination): the floor the suite is measured against. ``--mamujoco`` adds
Gymnasium-Robotics MaMuJoCo (MuJoCo C) in this one process.
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
from _args import check_profiles, check_scenarios, device_header, positive_int, write_json
from _timing import timed
from profiles import add_extra_profile_arg, register_extra_profiles

import envs
from mbvd_jax.cli import OneLineParser, run_main


def suite_loop(env, batch: int, steps: int):
    def run(key):
        keys = jax.random.split(key, batch)
        state = jax.vmap(env.reset)(keys)

        def body(carry, _):
            state, key = carry
            key, k = jax.random.split(key)
            acts = jax.random.randint(k, (batch, *env.action_shape), 0, env.num_actions)
            state = jax.vmap(env.step)(state, acts)
            return (state, key), state.reward.sum()

        (_, _), rewards = jax.lax.scan(body, (state, key), None, length=steps)
        return rewards.sum()

    return jax.jit(run)


def raw_loop(env, batch: int, steps: int):
    from mujoco import mjx  # after envs, which keeps MJX's note on warp-lang off stdout

    model = env.mjx_model
    frame_skip = env.robot.frame_skip
    nu = env.mj_model.nu

    def run(key):
        data = jax.vmap(lambda _: mjx.make_data(model, impl=env.physics.impl))(jnp.arange(batch))

        def body(carry, _):
            data, key = carry
            key, k = jax.random.split(key)
            ctrl = jax.random.uniform(k, (batch, nu), minval=-1.0, maxval=1.0)
            data = data.replace(ctrl=ctrl)
            data = jax.lax.fori_loop(
                0, frame_skip, lambda _, d: jax.vmap(lambda x: mjx.step(model, x))(d), data
            )
            return (data, key), data.qpos[:, 0].sum()

        (_, _), out = jax.lax.scan(body, (data, key), None, length=steps)
        return out.sum()

    return jax.jit(run)


def mamujoco_steps_per_s(scenario: str, steps: int = 2000) -> float | None:
    try:
        import numpy as np
        from gymnasium_robotics import mamujoco_v1
    except ImportError:
        return None
    base, conf = {
        "halfcheetah_6x1": ("HalfCheetah", "6x1"),
        "hopper_3x1": ("Hopper", "3x1"),
        "halfcheetah_2x3": ("HalfCheetah", "2x3"),
    }.get(scenario, (None, None))
    if base is None:
        return None
    env = mamujoco_v1.parallel_env(base, conf, agent_obsk=1)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        acts = {
            a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.agents
        }
        _, _, term, trunc, _ = env.step(acts)
        if any(term.values()) or any(trunc.values()):
            env.reset()
    return steps / (time.perf_counter() - t0)


def main(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["halfcheetah_6x1"])
    p.add_argument("--profiles", nargs="+", default=["faithful", "fast"])
    p.add_argument("--batches", nargs="+", type=positive_int, default=[8, 32, 128, 1024])
    p.add_argument(
        "--small-steps",
        type=positive_int,
        default=1000,
        help="scan length for batches <= 256 (latency-bound)",
    )
    p.add_argument("--large-steps", type=positive_int, default=100, help="scan length above 256")
    p.add_argument("--no-raw", action="store_true")
    p.add_argument("--mamujoco", action="store_true")
    p.add_argument("--json", help="write all rows here")
    add_extra_profile_arg(p)
    args = p.parse_args(argv)
    register_extra_profiles(args.extra_profile)
    check_scenarios(p, "--scenarios", args.scenarios)
    check_profiles(p, "--profiles", args.profiles)

    header = device_header()
    print(json.dumps(header))
    rows = []
    for scenario in args.scenarios:
        for profile in args.profiles:
            env = envs.make(scenario, physics=profile)
            for batch in args.batches:
                steps = args.small_steps if batch <= 256 else args.large_steps
                key = jax.random.key(0)
                t_suite, first = timed(suite_loop(env, batch, steps), key, repeats=2, reduce=min)
                row = {
                    "scenario": scenario,
                    "profile": profile,
                    "batch": batch,
                    "suite_sps": batch * steps / t_suite,
                    "suite_ms_per_step": 1e3 * t_suite / steps,
                    "suite_first_call_s": first,
                }
                if not args.no_raw:
                    t_raw, _ = timed(raw_loop(env, batch, steps), key, repeats=2, reduce=min)
                    row.update(
                        raw_sps=batch * steps / t_raw,
                        raw_ms_per_step=1e3 * t_raw / steps,
                        ratio=t_raw / t_suite,
                    )
                rows.append(row)
                print(json.dumps(row), flush=True)
                # Written after every row: a run cut off by a time limit keeps what it measured.
                write_json(args.json, header, rows)
        if args.mamujoco:
            sps = mamujoco_steps_per_s(scenario)
            if sps is not None:
                rows.append(
                    {"scenario": scenario, "profile": "mamujoco-cpu", "batch": 1, "suite_sps": sps}
                )
                print(json.dumps(rows[-1]), flush=True)
    print("\n| scenario | profile | batch | suite steps/s | ms/step | raw steps/s | suite/raw |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        raw = f"{r['raw_sps']:,.0f}" if "raw_sps" in r else "-"
        ratio = f"{r['ratio']:.2f}" if "ratio" in r else "-"
        ms = f"{r['suite_ms_per_step']:.2f}" if "suite_ms_per_step" in r else "-"
        print(
            f"| {r['scenario']} | {r['profile']} | {r['batch']} | {r['suite_sps']:,.0f} | {ms}"
            f" | {raw} | {ratio} |"
        )
    write_json(args.json, header, rows)


if __name__ == "__main__":
    sys.exit(run_main(main))
