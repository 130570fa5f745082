"""Aggregate env steps/s *with learning* at the paper protocol, per algorithm and seed count.

    python benchmarks/train_throughput.py --envs halfcheetah_6x1 --algos qmix mbvd \
        --seeds 1 8 32 --envs-per-seed 1 --chunks 2 --json out.json

Per configuration: the first chunk's time (trace, lower, compile and its own
run, each also on its own; ``--first-chunk-only`` stops there), then
the steady-state time of ``--chunks`` further chunks (each chunk = ``iters``
iterations of: collect E whole episodes, store, E gradient steps on 32
sampled episodes, target sync). Also: time of one update alone (jitted
``update_step`` on a full buffer, vmapped over the seeds), device memory in use
per seed, and replay bytes per stored step. With ``--split``: one iteration's
collection timed alone, and from it an update's cost inside the training scan
(the iteration less its collection, per update). Updates run from the first
iteration (the not-yet-ready select still computes them), so timings are the
steady state.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from _args import check_choices, check_profiles, check_scenarios, positive_int
from profiles import add_extra_profile_arg, register_extra_profiles

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.cli import OneLineParser, run_main, with_scenario_defaults
from mbvd_jax.config import TARGET_SCANS
from mbvd_jax.core.algos import ALGOS
from mbvd_jax.core.learner import update_step_groups
from mbvd_jax.core.replay import bytes_per_step
from mbvd_jax.loop import setup_compile_cache
from mbvd_jax.sharding import shard_runs


def device_bytes_in_use() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:
        return None
    return None if not stats else int(stats.get("bytes_in_use", 0))


def identity(env, algo, seeds, E, devices, physics, target_scan, update_group, buckets) -> dict:
    """The columns that say which configuration a row measured."""
    return {
        "env": env,
        "algo": algo,
        "seeds": seeds,
        "envs_per_seed": E,
        "devices": devices,
        "physics": physics,
        "target_scan": target_scan,
        "update_group": update_group,
        "length_buckets": buckets,
    }


def bench(
    env_name,
    algo,
    seeds,
    E,
    chunks,
    iters,
    buffer_size,
    physics,
    state_dtype,
    devices=1,
    remat=False,
    split=False,
    target_scan="auto",
    update_group=0,
    first_only=False,
    length_buckets=1,
):
    data = with_scenario_defaults(
        {
            "algo": algo,
            "env": {"name": env_name, **({"physics": physics} if physics else {})},
            "train": {
                "seeds": seeds,
                "envs_per_seed": E,
                "buffer_size": buffer_size,
                "state_dtype": state_dtype,
                "remat": remat,
                "target_scan": target_scan,
                "update_group": update_group,
                "length_buckets": length_buckets,
            },
        },
        env_name,
    )
    T = data["env"]["episode_limit"]  # the scenario's own (SMAX's 100)
    # eval_episodes = E: `evaluate` is then one iteration's collection alone.
    data["run"] = {"log_every": iters * E * T, "devices": devices, "eval_episodes": E}
    cfg = C.from_dict(data)
    mem0 = device_bytes_in_use()
    env, trainer = build.build(cfg)
    ts = shard_runs(trainer.init(), devices)
    jax.block_until_ready(ts)
    mem1 = device_bytes_in_use()
    # The first chunk in its stages (JAX's ahead-of-time API, the same program and
    # persistent cache as a first call): Python tracing, lowering to StableHLO, XLA's
    # compile, and the chunk's own run.
    marks = [time.perf_counter()]
    traced = trainer.chunk.trace(ts)
    marks.append(time.perf_counter())
    lowered = traced.lower()
    marks.append(time.perf_counter())
    chunk = lowered.compile()
    marks.append(time.perf_counter())
    ts, m = chunk(ts)
    jax.block_until_ready(m)
    marks.append(time.perf_counter())
    names = ("trace_s", "lower_s", "compile_s", "first_run_s")
    stages = dict(zip(names, np.diff(marks).tolist(), strict=True))
    compile_s = marks[-1] - marks[0]
    row = {
        **identity(
            env_name,
            algo,
            seeds,
            E,
            devices,
            env.physics.name if hasattr(env, "physics") else "-",  # SMAX has no profile
            trainer.learner.target_scan,  # "auto" resolved
            update_group,
            length_buckets,
        ),
        "remat": remat,
        "compile_first_chunk_s": compile_s,
        **{f"first_chunk_{k}": v for k, v in stages.items()},
        "replay_bytes_per_step": bytes_per_step(jax.tree.map(lambda x: x[0], ts.buffer), T),
        "state_actions_reward_flags_bytes": (
            env.state_size * jnp.dtype(state_dtype).itemsize + math.prod(env.action_shape) + 4 + 2
        ),
        "mem_per_seed_gb": None if mem0 is None else (mem1 - mem0) / seeds / 1e9,
        "peak_gb": None,
    }
    if not first_only:
        row.update(steady_state(chunk, trainer, cfg, ts, m, chunks, iters, E, seeds, split))
    try:
        row["peak_gb"] = jax.devices()[0].memory_stats()["peak_bytes_in_use"] / 1e9
    except Exception:
        pass
    return row


def steady_state(chunk, trainer, cfg, ts, m, chunks, iters, E, seeds, split) -> dict:
    """Throughput of ``chunks`` runs of the compiled ``chunk`` after the first (its
    metrics ``m``), and one update alone."""
    steps0 = int(np.asarray(m["env_steps"])[:, -1].sum())
    t0 = time.perf_counter()
    for _ in range(chunks):
        ts, m = chunk(ts)
    jax.block_until_ready(m)
    run_s = time.perf_counter() - t0
    steps = int(np.asarray(m["env_steps"])[:, -1].sum()) - steps0

    tx = trainer.learner.optimizer(cfg.train.rms_decay, cfg.train.rms_eps)
    group = trainer.update_group
    upd = jax.jit(lambda s: update_step_groups(s, tx, trainer.learner, group)[0].params)
    jax.block_until_ready(upd(ts))
    t0 = time.perf_counter()
    for _ in range(3):
        out = upd(ts)
    jax.block_until_ready(out)
    update_s = (time.perf_counter() - t0) / 3
    iteration_s = run_s / (chunks * iters)
    collect_s = None
    if split:
        # The iteration's E episodes of every seed collected alone (greedy, so the same
        # work for envs that never terminate early, like halfcheetah): the rest of an
        # iteration is its E updates, store and target sync as they run inside the scan.
        key = jax.random.key(1)
        jax.block_until_ready(trainer.evaluate(ts, key))
        t0 = time.perf_counter()
        for _ in range(2):
            returns = trainer.evaluate(ts, key)
        jax.block_until_ready(returns)
        collect_s = (time.perf_counter() - t0) / 2
    # Per-seed fingerprint of the trained weights: runs of the same seeds on
    # different device counts must agree to float32 rounding.
    fingerprint = sum(
        np.abs(np.asarray(x, np.float64)).reshape(seeds, -1).sum(1)
        for x in jax.tree.leaves(ts.params)
    )
    return {
        "aggregate_sps": steps / run_s,
        "per_seed_sps": steps / run_s / seeds,
        "update_s": update_s,
        "iteration_s": iteration_s,
        "collect_s": collect_s,
        "in_loop_update_s": None if collect_s is None else (iteration_s - collect_s) / E,
        "param_abs_sum_per_seed": [float(v) for v in fingerprint],
    }


def _fmt(row: dict, key: str, spec: str) -> str:
    """A row's value in ``spec``, "-" where the row has none (``--first-chunk-only``)."""
    return "-" if row.get(key) is None else format(row[key], spec)


