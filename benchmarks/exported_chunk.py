"""A first chunk from a serialized program: how much of a cached start is tracing.

    python benchmarks/exported_chunk.py --stage export   # trace, lower, serialize, run
    python benchmarks/exported_chunk.py --stage load     # a new process: deserialize, run
    python benchmarks/exported_chunk.py --stage plain    # a new process: the trainer's path

JAX's persistent compilation cache keeps XLA's executables, not JAX's traces,
so every process traces and lowers the training chunk again before the cache
can serve it (docs/benchmarks.md). ``jax.export`` serializes the lowered
program: a process that deserializes it skips both and goes straight to the
cache. This measures the two paths' first chunk in separate processes on one
small configuration (MBVD, 1 seed x 2 envs, 100-step episodes), all of them
sharing one compilation cache (``--cache``), so run ``export`` first and
``plain`` twice (its first call fills the cache for its own program). The
chunk's state is passed as its flat leaves (the in and out trees are then
plain lists, which serialize without registering the state's classes).

Needs ``flatbuffers`` (``pip install flatbuffers``), jax.export's serializer;
not a dependency of the package, whose trainer does not use this path yet.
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
    p.add_argument("--stage", required=True, choices=("export", "load", "plain"))
    p.add_argument("--env", default="halfcheetah_6x1")
    p.add_argument("--algo", default="mbvd", choices=("mbvd", "qmix", "vdn"))
    p.add_argument("--episode-limit", type=positive_int, default=100)
    p.add_argument("--cache", default="/tmp/mbvd_exported_chunk", help="cache and program folder")
    return p


def main(argv=None) -> int:
    start = time.perf_counter()
    parser = build_parser()
    args = parser.parse_args(argv)
    check_scenarios(parser, "--env", [args.env])
    import jax

    from mbvd_jax import build, loop
    from mbvd_jax import config as C

    folder = Path(args.cache)
    program = folder / f"chunk_{args.env}_{args.algo}.bin"
    if args.stage == "load" and not program.is_file():
        parser.error(f"--stage load: {program} does not exist; run --stage export first")
    if args.stage != "plain":
        try:
            import flatbuffers  # noqa: F401
        except ImportError:
            parser.error("jax.export's serializer needs flatbuffers: pip install flatbuffers")
    loop.setup_compile_cache(str(folder / "jax_cache"))
    data = C.to_dict(C.Config())
    data["env"].update(name=args.env, episode_limit=args.episode_limit)
    data["algo"] = args.algo
    data["train"].update(seeds=1, envs_per_seed=2, batch_size=4, buffer_size=20)
    data["run"]["log_every"] = 2 * args.episode_limit
    _, trainer = build.build(C.from_dict(data))
    marks = {"imports_and_build_s": time.perf_counter() - start}
    t = time.perf_counter()
    ts = trainer.init()
    jax.block_until_ready(ts)
    marks["init_s"] = time.perf_counter() - t
    leaves, treedef = jax.tree.flatten(ts)

    def flat_chunk(*flat):
        return jax.tree.leaves(trainer.chunk(jax.tree.unflatten(treedef, list(flat))))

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
        from jax import export

        if args.stage == "export":
            exported = export.export(jax.jit(flat_chunk))(*leaves)
            marks["trace_and_lower_s"] = time.perf_counter() - t
            folder.mkdir(parents=True, exist_ok=True)
            program.write_bytes(exported.serialize())
        else:
            exported = export.deserialize(bytearray(program.read_bytes()))
            marks["deserialize_s"] = time.perf_counter() - t
        t = time.perf_counter()
        jax.block_until_ready(jax.jit(exported.call)(*leaves))
        marks["compile_or_cache_and_run_s"] = time.perf_counter() - t
    marks["first_chunk_s"] = sum(
        v for k, v in marks.items() if k not in ("imports_and_build_s", "init_s")
    )
    print(
        json.dumps(
            {
                "stage": args.stage,
                "device": jax.devices()[0].device_kind,
                **{k: round(v, 2) for k, v in marks.items()},
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
