"""Running mean/variance of the stored state (observations are gathers of it).

The statistics are those of the vector replay stores, the env's observed state
(``obs_state``). Normalising it once and gathering observations from the
normalised vector gives each observation entry the statistics of the state
entry it is. The mixer's global state is the observed state clipped (only
walker2d's joint velocities, to +-10, envs/layout.py); it is standardised with
the same statistics after that clip, so its clipped entries stop at
``(10 - mean) / std`` of the raw velocities rather than being rescaled by
statistics of their own (the same as clipping the normalised vector at the
normalised bounds, since the map is increasing). The statistics live in the
training state, so checkpoints carry them.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

CLIP = 10.0


@struct.dataclass
class NormStats:
    """Running moments of a feature vector of size S (parallel Welford)."""

    mean: jnp.ndarray  # [S]
    var: jnp.ndarray  # [S]
    count: jnp.ndarray  # [] float32


def norm_init(size: int) -> NormStats:
    return NormStats(jnp.zeros(size), jnp.ones(size), jnp.zeros((), jnp.float32))


def norm_update(stats: NormStats, x: jnp.ndarray, mask: jnp.ndarray) -> NormStats:
    """Merge the rows of ``x [..., S]`` where ``mask [...]`` holds into ``stats``."""
    x = x.reshape(-1, x.shape[-1]).astype(jnp.float32)
    w = mask.reshape(-1).astype(jnp.float32)
    n_b = w.sum()
    mean_b = (w[:, None] * x).sum(0) / jnp.maximum(n_b, 1.0)
    var_b = (w[:, None] * (x - mean_b) ** 2).sum(0) / jnp.maximum(n_b, 1.0)
    total = stats.count + n_b
    delta = mean_b - stats.mean
    frac = n_b / jnp.maximum(total, 1.0)
    mean = stats.mean + delta * frac
    # A fresh tracker has var=1 as a placeholder; it must not leak into the merge.
    m_a = jnp.where(stats.count > 0, stats.var * stats.count, 0.0)
    m2 = m_a + var_b * n_b + delta**2 * stats.count * frac
    var = jnp.where(total > 0, m2 / jnp.maximum(total, 1.0), stats.var)
    return NormStats(mean=jnp.where(n_b > 0, mean, stats.mean), var=var, count=total)


def normalize(stats: NormStats | None, x: jnp.ndarray) -> jnp.ndarray:
    """Standardise ``x [..., S]`` (identity when ``stats`` is None), clipped to +-CLIP."""
    x = x.astype(jnp.float32)
    if stats is None:
        return x
    z = (x - stats.mean) / jnp.sqrt(stats.var + 1e-8)
    return jnp.clip(z, -CLIP, CLIP)
