"""Shared command-line plumbing: one-line errors and config assembly."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mbvd_jax import config as C

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

# The share of GPU memory XLA may use, unless the user sets it. JAX's default, 0.75,
# leaves a quarter of the card idle, and these programs are the card's only user; 0.9
# leaves room for what allocates outside XLA (the CUDA context, Warp's kernels). It is
# not a cure for a program that does not fit: 32 MBVD seeds x 16 envs with remat asked
# for 46.86 GiB of scratch at 0.75 of an H100 and 54.38 GiB at 0.9, out of memory both
# times (docs/benchmarks.md).
DEVICE_MEMORY_FRACTION = "0.9"


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are a single line (no usage dump)."""

    def error(self, message):
        raise UsageError(message)


def run_main(main, argv=None) -> int:
    """Call ``main(argv)``, turning user errors into one line on stderr and exit code 2.

    Sets ``XLA_PYTHON_CLIENT_MEM_FRACTION`` to :data:`DEVICE_MEMORY_FRACTION` unless it is
    set: the GPU backend reads it when it starts, after this.
    """
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", DEVICE_MEMORY_FRACTION)
    try:
        return main(argv) or 0
    except (UsageError, C.ConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def preset_files(env_name: str, algo: str) -> list[Path]:
    """The repository's scenario and algorithm YAMLs that apply, if present."""
    safe_name = env_name.replace("|", "_")
    files = [CONFIG_DIR / "algo" / f"{algo}.yaml", CONFIG_DIR / "env" / f"{safe_name}.yaml"]
    return [f for f in files if f.is_file()]


def assemble_config(
    *,
    env_name: str | None,
    algo: str | None,
    config_files: list[str],
    sets: list[str],
    sweeps: list[str],
    extra: dict,
) -> C.Config:
    """Defaults < algo and scenario presets < --config files, in order < flags < --set < --sweep."""
    user: dict = {}
    for path in config_files:
        user = C.merge(user, C.load_yaml(path))
    env_section = user.get("env") or {}
    if not isinstance(env_section, dict):
        raise C.ConfigError(f"env: expected a mapping such as {{name: ...}}, got {env_section!r}")
    algo = algo or user.get("algo") or C.Config().algo
    env_name = env_name or env_section.get("name") or C.EnvConfig().name
    # Checked here, before the names pick preset files.
    for field, value in (("algo", algo), ("env.name", env_name)):
        if not isinstance(value, str):
            raise C.ConfigError(f"{field}: expected a name (a string), got {value!r}")
    data: dict = {}
    for f in preset_files(env_name, algo):
        data = C.merge(data, C.load_yaml(f))
    data = C.merge(data, user)
    data = C.set_dotted(data, "algo", algo)
    data = C.set_dotted(data, "env.name", env_name)
    for key, value in extra.items():
        if value is not None:
            data = C.set_dotted(data, key, value)
    for text in sets:
        key, value = C.parse_assignment(text)
        data = C.set_dotted(data, key, value)
    if sweeps:
        sweep = data.get("sweep") or {}
        if not isinstance(sweep, dict):
            raise C.ConfigError(f"sweep: expected a mapping of dotted keys to lists, got {sweep!r}")
        sweep = dict(sweep)
        for text in sweeps:
            key, values = C.parse_sweep(text)
            sweep[key] = values
        data["sweep"] = sweep
    return C.from_dict(data)
