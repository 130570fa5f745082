"""The world model's part of the loss for a batch of episodes (docs/mbvd.md).

:func:`world_model_forward` is the whole of it, in the paper's order:

1. the posterior q(s_hat_t | h_t), its reconstruction of h_t and the FA loss
   (:func:`posterior_terms`);
2. the prior p(s_hat_t | s_hat_{t-1}, u_{t-1}) on the real pairs, its two
   reconstructions and the balanced KL (:func:`prior_terms`);
3. the aggregator's input sequence: the k-step imagined rollout under the greedy
   policy (mbvd), or the real next-k states / latents of the RS / LS ablations,
   with the imagination errors against the real latents (:func:`rollout_sequence`);
4. the GRU aggregate s_roll, over every step, or over the steps the adaptive
   horizon keeps (:func:`aggregate_rollout`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from mbvd_jax.core.horizon import AdaptiveHorizon, Rollout, cut_rollout, masked_aggregate
from mbvd_jax.core.imagination import MODES, WorldModel, future_window, imagine
from mbvd_jax.core.world_model_losses import (
    action_reconstruction_loss,
    balanced_kl,
    bce_with_logits,
    kl_to_standard_normal,
    masked_mean,
    reparameterize,
)

PRIOR_INPUTS = ("sample", "mean")

sg = jax.lax.stop_gradient


@dataclass(frozen=True)
class RolloutSpec:
    """The static options of :func:`world_model_forward` (hashable).

    Attributes:
      mode: ``"imagine"`` (mbvd), ``"real_states"`` (qmix_rs), ``"real_latents"`` (qmix_ls).
      horizon: k, the steps aggregated (with ``adaptive`` or ``per_run_horizon``: the
        steps imagined, K).
      action_loss: ``"ce"`` or ``"mse"`` for the prior's action decoders.
      prior_input: what the prior reads as s_hat_{t-1} in its losses: ``"sample"`` (the
        spec: a reparameterised posterior sample) or ``"mean"`` (the posterior mean, the
        same input the rollout feeds it).
      td_through_prior: whether gradients of ``s_roll`` reach the prior's weights through
        the rollout (the spec: yes).
      td_through_encoder: whether gradients of ``s_roll`` reach the posterior encoder
        through the start latents of the rollout (``imagine``) or the real latents
        (``real_latents``) (the spec: yes). With both off the TD loss trains only the
        aggregator, and the world model learns from its own losses.
      adaptive: the adaptive horizon's options (``imagine`` mode only; None: every rollout
        aggregates all ``horizon`` steps). With them each (episode, step) aggregates the
        steps before its uncertainty estimate passes the threshold (core/horizon.py).
      per_run_horizon: without ``adaptive``, aggregate the first ``fixed_horizon`` steps
        of the ``horizon`` imagined (a traced value, one per run of a sweep of
        ``mbvd.horizon``): the aggregate of a rollout of that many steps.
    """

    mode: str = "imagine"
    horizon: int = 3
    action_loss: str = "ce"
    prior_input: str = "sample"
    td_through_prior: bool = True
    td_through_encoder: bool = True
    adaptive: AdaptiveHorizon | None = None
    per_run_horizon: bool = False

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.prior_input not in PRIOR_INPUTS:
            raise ValueError(f"prior_input must be 'sample' or 'mean', got {self.prior_input!r}")
        if self.adaptive is not None and self.mode != "imagine":
            raise ValueError(
                f"an adaptive horizon cuts imagined rollouts; mode {self.mode!r} has none"
            )
        if self.adaptive is not None and self.per_run_horizon:
            raise ValueError("per_run_horizon is the fixed mode's; adaptive cuts per state")

    @property
    def ensemble(self) -> bool:
        """Whether the adaptive horizon's ensemble reads the prior trunk's features."""
        return self.adaptive is not None and self.adaptive.estimator.features


@struct.dataclass
class WorldModelInputs:
    """What the world model reads of a batch (time-major).

    Attributes:
      h_post: ``[T+1, B, n, H]`` encoder input (target-net hidden or sg(online); caller's choice).
      h_online: ``[T+1, B, n, H]`` online hidden states that start the rollouts.
      actions: ``[T, B, m]`` int, the joint action taken at each step (one per slot).
      avail: ``[T+1, B, m, A]`` available actions of each slot (bool or 0/1).
      states: ``[T+1, B, S]`` global states (``real_states`` mode).
      valid: ``[T+1, B]`` bool, filled steps.
      q_online: optional ``[T+1, B, m, A]`` online Q values at ``h_online`` (the learner
        has them; the first imagined action reads them instead of recomputing).
    """

    h_post: jnp.ndarray
    h_online: jnp.ndarray
    actions: jnp.ndarray
    avail: jnp.ndarray
    states: jnp.ndarray
    valid: jnp.ndarray
    q_online: jnp.ndarray | None = None


@struct.dataclass
class Posterior:
    """The posterior of every step: per agent ``mean``, ``logvar``, ``sample`` [T+1, B, n, z]."""

    mean: jnp.ndarray
    logvar: jnp.ndarray
    sample: jnp.ndarray


def joint(x):
    """``[..., n, z] -> [..., Z]``: the agents' latents as one joint latent."""
    return x.reshape((*x.shape[:-2], -1))


def posterior_terms(apply, use_fa_head: bool, x: WorldModelInputs, valid, key):
    """The posterior, its reconstruction loss of sg(h) and the FA loss (0 without the head).

    Masked means over the filled steps ``valid`` [T+1, B].
    """
    mean, logvar = apply(x.h_post, method=WorldModel.encode)
    post = Posterior(mean=mean, logvar=logvar, sample=reparameterize(key, mean, logvar))
    h_rec = apply(post.sample, method=WorldModel.decode)
    rc = masked_mean(jnp.square(h_rec - sg(x.h_post)), valid)
    fa = jnp.zeros(())
    if use_fa_head:
        fa_logits = apply(post.sample, method=WorldModel.fa_logits)
        fa = masked_mean(bce_with_logits(fa_logits, x.avail.astype(fa_logits.dtype)), valid)
    return post, {"rc": rc, "fa": fa}


def prior_terms(apply, num_actions: int, post: Posterior, actions, valid, key, spec, alpha):
    """The prior on the real (latent of t-1, action of t-1) pairs and its losses.

    Row t of the prior reads the posterior latent of t-1 (a sample or the mean,
    ``spec.prior_input``) and u_{t-1}; row 0 is a zero placeholder, masked out.

    Returns:
      ``(prior_out, mask, terms, metrics)``: the prior's outputs (mean, logvar[, trunk
      features]) [T+1, B, Z]; ``mask`` [T+1, B], filled steps t >= 1 whose step t-1 is
      filled; the loss terms ``rc_prior_latent``, ``rc_prior_action``, ``kl_prior_std``,
      ``kl_balance``; metrics ``prior_err`` (distance of the prior mean to the posterior
      mean of t) and ``prior_std``.
    """
    prior_in = joint(post.sample if spec.prior_input == "sample" else post.mean)
    prev_latent = jnp.concatenate([jnp.zeros_like(prior_in[:1]), prior_in[:-1]])
    # A residual prior's change is from the mean of t-1, which rollouts start from,
    # not from the sample it reads (the mean, where it reads the mean).
    post_mean_joint = joint(post.mean)
    base = jnp.concatenate([jnp.zeros_like(post_mean_joint[:1]), post_mean_joint[:-1]])
    prev_actions = jnp.concatenate([jnp.zeros_like(actions[:1]), actions]).astype(jnp.int32)
    # Index -1 one-hots to zeros: no previous action at t = 0 (the row is masked anyway).
    prev_onehot = jax.nn.one_hot(prev_actions.at[0].set(-1), num_actions, dtype=prev_latent.dtype)
    mask = valid & jnp.concatenate([jnp.zeros_like(valid[:1]), valid[:-1]])
    method = WorldModel.prior_features if spec.ensemble else WorldModel.prior
    prior_out = apply(prev_latent, prev_onehot, base, method=method)
    prior_mean, prior_logvar = prior_out[:2]
    prior_sample = reparameterize(key, prior_mean, prior_logvar)
    latent_rec, action_logits = apply(prior_sample, method=WorldModel.prior_decode)
    post_mean, post_logvar = joint(post.mean), joint(post.logvar)
    kl_bal = balanced_kl(post_mean, post_logvar, prior_mean, prior_logvar, alpha, False)
    action_rc = action_reconstruction_loss(action_logits, prev_actions, spec.action_loss)
    terms = {
        "rc_prior_latent": masked_mean(jnp.square(latent_rec - sg(prev_latent)), mask),
        "rc_prior_action": masked_mean(action_rc, mask),
        "kl_prior_std": masked_mean(kl_to_standard_normal(prior_mean, prior_logvar, False), mask),
        "kl_balance": masked_mean(kl_bal, mask),
    }
    metrics = {
        # One-step model error on the real (latent, action) pairs, beside imagine_err_1
        # (which uses the greedy action instead of the real one).
        "prior_err": masked_mean(jnp.linalg.norm(sg(prior_mean - post_mean), axis=-1), mask),
        "prior_std": masked_mean(jnp.exp(0.5 * prior_logvar), mask),
    }
    return prior_out, mask, terms, metrics


def imagination_errors(seq, real, valid, horizon: int):
    """How far each imagined latent is from the real one, and the metrics of it.

    Args:
      seq: ``[k+1, T+1, B, Z]`` the rollout (index 0 is the real start).
      real: ``[T+1, B, Z]`` posterior means.
    Returns:
      ``(err [k+1, T+1, B], pair [k+1, T+1, B], metrics)``: ``err[i]`` the distance of
      the latent imagined at t+i (rolled from t) to the posterior mean of real step t+i,
      ``pair[i]`` where both steps are filled; for i = 1..k metrics ``imagine_err_{i}``,
      ``imagine_still_{i}`` (the error of guessing "nothing changes", s_hat_t) and
      ``imagine_rel_err_{i}`` (``imagine_err_{i}`` over the mean norm of those means).
    """
    target = future_window(sg(real), horizon, valid)
    pair = future_window(valid[..., None], horizon)[..., 0] & valid
    err = jnp.linalg.norm(sg(seq) - target, axis=-1)
    # Two scales for err: the "nothing changes" error, and the latents' own size, which
    # training changes several-fold (the posterior's scale is tied to N(0, I) only
    # through the prior).
    still = jnp.linalg.norm(target - target[0], axis=-1)
    size = jnp.linalg.norm(target, axis=-1)
    metrics = {}
    for i in range(1, horizon + 1):
        metrics[f"imagine_err_{i}"] = masked_mean(err[i], pair[i])
        metrics[f"imagine_still_{i}"] = masked_mean(still[i], pair[i])
        metrics[f"imagine_rel_err_{i}"] = metrics[f"imagine_err_{i}"] / jnp.maximum(
            masked_mean(size[i], pair[i]), 1e-6
        )
    return err, pair, metrics


def rollout_sequence(wm_module, wm_params, q_fn, x: WorldModelInputs, real, valid, spec):
    """The aggregator's input ``[k+1, T+1, B, D]`` by ``spec.mode``, and imagination's extras.

    ``imagine``: the k-step rollout from the posterior means ``real`` [T+1, B, Z] under
    the greedy policy of ``q_fn``; ``real_latents``: the real next-k posterior means;
    ``real_states``: the real next-k global states.

    Returns:
      ``(seq, features, errors)``: ``features`` the rollout's prior-trunk features (the
      ensemble's input, else None), ``errors`` the :func:`imagination_errors` triple
      (``imagine`` mode, else None).
    """
    # Without td_through_encoder the aggregator's input starts from stop-gradient
    # latents: the TD loss no longer moves the latent space the prior is asked to
    # forecast (docs/mbvd.md). The imagination errors read sg(real) either way.
    start = real if spec.td_through_encoder else sg(real)
    if spec.mode == "real_latents":
        return future_window(start, spec.horizon, valid), None, None
    if spec.mode == "real_states":
        return future_window(x.states, spec.horizon, valid), None, None
    # Without td_through_prior the rollout sees frozen copies of the world-model
    # weights: gradients still reach the encoder through the start latents (unless
    # td_through_encoder is off) and the aggregator through seq, but not the prior's
    # weights.
    params = wm_params if spec.td_through_prior else jax.tree.map(sg, wm_params)
    rolled = imagine(
        params, wm_module, q_fn, start, x.h_online, x.avail, spec.horizon, x.q_online, spec.ensemble
    )
    seq, features = rolled if spec.ensemble else (rolled, None)
    return seq, features, imagination_errors(seq, real, valid, spec.horizon)


def world_model_forward(
    wm_module: WorldModel,
    wm_params,
    q_fn,
    x: WorldModelInputs,
    key,
    spec: RolloutSpec,
    alpha=0.3,
    horizon_target=3.0,
    fixed_horizon=None,
):
    """World-model losses and the aggregated rollout state of a batch of episodes.

    Args:
      wm_module, wm_params: the ``WorldModel`` and its variables.
      q_fn: online agent Q head in slot form ``[..., n, H] -> [..., m, A]`` (``imagine`` mode).
      x: the batch's inputs (:class:`WorldModelInputs`).
      key: PRNG key for the two reparameterised samples.
      spec: the static options (:class:`RolloutSpec`).
      alpha: KL-balancing weight, may be traced.
      horizon_target: the adaptive horizon's mean chosen horizon, may be traced.
      fixed_horizon: with ``spec.per_run_horizon``, the steps aggregated (int, may be
        traced; 1 to ``spec.horizon``).

    Returns:
      ``s_roll [T+1, B, S]``; ``aux``: scalar loss terms ``rc``, ``rc_prior``,
      ``kl_prior_std``, ``kl_balance``, ``fa`` (0 without the FA head), with
      L_KL = kl_prior_std + kl_balance, and with ``spec.adaptive`` ``horizon`` (the
      estimator's loss); ``metrics``: scalar diagnostics: ``prior_err``, ``prior_std``
      (:func:`prior_terms`), ``rc_prior_latent``, ``rc_prior_action``, ``latent_norm``,
      ``post_std``, in ``imagine`` mode those of :func:`imagination_errors`, and with
      ``spec.adaptive`` ``horizon_mean``, ``horizon_std``, ``horizon_corr`` and
      ``horizon_corr_{i}`` (horizon.cut_rollout).

    Every loss is a masked mean over elements: posterior terms (rc, fa) over the
    filled steps, prior terms over filled steps t >= 1 whose step t-1 is filled.
    """
    if wm_module.aggregate_states != (spec.mode == "real_states"):
        raise ValueError(
            f"mode {spec.mode!r} needs WorldModel(aggregate_states={spec.mode == 'real_states'})"
        )
    apply = functools.partial(wm_module.apply, wm_params)
    valid = x.valid.astype(bool)
    key_post, key_prior = jax.random.split(key)

    post, post_terms = posterior_terms(apply, wm_module.use_fa_head, x, valid, key_post)
    prior_out, prior_mask, prior_loss, prior_metrics = prior_terms(
        apply, wm_module.num_actions, post, x.actions, valid, key_prior, spec, alpha
    )
    real = joint(post.mean)
    seq, features, errors = rollout_sequence(wm_module, wm_params, q_fn, x, real, valid, spec)
    metrics = {
        "rc_prior_latent": prior_loss["rc_prior_latent"],
        "rc_prior_action": prior_loss["rc_prior_action"],
        "post_std": masked_mean(jnp.exp(0.5 * post.logvar), valid),
        "latent_norm": masked_mean(jnp.linalg.norm(real, axis=-1), valid),
        **prior_metrics,
        **(errors[2] if errors is not None else {}),
    }
    aux = {
        "rc": post_terms["rc"],
        "rc_prior": prior_loss["rc_prior_latent"] + prior_loss["rc_prior_action"],
        "kl_prior_std": prior_loss["kl_prior_std"],
        "kl_balance": prior_loss["kl_balance"],
        "fa": post_terms["fa"],
    }
    if spec.adaptive is None and not spec.per_run_horizon:
        return apply(seq, method=WorldModel.aggregate), aux, metrics
    if spec.adaptive is None:
        return first_steps_aggregate(wm_module, wm_params, seq, fixed_horizon), aux, metrics
    err, pair, _ = errors
    rollout = Rollout(
        seq=seq,
        err=err,
        pair=pair,
        valid=valid,
        features=features,
        real_features=prior_out[2] if spec.ensemble else None,
        real_target=sg(real),
        real_mask=prior_mask,
    )
    s_roll, aux["horizon"], cut_metrics = cut_rollout(
        wm_module, wm_params, rollout, spec.adaptive, horizon_target
    )
    return s_roll, aux, {**metrics, **cut_metrics}


def first_steps_aggregate(wm_module: WorldModel, wm_params, seq, steps):
    """The aggregate ``[..., S]`` of ``seq [K+1, ..., D]``'s first ``steps`` + 1 latents
    (s_hat_t and imagined steps 1..steps): that of a rollout of ``steps`` steps, the
    later ones read by no gradient (:func:`horizon.masked_aggregate`)."""
    index = jnp.arange(seq.shape[0]).reshape((-1,) + (1,) * (seq.ndim - 2))
    keep = jnp.broadcast_to(index <= steps, seq.shape[:-1])
    return masked_aggregate(wm_params["params"]["aggregator"], wm_module.state_dim, seq, keep)
