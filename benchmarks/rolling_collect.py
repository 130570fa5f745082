"""Collection under train.collect=episodes against rolling: steps of the env batch per
stored env step, and wall time.

    python benchmarks/rolling_collect.py --scenario hopper_3x1 --seeds 5 --envs-per-seed 32 \
        [--epsilon 1.0 0.0] [--iterations 8] [--physics P] [--json OUT]

Per mode, ``--iterations`` iterations of R = seeds runs x E envs (the trainer's
collection, the untrained agent at each epsilon), after one that compiles:

- ``episodes``: E episodes per run from reset until every one has ended
  (``collect.collect_groups``, the end checked every ``check_interval(T)`` steps);
- ``rolling``: envs that keep their episodes across iterations, until each run has
  finished E (``rolling.collect_rolling``, the trainer's carry of pending episodes).

The figures: env steps stored per second, the loop's steps per iteration (each a step
of the whole R x E batch), and the work share, stored env steps over batch steps x R x E
(1 where no env waits). Where an env step's time is mostly latency (a GPU at these
batches) the iteration's time follows the loop's steps; on a CPU it follows the steps
taken, so the CPU's ratio of wall times understates a GPU's.
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from _args import (
    check_epsilons,
    check_profiles,
    check_scenarios,
    device_header,
    positive_int,
    write_json,
)

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.cli import OneLineParser, run_main, with_scenario_defaults
from mbvd_jax.core.collect import PolicyGroup, collect_groups, split_each
from mbvd_jax.core.program import build_learner, init_params
from mbvd_jax.core.rolling import ROLLING_CHECK_EVERY, collect_rolling, rolling_init


def setup(scenario, physics, seeds):
    env_fields = {"name": scenario, **({"physics": physics} if physics else {})}
    cfg = C.from_dict(with_scenario_defaults({"algo": "qmix", "env": env_fields}, scenario))
    env = build.make_env(cfg)
    learner = build_learner(cfg, env)
    params = init_params(learner, env, jax.random.key(0))["agent"]
    params = jax.tree.map(lambda x: jnp.stack([x] * seeds), params)
    return env, learner.agent, params


def run_mode(mode, env, agent, params, seeds, E, epsilon, iterations):
    eps = jnp.full(seeds, epsilon)
    keys = jax.random.split(jax.random.key(1), seeds)
    if mode == "episodes":
        # The trainer's collection: one group of the runs' E envs, the end checked every
        # check_interval(T) steps; the loop reports the steps it ran.
        fn = jax.jit(lambda k: collect_groups(env, agent, [PolicyGroup(params, None, eps, k, E)]))

        def one(state, k):
            ((_, stats),), trips = fn(k)
            length = np.asarray(stats.length)
            return state, int(length.sum()), int(trips), int(length.size)

        state = None
    else:
        fn = jax.jit(
            lambda roll, k: collect_rolling(
                env, agent, params, None, eps, k, roll, E, ROLLING_CHECK_EVERY
            )[:2]
        )
        # Built by a jitted call, as the trainer's init builds its carry: from arrays
        # made op by op the loop's program would compile a second time at its second
        # call, when it gets its own outputs back.
        state = jax.jit(jax.vmap(lambda k: rolling_init(env, agent.hidden_dim, E, k)))(
            jax.random.split(jax.random.key(2), seeds)
        )

        def one(roll, k):
            roll, out = fn(roll, k)
            # The trainer pays E updates an iteration: the next quota as it would be.
            roll = roll.replace(pending=roll.pending - E)
            stored = np.asarray(out.stats.length)[np.asarray(out.valid())]
            return roll, int(np.asarray(out.steps).sum()), int(out.trips), int(stored.size)

    t0 = time.perf_counter()
    keys, k = split_each(keys)
    state, *_ = one(state, k)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    steps = trips = episodes = 0
    t0 = time.perf_counter()
    for _ in range(iterations):
        keys, k = split_each(keys)
        state, s, t, e = one(state, k)
        steps, trips, episodes = steps + s, trips + t, episodes + e
    wall = time.perf_counter() - t0
    return {
        "mode": mode,
        "epsilon": epsilon,
        "env_steps_per_s": steps / wall,
        "s_per_iteration": wall / iterations,
        "loop_steps_per_iteration": trips / iterations,
        "work_share": steps / (trips * seeds * E),
        "mean_episode_steps": steps / max(episodes, 1),
        "episodes_per_iteration": episodes / iterations,
        "first_iteration_s": compile_s,
    }


def main(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="hopper_3x1")
    p.add_argument("--physics", default=None)
    p.add_argument("--seeds", type=positive_int, default=5)
    p.add_argument("--envs-per-seed", type=positive_int, default=32)
    p.add_argument("--epsilon", type=float, nargs="+", default=[1.0])
    p.add_argument("--iterations", type=positive_int, default=8)
    p.add_argument("--json")
    args = p.parse_args(argv)
    check_scenarios(p, "--scenario", [args.scenario])
    if args.physics:
        check_profiles(p, "--physics", [args.physics])
    check_epsilons(p, "--epsilon", args.epsilon)
    env, agent, params = setup(args.scenario, args.physics, args.seeds)
    header = device_header()
    rows = []
    for epsilon in args.epsilon:
        for mode in ("episodes", "rolling"):
            row = run_mode(
                mode, env, agent, params, args.seeds, args.envs_per_seed, epsilon, args.iterations
            )
            row.update(
                scenario=args.scenario,
                profile=env.physics.name,
                seeds=args.seeds,
                envs_per_seed=args.envs_per_seed,
            )
            print(json.dumps(row), flush=True)
            rows.append(row)
            write_json(args.json, header, rows)  # after each row: a cut-off run keeps them


if __name__ == "__main__":
    sys.exit(run_main(main))
