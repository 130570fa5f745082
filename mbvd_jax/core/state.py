"""Containers of the training carry (one run; runs are a leading vmapped axis)."""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

from mbvd_jax.core.normalize import NormStats
from mbvd_jax.core.replay import EpisodeBuffer


@struct.dataclass
class HyperParams:
    """The sweepable hyperparameters of one run, as traced scalars.

    Every field mirrors a config field marked sweepable; a sweep gives each run
    of the vmapped axis its own values in one compiled program.
    """

    lr: jnp.ndarray
    grad_clip: jnp.ndarray
    gamma: jnp.ndarray
    reward_scale: jnp.ndarray
    td_lambda: jnp.ndarray
    target_update_episodes: jnp.ndarray
    eps_start: jnp.ndarray
    eps_finish: jnp.ndarray
    eps_anneal_steps: jnp.ndarray
    kl_alpha: jnp.ndarray
    w_rc: jnp.ndarray
    w_rc_prior: jnp.ndarray
    w_kl: jnp.ndarray
    w_kl_std: jnp.ndarray
    w_fa: jnp.ndarray
    horizon_target: jnp.ndarray
    w_horizon: jnp.ndarray
    horizon: jnp.ndarray  # int32: the steps a fixed-horizon run aggregates


# Config section of each HyperParams field (its dotted name is SECTION.field).
HYPER_SECTIONS = {
    "lr": "train",
    "grad_clip": "train",
    "gamma": "train",
    "reward_scale": "train",
    "td_lambda": "train",
    "target_update_episodes": "train",
    "eps_start": "train",
    "eps_finish": "train",
    "eps_anneal_steps": "train",
    "kl_alpha": "mbvd",
    "w_rc": "mbvd",
    "w_rc_prior": "mbvd",
    "w_kl": "mbvd",
    "w_kl_std": "mbvd",
    "w_fa": "mbvd",
    "horizon_target": "mbvd",
    "w_horizon": "mbvd",
    "horizon": "mbvd",
}


def hyper_from_config(cfg) -> HyperParams:
    """Scalars of one run from a (sweep-point) config."""
    vals = {}
    for name, section in HYPER_SECTIONS.items():
        v = getattr(getattr(cfg, section), name)
        dtype = jnp.int32 if isinstance(v, int) and not isinstance(v, bool) else jnp.float32
        vals[name] = jnp.asarray(v, dtype)
    return HyperParams(**vals)


def epsilon_at(hp: HyperParams, env_steps) -> jnp.ndarray:
    """Linear annealing from eps_start to eps_finish over eps_anneal_steps env steps."""
    frac = jnp.minimum(env_steps.astype(jnp.float32) / hp.eps_anneal_steps, 1.0)
    return hp.eps_start + frac * (hp.eps_finish - hp.eps_start)


@struct.dataclass
class TrainState:
    """Everything one run carries from iteration to iteration.

    ``params``/``target_params`` are dicts with ``agent``, ``mixer`` and, for
    algorithms with an aggregator, ``world_model``.
    """

    params: Any
    target_params: Any
    opt_state: Any
    buffer: EpisodeBuffer
    norm: NormStats | None
    hp: HyperParams
    key: jnp.ndarray
    env_steps: jnp.ndarray  # int32 []
    episodes: jnp.ndarray  # int32 []
    updates: jnp.ndarray  # int32 []
    last_sync: jnp.ndarray  # int32 [] episodes at the last target update
    # train.collect=rolling: the envs and their episodes in progress (core/rolling.py).
    rolling: Any = None
