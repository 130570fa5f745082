"""`--extra-profile NAME:ITER:LS`: benchmark-only solver profiles beside `envs.PROFILES`."""

import argparse

import envs


def add_extra_profile_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--extra-profile",
        action="append",
        default=[],
        metavar="NAME:ITER:LS",
        help="also register a solver profile (iterations, line-search iterations)",
    )


def register_extra_profiles(specs: list[str]) -> list[str]:
    """Add each ``NAME:ITER:LS`` to ``envs.PROFILES``; returns the names."""
    names = []
    for spec in specs:
        try:
            name, iters, ls = spec.split(":")
            profile = envs.PhysicsProfile(name, iterations=int(iters), ls_iterations=int(ls))
        except ValueError:
            raise SystemExit(
                f"--extra-profile {spec!r}: expected NAME:ITER:LS, e.g. p1_4:1:4"
            ) from None
        envs.PROFILES[name] = profile
        names.append(name)
    return names
