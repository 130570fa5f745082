"""What an evaluation costs: on its own after a chunk, or fused into the next chunk.

    python benchmarks/eval_cost.py --env halfcheetah_6x1 --algo qmix --seeds 5 \
        --envs-per-seed 32 --eval-episodes 8 --json out.json

Per configuration, warm (compiled) calls, median of ``--repeats``: one training
chunk (``Trainer.chunk``), one evaluation on its own (``Trainer.evaluate_stats``,
what the loop runs after a chunk without ``run.fused_eval``), and the chunk that
plays the evaluation beside its first iteration's collection
(``Trainer.chunk_eval``, with ``run.fused_eval``); each one's first call (compile
included) too. From them: what an evaluation adds to a chunk either way, and
the env steps/s of a run that evaluates after every chunk.
"""

from __future__ import annotations

import jax
from _args import check_scenarios, device_header, positive_int, write_json
from _timing import timed

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.cli import OneLineParser, assemble_config, run_main
from mbvd_jax.core.algos import ALGOS
from mbvd_jax.loop import setup_compile_cache


def measure(cfg: C.Config, repeats: int) -> dict:
    _, trainer = build.build(cfg)
    R = len(trainer.runs)
    key = jax.random.key(0)
    keys = jax.random.split(key, R)
    box = {"ts": trainer.init()}

    def chunk():
        box["ts"], metrics = trainer.chunk(box["ts"])
        return metrics

    def fused():
        box["ts"], metrics, played = trainer.chunk_eval(box["ts"], keys)
        return metrics, played

    def alone():
        return trainer.evaluate_stats(box["ts"], key)

    row = {}
    for name, fn in (("chunk", chunk), ("eval", alone), ("chunk_eval", fused)):
        warm, first = timed(fn, repeats=repeats)
        row[f"{name}_first_s"], row[f"{name}_s"] = round(first, 3), round(warm, 4)
    steps = int(jax.device_get(box["ts"].env_steps).min())
    calls = 2 * (1 + repeats)  # the chunks made (chunk and chunk_eval), the mean length
    per_chunk = steps / calls * R
    row["env_steps_per_chunk"] = int(per_chunk)
    row["eval_fused_adds_s"] = round(row["chunk_eval_s"] - row["chunk_s"], 4)
    row["sps_evaluating_alone"] = round(per_chunk / (row["chunk_s"] + row["eval_s"]))
    row["sps_evaluating_fused"] = round(per_chunk / row["chunk_eval_s"])
    row["sps_not_evaluating"] = round(per_chunk / row["chunk_s"])
    return row


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="halfcheetah_6x1")
    p.add_argument("--algo", nargs="+", default=["qmix"], help="one row per algorithm")
    p.add_argument("--seeds", type=positive_int, default=5)
    p.add_argument("--envs-per-seed", type=positive_int, default=32)
    p.add_argument("--eval-episodes", type=positive_int, default=8)
    p.add_argument("--episode-limit", type=positive_int, default=None)
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    check_scenarios(p, "--env", [args.env])
    bad = [a for a in args.algo if a not in ALGOS]
    if bad:
        p.error(f"--algo: unknown {', '.join(bad)}; valid: {', '.join(ALGOS)}")
    setup_compile_cache("none")
    header = device_header() | {"env": args.env, "set": args.set}
    rows = []
    for algo in args.algo:
        extra = {
            "train.seeds": args.seeds,
            "train.envs_per_seed": args.envs_per_seed,
            "run.eval_episodes": args.eval_episodes,
            # One iteration per chunk, as the GPU reproductions run.
            "run.log_every": 1,
            "env.episode_limit": args.episode_limit,
        }
        try:
            cfg = assemble_config(
                env_name=args.env, algo=algo, config_files=[], sets=args.set, sweeps=[], extra=extra
            )
            C.validate(cfg)
        except C.ConfigError as err:
            p.error(str(err).splitlines()[0])
        row = {"algo": algo, "seeds": args.seeds, "envs_per_seed": args.envs_per_seed}
        row |= {"eval_episodes": args.eval_episodes} | measure(cfg, args.repeats)
        rows.append(row)
        print(row, flush=True)
        write_json(args.json, header, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
