"""MBVD imagination module: posterior VAE, latent transition prior, k-step rollout, aggregator.

Described in ``docs/mbvd.md`` (after Xu et al., NeurIPS 2022). Shapes: ``n`` agents, ``A`` actions,
``H`` agent hidden size, ``z`` latent per agent, ``Z = n * z``, ``M`` MLP width,
``S`` global state size, ``k`` horizon; axis order time, batch, agents, features.

``WorldModel`` holds every parameter; its methods are called with
``module.apply(params, ..., method=WorldModel.<name>)``. ``imagine``,
and ``future_window`` are pure functions around it; the world model's part of
the loss is mbvd_jax/core/model_terms.py.
"""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from mbvd_jax.core.horizon import ErrorHead, PriorHeads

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
    and sharing keeps the embedding independent of ``n``. With ``residual`` the mean
    head predicts the change from ``base`` (default ``prev_latent``).
    """

    mlp_dim: int
    joint_latent_dim: int
    action_embed_dim: int
    residual: bool = False

    @nn.compact
    def __call__(self, prev_latent, prev_action_onehot, features: bool = False, base=None):
        """``(mean, logvar)``, and the trunk's output ``[..., M]`` too with ``features``."""
        lat = _MLP(self.mlp_dim, self.mlp_dim, name="latent_branch")(prev_latent)
        act = nn.Dense(self.action_embed_dim, name="action_embed")(prev_action_onehot)
        act = act.reshape((*act.shape[:-2], -1))
        x = _MLP(self.mlp_dim, self.mlp_dim, name="trunk")(jnp.concatenate([lat, act], -1))
        # A residual mean head starts at zero: an untrained prior forecasts "nothing changes".
        zero = {"kernel_init": nn.initializers.zeros} if self.residual else {}
        mean = nn.Dense(self.joint_latent_dim, name="mean", **zero)(x)
        if self.residual:
            mean = mean + (prev_latent if base is None else base)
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
    residual_prior: bool = False  # the prior's mean is its input latent plus its output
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
        self.prior_net = _Prior(
            self.mlp_dim, self.joint_latent_dim, self.action_embed_dim, self.residual_prior
        )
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

    def prior(self, prev_latent, prev_action_onehot, base=None):
        """``(prev_latent [..., Z], prev_action_onehot [..., m, A]) -> (mean, logvar) [..., Z]``.

        The caller passes zeros for both at t = 0 (no previous step). ``base``: with
        ``residual_prior``, the latent the mean is a change from (default ``prev_latent``;
        the losses pass the posterior mean where the prior reads a sample).
        """
        return self.prior_net(prev_latent, prev_action_onehot, base=base)

    def prior_features(self, prev_latent, prev_action_onehot, base=None):
        """:meth:`prior`'s ``(mean, logvar)`` and its trunk's output ``[..., M]``."""
        return self.prior_net(prev_latent, prev_action_onehot, features=True, base=base)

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
