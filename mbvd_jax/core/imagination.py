"""MBVD imagination module: posterior VAE, latent transition prior, k-step rollout, aggregator.

Described in ``docs/mbvd.md`` (after Xu et al., NeurIPS 2022). Shapes: ``n`` agents, ``A`` actions,
``H`` agent hidden size, ``z`` latent per agent, ``Z = n * z``, ``M`` MLP width,
``S`` global state size, ``k`` horizon; axis order time, batch, agents, features.

``WorldModel`` holds every parameter; its methods are called with
``module.apply(params, ..., method=WorldModel.<name>)``. ``imagine``,
``future_window`` and ``world_model_forward`` are pure functions around it.
"""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from mbvd_jax.core.horizon import AdaptiveHorizon, ErrorHead, PriorHeads, Rollout, cut_rollout
from mbvd_jax.core.world_model_losses import (
    action_reconstruction_loss,
    balanced_kl,
    bce_with_logits,
    kl_to_standard_normal,
    masked_mean,
    reparameterize,
)

MODES = ("imagine", "real_states", "real_latents")


class _MLP(nn.Module):
    """Dense(hidden) -> ReLU -> Dense(out)."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Dense(self.hidden, name="hidden")(x))
        return nn.Dense(self.out, name="out")(x)


class _Encoder(nn.Module):
    """Per-agent posterior q(s_hat | h): Dense(M) -> ReLU -> heads Dense(z) for mean, logvar."""

    mlp_dim: int
    latent_dim: int

    @nn.compact
    def __call__(self, h):
        x = nn.relu(nn.Dense(self.mlp_dim, name="hidden")(h))
        return nn.Dense(self.latent_dim, name="mean")(x), nn.Dense(self.latent_dim, name="logvar")(
            x
        )


class _Prior(nn.Module):
    """Joint transition p(s_hat_t | s_hat_{t-1}, u_{t-1}); layer list exactly as in the spec.

    The action embedding Dense(4) is shared by all agents: the concatenation keeps
    each agent's code in its own slot, so the next layer still tells agents apart,
    and sharing keeps the embedding independent of ``n``.
    """

    mlp_dim: int
    joint_latent_dim: int
    action_embed_dim: int

    @nn.compact
    def __call__(self, prev_latent, prev_action_onehot, features: bool = False):
        """``(mean, logvar)``, and the trunk's output ``[..., M]`` too with ``features``."""
        lat = _MLP(self.mlp_dim, self.mlp_dim, name="latent_branch")(prev_latent)
        act = nn.Dense(self.action_embed_dim, name="action_embed")(prev_action_onehot)
        act = act.reshape((*act.shape[:-2], -1))
        x = _MLP(self.mlp_dim, self.mlp_dim, name="trunk")(jnp.concatenate([lat, act], -1))
        mean = nn.Dense(self.joint_latent_dim, name="mean")(x)
        logvar = nn.Dense(self.joint_latent_dim, name="logvar")(x)
        return (mean, logvar, x) if features else (mean, logvar)


class _PriorDecoder(nn.Module):
    """Reconstructs the prior's inputs (s_hat_{t-1}, u_{t-1}) from a prior sample.

    The m action decoders (one per action slot: per agent, or per joint of an
    agent that drives several, mbvd_jax/core/slots.py) have distinct parameters
    (``nn.vmap`` over a leading slot axis of every kernel, e.g. ``hidden.kernel
    [m, Z, M]``); all read the same joint sample.
    """

    mlp_dim: int
    joint_latent_dim: int
    num_slots: int
    num_actions: int

    @nn.compact
    def __call__(self, sample):
        latent_rec = _MLP(self.mlp_dim, self.joint_latent_dim, name="latent_decoder")(sample)
        per_agent = nn.vmap(
            _MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=-2,
            axis_size=self.num_slots,
        )
        logits = per_agent(self.mlp_dim, self.num_actions, name="action_decoders")(sample)
        return latent_rec, logits


