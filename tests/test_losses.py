import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbvd_jax.losses import (
    double_q_next_actions,
    gather_q,
    mask_from,
    masked_mean,
    td_loss,
    td_targets,
)

# T = 4 steps, B = 2 episodes.
# Episode b=0 terminates at t=1; t=2,3 are unfilled padding.
# Episode b=1 runs to the time limit: t=3 is truncated, not terminal, so it bootstraps.
REWARDS = jnp.array([[1.0, 0.5], [2.0, 0.5], [9.0, 0.5], [9.0, 1.0]])
TERMINATED = jnp.array([[0, 0], [1, 0], [0, 0], [0, 0]], bool)
FILLED = jnp.array([[1, 1], [1, 1], [0, 1], [0, 1]], bool)
NEXT_Q = jnp.array([[10.0, 4.0], [7.0, 4.0], [5.0, 4.0], [5.0, 2.0]])
GAMMA = 0.5


def test_td_targets_by_hand():
    y = td_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA)
    # b=0: t0 1 + .5*10 = 6; t1 terminal: 2; t2, t3 (unfilled) 9 + .5*5 = 11.5.
    # b=1: .5 + .5*4 = 2.5 for t0..t2; truncated t3: 1 + .5*2 = 2.
    expected = np.array([[6.0, 2.5], [2.0, 2.5], [11.5, 2.5], [11.5, 2.0]])
    np.testing.assert_allclose(y, expected)


def test_td_targets_traced_gamma():
    f = jax.jit(jax.vmap(td_targets, in_axes=(None, None, None, 0)))
    ys = f(REWARDS, TERMINATED, NEXT_Q, jnp.array([0.0, GAMMA]))
    np.testing.assert_allclose(ys[0], REWARDS)
    np.testing.assert_allclose(ys[1], td_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA))


def test_mask_from():
    mask = mask_from(FILLED, TERMINATED)
    np.testing.assert_array_equal(mask, [[1, 1], [1, 1], [0, 1], [0, 1]])
    # Steps after a termination are masked even when a collector marks them filled.
    filled = jnp.ones((4, 1), bool)
    term = jnp.array([[0], [1], [1], [0]], bool)
    np.testing.assert_array_equal(mask_from(filled, term)[:, 0], [1, 1, 0, 0])


def test_td_loss_by_hand():
    q_tot = jnp.array([[5.0, 2.5], [3.0, 0.5], [100.0, 1.5], [-100.0, 2.0]])
    y = td_targets(REWARDS, TERMINATED, NEXT_Q, GAMMA)
    mask = mask_from(FILLED, TERMINATED)
    # Squared errors on the 6 counted steps: (6-5)^2=1, (2-3)^2=1, 0, 4, 1, 0.
    np.testing.assert_allclose(td_loss(q_tot, y, mask), 7.0 / 6.0, rtol=1e-6)


def test_td_loss_stops_gradient_on_targets():
    q = jnp.array([[1.0]])
    grad_y = jax.grad(lambda y: td_loss(q, y, jnp.ones((1, 1))))(jnp.array([[3.0]]))
    grad_q = jax.grad(lambda q: td_loss(q, jnp.array([[3.0]]), jnp.ones((1, 1))))(q)
    np.testing.assert_allclose(grad_y, 0.0)
    np.testing.assert_allclose(grad_q, [[-4.0]])  # d/dq (3 - q)^2 at q=1


def test_masked_mean_empty_and_nonfinite():
    assert float(masked_mean(jnp.arange(3.0), jnp.zeros(3))) == 0.0
    x = jnp.array([1.0, 3.0, jnp.inf, jnp.nan])
    assert float(masked_mean(x, jnp.array([1, 1, 0, 0]))) == pytest.approx(2.0)
    # A [T, 1] mask broadcasts over the trailing axis.
    assert float(masked_mean(jnp.ones((2, 3)), jnp.array([[1.0], [0.0]]))) == 1.0


def test_double_q_respects_availability():
    qs = jnp.array([[[[1.0, 5.0, 3.0], [-2.0, -1.0, -3.0]]]])  # [1, 1, 2, 3]
    avail = jnp.array([[[[1, 0, 1], [1, 0, 1]]]])
    acts = double_q_next_actions(qs, avail)
    np.testing.assert_array_equal(acts, [[[2, 0]]])
    assert acts.dtype == jnp.int32
    np.testing.assert_array_equal(double_q_next_actions(qs, jnp.ones_like(avail)), [[[1, 1]]])


def test_gather_q():
    qs = jnp.arange(12.0).reshape(2, 2, 3)  # [B, n, A]
    acts = jnp.array([[0, 2], [1, 1]], jnp.uint8)
    np.testing.assert_array_equal(gather_q(qs, acts), [[0.0, 5.0], [7.0, 10.0]])
