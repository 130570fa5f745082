"""`--extra-profile NAME:ITER:LS[:FRAMES]`: benchmark-only profiles beside `envs.PROFILES`.

ITER / LS: solver and line-search iterations ("-" keeps the model's value);
FRAMES: plane/capsule contact frames, "c" (default) or "mjx".
"""

import argparse

import envs


def add_extra_profile_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--extra-profile",
        action="append",
        default=[],
        metavar="NAME:ITER:LS[:FRAMES]",
        help="also register a profile: solver iterations, line-search iterations "
        "('-': the model's), contact frames (c or mjx)",
    )


def register_extra_profiles(specs: list[str]) -> list[str]:
    """Add each ``NAME:ITER:LS[:FRAMES]`` to ``envs.PROFILES``; returns the names."""

    def count(text: str) -> int | None:
        return None if text == "-" else int(text)

    names = []
    for spec in specs:
        try:
            name, iters, ls, *frames = spec.split(":")
            if len(frames) > 1:
                raise ValueError(spec)
            profile = envs.PhysicsProfile(
                name,
                iterations=count(iters),
                ls_iterations=count(ls),
                capsule_frames=frames[0] if frames else "c",
            )
        except ValueError:
            raise SystemExit(
                f"--extra-profile {spec!r}: expected NAME:ITER:LS[:FRAMES] with FRAMES "
                "c or mjx, e.g. p1_4:1:4 or mjx_frames:-:-:mjx"
            ) from None
        envs.PROFILES[name] = profile
        names.append(name)
    return names
