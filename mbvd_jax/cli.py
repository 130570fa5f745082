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


def prng_seed(text: str) -> int:
    """An argparse type: a PRNG seed, an integer in [0, 2**32) (JAX keys take 32 bits)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"a seed must be in [0, 2**32), got {value}")
    return value


def _check_can_make(folder: Path, flag: str, path: Path) -> None:
    """UsageError naming ``flag`` unless ``folder`` exists or can be made (its nearest
    existing ancestor is a writable folder); makes nothing."""
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"{flag} {path}: cannot make folder {folder} ({existing} is a file)")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: folder {existing} is not writable")


def prepare_output_file(path: str | Path, flag: str) -> Path:
    """Check, before any work, that ``path`` can be written as a file.

    Makes nothing: the writer makes the missing folders once there is something to
    write, so a command that fails later leaves no empty folder behind. Raises
    UsageError naming ``flag`` when the path is a directory, a file stands where a
    folder must be, or the nearest existing folder is not writable.
    """
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{flag} {path} is a directory, not a file")
    _check_can_make(path.parent, flag, path)
    return path


def prepare_output_folder(path: str | Path, flag: str) -> Path:
    """Check, before any work, that ``path`` is a folder or can be made one; makes
    nothing (as :func:`prepare_output_file`)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {path} is a file, not a folder")
    _check_can_make(path, flag, path)
    return path


def check_seed_index(index: int, num_runs: int) -> int:
    """UsageError unless ``index`` picks one of a run directory's ``num_runs`` runs."""
    if not 0 <= index < num_runs:
        raise UsageError(
            f"--seed-index {index} is out of range: the run holds {num_runs} runs "
            f"(0..{num_runs - 1})"
        )
    return index


def check_at_least(flag: str, value: int | None, low: int) -> None:
    """UsageError unless ``value`` (a flag's, None when not given) is at least ``low``;
    for flags that set no config field (a field's own bounds check the others)."""
    if value is not None and value < low:
        raise UsageError(f"{flag} must be >= {low}, got {value}")


STEP_NEEDS_RESUME = "--step needs --resume (it picks the checkpoint to continue from)"


def check_run_dir(run_dir: Path) -> Path:
    """UsageError unless ``run_dir`` is a directory holding a run (its config.yaml)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise UsageError(f"run directory {run_dir} is a file, not a directory")
    if not run_dir.is_dir():
        raise UsageError(f"run directory {run_dir} not found")
    if not (run_dir / "config.yaml").is_file():
        raise UsageError(f"{run_dir} holds no run (no config.yaml)")
    return run_dir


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


def scenario_config(name: str) -> dict:
    """``{dotted config field: value}`` that scenario ``name`` sets where the user
    does not: its own episode limit (SMAX's 100), and the feasible-action head
    for scenarios with action masks (the paper's FA loss). {} for an unknown name
    (make_env reports it)."""
    import envs

    try:
        limit = envs.scenario_defaults(name)["episode_limit"]
        masked = envs.scenario_has_action_masks(name)
    except ValueError:
        return {}
    return {"env.episode_limit": limit, **({"mbvd.fa_head": True} if masked else {})}


def with_scenario_defaults(data: dict, env_name: str) -> dict:
    """``data`` (a nested config mapping) with the scenario's own defaults
    (:func:`scenario_config`) where it sets none: below everything the user gave."""
    for key, value in scenario_config(env_name).items():
        if C.get_dotted(data, key) is None:
            data = C.set_dotted(data, key, value)
    return data


def _first_given(*values):
    return next(v for v in values if v is not None)


def assemble_config(
    *,
    env_name: str | None,
    algo: str | None,
    config_files: list[str],
    sets: list[str],
    sweeps: list[str],
    extra: dict,
    flags: dict[str, str] | None = None,
) -> C.Config:
    """Defaults < --config files, in order < flags < --set < --sweep.

    ``extra``: ``{dotted field: value}`` of the flags, None where not given; ``flags``:
    ``{dotted field: flag}``, so an error in a field a flag set names the flag.
    """
    user: dict = {}
    for path in config_files:
        user = C.merge(user, C.load_yaml(path))
    env_section = user.get("env") or {}
    if not isinstance(env_section, dict):
        raise C.ConfigError(f"env: expected a mapping such as {{name: ...}}, got {env_section!r}")
    # A name given but empty is an error, not a request for the default.
    algo = _first_given(algo, user.get("algo"), C.Config().algo)
    env_name = _first_given(env_name, env_section.get("name"), C.EnvConfig().name)
    # Checked here, before anything is built from them.
    for field, value in (("algo", algo), ("env.name", env_name)):
        if not isinstance(value, str) or not value.strip():
            raise C.ConfigError(f"{field}: expected a name (a non-empty string), got {value!r}")
    data = user
    data = C.set_dotted(data, "algo", algo)
    data = C.set_dotted(data, "env.name", env_name)
    for key, value in extra.items():
        if value is not None:
            data = C.set_dotted(data, key, value)
    by_flag = {k: f for k, f in (flags or {}).items() if extra.get(k) is not None}
    for text in sets:
        key, value = C.parse_assignment(text)
        data = C.set_dotted(data, key, value)
        by_flag.pop(key, None)  # --set, later, gave this field its value
    data = with_scenario_defaults(data, env_name)
    if sweeps:
        sweep = data.get("sweep") or {}
        if not isinstance(sweep, dict):
            raise C.ConfigError(f"sweep: expected a mapping of dotted keys to lists, got {sweep!r}")
        sweep = dict(sweep)
        for text in sweeps:
            key, values = C.parse_sweep(text)
            sweep[key] = values
        data["sweep"] = sweep
    return C.from_dict(data, by_flag)
