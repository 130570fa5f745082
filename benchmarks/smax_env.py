"""Env steps/s of the SMAX scenarios against JaxMARL's SMAX itself at the same batch.

    python benchmarks/smax_env.py --scenarios smax_3m smax_2s3z --batches 8 128 1024 \
        --json out.json

For each (scenario, batch): one jitted ``lax.scan`` of ``steps`` env steps over a
vmapped batch, timed as the fastest of ``--rounds`` calls after the first
(compile excluded), the suite's and the raw loop's calls alternating so that a
load that comes and goes on a shared machine weighs on both alike. Both loops
take random available actions (drawn from the masks, as a learner's
epsilon-greedy exploration does) and read each step's observations and reward,
so that neither program can drop work the other does. "suite" is
``envs.make(name)`` (``SmaxEnv.step``); "raw" is the same HeuristicEnemySMAX's
``step_env`` and ``get_avail_actions`` on JaxMARL's per-agent dicts, the floor
the adapter is measured against (ratio = suite steps/s over raw steps/s).
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
from _args import check_scenarios, device_header, positive_int, write_json

import envs
from mbvd_jax.cli import OneLineParser, run_main


def sample(key, avail):
    """A uniform available action per agent (avail [..., n, K], nonzero = available)."""
    return jax.random.categorical(key, jnp.where(avail > 0, 0.0, -jnp.inf), axis=-1)


def suite_loop(env, batch: int, steps: int):
    def run(key):
        key, k_reset = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, batch))

        def body(state, k):
            actions = sample(k, state.avail_actions).astype(jnp.int32)
            state = jax.vmap(env.step)(state, actions)
            # obs_state: every agent's observation and the world state.
            return state, state.obs_state.sum() + state.reward.sum()

        _, out = jax.lax.scan(body, state, jax.random.split(key, steps))
        return out.sum()

    return jax.jit(run)


def raw_loop(env, batch: int, steps: int):
    raw, agents = env.smax, env.agents

    def reset(key):
        _, state = raw.reset(key)
        masks = raw.get_avail_actions(state)
        return state, jnp.stack([masks[a] for a in agents])

    def step(key, state, actions):
        obs, state, rewards, _, _ = raw.step_env(
            key, state, {a: actions[i] for i, a in enumerate(agents)}
        )
        masks = raw.get_avail_actions(state)
        read = sum(obs[a].sum() for a in agents) + obs["world_state"].sum() + rewards[agents[0]]
        return state, jnp.stack([masks[a] for a in agents]), read

    def run(key):
        key, k_reset = jax.random.split(key)
        carry = jax.vmap(reset)(jax.random.split(k_reset, batch))

        def body(carry, k):
            state, avail = carry
            k_act, k_step = jax.random.split(k)
            actions = sample(k_act, avail).astype(jnp.int32)
            state, avail, read = jax.vmap(step)(jax.random.split(k_step, batch), state, actions)
            return (state, avail), read.sum()

        _, out = jax.lax.scan(body, carry, jax.random.split(key, steps))
        return out.sum()

    return jax.jit(run)


def alternate(fns: dict, key, rounds: int) -> tuple[dict, dict]:
    """Per function: the fastest of ``rounds`` calls, alternating, and its first call."""
    first, best = {}, {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(key))
        first[name] = time.perf_counter() - t0
    for i in range(rounds):
        for name in list(fns) if i % 2 == 0 else list(fns)[::-1]:
            t0 = time.perf_counter()
            jax.block_until_ready(fns[name](key))
            best[name] = min(best.get(name, float("inf")), time.perf_counter() - t0)
    return best, first


def main(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["smax_3m"])
    p.add_argument("--batches", nargs="+", type=positive_int, default=[8, 128, 1024])
    p.add_argument(
        "--small-steps", type=positive_int, default=500, help="scan length for batches <= 256"
    )
    p.add_argument("--large-steps", type=positive_int, default=100, help="scan length above 256")
    p.add_argument("--rounds", type=positive_int, default=4, help="timed calls of each loop")
    p.add_argument("--json", help="write all rows here")
    args = p.parse_args(argv)
    check_scenarios(p, "--scenarios", args.scenarios)
    smax = envs.list_scenarios("smax")
    other = [name for name in args.scenarios if name not in smax]
    if other:
        p.error(f"--scenarios {other[0]}: not a SMAX scenario; valid: {', '.join(smax)}")

    header = device_header()
    print(json.dumps(header))
    rows = []
    for scenario in args.scenarios:
        env = envs.make(scenario)
        for batch in args.batches:
            steps = args.small_steps if batch <= 256 else args.large_steps
            loops = {"suite": suite_loop(env, batch, steps), "raw": raw_loop(env, batch, steps)}
            best, first = alternate(loops, jax.random.key(0), args.rounds)
            t_suite, t_raw = best["suite"], best["raw"]
            row = {
                "scenario": scenario,
                "batch": batch,
                "steps": steps,
                "suite_sps": batch * steps / t_suite,
                "raw_sps": batch * steps / t_raw,
                "ratio": t_raw / t_suite,
                "suite_ms_per_step": 1e3 * t_suite / steps,
                "raw_ms_per_step": 1e3 * t_raw / steps,
                "suite_first_call_s": first["suite"],
                "raw_first_call_s": first["raw"],
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
            # Written after every row: a run cut off by a time limit keeps what it measured.
            write_json(args.json, header, rows)
    print("\n| scenario | batch | suite steps/s | raw steps/s | suite/raw |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['scenario']} | {r['batch']} | {r['suite_sps']:,.0f} | {r['raw_sps']:,.0f}"
            f" | {r['ratio']:.2f} |"
        )
    write_json(args.json, header, rows)


if __name__ == "__main__":
    sys.exit(run_main(main))
