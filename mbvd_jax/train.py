"""Train QMIX, VDN, MBVD and its ablations: ``python -m mbvd_jax.train --env NAME``.

The command line: parses and checks the arguments, assembles the config and
prepares the run directory, then hands over to the host loop
(:func:`mbvd_jax.loop.train`), which runs the compiled program.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.cli import (
    STEP_NEEDS_RESUME,
    OneLineParser,
    UsageError,
    assemble_config,
    check_at_least,
    run_main,
)
from mbvd_jax.core.algos import ALGOS


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="python -m mbvd_jax.train",
        description="Train a value-decomposition learner on a multi-agent MuJoCo (MJX) task. "
        "Config precedence: defaults < --config < flags < --set < --sweep.",
        epilog="Algorithms (--algo):\n  "
        + "\n  ".join(f"{name:<8} {spec.summary}" for name, spec in ALGOS.items())
        + "\n\nConfig fields (set with --set section.key=value):\n  "
        + "\n  ".join(C.describe()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", help="scenario, e.g. halfcheetah_6x1 (see envs.list_scenarios())")
    p.add_argument("--algo", help=f"algorithm, default {C.Config().algo}: {', '.join(ALGOS)}")
    p.add_argument("--seeds", type=int, help="seeds trained side by side (train.seeds)")
    p.add_argument("--total-steps", type=int, help="env steps per seed (train.total_steps)")
    p.add_argument(
        "--envs-per-seed",
        type=int,
        help="parallel envs per seed, E (train.envs_per_seed): an iteration collects E "
        "episodes per seed, then takes E gradient steps; a chunk holds "
        "run.log_every // (E x episode_limit) iterations",
    )
    p.add_argument(
        "--config",
        action="append",
        default=[],
        help="YAML file with config overrides (repeatable; later files win)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one config field (repeatable)",
    )
    p.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="SECTION.KEY=V1,V2",
        help="train every value of a sweepable field in the same program "
        "(repeatable; the product of all sweeps times the seeds is trained)",
    )
    p.add_argument("--run-dir", help="output directory (default runs/<env>-<algo>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir")
    p.add_argument(
        "--step",
        type=int,
        metavar="N",
        help="with --resume: continue from the checkpoint at env step N (default: the "
        "newest that can be read). Newer checkpoints are moved aside, not deleted, so "
        "the run can save past them: to checkpoints/unreadable-STEP, or skipped-STEP "
        "with --step",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="delete an existing --run-dir and start afresh"
    )
    p.add_argument("--devices", type=int, help="devices to shard runs over (run.devices)")
    return p


def prepare_run_dir(cfg: C.Config, run_dir: str | None, resume: bool, overwrite: bool) -> Path:
    """Create (or check, for --resume) the run directory without losing anything.

    --overwrite deletes only a directory that holds a run (its config.yaml), so
    a mistyped path cannot wipe unrelated files.
    """
    if resume and overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if run_dir is None:
        if resume:
            raise UsageError("--resume needs --run-dir")
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = f"runs/{cfg.env.name.replace('|', '_')}-{cfg.algo}-{stamp}"
    path = Path(run_dir)
    if path.exists() and not path.is_dir():
        raise UsageError(f"run directory {path} is a file, not a directory")
    if resume:
        if not (path / "config.yaml").is_file():
            raise UsageError(f"--resume: {path} holds no run (no config.yaml)")
        saved = build.load_run_config(path)
        diff = C.config_difference(C.config_record(saved), cfg, "config.yaml")
        if diff is not None:
            free = [*C.CONFIG_FREE_KEYS, *(f"the {s} section" for s in C.CONFIG_FREE_SECTIONS)]
            raise UsageError(
                f"--resume: the config differs from the one saved in {path}: {diff}; "
                f"only {', '.join(free)} may change"
            )
        return path
    if path.exists() and any(path.iterdir()):
        if not overwrite:
            raise UsageError(
                f"run directory {path} exists; pass --resume to continue it or "
                "--overwrite to replace it"
            )
        if not (path / "config.yaml").is_file():
            raise UsageError(
                f"--overwrite: {path} holds no run (no config.yaml); refusing to delete it"
            )
        shutil.rmtree(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"cannot create run directory {path}: {err.strerror}") from None
    return path


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    check_at_least("--step", args.step, 0)
    if args.step is not None and not args.resume:
        raise UsageError(STEP_NEEDS_RESUME)
    flags = {
        "train.seeds": "--seeds",
        "train.total_steps": "--total-steps",
        "train.envs_per_seed": "--envs-per-seed",
        "run.devices": "--devices",
    }
    extra = {key: getattr(args, flag[2:].replace("-", "_")) for key, flag in flags.items()}
    config_files = args.config
    if (
        args.resume
        and args.run_dir
        and (Path(args.run_dir) / "config.yaml").is_file()
        and not (args.env or args.algo or args.config or args.set or args.sweep)
    ):
        # A bare --resume continues the saved config; the same assembly as a fresh
        # run's, so --seeds and --total-steps are checked and coerced alike.
        config_files = [str(Path(args.run_dir) / "config.yaml")]
    cfg = assemble_config(
        env_name=args.env,
        algo=args.algo,
        config_files=config_files,
        sets=args.set,
        sweeps=args.sweep,
        extra=extra,
        flags=flags,
    )
    # Imported once the arguments are known to be good: the loop imports JAX and
    # the env suite (MJX), seconds that --help and a mistyped flag need not wait.
    from mbvd_jax import loop

    # Bad scenarios, configs the env cannot take and device counts fail before the run
    # directory is touched.
    env, trainer = build.build(cfg)
    loop.check_devices(cfg)
    run_dir = prepare_run_dir(cfg, args.run_dir, args.resume, args.overwrite)
    loop.setup_compile_cache(cfg.run.compile_cache)
    try:
        result = loop.train(
            cfg, run_dir, resume=args.resume, step=args.step, env=env, trainer=trainer
        )
    except Exception as err:
        oom = loop.out_of_memory(err, cfg, run_dir)
        if oom is None:
            raise
        raise oom from None
    if result.test_returns is not None and not math.isnan(float(result.test_returns.mean())):
        med = float(np.median(result.test_returns.mean(axis=1)))
        print(f"median test return over runs: {med:.2f}", file=sys.stderr)
    if result.interrupted:
        print(
            f"interrupted at env step {result.env_steps:,} per run; checkpoint saved, "
            f"--resume --run-dir {run_dir} continues",
            file=sys.stderr,
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
