import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbvd_jax.core.replay import (
    buffer_add,
    buffer_can_sample,
    buffer_init,
    buffer_sample,
    bytes_per_episode,
    bytes_per_step,
)

T = 4


def _example():
    return {"state": jnp.zeros((T, 3), jnp.float32), "actions": jnp.zeros((T, 2), jnp.uint8)}


def _episodes(ids):
    """Episodes whose every entry equals their id (ids start at 1 so no slot looks empty)."""
    ids = jnp.asarray(ids)
    return {
        "state": jnp.broadcast_to(ids[:, None, None], (len(ids), T, 3)).astype(jnp.float32),
        "actions": jnp.broadcast_to(ids[:, None, None], (len(ids), T, 2)).astype(jnp.int32),
    }


def test_init_keeps_dtypes_and_bytes():
    buf = buffer_init(_example(), 7)
    assert buf.data["state"].shape == (7, T, 3) and buf.data["actions"].dtype == jnp.uint8
    assert int(buf.num_stored) == 0 and int(buf.insert_pos) == 0
    assert bytes_per_episode(buf) == T * 3 * 4 + T * 2 * 1
    assert bytes_per_step(buf, T) == 14.0
    shaped = jax.eval_shape(functools.partial(buffer_init, capacity=5000), _example())
    assert bytes_per_episode(shaped) == bytes_per_episode(buf)


def test_wrap_around():
    add = jax.jit(buffer_add)
    buf = buffer_init(_example(), 5)
    buf = add(buf, _episodes([1, 2, 3]))
    assert int(buf.insert_pos) == 3 and int(buf.num_stored) == 3
    buf = add(buf, _episodes([4, 5, 6]))  # 6 wraps into slot 0
    assert int(buf.insert_pos) == 1 and int(buf.num_stored) == 5
    np.testing.assert_array_equal(buf.data["state"][:, 0, 0], [6, 2, 3, 4, 5])
    buf = add(buf, _episodes([7, 8, 9, 10, 11]))  # E == capacity
    assert int(buf.insert_pos) == 1 and int(buf.num_stored) == 5
    np.testing.assert_array_equal(buf.data["state"][:, 0, 0], [11, 7, 8, 9, 10])
    np.testing.assert_array_equal(buf.data["actions"][:, -1, -1], [11, 7, 8, 9, 10])
    assert buf.data["actions"].dtype == jnp.uint8
    with pytest.raises(ValueError):
        buffer_add(buf, _episodes(list(range(1, 7))))


def test_sample_only_stored_without_replacement():
    buf = buffer_add(buffer_init(_example(), 50), _episodes(list(range(1, 11))))
    sample = jax.jit(buffer_sample, static_argnums=2)
    assert bool(buffer_can_sample(buf, 10)) and not bool(buffer_can_sample(buf, 11))
    counts = np.zeros(11)
    for i in range(300):
        batch = sample(buf, jax.random.key(i), 4)
        ids = np.asarray(batch["state"][:, 0, 0]).astype(int)
        assert batch["actions"].dtype == jnp.uint8 and batch["state"].shape == (4, T, 3)
        assert len(set(ids)) == 4 and set(ids) <= set(range(1, 11))
        np.testing.assert_array_equal(batch["actions"][:, 0, 0], ids)
        counts[ids] += 1
    # 1200 draws over 10 episodes: 120 each on average, std about 10.
    assert counts[0] == 0 and counts[1:].min() > 80 and counts[1:].max() < 160


def test_sample_with_replacement_when_few_stored():
    buf = buffer_add(buffer_init(_example(), 50), _episodes([1, 2]))
    # Over many draws of 8 from 2 stored episodes: both are drawn, about equally
    # often, and nothing else (the 48 empty slots hold zeros).
    keys = jax.random.split(jax.random.key(0), 200)
    batch = jax.vmap(lambda k: buffer_sample(buf, k, 8))(keys)
    ids = np.asarray(batch["state"][..., 0, 0]).astype(int)
    assert ids.shape == (200, 8)
    assert set(ids.ravel()) == {1, 2}
    assert abs((ids == 1).mean() - 0.5) < 0.05  # 1600 draws: 0.05 is > 4 standard errors


def test_jit_vmap_over_seeds():
    seeds, cap = 3, 4
    bufs = jax.vmap(lambda _: buffer_init(_example(), cap))(jnp.arange(seeds))
    eps = jax.vmap(lambda s: _episodes(jnp.array([1, 2, 3, 4, 5, 6]) + 10 * s))(jnp.arange(seeds))
    add = jax.jit(jax.vmap(buffer_add))
    first = jax.tree.map(lambda x: x[:, :3], eps)
    bufs = add(add(bufs, first), jax.tree.map(lambda x: x[:, 3:], eps))
    np.testing.assert_array_equal(bufs.insert_pos, [2] * seeds)
    np.testing.assert_array_equal(bufs.num_stored, [cap] * seeds)
    sample = jax.jit(jax.vmap(functools.partial(buffer_sample, batch_size=3)))
    batch = sample(bufs, jax.random.split(jax.random.key(0), seeds))
    assert batch["state"].shape == (seeds, 3, T, 3)
    for s in range(seeds):
        # 4, 5, 6 went to slots 3, 0, 1 (+ 10 * seed); episodes 1 and 2 are gone.
        np.testing.assert_array_equal(
            bufs.data["state"][s, :, 0, 0], np.array([5, 6, 3, 4]) + 10 * s
        )
        ids = set(np.asarray(batch["state"][s, :, 0, 0]).astype(int))
        assert len(ids) == 3 and ids <= {3 + 10 * s, 4 + 10 * s, 5 + 10 * s, 6 + 10 * s}
