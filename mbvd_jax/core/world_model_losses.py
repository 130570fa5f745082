"""Loss primitives of the MBVD world model: Gaussian KLs, KL balancing, reparameterisation.

All Gaussians are diagonal and given by ``(mean, logvar)`` arrays of the same shape.

Reduction convention: the KL functions return the KL *per dimension* when
``reduce=False`` and the true KL of the joint diagonal Gaussian (summed over the
last axis) when ``reduce=True`` (the default). The learner's loss terms are masked
means over *elements* (spec section 3), so ``model_terms.world_model_forward`` uses
``reduce=False`` and averages over steps and latent dimensions, exactly as the MSE
terms average over steps and hidden units.
"""

import jax
import jax.numpy as jnp

from mbvd_jax.core import losses as _losses


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over the elements where ``mask`` is set.

    ``mask`` covers the *leading* axes of ``x`` (e.g. ``[T, B]`` for ``x [T, B, n, H]``)
    and is broadcast over the trailing ones, so every element of a masked-in step
    counts once. Returns 0 when nothing is masked in. Wraps ``losses.masked_mean``,
    whose mask broadcasts NumPy-style from the trailing axes.
    """
    return _losses.masked_mean(x, mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)))


def _reduce(kl: jax.Array, reduce: bool) -> jax.Array:
    return jnp.sum(kl, axis=-1) if reduce else kl


def gaussian_kl(
    mean_q: jax.Array,
    logvar_q: jax.Array,
    mean_p: jax.Array,
    logvar_p: jax.Array,
    reduce: bool = True,
) -> jax.Array:
    """Analytic KL(q || p) of diagonal Gaussians. ``[..., D] -> [...]`` (``[..., D]`` unreduced).

    Per dimension: ``0.5 * (logvar_p - logvar_q + (var_q + (mean_q - mean_p)^2) / var_p - 1)``.
    """
    kl = 0.5 * (
        logvar_p
        - logvar_q
        + (jnp.exp(logvar_q) + jnp.square(mean_q - mean_p)) * jnp.exp(-logvar_p)
        - 1.0
    )
    return _reduce(kl, reduce)


def kl_to_standard_normal(mean: jax.Array, logvar: jax.Array, reduce: bool = True) -> jax.Array:
    """KL(N(mean, exp(logvar)) || N(0, I)). ``[..., D] -> [...]`` (``[..., D]`` unreduced)."""
    kl = 0.5 * (jnp.exp(logvar) + jnp.square(mean) - 1.0 - logvar)
    return _reduce(kl, reduce)


def balanced_kl(
    mean_q: jax.Array,
    logvar_q: jax.Array,
    mean_p: jax.Array,
    logvar_p: jax.Array,
    alpha: jax.Array | float,
    reduce: bool = True,
) -> jax.Array:
    """KL balancing: ``alpha * KL(q || sg(p)) + (1 - alpha) * KL(sg(q) || p)``.

    The value equals KL(q || p); only the gradient is split: a share ``alpha`` moves
    the posterior q toward the prior, ``1 - alpha`` moves the prior toward q. With
    alpha = 0.3 the prior learns faster than the posterior is regularised. ``alpha``
    may be a traced scalar.
    """
    sg = jax.lax.stop_gradient
    to_posterior = gaussian_kl(mean_q, logvar_q, sg(mean_p), sg(logvar_p), reduce)
    to_prior = gaussian_kl(sg(mean_q), sg(logvar_q), mean_p, logvar_p, reduce)
    return alpha * to_posterior + (1.0 - alpha) * to_prior


def reparameterize(key: jax.Array, mean: jax.Array, logvar: jax.Array) -> jax.Array:
    """Sample ``mean + exp(logvar / 2) * eps``, ``eps ~ N(0, I)``; differentiable in both."""
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    return mean + jnp.exp(0.5 * logvar) * eps


def bce_with_logits(logits: jax.Array, targets: jax.Array) -> jax.Array:
    """Elementwise binary cross-entropy of ``sigmoid(logits)`` against ``targets`` in [0, 1].

    Written as ``softplus(x) - t * x``, which stays finite for large ``|x|``.
    """
    return jax.nn.softplus(logits) - targets * logits


def action_reconstruction_loss(logits: jax.Array, actions: jax.Array, kind: str) -> jax.Array:
    """Per-agent loss of the prior's action decoders. ``logits [..., n, A]``, ``actions [..., n]``.

    ``"ce"``: cross-entropy of ``log_softmax(logits)`` against the taken action, ``[..., n]``
    (one element per agent, a class-sum by definition). ``"mse"``: squared error of
    ``softmax(logits)`` against the one-hot action, ``[..., n, A]`` (the paper's single
    MSE over the (latent, action) pair treats the one-hot as a continuous target; the
    softmax keeps the prediction on the same simplex).
    """
    onehot = jax.nn.one_hot(actions, logits.shape[-1], dtype=logits.dtype)
    if kind == "ce":
        return -jnp.sum(onehot * jax.nn.log_softmax(logits), axis=-1)
    if kind == "mse":
        return jnp.square(jax.nn.softmax(logits) - onehot)
    raise ValueError(f"action_loss must be 'ce' or 'mse', got {kind!r}")
