"""Argument checks shared by the benchmark scripts.

Bad input ends a benchmark before anything compiles, with one line naming the
problem and the valid choices, and exit code 2.
"""

import argparse

# The package's own one-line parser and error plumbing: a script's
# `sys.exit(run_main(main))` prints `error: ...` and exits 2 for any UsageError or
# ConfigError, as the package's CLIs do.
from mbvd_jax.cli import OneLineParser as Parser
from mbvd_jax.cli import UsageError, run_main

__all__ = [
    "Parser",
    "UsageError",
    "check_choices",
    "check_profiles",
    "check_scenarios",
    "positive_int",
    "run_main",
]


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def check_scenarios(parser: argparse.ArgumentParser, flag: str, names) -> None:
    """Refuse a scenario envs.make would not build (its message lists the valid ones)."""
    import envs  # here, so scripts that check no names do not import MJX

    for name in names:
        try:
            envs.resolve(name)
        except ValueError as err:
            parser.error(f"{flag} {name}: {str(err).splitlines()[0]}")


def check_profiles(parser: argparse.ArgumentParser, flag: str, names) -> None:
    """Refuse a physics profile that is unknown or whose backend is missing.

    ``None`` (a robot's own default profile) is always valid. Call after
    profiles.register_extra_profiles, so the extra profiles count as known.
    """
    import envs

    scenario = envs.resolve(envs.list_scenarios()[0])
    for name in names:
        if name is None:
            continue
        try:
            envs.validate(scenario, {"physics": name})
        except ValueError as err:
            parser.error(f"{flag} {name}: {str(err).splitlines()[0]}")


def check_choices(parser: argparse.ArgumentParser, flag: str, names, valid) -> None:
    """Refuse names outside ``valid``, listing the valid ones."""
    bad = [n for n in names if n not in valid]
    if bad:
        parser.error(f"{flag}: unknown {', '.join(map(str, bad))}; valid: {', '.join(valid)}")
