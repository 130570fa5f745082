"""Algorithms as data: each is a mixer plus where the mixer's extra state comes from."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AlgoSpec:
    """One value-decomposition variant.

    Attributes:
      mixer: name in ``mbvd_jax.core.networks.MIXERS``.
      aggregate: what the rollout aggregator reads, or None for no aggregator:
        ``"imagine"`` (k imagined latents, MBVD), ``"real_states"`` (the stored
        next k global states, QMIX-RS) or ``"real_latents"`` (posterior latents
        of the real next k steps, QMIX-LS).
      world_model: whether the posterior/prior VAEs are trained (their losses
        join the total loss).
      summary: one line for ``--help``.
    """

    mixer: str
    aggregate: str | None
    world_model: bool
    summary: str


ALGOS: dict[str, AlgoSpec] = {
    "vdn": AlgoSpec("vdn", None, False, "VDN: sum of agent utilities"),
    "qmix": AlgoSpec("qmix", None, False, "QMIX: monotonic hypernetwork mixer on the state"),
    "mbvd": AlgoSpec(
        "qmix", "imagine", True, "MBVD: QMIX whose mixer also sees k imagined latent steps"
    ),
    "qmix_rs": AlgoSpec(
        "qmix", "real_states", False, "ablation: aggregate the real next-k global states"
    ),
    "qmix_ls": AlgoSpec(
        "qmix",
        "real_latents",
        True,
        "ablation: aggregate posterior latents of the real next k steps",
    ),
}


def get_algo(name: str) -> AlgoSpec:
    if name not in ALGOS:
        raise ValueError(f"unknown algorithm {name!r}; valid: {', '.join(sorted(ALGOS))}")
    return ALGOS[name]