# Scanning the cell keeps one set of GRU weights whatever the sequence length k.
_ReverseGRU = nn.scan(
    nn.GRUCell,
    variable_broadcast="params",
    split_rngs={"params": False},
    in_axes=0,
    out_axes=0,
    reverse=True,
)


class WorldModel(nn.Module):
    """All MBVD imagination parameters.

    ``aggregate_states`` sets the aggregator's input width: False reads joint
    latents (size Z; modes ``imagine`` and ``real_latents``), True reads global
    states (size S; mode ``real_states``, i.e. ``qmix_rs``). It is a field because
    a GRU's input kernel is sized by its input. The FA head exists only when
    ``use_fa_head`` is set, so parameter counts are honest.

    Top-level parameter groups: ``encoder``, ``decoder``, ``prior_net``,
    ``prior_decoder`` (``latent_decoder``, ``action_decoders``), ``fa_head``,
    ``aggregator``; in adaptive-horizon mode ``error_head`` or ``prior_ensemble``
    (kernel ``[E, M, Z]``), each only where its field is set.
    """

    num_agents: int
    num_actions: int
    hidden_dim: int
    latent_dim: int
    state_dim: int
    mlp_dim: int = 128
    action_embed_dim: int = 4
    use_fa_head: bool = False
    aggregate_states: bool = False
    num_action_slots: int = 0  # m; 0 means one per agent
    # Adaptive horizon's estimators (mbvd_jax/core/horizon.py), absent at 0: the error head's
    # step count k, and the number of extra prior mean heads.
    error_head_steps: int = 0
    prior_heads: int = 0

    @property
    def num_slots(self) -> int:
        return self.num_action_slots or self.num_agents

    @property
    def joint_latent_dim(self) -> int:
        return self.num_agents * self.latent_dim

    def setup(self):
        self.encoder = _Encoder(self.mlp_dim, self.latent_dim)
        self.decoder = _MLP(self.mlp_dim, self.hidden_dim)
        self.prior_net = _Prior(self.mlp_dim, self.joint_latent_dim, self.action_embed_dim)
        self.prior_decoder = _PriorDecoder(
            self.mlp_dim, self.joint_latent_dim, self.num_slots, self.num_actions
        )
        if self.use_fa_head:
            self.fa_head = _MLP(self.mlp_dim, self.num_actions)
        self.aggregator = _ReverseGRU(features=self.state_dim)
        if self.error_head_steps:
            self.error_head = ErrorHead(self.mlp_dim, self.error_head_steps)
        if self.prior_heads:
            self.prior_ensemble = PriorHeads(self.prior_heads, self.joint_latent_dim)

    def __call__(self, h):
        """Touches every submodule, so ``init(key, zeros([n, H]))`` creates all parameters."""
        mean, _ = self.encode(h)
        joint = mean.reshape((*mean.shape[:-2], self.joint_latent_dim))
        onehot = jnp.zeros((*h.shape[:-2], self.num_slots, self.num_actions), h.dtype)
        prior_mean, _ = self.prior(joint, onehot)
        out = {"h_rec": self.decode(mean), "prior": self.prior_decode(prior_mean)}
        if self.use_fa_head:
            out["fa_logits"] = self.fa_logits(mean)
        agg_in = jnp.zeros((*joint.shape[:-1], self.state_dim)) if self.aggregate_states else joint
        out["s_roll"] = self.aggregate(agg_in[None])
        if self.error_head_steps:
            steps = jnp.broadcast_to(joint, (self.error_head_steps, *joint.shape))
            out["log_error"] = self.log_error(joint, steps)
        if self.prior_heads:
            out["ensemble"] = self.ensemble_means(self.prior_features(joint, onehot)[2])
        return out

    def encode(self, h):
        """``h [..., n, H] -> (mean, logvar) [..., n, z]``; weights shared across agents."""
        return self.encoder(h)

    def decode(self, lat):
        """``lat [..., n, z] -> h_hat [..., n, H]``; tanh because GRU states lie in (-1, 1)."""
        return jnp.tanh(self.decoder(lat))

    def prior(self, prev_latent, prev_action_onehot):
        """``(prev_latent [..., Z], prev_action_onehot [..., m, A]) -> (mean, logvar) [..., Z]``.

        The caller passes zeros for both at t = 0 (no previous step).
        """
        return self.prior_net(prev_latent, prev_action_onehot)

    def prior_features(self, prev_latent, prev_action_onehot):
        """:meth:`prior`'s ``(mean, logvar)`` and its trunk's output ``[..., M]``."""
        return self.prior_net(prev_latent, prev_action_onehot, features=True)

    def log_error(self, latent0, latents):
        """``latent0 [..., Z]``, ``latents [k, ..., Z] -> [k, ...]``: predicted log distance of
        imagined step i (i = 1..k) to the real latent of t+i (adaptive horizon)."""
        return self.error_head(latent0, latents)

    def ensemble_means(self, features):
        """``features [..., M] -> [E, ..., Z]``: the extra prior mean heads on the trunk output."""
        return self.prior_ensemble(features)

    def prior_decode(self, prior_sample):
        """``prior_sample [..., Z] -> (latent_rec [..., Z], action_logits [..., m, A])``."""
        return self.prior_decoder(prior_sample)

    def fa_logits(self, lat):
        """``lat [..., n, z] -> [..., n, A]`` logits of the available-action mask."""
        return self.fa_head(lat)

    def fa_mask(self, lat):
        """Predicted mask ``sigmoid(logits) > 0.5``, ``[..., n, A]`` bool.

        The most likely action is always kept, so the greedy argmax never sees an
        empty mask (when any logit is positive the argmax is already in the mask).
        """
        logits = self.fa_logits(lat)
        best = jax.nn.one_hot(jnp.argmax(logits, -1), self.num_actions, dtype=bool)
        return (logits > 0.0) | best

    def aggregate(self, seq):
        """``seq [k+1, ..., D] -> s_roll [..., S]``, D = Z (or S with ``aggregate_states``).

        A GRU with hidden size S, started from zeros, reads seq[k] first and seq[0]
        (s_hat_t) last, so the current step has the most direct influence; the last
        hidden state is returned.
        """
        carry = jnp.zeros((*seq.shape[1:-1], self.state_dim), seq.dtype)
        carry, _ = self.aggregator(carry, seq)
        return carry


