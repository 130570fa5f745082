"""Hand-computed and analytic checks of the world-model loss primitives."""

import jax
import jax.numpy as jnp
import numpy as np

from mbvd_jax.core.world_model_losses import (
    action_reconstruction_loss,
    balanced_kl,
    bce_with_logits,
    gaussian_kl,
    kl_to_standard_normal,
    masked_mean,
    reparameterize,
)

MQ = jnp.array([0.3, -1.0, 0.5])
LQ = jnp.array([-0.5, 0.2, 0.0])
MP = jnp.array([0.0, 0.5, 1.5])
LP = jnp.array([0.1, -0.3, 0.4])


def test_gaussian_kl_hand_value():
    # KL(N(1, 1) || N(0, 1)) = 0.5 * 1^2; KL(N(0, e) || N(0, 1)) = 0.5 * (e - 1 - 1).
    assert np.isclose(gaussian_kl(jnp.ones(1), jnp.zeros(1), jnp.zeros(1), jnp.zeros(1)), 0.5)
    got = kl_to_standard_normal(jnp.zeros(1), jnp.ones(1))
    assert np.isclose(got, 0.5 * (np.e - 2.0), atol=1e-6)


def test_gaussian_kl_matches_monte_carlo():
    # E_q[log q(x) - log p(x)], 400k samples; the per-dim KLs here are O(1), MC std ~ 3e-3.
    x = MQ + jnp.exp(0.5 * LQ) * jax.random.normal(jax.random.key(0), (400_000, 3))

    def logpdf(x, m, lv):
        return -0.5 * (jnp.log(2 * jnp.pi) + lv + jnp.square(x - m) / jnp.exp(lv))

    mc = jnp.mean(logpdf(x, MQ, LQ) - logpdf(x, MP, LP), axis=0)
    per_dim = gaussian_kl(MQ, LQ, MP, LP, reduce=False)
    np.testing.assert_allclose(per_dim, mc, atol=1.5e-2)
    assert np.isclose(gaussian_kl(MQ, LQ, MP, LP), jnp.sum(per_dim))
    np.testing.assert_allclose(
        kl_to_standard_normal(MQ, LQ), gaussian_kl(MQ, LQ, jnp.zeros(3), jnp.zeros(3)), rtol=1e-6
    )


def test_balanced_kl_value_and_gradient_split():
    alpha = 0.3
    assert np.isclose(balanced_kl(MQ, LQ, MP, LP, alpha), gaussian_kl(MQ, LQ, MP, LP))
    g_bal = jax.grad(lambda *a: balanced_kl(*a, alpha), argnums=(0, 1, 2, 3))(MQ, LQ, MP, LP)
    g_kl = jax.grad(gaussian_kl, argnums=(0, 1, 2, 3))(MQ, LQ, MP, LP)
    for i in (0, 1):  # posterior parameters get alpha of the KL gradient
        np.testing.assert_allclose(g_bal[i], alpha * g_kl[i], rtol=1e-6)
    for i in (2, 3):  # prior parameters get 1 - alpha
        np.testing.assert_allclose(g_bal[i], (1 - alpha) * g_kl[i], rtol=1e-6)


def test_balanced_kl_accepts_traced_alpha():
    f = jax.jit(lambda a: balanced_kl(MQ, LQ, MP, LP, a))
    assert np.isclose(f(jnp.float32(0.7)), gaussian_kl(MQ, LQ, MP, LP))


def test_balanced_kl_traced_alpha_splits_the_gradient_by_hand():
    """Per dimension, dKL/d(mean_q, logvar_q, mean_p, logvar_p) is
    ((mq - mp) / vp, (vq / vp - 1) / 2, -(mq - mp) / vp, (1 - (vq + (mq - mp)^2) / vp) / 2).
    Dimension 0: q = N(1, 1), p = N(0, 1): (1, 0, -1, -1/2).
    Dimension 1: q = N(0, 4), p = N(2, 2): (-1, 1/2, 1, -3/2).
    KL = 1/2 + (3 - log 2) / 2.
    """
    mq, lq = jnp.array([1.0, 0.0]), jnp.log(jnp.array([1.0, 4.0]))
    mp, lp = jnp.array([0.0, 2.0]), jnp.log(jnp.array([1.0, 2.0]))
    grad_q = np.array([[1.0, -1.0], [0.0, 0.5]])  # d/d mean_q, d/d logvar_q
    grad_p = np.array([[-1.0, 1.0], [-0.5, -1.5]])  # d/d mean_p, d/d logvar_p
    traces = []

    def kl(*args):
        traces.append(None)  # runs once per trace, not per call
        return balanced_kl(*args)

    f = jax.jit(jax.value_and_grad(kl, argnums=(0, 1, 2, 3, 4)))
    for alpha in (0.3, 0.8):
        value, (g_mq, g_lq, g_mp, g_lp, g_alpha) = f(mq, lq, mp, lp, jnp.float32(alpha))
        assert np.isclose(value, 0.5 + 0.5 * (3.0 - np.log(2.0)), rtol=1e-6)
        np.testing.assert_allclose([g_mq, g_lq], alpha * grad_q, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose([g_mp, g_lp], (1 - alpha) * grad_p, rtol=1e-6, atol=1e-7)
        assert np.isclose(g_alpha, 0.0, atol=1e-6)  # both sides have the value KL(q || p)
    assert len(traces) == 1  # alpha was a traced argument: one program for both values


def test_reparameterize_moments_and_gradient():
    mean, logvar = jnp.array([1.0, -2.0]), jnp.array([0.0, jnp.log(4.0)])
    x = jax.vmap(lambda k: reparameterize(k, mean, logvar))(
        jax.random.split(jax.random.key(1), 100_000)
    )
    np.testing.assert_allclose(x.mean(0), mean, atol=0.03)
    np.testing.assert_allclose(x.std(0), [1.0, 2.0], atol=0.03)
    g = jax.grad(lambda m: reparameterize(jax.random.key(2), m, logvar).sum())(mean)
    np.testing.assert_allclose(g, 1.0)


def test_bce_with_logits_hand_values_and_stability():
    # x = 0: log 2 whatever the target; x = 2, t = 1: log(1 + e^-2).
    got = bce_with_logits(jnp.array([0.0, 0.0, 2.0, -2.0]), jnp.array([0.0, 1.0, 1.0, 1.0]))
    np.testing.assert_allclose(got, np.log([2, 2, 1 + np.exp(-2), 1 + np.exp(2)]), rtol=1e-6)
    big = bce_with_logits(jnp.array([100.0, -100.0]), jnp.array([1.0, 1.0]))
    np.testing.assert_allclose(big, [0.0, 100.0], atol=1e-6)


def test_masked_mean_broadcasts_over_trailing_axes():
    x = jnp.arange(12.0).reshape(3, 2, 2)  # [T, B, F]
    mask = jnp.array([[True, False], [True, True], [False, False]])
    # Kept rows: [0,1], [4,5], [6,7] -> mean 23 / 6.
    assert np.isclose(masked_mean(x, mask), 23.0 / 6.0)
    assert masked_mean(x, jnp.zeros((3, 2), bool)) == 0.0


def test_action_reconstruction_loss():
    logits = jnp.log(jnp.array([[0.5, 0.25, 0.25]]))  # [n=1, A=3]
    ce = action_reconstruction_loss(logits, jnp.array([1]), "ce")
    np.testing.assert_allclose(ce, [np.log(4.0)], rtol=1e-6)
    mse = action_reconstruction_loss(logits, jnp.array([1]), "mse")
    np.testing.assert_allclose(mse, [[0.25, 0.5625, 0.0625]], rtol=1e-6)
