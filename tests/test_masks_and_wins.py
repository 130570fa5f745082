"""Action masks and wins (SMAX's), on a toy env that has both (toy_env.MaskedDuel):
an unavailable action is never taken, wins are counted per episode, and training
raises the greedy win rate above the random policy's, measured here."""

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy_env import CoordinationGame, MaskedDuel

from mbvd_jax import config as C
from mbvd_jax.core.collect import collect, epsilon_greedy
from mbvd_jax.core.program import build_learner, init_params, make_train
from mbvd_jax.loop import train


@pytest.mark.parametrize("epsilon", [0.0, 0.3, 1.0])
def test_epsilon_greedy_never_picks_an_unavailable_action(epsilon):
    """Over random Q values and masks (each with at least one available action),
    greedy, exploring and mixed choices all land on available actions."""
    k_q, k_mask, k_pick, k_first = jax.random.split(jax.random.key(int(epsilon * 10)), 4)
    q = jax.random.normal(k_q, (512, 3, 7)) * 10.0
    avail = jax.random.bernoulli(k_mask, 0.3, (512, 3, 7))
    first = jax.random.randint(k_first, (512, 3), 0, 7)  # one action always available
    avail = avail | jax.nn.one_hot(first, 7, dtype=bool)
    avail = avail.at[:128].set(True)  # some rows with every action available
    picks = np.asarray(epsilon_greedy(k_pick, q, avail, epsilon))
    taken = np.take_along_axis(np.asarray(avail), picks[..., None], axis=-1)[..., 0]
    assert taken.all()
    if epsilon == 0.0:  # greedy: the best available action
        best = np.argmax(np.where(np.asarray(avail), np.asarray(q), -np.inf), axis=-1)
        np.testing.assert_array_equal(picks, best)
    if epsilon == 1.0:  # uniform over the available ones: every one of them is drawn
        counts = np.bincount(picks[:128].reshape(-1), minlength=7)  # 384 draws
        assert (counts > 0).all()


@pytest.mark.parametrize("epsilon", [0.0, 1.0])
def test_collected_actions_are_available_and_wins_are_counted(epsilon):
    env = MaskedDuel(num_actions=5, episode_limit=8, win_hits=2)
    learner = build_learner(C.from_dict({"algo": "vdn"}), env)
    params = init_params(learner, env, jax.random.key(2))["agent"]
    ep, stats = jax.jit(lambda k: collect(env, learner.agent, params, None, epsilon, k, 64))(
        jax.random.key(4)
    )
    actions, avail = (
        np.asarray(ep.actions, np.int64),
        np.asarray(ep.avail),
    )  # [E, T, n], [E, T+1, n, K]
    filled = np.asarray(ep.filled)
    taken = np.take_along_axis(avail[:, :-1], actions[..., None], axis=-1)[..., 0]  # [E, T, n]
    assert taken[filled].all()
    # Only a hit pays (1), and the second hit wins: won <=> return 2, and a won
    # episode ends at its winning step, terminated.
    ret, won = np.asarray(stats.ret), np.asarray(stats.won)
    np.testing.assert_array_equal(won, ret >= 2)
    np.testing.assert_array_equal(won, np.asarray(ep.terminated).any(axis=1))
    assert won.any() or epsilon == 0.0  # random play wins some of 64 episodes
    assert won.shape == (64,) and won.dtype == bool


def test_envs_without_wins_report_none():
    env = CoordinationGame()
    learner = build_learner(C.from_dict({"algo": "vdn"}), env)
    params = init_params(learner, env, jax.random.key(0))["agent"]
    _, stats = collect(env, learner.agent, params, None, 0.5, jax.random.key(1), 4)
    assert stats.won is None


def duel_config(total_steps):
    train_cfg = {
        "normalize": False,
        "seeds": 2,
        "total_steps": total_steps,
        "buffer_size": 400,
        "batch_size": 16,
        "eps_anneal_steps": 2000,
        "target_update_episodes": 50,
    }
    run_cfg = {
        "log_every": 400,
        "eval_every": 800,
        "eval_episodes": 64,
        "save_every": 100_000,
        # Win rates through both evaluation paths: fused into the next chunk, and
        # on their own at the end.
        "fused_eval": True,
        "progress": False,
        "tensorboard": False,
    }
    return C.from_dict({"algo": "qmix", "train": train_cfg, "run": run_cfg})


def test_training_raises_the_win_rate_above_the_random_policy(tmp_path):
    """Random play wins an episode (3 hits in 6 steps, each hit a 1-in-4 to 1-in-16
    chance) rarely; the greedy policy trained here wins most of them. Both rates come
    from this test's own episodes, and the win rates land in metrics.csv."""
    env = MaskedDuel(num_actions=4, episode_limit=6, win_hits=3)
    cfg = duel_config(total_steps=4800)
    trainer = make_train(cfg, env)
    ts = trainer.init()
    random_rate = float(
        jnp.mean(
            jax.vmap(lambda p, k: collect(env, trainer.learner.agent, p, None, 1.0, k, 256)[1].won)(
                ts.params["agent"], jax.random.split(jax.random.key(9), 2)
            )
        )
    )
    (tmp_path / "run").mkdir()
    result = train(cfg, tmp_path / "run", env=env)
    stats = jax.device_get(trainer.evaluate_stats(result.state, jax.random.key(3)))
    greedy_rate = np.asarray(stats["won"]).mean(axis=1)  # [R]
    assert random_rate < 0.2
    assert (greedy_rate > random_rate + 0.4).all(), (random_rate, greedy_rate)
    assert "action_sq" not in stats  # the bins' torque measure is for unmasked envs
    with (tmp_path / "run" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {"test_win_rate", "train_win_rate"} <= set(rows[0])
    tested = [float(r["test_win_rate"]) for r in rows if r["test_win_rate"]]
    assert len(tested) == 2 * 6 and all(0.0 <= x <= 1.0 for x in tested)
    assert all(r["test_win_rate"] == "" for r in rows if not r["test_return"])
    # The last evaluation's win rate is that of the episodes it played.
    last = [float(r["test_win_rate"]) for r in rows[-2:]]
    assert max(last) > random_rate + 0.4