def imagine(
    params, module: WorldModel, q_fn, latent0, h0, avail, k: int, q0=None, features: bool = False
):
    """Deterministic k-step imagined rollout; ``-> latents [k+1, ..., Z]`` (latents[0] = latent0).

    Args:
      params: ``WorldModel`` variables.
      module: the ``WorldModel``.
      q_fn: online agent Q head in slot form, ``[..., n, H] -> [..., m, A]``
        (m action slots, m = n with one joint per agent; mbvd_jax/core/slots.py).
      latent0: ``[..., Z]`` posterior mean at t.
      h0: ``[..., n, H]`` online agent hidden states at t.
      avail: ``[..., m, A]`` real available actions of each slot at t (bool or 0/1).
      k: horizon (static).
      q0: optional ``[..., m, A]``, ``q_fn(h0)`` when the caller has it already.
      features: also return the prior trunk's output of each step, ``[k, ..., M]``
        (entry i - 1 made latent i): ``(latents, features)``.

    Each step picks ``u_hat = argmax`` of the masked Q values under stop_gradient,
    takes the prior mean given (latent, one_hot(u_hat)) as the next latent and the
    decoded next latent as the next hidden states. Gradients flow along the latent
    chain into the prior and (via latent0) the encoder, but not into ``q_fn``; the
    decoder only feeds the (non-differentiable) action choice, so it reads a
    stop-gradient latent, and the last latent is not decoded at all.

    Masks: step 0 uses the real ``avail`` (that step is real). Later steps use the
    FA head's predicted mask when ``module.use_fa_head``, else the real mask of t
    again (on tasks without action masks it is all ones).

    The k steps are unrolled (k is small and static): XLA then fuses across steps
    instead of running a loop.
    """
    apply = functools.partial(module.apply, params)
    sg = jax.lax.stop_gradient
    n, z = module.num_agents, module.latent_dim
    per_agent = lambda lat: lat.reshape((*lat.shape[:-1], n, z))
    avail = avail.astype(bool)
    q = sg(q_fn(h0) if q0 is None else q0)
    latents, feats = [latent0], []
    for i in range(k):
        latent = latents[-1]
        mask = avail
        if module.use_fa_head and i > 0:
            mask = apply(per_agent(sg(latent)), method=WorldModel.fa_mask)
        u_hat = jnp.argmax(jnp.where(mask, q, -jnp.inf), axis=-1)
        onehot = jax.nn.one_hot(u_hat, module.num_actions, dtype=latent.dtype)
        if features:
            mean, _, x = apply(latent, onehot, method=WorldModel.prior_features)
            feats.append(x)
        else:
            mean = apply(latent, onehot, method=WorldModel.prior)[0]
        latents.append(mean)
        if i + 1 < k:
            q = sg(q_fn(apply(per_agent(sg(latents[-1])), method=WorldModel.decode)))
    return (jnp.stack(latents), jnp.stack(feats)) if features else jnp.stack(latents)


