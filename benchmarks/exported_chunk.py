"""A first chunk from a stored program (``run.program_store``) against the traced one.

    python benchmarks/exported_chunk.py --stage store   # trace, export, store, run
    python benchmarks/exported_chunk.py --stage load    # a new process: the stored program
    python benchmarks/exported_chunk.py --stage plain   # a new process: the traced path

JAX's persistent compilation cache keeps XLA's executables, not JAX's traces,
so every process traces and lowers the training chunk again before the cache
can serve it (docs/benchmarks.md). With ``run.program_store`` the trainer
stores the chunk as a ``jax.export`` program (mbvd_jax/program_store.py): a
process that finds it skips both. This times the trainer's first chunk each
way, in separate processes, on one small configuration (MBVD, 1 seed x 2 envs,
100-step episodes), all sharing one compilation cache (``--cache``): run
``store`` first and ``plain`` twice (its first call fills the cache for its
own program); ``plain`` splits its first chunk into trace, lower, compile (or
cache) and run.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from _args import check_scenarios, positive_int

from mbvd_jax.cli import OneLineParser, run_main


def build_parser() -> OneLineParser:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--stage", required=True, choices=("store", "load", "plain"))
    p.add_argument("--env", default="halfcheetah_6x1")
    p.add_argument("--algo", default="mbvd", choices=("mbvd", "qmix", "vdn"))
    p.add_argument("--episode-limit", type=positive_int, default=100)
    p.add_argument("--cache", default="/tmp/mbvd_exported_chunk", help="compile cache folder")
    return p


def main(argv=None) -> int:
    start = time.perf_counter()
    parser = build_parser()
    args = parser.parse_args(argv)
    check_scenarios(parser, "--env", [args.env])
    import jax

    from mbvd_jax import build, loop
    from mbvd_jax import config as C

    if args.stage == "load" and not any((Path(args.cache) / "programs").glob("chunk-*.bin")):
        parser.error(f"--stage load: no stored program in {args.cache}; run --stage store")
    loop.setup_compile_cache(args.cache)
    data = C.to_dict(C.Config())
    data["env"].update(name=args.env, episode_limit=args.episode_limit)
    data["algo"] = args.algo
    data["train"].update(seeds=1, envs_per_seed=2, batch_size=4, buffer_size=20)
    data["run"].update(
        log_every=2 * args.episode_limit,
        compile_cache=args.cache,
        program_store=args.stage != "plain",
        devices=1,
    )
    _, trainer = build.build(C.from_dict(data))
    marks = {"imports_and_build_s": time.perf_counter() - start}
    t = time.perf_counter()
    ts = trainer.init()
    jax.block_until_ready(ts)
    marks["init_s"] = time.perf_counter() - t
    t = time.perf_counter()
    if args.stage == "plain":
        traced = trainer.chunk.trace(ts)
        marks["trace_s"] = time.perf_counter() - t
        t = time.perf_counter()
        lowered = traced.lower()
        marks["lower_s"] = time.perf_counter() - t
        t = time.perf_counter()
        compiled = lowered.compile()
        marks["compile_or_cache_s"] = time.perf_counter() - t
        t = time.perf_counter()
        jax.block_until_ready(compiled(ts))
        marks["run_s"] = time.perf_counter() - t
    else:
        jax.block_until_ready(trainer.chunk(ts))
        marks["first_call_s"] = time.perf_counter() - t
        if args.stage == "load" and trainer.chunk.load != "loaded":
            parser.error(f"--stage load: no stored program in {args.cache}; run --stage store")
    first = sum(v for k, v in marks.items() if k not in ("imports_and_build_s", "init_s"))
    extra = {} if args.stage == "plain" else {"program": trainer.chunk.load}
    device = jax.devices()[0].device_kind
    rounded = {k: round(v, 2) for k, v in marks.items()}
    print(
        json.dumps(
            {
                "stage": args.stage,
                "device": device,
                **extra,
                **rounded,
                "first_chunk_s": round(first, 2),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
