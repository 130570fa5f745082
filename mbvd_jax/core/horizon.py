"""Adaptive rollout horizon: the world model's own uncertainty picks k per state.

Every rollout imagines K = ``mbvd.max_horizon`` steps, so shapes stay static and
the update stays one compiled program. An estimate ``u_i`` of how far imagined
step i (i = 1..K) of the rollout from (episode, step) t is from the real latent
of t+i decides how many steps the aggregator reads: the horizon j(t) ends before
the first step whose estimate passes a threshold. The aggregator's GRU holds its
state over the steps past j(t); it reads the furthest step first, from zeros, so
a rollout cut at j gives exactly the aggregate of a fixed k = j rollout
(:func:`masked_aggregate`). Described in docs/mbvd.md.

Shapes: K imagined steps, E heads, ``...`` the rollouts' leading axes
(``[T+1, B]`` in the learner), Z joint latent, M prior trunk width, S state size.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from mbvd_jax.core.world_model_losses import masked_mean

# The error predictor regresses log(distance + eps): latents are O(1), and eps keeps the
# log finite where a rollout lands on the real latent.
LOG_ERR_EPS = 1e-3


class ErrorHead(nn.Module):
    """Predicted log imagination error of each imagined step (``WorldModel.log_error``).

    One hidden layer on (s_hat_t, imagined latent i, one-hot of i), the first
    layer written as its three partial products so that neither s_hat_t nor the
    one-hot is broadcast over the K steps before the matmul.
    """

    mlp_dim: int
    steps: int

    @nn.compact
    def __call__(self, latent0, latents):
        """``latent0 [..., Z]``, ``latents [K, ..., Z]`` (steps 1..K) ``-> [K, ...]``."""
        step_bias = self.param("step_bias", nn.initializers.zeros, (self.steps, self.mlp_dim))
        x = nn.Dense(self.mlp_dim, name="start")(latent0)
        x = x + nn.Dense(self.mlp_dim, use_bias=False, name="step_latent")(latents)
        x = x + step_bias.reshape((self.steps,) + (1,) * (latents.ndim - 2) + (self.mlp_dim,))
        return nn.Dense(1, name="out")(nn.relu(x))[..., 0]


class PriorHeads(nn.Module):
    """E linear mean heads on the prior trunk's output, each with its own weights
    (``heads.kernel [E, M, Z]``); ``[..., M] -> [E, ..., Z]``."""

    num_heads: int
    out: int

    @nn.compact
    def __call__(self, x):
        heads = nn.vmap(
            nn.Dense,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_heads,
        )
        return heads(self.out, name="heads")(x)


@struct.dataclass
class Rollout:
    """What the estimators and the cut read of one batch of rollouts.

    Attributes:
      seq: ``[K+1, ..., Z]`` imagined latents, ``seq[0]`` = s_hat_t.
      err: ``[K+1, ...]`` distance of ``seq[i]`` to the posterior mean of t+i (no gradient).
      pair: ``[K+1, ...]`` bool, steps t and t+i both filled (where ``err`` is measured).
      valid: ``[...]`` bool, filled steps t.
      features: ``[K, ..., M]`` prior trunk output of each imagined step (ensemble only).
      real_features: ``[..., M]`` prior trunk output of the real (s_hat_{t-1}, u_{t-1}).
      real_target: ``[..., Z]`` posterior mean of t, what the prior at t predicts.
      real_mask: ``[...]`` bool, the prior terms' mask (t and t-1 filled).
    """

    seq: jax.Array
    err: jax.Array
    pair: jax.Array
    valid: jax.Array
    features: Any
    real_features: Any
    real_target: jax.Array
    real_mask: jax.Array


def error_estimate(module, params, r: Rollout):
    """Learned predictor: ``(u [K, ...], loss)``, u the predicted distance of each step.

    The head reads stop-gradient latents and regresses the stop-gradient log of the
    measured error, so its loss trains the head alone.
    """
    sg = jax.lax.stop_gradient
    log_pred = module.apply(params, sg(r.seq[0]), sg(r.seq[1:]), method="log_error")
    target = jnp.log(sg(r.err[1:]) + LOG_ERR_EPS)
    loss = masked_mean(jnp.square(log_pred - target), r.pair[1:])
    return sg(jnp.exp(log_pred)), loss


def disagreement(means):
    """``means [E, ..., Z] -> [...]``: norm of the heads' standard deviation over Z.

    The variance is taken of the differences to head 0, so identical heads give
    exactly zero (a plain mean of E equal floats need not round back to them).
    """
    delta = means - means[:1]
    var = jnp.mean(jnp.square(delta), 0) - jnp.square(jnp.mean(delta, 0))
    return jnp.sqrt(jnp.maximum(var, 0.0).sum(-1))


def ensemble_estimate(module, params, r: Rollout):
    """Ensemble of prior mean heads: ``(u [K, ...], loss)``.

    Step i's disagreement is that of the heads on the trunk output that made
    latent i; errors of successive steps add, so u_i is the root of the summed
    squared disagreements of steps 1..i. Each head regresses the posterior mean of
    t from the (stop-gradient) trunk output of the real pair: the heads' loss
    trains the heads alone, and heads that share data but not their initial
    weights keep disagreeing where the trunk's output is unlike the real pairs'.
    """
    sg = jax.lax.stop_gradient
    heads = lambda x: module.apply(params, sg(x), method="ensemble_means")
    spread = disagreement(heads(r.features))
    u = jnp.sqrt(jnp.cumsum(jnp.square(spread), axis=0))
    sq = jnp.square(heads(r.real_features) - sg(r.real_target))  # [E, ..., Z]
    loss = masked_mean(jnp.moveaxis(sq, 0, -2), r.real_mask)
    return sg(u), loss


@dataclass(frozen=True)
class Estimator:
    """One uncertainty estimate of imagined steps.

    Attributes:
      estimate: ``(module, params, Rollout) -> (u [K, ...], loss [])``.
      world_model_fields: ``MBVDConfig -> dict`` of the ``WorldModel`` fields it needs.
      features: whether it reads the prior trunk's output (``Rollout.features``).
    """

    estimate: Callable
    world_model_fields: Callable
    features: bool


ESTIMATORS: dict[str, Estimator] = {
    "error": Estimator(error_estimate, lambda c: {"error_head_steps": c.max_horizon}, False),
    "ensemble": Estimator(ensemble_estimate, lambda c: {"prior_heads": c.ensemble_size}, True),
}


@dataclass(frozen=True)
class AdaptiveHorizon:
    """Static options of the adaptive horizon (the learner holds None in fixed mode).

    The horizon imagined, K, is the rollout's length; the mean chosen horizon is a
    traced hyperparameter (``HyperParams.horizon_target``).
    """

    estimate: str  # a key of ESTIMATORS

    @property
    def estimator(self) -> Estimator:
        return ESTIMATORS[self.estimate]


def threshold(values, valid, level):
    """The ``level`` quantile of ``values [J, ...]`` pooled over the valid ``[...]``.

    The ``round(level * count)``-th smallest valid value, so that that many values
    lie at or below it (ties aside); -inf when that is none.
    """
    if values.shape[0] == 0:
        return jnp.asarray(-jnp.inf, values.dtype)
    pooled = jnp.where(valid, values, jnp.inf).reshape(-1)
    count = jnp.clip(level, 0.0, 1.0) * values.shape[0] * valid.sum()
    rank = jnp.round(count).astype(jnp.int32)
    ordered = jnp.sort(pooled)
    return jnp.where(rank > 0, ordered[jnp.maximum(rank - 1, 0)], -jnp.inf)


def choose_horizon(u, valid, target):
    """Per-state horizons from estimates ``u [K, ...]``; ``-> (horizon [...] int32, keep)``.

    ``keep [K+1, ...]`` bool marks the latents the aggregator reads: s_hat_t and
    steps 1..j. Step 1 is always read (the shortest fixed horizon is 1). A state's
    later steps end before the first whose estimate passes the threshold, which is
    the quantile of the batch's estimates of steps 2..K that leaves a fraction
    ``(target - 1) / (K - 1)`` of them below it: the mean horizon over the valid
    states is then ``target`` (up to rounding and ties), whatever the estimate's
    scale, which the world model's training changes several-fold.
    """
    K = u.shape[0]
    # Stopping at the first step past the threshold is counting the steps whose running
    # maximum stays below it; the quantile of running maxima then sets the mean count.
    envelope = jax.lax.cummax(u, axis=0)[1:]
    level = (target - 1.0) / max(K - 1, 1)
    later = envelope <= threshold(envelope, valid, level)
    keep = jnp.concatenate([jnp.ones((2, *u.shape[1:]), bool), later])
    return 1 + later.sum(0, dtype=jnp.int32), keep


def masked_aggregate(cell_params, state_dim: int, seq, keep):
    """The aggregator's GRU over ``seq [K+1, ..., D]`` where ``keep [K+1, ...]``; ``-> [..., S]``.

    ``cell_params``: the ``aggregator`` parameters, one GRU cell's (the aggregator
    scans that cell with its parameters broadcast). It reads seq[K] first and
    seq[0] last, from zeros, and holds its state where a step is not kept. The
    kept steps are 0..j, so the held ones come first: the state stays zeros until
    seq[j], and the result is the fixed k = j aggregate. Steps not kept get no
    gradient (``where`` passes none to the branch it drops), and their inputs are
    zeroed before the cell: a zero cotangent times an infinite step's Jacobian would
    be NaN, which the fixed k = j rollout, computing no such step, cannot give.
    """
    seq = jnp.where(keep[..., None], seq, jnp.zeros((), seq.dtype))
    cell = nn.GRUCell(features=state_dim)
    variables = {"params": cell_params}

    def step(h, inputs):
        x, k = inputs
        new, _ = cell.apply(variables, h, x)
        return jnp.where(k[..., None], new, h), None

    h0 = jnp.zeros((*seq.shape[1:-1], state_dim), seq.dtype)
    h, _ = jax.lax.scan(step, h0, (seq, keep), reverse=True)
    return h


def masked_corr(x, y, mask):
    """Pearson correlation of ``x`` and ``y`` over ``mask`` (same shapes); NaN if undefined."""
    m = mask.astype(x.dtype)
    n = jnp.maximum(m.sum(), 1.0)
    dx = (x - (x * m).sum() / n) * m
    dy = (y - (y * m).sum() / n) * m
    vx, vy = jnp.sum(dx * dx), jnp.sum(dy * dy)
    ok = (vx > 0) & (vy > 0)
    return jnp.where(ok, jnp.sum(dx * dy) / jnp.sqrt(jnp.where(ok, vx * vy, 1.0)), jnp.nan)


def horizon_metrics(horizon, u, r: Rollout) -> dict:
    """Mean and std of the chosen horizon over the valid states; correlation of the
    estimate with the measured error, pooled (``horizon_corr``) and per step i
    (``horizon_corr_{i}``), over the pairs where the error is measured."""
    h = horizon.astype(jnp.float32)
    mean = masked_mean(h, r.valid)
    out = {
        "horizon_mean": mean,
        "horizon_std": jnp.sqrt(masked_mean(jnp.square(h - mean), r.valid)),
        "horizon_corr": masked_corr(u, r.err[1:], r.pair[1:]),
    }
    for i in range(1, u.shape[0] + 1):
        out[f"horizon_corr_{i}"] = masked_corr(u[i - 1], r.err[i], r.pair[i])
    return out


def cut_rollout(module, params, r: Rollout, spec: AdaptiveHorizon, target):
    """``(s_roll [..., S], estimator loss [], metrics)`` of rollouts cut per state.

    ``module``, ``params``: the ``WorldModel`` and its variables; ``target``: the
    mean horizon (may be traced). The cut is a discrete choice from stop-gradient
    estimates: the TD loss reaches the imagined latents of the kept steps only, as
    in a fixed rollout of each state's horizon, and never the estimator.
    """
    u, loss = spec.estimator.estimate(module, params, r)
    horizon, keep = choose_horizon(u, r.valid, target)
    s_roll = masked_aggregate(params["params"]["aggregator"], module.state_dim, r.seq, keep)
    return s_roll, loss, horizon_metrics(horizon, u, r)
