"""Running state statistics: exact merges, masks, clipping, and the trainer's carry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy_env import CoordinationGame

from mbvd_jax import config as C
from mbvd_jax.core.normalize import CLIP, NormStats, norm_init, norm_update, normalize
from mbvd_jax.core.program import make_train


def moments(x):
    x = np.asarray(x, np.float64)
    return x.mean(0), x.var(0)


def test_first_update_from_the_placeholder_is_exact():
    """The fresh tracker's var = 1 is a placeholder: one batch gives that batch's moments."""
    x = np.array([[1.0, -2.0, 10.0], [3.0, 2.0, 10.0], [5.0, 0.0, 10.0]], np.float32)
    stats = norm_update(norm_init(3), jnp.asarray(x), jnp.ones(3, bool))
    # Hand values: means (3, 0, 10); population variances (8/3, 8/3, 0).
    np.testing.assert_allclose(stats.mean, [3.0, 0.0, 10.0], rtol=1e-6)
    np.testing.assert_allclose(stats.var, [8 / 3, 8 / 3, 0.0], rtol=1e-6, atol=1e-7)
    assert float(stats.count) == 3.0


def test_merges_match_the_moments_of_the_concatenated_data():
    rng = np.random.default_rng(0)
    batches = [
        rng.normal(loc=3.0, scale=s, size=(m, 5)).astype(np.float32)
        for m, s in ((7, 0.5), (1, 2.0), (40, 4.0), (3, 1.0))
    ]
    stats = norm_init(5)
    for i, b in enumerate(batches):
        stats = norm_update(stats, jnp.asarray(b), jnp.ones(len(b), bool))
        mean, var = moments(np.concatenate(batches[: i + 1]))
        np.testing.assert_allclose(stats.mean, mean, rtol=1e-5)
        np.testing.assert_allclose(stats.var, var, rtol=1e-4)
    assert float(stats.count) == sum(len(b) for b in batches)


def test_masked_rows_are_ignored_and_leading_axes_flatten():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 3, 2)).astype(np.float32)  # [T, B, S]
    mask = rng.random((4, 3)) < 0.6
    mask[0, 0] = True
    poisoned = np.where(mask[..., None], x, 1e6).astype(np.float32)
    stats = norm_update(norm_init(2), jnp.asarray(poisoned), jnp.asarray(mask))
    mean, var = moments(x[mask])
    np.testing.assert_allclose(stats.mean, mean, rtol=1e-5)
    np.testing.assert_allclose(stats.var, var, rtol=1e-4)
    assert float(stats.count) == mask.sum()

    # A batch with no valid row changes nothing (including the placeholder).
    again = norm_update(stats, jnp.asarray(poisoned), jnp.zeros((4, 3), bool))
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(stats), strict=True):
        np.testing.assert_array_equal(a, b)
    fresh = norm_update(norm_init(2), jnp.asarray(poisoned), jnp.zeros((4, 3), bool))
    np.testing.assert_array_equal(fresh.mean, 0.0)
    np.testing.assert_array_equal(fresh.var, 1.0)
    assert float(fresh.count) == 0.0


def test_normalize_standardises_and_clips():
    x = jnp.array([[0.0, 1.0], [4.0, -1e4], [2.0, 1e4]])
    np.testing.assert_array_equal(normalize(None, x), x)
    stats = NormStats(mean=jnp.array([2.0, 0.0]), var=jnp.array([4.0, 1.0]), count=jnp.float32(10))
    z = np.asarray(normalize(stats, x))
    np.testing.assert_allclose(z[:, 0], [-1.0, 1.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(z[:, 1], [1.0, -CLIP, CLIP], rtol=1e-6)
    # A constant feature (var 0) stays finite thanks to the epsilon, and is clipped.
    flat = NormStats(mean=jnp.zeros(1), var=jnp.zeros(1), count=jnp.float32(3))
    np.testing.assert_array_equal(normalize(flat, jnp.array([[0.0], [1.0]])), [[0.0], [CLIP]])


@pytest.mark.parametrize("collect", ["episodes", "rolling"])
def test_trainer_carries_statistics_of_the_valid_states(collect):
    """Episodes end by termination after 2 of 6 steps: 3 valid states each, 4 zero rows.

    The toy state is a one-hot of a uniform target over 4 symbols, so every
    entry's mean tends to 1/4; zero rows leaking in would pull it to 3/28. Rolling
    envs (train.collect=rolling) store the episodes that ended in an iteration, as
    many as the loop finished: the statistics count exactly those.
    """
    env = CoordinationGame(num_actions=4, episode_limit=6, terminate_at=2)
    cfg = C.from_dict(
        {
            "algo": "qmix",
            "train": {
                "seeds": 2,
                "buffer_size": 64,
                "batch_size": 8,
                "eps_anneal_steps": 200,
                "normalize": True,
                "collect": collect,
            },
            "run": {"log_every": 120},
        }
    )
    trainer = make_train(cfg, env)
    ts = trainer.init()
    np.testing.assert_array_equal(ts.norm.count, 0.0)
    ts, m = trainer.chunk(ts)
    m = jax.device_get(m)
    episodes = np.asarray(ts.episodes)
    pending = 0 if ts.rolling is None else np.asarray(ts.rolling.pending)
    np.testing.assert_array_equal(episodes - pending, trainer.iterations_per_chunk)
    np.testing.assert_array_equal(ts.norm.count, 3 * episodes)
    mean = np.asarray(ts.norm.mean)
    assert mean.shape == (2, env.state_size)
    np.testing.assert_allclose(mean.sum(-1), 1.0, rtol=1e-5)  # one-hot rows
    # About 60 states a run (a standard deviation of 0.056 each entry); rolling envs draw
    # other targets, whose entries come within 0.12 (the exact check follows).
    np.testing.assert_allclose(mean, 0.25, atol=0.1 if collect == "episodes" else 0.12)
    # Exact: the carried mean is the average of the stored valid states.
    stored = jax.device_get(ts.buffer.data)
    valid = np.concatenate([np.ones_like(stored.filled[:, :, :1]), stored.filled], axis=-1)
    stored_n = np.asarray(ts.buffer.num_stored)
    np.testing.assert_array_equal(stored_n, episodes)  # the buffer still holds every episode
    for r in range(2):
        states = stored.state[r, : stored_n[r]][valid[r, : stored_n[r]]]
        np.testing.assert_allclose(mean[r], states.mean(0), rtol=1e-5)
    assert np.isfinite(m["loss_td"][:, -1]).all()

    ts, m = trainer.chunk(ts)
    np.testing.assert_array_equal(ts.norm.count, 3 * np.asarray(ts.episodes))
    assert np.isfinite(jax.device_get(m["loss_td"])[:, -1]).all()
