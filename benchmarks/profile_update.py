"""Where one update spends its time: agent unroll, world model, mixer, gradient.

    python benchmarks/profile_update.py --env halfcheetah_6x1 --batch 32 [--episode-limit 1000]
        [--unroll 1 8] [--remat] [--target-scan stacked paired]
        [--agent-scan cell hoisted] [--seeds 1 5]
        [--set train.td_lambda=0.8] [--algos qmix mbvd]
        [--mbvd-set mbvd.horizon_mode=adaptive mbvd.max_horizon=8]

Times (median of repeats, compile excluded), each jitted alone on a random
batch of stored episodes: the online+target agent unroll (forward), the QMIX
loss forward, the MBVD loss forward, and value_and_grad of both losses (the
update minus the optimizer, which is negligible), with XLA's scratch memory
of each gradient. ``--algos mbvd`` leaves QMIX (and the unroll it is timed with)
out: each configuration compiles its own programs, and a question about MBVD
alone, such as the adaptive horizon's cost, need not wait for QMIX's. Per
variant of the agent's time scan: `train.scan_unroll` values (`--unroll`), with
`--remat` each also with `train.remat`, and each of the `train.target_scan`
values given (`--target-scan`) and of the `train.agent_scan` values given
(`--agent-scan`; keys of `hoisted` end `_hoisted`). The target parameters
differ from the online ones and are not differentiated, as in an update.
With ``--mbvd-set``, MBVD is timed a second time under those config overrides
(keys ``mbvd_set_*``, and ``mbvd_set_over_mbvd_grad``: its gradient's time over
the default MBVD's, e.g. the adaptive horizon against fixed k = 3).

With ``--seeds 1 5``, the gradient is also timed vmapped over 5 seeds, each its
own parameters and batch, as the trainer's runs take their updates side by
side (keys ``*_seeds5``; ``*_seeds5_over_1``: the 5 seeds' time over one
seed's, near 1 where the unroll's latency bounds the update, near 5 where its
arithmetic does).
"""

from __future__ import annotations

import functools
import itertools
import json
import sys

import jax
import jax.numpy as jnp
from _args import add_overrides, check_choices, check_scenarios, positive_int
from _timing import timed

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.cli import OneLineParser, run_main
from mbvd_jax.config import AGENT_SCANS, TARGET_SCANS
from mbvd_jax.core.collect import empty_episode
from mbvd_jax.core.learner import agent_forward, loss_fn, time_major
from mbvd_jax.core.program import build_learner, init_params
from mbvd_jax.core.state import hyper_from_config


def median_s(fn, *args) -> float:
    """Median seconds of 5 calls, compile excluded."""
    return timed(fn, *args)[0]


def compiled(fn, *args):
    """``jit(fn)`` compiled once for ``args``: timed, and asked for its memory."""
    return jax.jit(fn).lower(*args).compile()


def random_batch(env, batch, key):
    ep = empty_episode(env, jnp.float32, (batch,))
    k1, k2 = jax.random.split(key)
    return ep.replace(
        state=jax.random.normal(k1, ep.state.shape),
        actions=jax.random.randint(k2, ep.actions.shape, 0, env.num_actions).astype(
            ep.actions.dtype
        ),
        filled=jnp.ones_like(ep.filled),
    )


def _unroll(learner, params, batch):
    return agent_forward(
        learner, params["agent"], params["agent"], batch.state, batch.actions.astype(jnp.int32)
    )


def _total_loss(learner, hp, params, target, batch):
    return loss_fn(params, target, batch, None, hp, jax.random.key(2), learner)[0]


def stacked(tree, seeds: int, key):
    """``tree`` [...] as ``seeds`` [S, ...] different copies (a 1% random change each)."""
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(key, len(leaves))
    return treedef.unflatten(
        [
            x[None] * (1 + 0.01 * jax.random.normal(k, (seeds, *x.shape), x.dtype))
            if jnp.issubdtype(x.dtype, jnp.floating)
            else jnp.broadcast_to(x, (seeds, *x.shape))
            for x, k in zip(leaves, keys, strict=True)
        ]
    )


def config_of(algo: str, overrides: dict, env_name: str, limit: int, train: dict) -> C.Config:
    """The timed configuration: ``algo`` on ``env_name`` (episodes of ``limit`` steps) with
    ``train`` fields, then ``overrides`` (dotted keys, as ``--set``)."""
    data = {"algo": algo, "env": {"name": env_name, "episode_limit": limit}, "train": train}
    for key, value in overrides.items():
        data = C.set_dotted(data, key, value)
    return C.from_dict(data)


