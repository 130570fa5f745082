"""Milliseconds per env step of whole-episode collection (policy + env + records).

    python benchmarks/collect_latency.py --physics fast --batches 8 128 --check-every 1 10 50

Against `env_throughput.py` (env alone) this is the policy's and the episode
records' share of a collection step; `--check-every` compares the end check
every step (a device-to-host sync per step on a GPU) with the chunked default.
Untrained agent, epsilon 0.5; the batch is the number of envs collected at once
(seeds x envs per seed in training).
"""

from __future__ import annotations

import itertools
import json
import sys
import time

import jax
from _args import check_profiles, check_scenarios, positive_int
from profiles import add_extra_profile_arg, register_extra_profiles

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.cli import OneLineParser, run_main, with_scenario_defaults
from mbvd_jax.core.collect import check_interval, collect
from mbvd_jax.core.program import build_learner, init_params


def bench(scenario, physics, batch, check_every, repeats):
    env_fields = {"name": scenario, **({"physics": physics} if physics else {})}
    cfg = C.from_dict(with_scenario_defaults({"algo": "qmix", "env": env_fields}, scenario))
    env = build.make_env(cfg)
    check_every = check_every or check_interval(env.episode_limit)
    # The trainer's own agent network and initialisation (qmix: no world model).
    learner = build_learner(cfg, env)
    agent = learner.agent
    params = init_params(learner, env, jax.random.key(0))["agent"]
    fn = jax.jit(
        lambda k: collect(env, agent, params, None, 0.5, k, batch, check_every=check_every)[1]
    )
    t0 = time.perf_counter()
    jax.block_until_ready(fn(jax.random.key(0)))
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        stats = jax.block_until_ready(fn(jax.random.key(r + 1)))
        times.append(time.perf_counter() - t0)
    steps = int(stats.length.max())
    best = min(times)
    return {
        "scenario": scenario,
        "profile": env.physics.name,
        "batch": batch,
        "check_every": check_every,
        "ms_per_step": 1e3 * best / steps,
        "env_steps_per_s": batch * steps / best,
        "episode_steps": steps,
        "compile_s": compile_s,
    }


def main(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="halfcheetah_6x1")
    p.add_argument("--physics", nargs="+", default=[None])
    p.add_argument("--batches", nargs="+", type=positive_int, default=[8])
    p.add_argument(
        "--check-every",
        nargs="+",
        type=positive_int,
        default=[None],
        help="steps between end checks (default: the trainer's, collect.check_interval)",
    )
    p.add_argument("--repeats", type=positive_int, default=2)
    p.add_argument("--json")
    add_extra_profile_arg(p)
    args = p.parse_args(argv)
    register_extra_profiles(args.extra_profile)
    check_scenarios(p, "--scenario", [args.scenario])
    check_profiles(p, "--physics", args.physics)
    header = {"device": jax.devices()[0].device_kind, "jax": jax.__version__}
    print(json.dumps(header), flush=True)
    rows = []
    for physics, batch, every in itertools.product(args.physics, args.batches, args.check_every):
        rows.append(bench(args.scenario, physics, batch, every, args.repeats))
        print(json.dumps(rows[-1]), flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"header": header, "rows": rows}, f, indent=1)
    print("\n| profile | batch | check every | ms/step | env steps/s | compile s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['profile']} | {r['batch']} | {r['check_every']} | {r['ms_per_step']:.2f} | "
            f"{r['env_steps_per_s']:,.0f} | {r['compile_s']:.0f} |"
        )


if __name__ == "__main__":
    sys.exit(run_main(main))
