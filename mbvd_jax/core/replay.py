"""On-device ring buffer of whole episodes, generic over any pytree of arrays.

Every leaf of `EpisodeBuffer.data` has a leading episode axis of size
`capacity`. Slots are filled from 0 upward and, once full, overwritten oldest
first, so the stored episodes are always slots `[0, num_stored)`. All functions
are pure and jit/vmap safe (vmap them over a leading seed axis).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EpisodeBuffer:
    """Ring buffer state.

    Attributes:
      data: pytree; each leaf `[capacity, ...]` (dtype of the example episode).
      insert_pos: `[]` int32, slot the next episode is written to.
      num_stored: `[]` int32, number of valid slots, at most `capacity`.
      capacity: static number of episode slots.
    """

    data: object
    insert_pos: jax.Array
    num_stored: jax.Array
    capacity: int = struct.field(pytree_node=False)


def buffer_init(example_episode, capacity: int) -> EpisodeBuffer:
    """Zero buffer shaped like `example_episode` (one episode, no leading axis).

    Leaves may be arrays or `jax.ShapeDtypeStruct`s; each keeps its dtype, so
    e.g. actions stored as uint8 stay uint8.
    """
    data = jax.tree.map(lambda x: jnp.zeros((capacity, *x.shape), dtype=x.dtype), example_episode)
    zero = jnp.zeros((), jnp.int32)
    return EpisodeBuffer(data=data, insert_pos=zero, num_stored=zero, capacity=capacity)


def buffer_add(buf: EpisodeBuffer, episodes) -> EpisodeBuffer:
    """Write `E` episodes (each leaf `[E, ...]`, `E <= capacity`) at the insert position.

    A scatter at `(insert_pos + arange(E)) % capacity` handles wrap-around for any
    E; `dynamic_update_slice` cannot, because it clamps instead of wrapping.
    Values are cast to the buffer's dtypes, so collectors may pass int32 actions
    to a uint8 action leaf.
    """
    num_new = jax.tree.leaves(episodes)[0].shape[0]
    if num_new > buf.capacity:
        raise ValueError(f"cannot add {num_new} episodes to a buffer of {buf.capacity}")
    idx = (buf.insert_pos + jnp.arange(num_new, dtype=jnp.int32)) % buf.capacity
    data = jax.tree.map(
        lambda d, x: d.at[idx].set(x.astype(d.dtype), unique_indices=True), buf.data, episodes
    )
    return buf.replace(
        data=data,
        insert_pos=(buf.insert_pos + num_new) % buf.capacity,
        num_stored=jnp.minimum(buf.num_stored + num_new, buf.capacity),
    )


def buffer_add_first(buf: EpisodeBuffer, episodes, count) -> EpisodeBuffer:
    """`buffer_add` of the first `count` of `N` episodes (each leaf `[N, ...]`,
    `N <= capacity`; `count` traced, `0 <= count <= N`), in their order.

    The rest are not written: their scatter indices lie past the buffer (each its own,
    so the indices stay unique) and are dropped.
    """
    num = jax.tree.leaves(episodes)[0].shape[0]
    if num > buf.capacity:
        raise ValueError(f"cannot add {num} episodes to a buffer of {buf.capacity}")
    slot = jnp.arange(num, dtype=jnp.int32)
    idx = jnp.where(slot < count, (buf.insert_pos + slot) % buf.capacity, buf.capacity + slot)
    data = jax.tree.map(
        lambda d, x: d.at[idx].set(x.astype(d.dtype), mode="drop", unique_indices=True),
        buf.data,
        episodes,
    )
    return buf.replace(
        data=data,
        insert_pos=(buf.insert_pos + count) % buf.capacity,
        num_stored=jnp.minimum(buf.num_stored + count, buf.capacity),
    )


def buffer_can_sample(buf: EpisodeBuffer, batch_size: int) -> jax.Array:
    """`[]` bool: at least `batch_size` episodes are stored (PyMARL's rule)."""
    return buf.num_stored >= batch_size


def sample_indices(buf: EpisodeBuffer, key: jax.Array, batch_size: int) -> jax.Array:
    """`[B]` int32 slot indices, uniform over the stored episodes.

    When `num_stored >= B` the draw is without replacement, as PyMARL: the B
    stored slots with the largest i.i.d. uniform scores (`lax.top_k`, O(capacity),
    a few microseconds at capacity 5000) form a uniformly random B-subset; unused
    slots score -1 and are never picked. With fewer stored episodes it falls back
    to drawing with replacement from the stored ones (only reachable if the
    caller ignores `buffer_can_sample`); an empty buffer yields slot 0.
    """
    key_subset, key_repl = jax.random.split(key)
    stored = jnp.arange(buf.capacity) < buf.num_stored
    scores = jnp.where(stored, jax.random.uniform(key_subset, (buf.capacity,)), -1.0)
    without = jax.lax.top_k(scores, batch_size)[1].astype(jnp.int32)
    with_repl = jax.random.randint(key_repl, (batch_size,), 0, jnp.maximum(buf.num_stored, 1))
    return jnp.where(buf.num_stored >= batch_size, without, with_repl)


def buffer_sample(buf: EpisodeBuffer, key: jax.Array, batch_size: int):
    """Pytree of `batch_size` stored episodes, each leaf `[B, ...]` (see `sample_indices`)."""
    idx = sample_indices(buf, key, batch_size)
    return jax.tree.map(lambda d: d[idx], buf.data)


def bytes_per_episode(buf: EpisodeBuffer) -> int:
    """Bytes one episode slot takes, summed over leaves.

    Counts the axes after the episode axis, so call it on a single-seed buffer
    (e.g. `jax.eval_shape(buffer_init, example, capacity)`), not a vmapped one.
    """
    return sum(
        math.prod(x.shape[1:]) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(buf.data)
    )


def bytes_per_step(buf: EpisodeBuffer, episode_length: int) -> float:
    """Bytes per stored environment step, for an episode of `episode_length` steps."""
    return bytes_per_episode(buf) / episode_length
