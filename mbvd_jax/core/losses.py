"""TD targets, double-Q action selection and masked means.

Shapes: `[T, B]` per step, `[T, B, n]` per agent, `[T, B, n, A]` per action;
time is axis 0 wherever a function looks along time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of `x` over entries where `mask` (broadcastable to `x`) is non-zero.

    Masked entries are zeroed with `where`, not multiplied, so an inf or NaN
    there (e.g. a -inf Q of an unavailable action) cannot leak in. Returns 0
    when the mask sums to 0.
    """
    mask = jnp.broadcast_to(mask, x.shape).astype(x.dtype)
    total = jnp.sum(jnp.where(mask != 0, x * mask, 0.0))
    count = jnp.sum(mask)
    return jnp.where(count > 0, total / jnp.where(count > 0, count, 1.0), 0.0)


def td_targets(
    rewards: jax.Array, terminated: jax.Array, next_q_tot: jax.Array, gamma
) -> jax.Array:
    """One-step targets `y = r + gamma * (1 - terminated) * next_q_tot`, all `[T, B]`.

    `next_q_tot[t]` must already be the target-network value at `t + 1`. Only a
    real termination cuts the bootstrap: a time-limit truncation has
    `terminated = False` and bootstraps. `gamma` may be traced (per-seed sweeps).
    """
    not_done = 1.0 - terminated.astype(rewards.dtype)
    return rewards + gamma * not_done * next_q_tot


def lambda_targets(
    rewards: jax.Array, terminated: jax.Array, next_q_tot: jax.Array, gamma, lam, unroll: int = 1
) -> jax.Array:
    """TD(lambda) targets over whole episodes, all `[T, B]` (time axis 0).

    `y_t = r_t + gamma (1 - terminated_t) ((1 - lam) next_q_tot_t + lam y_{t+1})`,
    with `y_T = next_q_tot_{T-1}` past the last step: lam = 0 is :func:`td_targets`
    (returned exactly, so the paper's setting is unchanged), lam = 1 the discounted
    rewards to the end of the stored episode plus its bootstrap there. A
    termination cuts both the bootstrap and the recursion, so the steps after an
    episode's end (padding) never reach the steps before it. `gamma` and `lam`
    may be traced (per-seed sweeps). ``unroll``: time steps per trip of the
    backward scan's loop (``train.scan_unroll``, as the agent's scan): the same
    arithmetic in fewer trips.
    """
    not_done = 1.0 - terminated.astype(rewards.dtype)

    def back(later, xs):
        r, nd, q_next = xs
        y = r + gamma * nd * ((1.0 - lam) * q_next + lam * later)
        return y, y

    _, ys = jax.lax.scan(
        back, next_q_tot[-1], (rewards, not_done, next_q_tot), reverse=True, unroll=unroll
    )
    one_step = td_targets(rewards, terminated, next_q_tot, gamma)
    return jnp.where(lam > 0, ys, one_step)


def double_q_next_actions(online_qs_next: jax.Array, avail_next: jax.Array) -> jax.Array:
    """Greedy next actions of the online net over available actions.

    Args:
      online_qs_next: `[T, B, n, A]` online-network Qs at `t + 1`.
      avail_next: `[T, B, n, A]` available-action mask (bool or 0/1) at `t + 1`.

    Returns:
      `[T, B, n]` int32. An agent with no available action gets action 0.
    """
    masked = jnp.where(avail_next != 0, online_qs_next, -jnp.inf)
    return jnp.argmax(masked, axis=-1).astype(jnp.int32)


def gather_q(qs: jax.Array, actions: jax.Array) -> jax.Array:
    """Q of the chosen actions: `qs [..., n, A]`, `actions [..., n]` int -> `[..., n]`."""
    idx = actions.astype(jnp.int32)[..., None]
    return jnp.take_along_axis(qs, idx, axis=-1)[..., 0]


def td_loss(q_tot: jax.Array, y: jax.Array, mask: jax.Array) -> jax.Array:
    """Masked mean of `(sg(y) - q_tot)^2`, all `[T, B]` -> scalar.

    The stop-gradient is applied here so no caller can differentiate through the
    targets (and hence the target networks) by mistake.
    """
    return masked_mean(jnp.square(jax.lax.stop_gradient(y) - q_tot), mask)
