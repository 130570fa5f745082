"""Argument checks and output helpers shared by the benchmark scripts.

Bad input ends a benchmark before anything compiles, with one line naming the
problem and the valid choices, and exit code 2: the scripts parse with
`mbvd_jax.cli.OneLineParser` and run under `mbvd_jax.cli.run_main`, as the
package's CLIs do.
"""

import argparse
import json


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def add_overrides(parser: argparse.ArgumentParser, help: str) -> None:
    """``--set KEY=VALUE ...`` (into ``args.sets``): config overrides, dotted keys."""
    parser.add_argument("--set", nargs="+", default=[], dest="sets", metavar="KEY=VALUE", help=help)


def check_epsilons(parser: argparse.ArgumentParser, flag: str, values) -> None:
    """Refuse an exploration rate outside [0, 1]."""
    bad = [e for e in values if not 0.0 <= e <= 1.0]
    if bad:
        parser.error(f"{flag}: {bad[0]} is not in [0, 1]")


def _check_each(parser: argparse.ArgumentParser, flag: str, names, check) -> None:
    """Refuse the first name ``check`` raises ValueError for, with its first line."""
    for name in names:
        try:
            check(name)
        except ValueError as err:
            parser.error(f"{flag} {name}: {str(err).splitlines()[0]}")


def check_scenarios(parser: argparse.ArgumentParser, flag: str, names) -> None:
    """Refuse a scenario envs.make would not build (its message lists the valid ones)."""
    import envs  # here, so scripts that check no names do not import MJX

    _check_each(parser, flag, names, envs.resolve)


def check_profiles(parser: argparse.ArgumentParser, flag: str, names) -> None:
    """Refuse a physics profile that is unknown or whose backend is missing.

    ``None`` (a robot's own default profile) is always valid. Call after
    profiles.register_extra_profiles, so the extra profiles count as known.
    """
    import envs

    scenario = envs.resolve(envs.list_scenarios()[0])
    named = [n for n in names if n is not None]
    _check_each(parser, flag, named, lambda n: envs.validate(scenario, {"physics": n}))


def check_choices(parser: argparse.ArgumentParser, flag: str, names, valid) -> None:
    """Refuse names outside ``valid``, listing the valid ones."""
    bad = [n for n in names if n not in valid]
    if bad:
        parser.error(f"{flag}: unknown {', '.join(map(str, bad))}; valid: {', '.join(valid)}")


def device_header() -> dict:
    """The first JSON line of a benchmark's output: the device, JAX, host and date."""
    import platform
    import time

    import jax

    dev = jax.devices()[0]
    return {
        "device": dev.device_kind,
        "platform": dev.platform,
        "jax": jax.__version__,
        "host": platform.node(),
        "date": time.strftime("%Y-%m-%d"),
    }


def write_json(path: str | None, header: dict, rows: list[dict]) -> None:
    """``{"header", "rows"}`` to ``path`` (nothing without one); rewritten after every
    row, so a run cut off by a time limit keeps what it measured."""
    if path:
        with open(path, "w") as f:
            json.dump({"header": header, "rows": rows}, f, indent=1)