def print_table(rows: list[dict]) -> None:
    """The rows as a markdown table."""
    print(
        "\n| env | physics | algo | target scan | seeds | E | dev | group | buckets "
        "| agg steps/s | update s | in-loop update s | iter s | first chunk s (trace / XLA) "
        "| B/step |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(
                f"| {r['env']} | {r['physics']} | {r['algo']} | {r['target_scan']} | "
                f"{r['seeds']} | {r['envs_per_seed']} | {r['devices']} | {r['update_group']} | "
                f"{r['length_buckets']} | {r['error'][:60]} |"
            )
            continue
        print(
            f"| {r['env']} | {r['physics']} | {r['algo']} | {r['target_scan']} | {r['seeds']} | "
            f"{r['envs_per_seed']} | {r['devices']} | {r['update_group'] or r['seeds']} | "
            f"{r['length_buckets']} | {_fmt(r, 'aggregate_sps', ',.0f')} | "
            f"{_fmt(r, 'update_s', '.3f')} | "
            f"{_fmt(r, 'in_loop_update_s', '.3f')} | {_fmt(r, 'iteration_s', '.2f')} | "
            f"{r['compile_first_chunk_s']:.0f} "
            f"({r['first_chunk_trace_s']:.0f} / {r['first_chunk_compile_s']:.0f}) | "
            f"{r['replay_bytes_per_step']:.1f} |"
        )