def future_window(x, k: int, valid=None):
    """``x [T+1, B, F] -> [k+1, T+1, B, F]`` with entry ``[i, t] = x[t + i]``.

    Zero past the stored episode: where ``t + i > T``, and where ``valid [T+1, B]``
    (if given) is False at ``t + i``. Used for the ``qmix_rs`` (real states) and
    ``qmix_ls`` (posterior latents) aggregator inputs and for imagination targets.
    """
    if valid is not None:
        x = jnp.where(valid.reshape(valid.shape + (1,) * (x.ndim - valid.ndim)), x, 0)
    steps = x.shape[0]
    padded = jnp.concatenate([x, jnp.zeros((k, *x.shape[1:]), x.dtype)], axis=0)
    return jnp.stack([padded[i : i + steps] for i in range(k + 1)])


def world_model_forward(
    wm_module: WorldModel,
    wm_params,
    q_fn,
    *,
    h_post,
    h_online,
    actions,
    avail,
    states,
    valid,
    key,
    mode: str,
    horizon: int,
    action_loss: str = "ce",
    alpha=0.3,
    prior_input: str = "sample",
    td_through_prior: bool = True,
    q_online=None,
    adaptive: AdaptiveHorizon | None = None,
    horizon_target=3.0,
):
    """World-model losses and the aggregated rollout state of a batch of episodes.

    Args:
      wm_module, wm_params: the ``WorldModel`` and its variables.
      q_fn: online agent Q head in slot form ``[..., n, H] -> [..., m, A]`` (``imagine`` mode).
      h_post: ``[T+1, B, n, H]`` encoder input (target-net hidden or sg(online); caller's choice).
      h_online: ``[T+1, B, n, H]`` online hidden states that start the rollouts.
      actions: ``[T, B, m]`` int, the joint action taken at each step (one per slot).
      avail: ``[T+1, B, m, A]`` available actions of each slot (bool or 0/1).
      states: ``[T+1, B, S]`` global states (``real_states`` mode).
      valid: ``[T+1, B]`` bool, filled steps.
      key: PRNG key for the two reparameterised samples.
      mode: ``"imagine"`` (mbvd), ``"real_states"`` (qmix_rs), ``"real_latents"`` (qmix_ls).
      horizon: k (static).
      action_loss: ``"ce"`` or ``"mse"`` for the prior's action decoders.
      alpha: KL-balancing weight, may be traced.
      prior_input: what the prior reads as s_hat_{t-1} in its losses: ``"sample"`` (the
        spec: a reparameterised posterior sample) or ``"mean"`` (the posterior mean, the
        same input the rollout feeds it).
      td_through_prior: whether gradients of ``s_roll`` reach the prior's weights through
        the rollout (the spec: yes).
      q_online: optional ``[T+1, B, m, A]`` online Q values at ``h_online`` (the learner
        has them; the first imagined action reads them instead of recomputing).
      adaptive: the adaptive horizon's static options (``imagine`` mode only; None: every
        rollout aggregates all ``horizon`` steps). With them ``horizon`` is the steps
        imagined, K, and each (episode, step) aggregates the steps before its
        uncertainty estimate passes the threshold (mbvd_jax/core/horizon.py).
      horizon_target: the adaptive horizon's mean chosen horizon, may be traced.

    Returns:
      ``s_roll [T+1, B, S]``; ``aux``: scalar loss terms ``rc``, ``rc_prior``,
      ``kl_prior_std``, ``kl_balance``, ``fa`` (0 without the FA head), with
      L_KL = kl_prior_std + kl_balance; ``metrics``: scalar diagnostics: ``prior_err``
      (distance of the prior mean, given the real action and the ``prior_input`` latent
      of t-1, to the posterior mean of t), ``latent_norm``, ``post_std``,
      ``prior_std`` and, for i = 1..k in ``imagine`` mode, ``imagine_err_{i}`` (mean
      distance of the imagined latent at t+i to the posterior mean of t+i),
      ``imagine_still_{i}`` (same for the guess s_hat_t) and ``imagine_rel_err_{i}``
      (``imagine_err_{i}`` over the mean norm of those posterior means). With
      ``adaptive``: aux ``horizon`` (the estimator's loss) and metrics ``horizon_mean``,
      ``horizon_std``, ``horizon_corr`` and ``horizon_corr_{i}`` (horizon.cut_rollout).

    Every loss is a masked mean over elements: posterior terms (rc, fa) over the
    filled steps, prior terms over filled steps t >= 1 whose step t-1 is filled.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if wm_module.aggregate_states != (mode == "real_states"):
        raise ValueError(
            f"mode {mode!r} needs WorldModel(aggregate_states={mode == 'real_states'})"
        )
    if adaptive is not None and mode != "imagine":
        raise ValueError(f"an adaptive horizon cuts imagined rollouts; mode {mode!r} has none")
    # The ensemble reads the prior trunk's output, of the real pairs and of the rollout.
    ensemble = adaptive is not None and adaptive.estimator.features
    prior_method = WorldModel.prior_features if ensemble else WorldModel.prior
    sg = jax.lax.stop_gradient
    apply = functools.partial(wm_module.apply, wm_params)
    num_actions, zdim = wm_module.num_actions, wm_module.joint_latent_dim
    lead = h_post.shape[:-2]
    joint = lambda x: x.reshape((*lead, zdim))
    valid = valid.astype(bool)
    key_post, key_prior = jax.random.split(key)

    post_mean, post_logvar = apply(h_post, method=WorldModel.encode)
    post_sample = reparameterize(key_post, post_mean, post_logvar)
    h_rec = apply(post_sample, method=WorldModel.decode)
    rc = masked_mean(jnp.square(h_rec - sg(h_post)), valid)

    if prior_input not in ("sample", "mean"):
        raise ValueError(f"prior_input must be 'sample' or 'mean', got {prior_input!r}")
    # Prior at t reads (posterior latent of t-1, u_{t-1}); row t = 0 is a zero placeholder.
    prior_in = joint(post_sample if prior_input == "sample" else post_mean)
    prev_latent = jnp.concatenate([jnp.zeros_like(prior_in[:1]), prior_in[:-1]])
    prev_actions = jnp.concatenate([jnp.zeros_like(actions[:1]), actions]).astype(jnp.int32)
    # Index -1 one-hots to zeros: no previous action at t = 0 (the row is masked anyway).
    prev_onehot = jax.nn.one_hot(prev_actions.at[0].set(-1), num_actions, dtype=prev_latent.dtype)
    prior_mask = valid & jnp.concatenate([jnp.zeros_like(valid[:1]), valid[:-1]])
    prior_out = apply(prev_latent, prev_onehot, method=prior_method)
    prior_mean, prior_logvar = prior_out[:2]
    prior_sample = reparameterize(key_prior, prior_mean, prior_logvar)
    latent_rec, action_logits = apply(prior_sample, method=WorldModel.prior_decode)
    rc_prior_latent = masked_mean(jnp.square(latent_rec - sg(prev_latent)), prior_mask)
    rc_prior_action = masked_mean(
        action_reconstruction_loss(action_logits, prev_actions, action_loss), prior_mask
    )
    kl_prior_std = masked_mean(kl_to_standard_normal(prior_mean, prior_logvar, False), prior_mask)
    post_mean_j, post_logvar_j = joint(post_mean), joint(post_logvar)
    kl_bal = balanced_kl(post_mean_j, post_logvar_j, prior_mean, prior_logvar, alpha, False)
    kl_balance = masked_mean(kl_bal, prior_mask)

    fa = jnp.zeros(())
    if wm_module.use_fa_head:
        fa_logits = apply(post_sample, method=WorldModel.fa_logits)
        fa = masked_mean(bce_with_logits(fa_logits, avail.astype(fa_logits.dtype)), valid)

    metrics = {
        "rc_prior_latent": rc_prior_latent,
        "rc_prior_action": rc_prior_action,
        "post_std": masked_mean(jnp.exp(0.5 * post_logvar), valid),
        "latent_norm": masked_mean(jnp.linalg.norm(post_mean_j, axis=-1), valid),
        # One-step model error on the real (latent, action) pairs, beside imagine_err_1
        # (which uses the greedy action instead of the real one).
        "prior_err": masked_mean(
            jnp.linalg.norm(sg(prior_mean - post_mean_j), axis=-1), prior_mask
        ),
        "prior_std": masked_mean(jnp.exp(0.5 * prior_logvar), prior_mask),
    }
    if mode == "imagine":
        # Without td_through_prior the rollout sees frozen copies of the world-model
        # weights: gradients still reach the encoder through latent0 and the aggregator
        # through seq, but not the prior's weights.
        roll_params = wm_params if td_through_prior else jax.tree.map(sg, wm_params)
        rolled = imagine(
            roll_params, wm_module, q_fn, post_mean_j, h_online, avail, horizon, q_online, ensemble
        )
        seq, feats = rolled if ensemble else (rolled, None)
        # Imagined latent at t+i (rolled from t) vs the posterior mean of real step t+i.
        target = future_window(sg(post_mean_j), horizon, valid)
        pair = future_window(valid[..., None], horizon)[..., 0] & valid
        err = jnp.linalg.norm(sg(seq) - target, axis=-1)
        # Two scales for err: the error of predicting "nothing changes" (s_hat_{t+i} =
        # s_hat_t), and the latents' own size, which training changes several-fold (the
        # posterior's scale is tied to N(0, I) only through the prior).
        still = jnp.linalg.norm(target - target[0], axis=-1)
        size = jnp.linalg.norm(target, axis=-1)
        for i in range(1, horizon + 1):
            metrics[f"imagine_err_{i}"] = masked_mean(err[i], pair[i])
            metrics[f"imagine_still_{i}"] = masked_mean(still[i], pair[i])
            metrics[f"imagine_rel_err_{i}"] = metrics[f"imagine_err_{i}"] / jnp.maximum(
                masked_mean(size[i], pair[i]), 1e-6
            )
    elif mode == "real_latents":
        seq = future_window(post_mean_j, horizon, valid)
    else:
        seq = future_window(states, horizon, valid)
    extra = {}
    if adaptive is None:
        s_roll = apply(seq, method=WorldModel.aggregate)
    else:
        rollout = Rollout(
            seq=seq,
            err=err,
            pair=pair,
            valid=valid,
            features=feats,
            real_features=prior_out[2] if ensemble else None,
            real_target=sg(post_mean_j),
            real_mask=prior_mask,
        )
        s_roll, extra["horizon"], cut_metrics = cut_rollout(
            wm_module, wm_params, rollout, adaptive, horizon_target
        )
        metrics.update(cut_metrics)

    aux = {
        "rc": rc,
        "rc_prior": rc_prior_latent + rc_prior_action,
        "kl_prior_std": kl_prior_std,
        "kl_balance": kl_balance,
        "fa": fa,
        **extra,
    }
    return s_roll, aux, metrics
