"""Short CPU runs of MBVD on halfcheetah: its world model learns (minutes each; ``-m slow``).

These are not benchmarks. They check that MBVD's world-model losses fall and
its imagination error shrinks on the real dynamics within a budget a 2-core
CPU can afford. The default suite's learning test (QMIX beating the random
policy on hopper_3x1) is tests/test_learning.py.
"""

import jax
import numpy as np
import pytest

from mbvd_jax import config as C
from mbvd_jax.build import make_env
from mbvd_jax.core.program import make_train

pytestmark = pytest.mark.slow


def train_to(trainer, ts, total_steps):
    """Run chunks until every run reached ``total_steps``; metrics stacked over iterations."""
    history = []
    while int(np.min(np.asarray(ts.env_steps))) < total_steps:
        ts, metrics = trainer.chunk(ts)
        history.append(jax.device_get(metrics))
    stacked = {k: np.concatenate([h[k] for h in history], axis=1) for k in history[0]}
    return ts, stacked


# Required fall (late / early) of each world-model loss. loss_rc_prior sums the
# latent MSE and the action cross-entropy; the latter stays at chance, log(31) ~ 3.43,
# on this run (the prior's sample carries no action information), so the sum can
# fall only by its latent part; that part is checked on its own.
WORLD_MODEL_LOSSES = {
    "loss_rc": 0.8,
    "rc_prior_latent": 0.8,
    "loss_rc_prior": 0.95,
    "loss_kl_prior_std": 0.8,
    "loss_kl_balance": 0.8,
}
WINDOW = 10  # updates averaged at each end of the run


def cheetah_mbvd_run(**mbvd):
    """MBVD on 100-step HalfCheetah episodes, 10k env steps per seed (85 updates), two seeds.

    States are normalised: with raw states the TD loss starts near 1e5 and
    drives the latents' scale up (mean norm x3.3 over this run), so
    loss_kl_prior_std rises (2.4 -> 4.1) instead of falling.
    """
    total = 10_000
    cfg = C.from_dict(
        {
            "algo": "mbvd",
            "env": {"name": "halfcheetah_6x1", "episode_limit": 100},
            "mbvd": mbvd,
            "train": {
                "seeds": 2,
                "total_steps": total,
                "batch_size": 16,
                "buffer_size": 500,
                "eps_anneal_steps": total,
                "target_update_episodes": 50,
                "normalize": True,
            },
            "run": {"log_every": 1000},
        }
    )
    env = make_env(cfg)
    trainer = make_train(cfg, env)
    _, metrics = train_to(trainer, trainer.init(), total)
    return metrics


@pytest.fixture(scope="module")
def cheetah_mbvd_metrics():
    """The paper's MBVD."""
    return cheetah_mbvd_run()


@pytest.fixture(scope="module")
def cheetah_world_model_metrics():
    """MBVD whose prior learns from the world-model losses alone (``td_through_prior``)."""
    return cheetah_mbvd_run(td_through_prior=False)


def early_late(metrics, key):
    """Per run: means of the first and last WINDOW updates (NaN marks an iteration without one)."""
    out = []
    for row in np.asarray(metrics[key]):
        done = row[np.isfinite(row)]
        assert len(done) >= 4 * WINDOW, (key, len(done))
        out.append((done[:WINDOW].mean(), done[-WINDOW:].mean()))
    return np.asarray(out)  # [R, 2]


def test_mbvd_world_model_losses_decrease_on_halfcheetah(cheetah_mbvd_metrics):
    ends = {key: early_late(cheetah_mbvd_metrics, key) for key in WORLD_MODEL_LOSSES}
    for key, e in ends.items():
        print(f"{key}: early {e[:, 0]}, late {e[:, 1]}")
    for key, ratio in WORLD_MODEL_LOSSES.items():
        assert (ends[key][:, 1] < ratio * ends[key][:, 0]).all(), key


def test_imagination_error_decreases_when_the_prior_is_a_world_model(
    cheetah_world_model_metrics,
):
    """Imagined latents approach the real ones, relative to the latents' size.

    The relative error is the measure: the latents' scale doubles over this run
    (latent_norm 2.1 -> 4.0), so the absolute distance grows with it. Four seeds
    measured (2-core CPU): imagine_rel_err_1 0.93-1.00 -> 0.63-0.76 and
    imagine_rel_err_3 0.96-1.00 -> 0.87-0.89. With the paper's gradient path
    (td_through_prior on) the TD loss shapes the imagined latents instead: they
    grow to 2x (1 step) and 17x (3 steps) the size of the real ones, and no error
    falls reliably; docs/mbvd.md has the figures.
    """
    ends = {i: early_late(cheetah_world_model_metrics, f"imagine_rel_err_{i}") for i in (1, 2, 3)}
    for i, e in ends.items():
        print(f"imagine_rel_err_{i}: early {e[:, 0]}, late {e[:, 1]}")
    for i, e in ends.items():
        assert (e[:, 1] < 0.95 * e[:, 0]).all(), i
        assert (e[:, 1] < 1.0).all(), i  # closer than predicting the zero latent