def main(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["halfcheetah_6x1"])
    p.add_argument("--algos", nargs="+", default=["qmix", "mbvd"])
    p.add_argument("--seeds", nargs="+", type=positive_int, default=[1, 8, 32])
    p.add_argument("--envs-per-seed", nargs="+", type=positive_int, default=[1])
    p.add_argument("--chunks", type=positive_int, default=2)
    p.add_argument(
        "--first-chunk-only",
        action="store_true",
        help="time the first chunk's stages (trace, lower, compile, run) and stop there",
    )
    p.add_argument("--iters", type=positive_int, default=2, help="iterations per chunk")
    p.add_argument("--buffer-size", type=positive_int, default=5000)
    p.add_argument(
        "--physics", nargs="+", default=[None], help="profiles (default: the robot's own)"
    )
    p.add_argument("--state-dtype", default="float32")
    p.add_argument(
        "--devices",
        nargs="+",
        type=positive_int,
        default=[1],
        help="device counts to shard the seeds over",
    )
    p.add_argument(
        "--compile-cache",
        default="none",
        help="JAX's persistent compilation cache directory, as the trainer's run.compile_cache "
        "(a second process with the same directory measures a second run's first chunk)",
    )
    p.add_argument(
        "--remat",
        action="store_true",
        help="train.remat: recompute the agent scan in the backward pass (less update memory)",
    )
    p.add_argument(
        "--target-scan",
        nargs="+",
        default=["auto"],
        help="train.target_scan values (auto, stacked, paired): how the target agent shares "
        "the learner's scan",
    )
    p.add_argument(
        "--update-group",
        nargs="+",
        type=int,
        default=[0],
        help="train.update_group values: runs whose gradient steps run side by side "
        "(0 = all; less update memory below the seed count)",
    )
    p.add_argument(
        "--length-buckets",
        nargs="+",
        type=positive_int,
        default=[1],
        help="train.length_buckets values: versions of the gradient step on shorter "
        "prefixes of the batch (1 = the whole episode limit only)",
    )
    p.add_argument(
        "--split",
        action="store_true",
        help="also time one iteration's collection alone: the iteration less that, per update, "
        "is an update's cost inside the training scan (update_s times one alone)",
    )
    p.add_argument("--json")
    add_extra_profile_arg(p)
    args = p.parse_args(argv)
    register_extra_profiles(args.extra_profile)
    check_scenarios(p, "--envs", args.envs)
    check_choices(p, "--algos", args.algos, list(ALGOS))
    check_profiles(p, "--physics", args.physics)
    check_choices(p, "--target-scan", args.target_scan, list(TARGET_SCANS))
    for g in args.update_group:
        bad = [n for n in args.seeds if g < 0 or (g and n % g)]
        if bad:
            p.error(f"--update-group {g} must be 0 or divide every --seeds value (not {bad[0]})")
    batch = C.TrainConfig().batch_size
    if args.buffer_size < batch:
        p.error(f"--buffer-size must hold a batch of {batch} episodes, got {args.buffer_size}")
    setup_compile_cache(args.compile_cache)
    dev = jax.devices()[0]
    header = {
        "device": dev.device_kind,
        "jax": jax.__version__,
        "date": time.strftime("%F"),
        "compile_cache": args.compile_cache,
    }
    print(json.dumps(header), flush=True)
    rows = []
    for env_name in args.envs:
        for seeds in args.seeds:
            for algo in args.algos:
                for E, devices, physics, target_scan, group, buckets in itertools.product(
                    args.envs_per_seed,
                    args.devices,
                    args.physics,
                    args.target_scan,
                    args.update_group,
                    args.length_buckets,
                ):
                    try:
                        row = bench(
                            env_name,
                            algo,
                            seeds,
                            E,
                            args.chunks,
                            args.iters,
                            args.buffer_size,
                            physics,
                            args.state_dtype,
                            devices,
                            args.remat,
                            args.split,
                            target_scan,
                            group,
                            args.first_chunk_only,
                            buckets,
                        )
                    except Exception as e:
                        # A configuration that does not fit the card is a result too; the
                        # rows after it still run.
                        if "RESOURCE_EXHAUSTED" not in str(e):
                            raise
                        row = {
                            **identity(
                                env_name,
                                algo,
                                seeds,
                                E,
                                devices,
                                physics,
                                target_scan,
                                group,
                                buckets,
                            ),
                            "error": str(e).splitlines()[0][:400],
                        }
                    rows.append(row)
                    print(json.dumps(row), flush=True)
                    if args.json:
                        with open(args.json, "w") as f:
                            json.dump({"header": header, "rows": rows}, f, indent=1)
    print_table(rows)


if __name__ == "__main__":
    sys.exit(run_main(main))
