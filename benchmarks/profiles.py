"""`--extra-profile NAME:ITER:LS[:FRAMES[:LOOP[:IMPL]]]`: benchmark-only physics profiles.

ITER / LS: solver and line-search iterations ("-" keeps the model's value);
FRAMES: plane/capsule contact frames, "c" (default) or "mjx";
LOOP: the solver's loop, "while" (default) or "scan" (envs/solver_loop.py);
IMPL: MJX's backend, "jax" (default) or "warp" (needs warp-lang).
"""

import argparse

import envs
from mbvd_jax.cli import UsageError


def add_extra_profile_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--extra-profile",
        action="append",
        default=[],
        metavar="NAME:ITER:LS[:FRAMES[:LOOP[:IMPL]]]",
        help="also register a profile: solver iterations, line-search iterations "
        "('-': the model's), contact frames (c or mjx), solver loop (while or scan), "
        "backend (jax or warp)",
    )


def register_extra_profiles(specs: list[str]) -> list[str]:
    """Add each ``NAME:ITER:LS[:FRAMES[:LOOP[:IMPL]]]`` to ``envs.PROFILES``; returns the names."""

    def count(text: str) -> int | None:
        return None if text == "-" else int(text)

    names = []
    for spec in specs:
        try:
            name, iters, ls, *rest = spec.split(":")
            if len(rest) > 3:
                raise ValueError(spec)
            frames, loop, impl = [*rest, "", "", ""][:3]
            profile = envs.PhysicsProfile(
                name,
                iterations=count(iters),
                ls_iterations=count(ls),
                capsule_frames=frames or "c",
                solver_loop=loop or "while",
                impl=impl or "jax",
            )
        except ValueError:
            raise UsageError(
                f"--extra-profile {spec!r}: expected NAME:ITER:LS[:FRAMES[:LOOP[:IMPL]]] with "
                "FRAMES c or mjx, LOOP while or scan and IMPL jax or warp, e.g. p1_4:1:4, "
                "mjx_frames:-:-:mjx, p3_4s:3:4:c:scan or warp:4:8:c:while:warp"
            ) from None
        envs.PROFILES[name] = profile
        names.append(name)
    return names