def main(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="halfcheetah_6x1")
    p.add_argument("--batch", type=positive_int, default=32)
    p.add_argument("--episode-limit", type=positive_int, default=1000)
    p.add_argument(
        "--unroll",
        type=positive_int,
        nargs="+",
        default=[1],
        help="train.scan_unroll values to time (the agent's time scan, steps per loop trip)",
    )
    p.add_argument(
        "--remat",
        action="store_true",
        help="also time each unroll with train.remat (the agent scan recomputed in backward)",
    )
    p.add_argument(
        "--target-scan",
        nargs="+",
        default=["stacked"],
        help="train.target_scan values to time (stacked, paired)",
    )
    p.add_argument(
        "--agent-scan",
        nargs="+",
        default=["cell"],
        help="train.agent_scan values to time (cell, hoisted)",
    )
    p.add_argument(
        "--algos",
        nargs="+",
        default=["qmix", "mbvd"],
        help="algorithms to time (qmix, mbvd); the unroll is timed with qmix",
    )
    p.add_argument(
        "--mbvd-set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="also time MBVD under these config overrides (keys mbvd_set_*), e.g. "
        "mbvd.horizon_mode=adaptive mbvd.max_horizon=8",
    )
    add_overrides(
        p,
        "config overrides for every timed configuration, e.g. train.td_lambda=0.8 "
        "(the reproduction runs' TD(lambda) targets)",
    )
    p.add_argument(
        "--seeds",
        type=positive_int,
        nargs="+",
        default=[1],
        help="also time the gradient vmapped over these numbers of seeds (keys *_seeds<S>)",
    )
    p.add_argument("--json")
    args = p.parse_args(argv)
    check_scenarios(p, "--env", [args.env])
    # Explicit variants only: "auto" would name the backend's pick, not a variant.
    check_choices(p, "--target-scan", args.target_scan, [s for s in TARGET_SCANS if s != "auto"])
    check_choices(p, "--agent-scan", args.agent_scan, list(AGENT_SCANS))
    check_choices(p, "--algos", args.algos, ["qmix", "mbvd"])
    if args.mbvd_set and "mbvd" not in args.algos:
        p.error("--mbvd-set times MBVD against its default: --algos must include mbvd")
    common = dict(C.parse_assignment(text) for text in args.sets)
    overrides = dict(C.parse_assignment(text) for text in args.mbvd_set)
    # (row name, algorithm, overrides); a bad override fails here, before anything compiles.
    algos = [(a, a, common) for a in ("qmix", "mbvd") if a in args.algos]
    if overrides:
        algos.append(("mbvd_set", "mbvd", {**common, **overrides}))
    for _, algo, sets in algos:
        config_of(algo, sets, args.env, args.episode_limit, {})
    env = build.make_env(config_of("qmix", common, args.env, args.episode_limit, {}))
    batch = time_major(random_batch(env, args.batch, jax.random.key(0)))
    rows = {
        "device": jax.devices()[0].device_kind,
        "env": args.env,
        "batch": args.batch,
        "T": args.episode_limit,
        "set": common,
    }
    variants = itertools.product(
        args.unroll, [False, True] if args.remat else [False], args.target_scan, args.agent_scan
    )
    for u, remat, target_scan, agent_scan in variants:
        # The default variant keeps the plain names (earlier results); others get a suffix.
        sfx = ("" if u == 1 else f"_unroll{u}") + ("_remat" if remat else "")
        sfx += "" if target_scan == "stacked" else f"_{target_scan}"
        sfx += "" if agent_scan == "cell" else f"_{agent_scan}"
        for name, algo, sets in algos:
            train = {
                "scan_unroll": u,
                "remat": remat,
                "target_scan": target_scan,
                "agent_scan": agent_scan,
            }
            cfg = config_of(algo, sets, args.env, args.episode_limit, train)
            learner = build_learner(cfg, env)
            params = init_params(learner, env, jax.random.key(1))
            target = jax.tree.map(lambda x: 0.9 * x, params)
            hp = hyper_from_config(cfg)
            row = {}
            if algo == "qmix":
                fwd = compiled(functools.partial(_unroll, learner), params, batch)
                row["agent_unroll_fwd_s"] = median_s(fwd, params, batch)
            total = functools.partial(_total_loss, learner, hp)
            loss = compiled(total, params, target, batch)
            grad = compiled(jax.value_and_grad(total), params, target, batch)
            row[f"{name}_loss_fwd_s"] = median_s(loss, params, target, batch)
            row[f"{name}_value_and_grad_s"] = median_s(grad, params, target, batch)
            # XLA's own count of the gradient's scratch memory (per seed: no seed axis here).
            mem = grad.memory_analysis()
            if mem is not None:
                row[f"{name}_grad_temp_gb"] = mem.temp_size_in_bytes / 1e9
            for n in (n for n in args.seeds if n > 1):
                key = jax.random.key(3 + n)
                ps, ts = stacked(params, n, key), stacked(target, n, jax.random.fold_in(key, 1))
                bs = stacked(batch, n, jax.random.fold_in(key, 2))
                grad_n = compiled(jax.vmap(jax.value_and_grad(total)), ps, ts, bs)
                row[f"{name}_value_and_grad_s_seeds{n}"] = median_s(grad_n, ps, ts, bs)
                mem = grad_n.memory_analysis()
                if mem is not None:
                    row[f"{name}_grad_temp_gb_seeds{n}"] = mem.temp_size_in_bytes / 1e9
                row[f"{name}_value_and_grad_s_seeds{n}_over_1"] = (
                    row[f"{name}_value_and_grad_s_seeds{n}"] / row[f"{name}_value_and_grad_s"]
                )
            print(name, sfx or "default", row, flush=True)
            rows.update({f"{k}{sfx}": v for k, v in row.items()})
        grad_s = {name: rows[f"{name}_value_and_grad_s{sfx}"] for name, _, _ in algos}
        if {"qmix", "mbvd"} <= grad_s.keys():
            rows[f"mbvd_over_qmix_grad{sfx}"] = grad_s["mbvd"] / grad_s["qmix"]
        if overrides:
            rows[f"mbvd_set_over_mbvd_grad{sfx}"] = grad_s["mbvd_set"] / grad_s["mbvd"]
    print(json.dumps(rows, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    sys.exit(run_main(main))
