"""The compiled trainer on a small cooperative task: learning, seeds, determinism."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy_env import CoordinationGame, MaskedDuel

from mbvd_jax import config as C
from mbvd_jax.core.collect import collect
from mbvd_jax.core.learner import length_version, sample_step, update_step_groups
from mbvd_jax.core.program import length_buckets, make_train, resolve_length_buckets
from mbvd_jax.core.replay import buffer_add


def small_config(algo="qmix", **train):
    # Raw states: the toy game's state is a one-hot, and these tests pin the learner,
    # not the running normaliser (tests/test_normalize.py does).
    base = {
        "normalize": False,
        "seeds": 2,
        "buffer_size": 200,
        "batch_size": 16,
        "eps_anneal_steps": 1500,
        "target_update_episodes": 50,
    }
    base.update(train)
    return C.from_dict(
        {"algo": algo, "train": base, "run": {"log_every": 400, "eval_episodes": 16}}
    )


def run_chunks(trainer, chunks):
    ts = trainer.init()
    for _ in range(chunks):
        ts, metrics = trainer.chunk(ts)
    return ts, jax.device_get(metrics)


def train_to_optimum(env, algo, chunks):
    """Train; greedy returns start below 2 and end at the optimum 4 in every seed.

    Returns the final carry and each chunk's metrics (host arrays [R, iterations]).
    """
    trainer = make_train(small_config(algo), env)
    ts = trainer.init()
    before = np.asarray(trainer.evaluate(ts, jax.random.key(0))).mean()
    history = []
    for _ in range(chunks):
        ts, m = trainer.chunk(ts)
        history.append(jax.device_get(m))
    after = np.asarray(trainer.evaluate(ts, jax.random.key(1))).mean(axis=1)
    assert before < 2.0
    np.testing.assert_allclose(after, 4.0)
    return ts, history


@pytest.mark.parametrize("algo", ["qmix", "vdn"])
def test_learns_the_joint_optimum(algo):
    """Random play earns 4/16 = 0.25 per episode; the optimum is 4 (both pick the target)."""
    train_to_optimum(CoordinationGame(num_actions=4, episode_limit=4), algo, 8)


def test_seeds_start_apart_and_same_seed_repeats():
    env = CoordinationGame()
    trainer = make_train(small_config(), env)
    ts = trainer.init()
    kernel = np.asarray(ts.params["agent"]["params"]["encoder"]["kernel"])
    assert not np.allclose(kernel[0], kernel[1])
    _, m1 = run_chunks(trainer, 2)
    _, m2 = run_chunks(make_train(small_config(), env), 2)
    for key in ("loss_td", "train_return", "grad_norm"):
        np.testing.assert_array_equal(m1[key], m2[key])
    assert not np.array_equal(m1["train_return"][0], m1["train_return"][1])


def test_sweep_runs_every_value_in_one_program():
    env = CoordinationGame()
    cfg = C.from_dict(
        {
            "algo": "qmix",
            "train": {"seeds": 2, "buffer_size": 64, "batch_size": 8},
            "run": {"log_every": 80},
            "sweep": {"train.lr": [1e-4, 1e-3]},
        }
    )
    trainer = make_train(cfg, env)
    assert [(r.seed, r.point["train.lr"]) for r in trainer.runs] == [
        (0, 1e-4),
        (1, 1e-4),
        (0, 1e-3),
        (1, 1e-3),
    ]
    ts = trainer.init()
    lr = np.asarray(ts.opt_state.hyperparams["learning_rate"])
    np.testing.assert_allclose(lr, [1e-4, 1e-4, 1e-3, 1e-3])
    # Trainer.hypers are the runs' hyperparameters as init gives them.
    for got, want in zip(jax.tree.leaves(ts.hp), jax.tree.leaves(trainer.hypers), strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(np.asarray(trainer.hypers.lr), [1e-4, 1e-4, 1e-3, 1e-3])
    ts, m = trainer.chunk(ts)
    assert np.asarray(m["env_steps"]).shape == (4, trainer.iterations_per_chunk)


def replay_of_random_play(trainer, env, episodes=8):
    """The trainer's fresh carry with ``episodes`` random-play episodes in each run's replay."""

    def fill(t, key):
        played, _ = collect(env, trainer.learner.agent, t.params["agent"], None, 1.0, key, episodes)
        return t.replace(buffer=buffer_add(t.buffer, played))

    runs = len(trainer.runs)
    return jax.jit(jax.vmap(fill))(trainer.init(), jax.random.split(jax.random.key(0), runs))


@pytest.mark.slow
def test_update_groups_take_the_same_step():
    """An MBVD gradient step of 4 runs taken 2 runs at a time (train.update_group) is
    the step of all 4 at once, to float32 rounding (batched and single kernels round
    apart by ~1e-8, which RMSProp amplifies over many steps). Slow-marked: the groups
    split the carry's run axis whatever the algorithm's parameters, and QMIX's whole
    chunk with groups is compared by default, below."""
    env = CoordinationGame(episode_limit=4)
    cfg = small_config("mbvd", seeds=4, batch_size=8, envs_per_seed=2)
    trainer = make_train(cfg, env)
    ts = replay_of_random_play(trainer, env)
    tx = trainer.learner.optimizer(cfg.train.rms_decay, cfg.train.rms_eps)
    step = {
        g: jax.jit(lambda s, g=g: update_step_groups(s, tx, trainer.learner, g))(ts) for g in (4, 2)
    }
    ts4, m4 = step[4]
    assert np.asarray(m4["updated"]).all()
    moved = [
        np.abs(np.asarray(a) - np.asarray(b)).max()
        for a, b in zip(jax.tree.leaves(ts4.params), jax.tree.leaves(ts.params), strict=True)
    ]
    assert max(moved) > 1e-4  # the step changed the parameters
    ts_g, m_g = step[2]
    assert np.array_equal(jax.random.key_data(ts4.key), jax.random.key_data(ts_g.key))
    np.testing.assert_array_equal(ts4.updates, ts_g.updates)
    pairs = zip(
        jax.tree.leaves((ts4.params, ts4.opt_state)),
        jax.tree.leaves((ts_g.params, ts_g.opt_state)),
        strict=True,
    )
    for a, b in pairs:
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    for k in m4:
        np.testing.assert_allclose(m_g[k], m4[k], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "algo, env, td_lambda, steps",
    [
        # Episodes of random lengths (a win ends one) and action masks, cut to 32 of 64.
        ("qmix", MaskedDuel(episode_limit=64, win_hits=1), 0.8, 32),
        # Every episode 8 steps: the 8-step version, at its boundary; the world model's
        # terms too (a minute of compiling: -m slow).
        pytest.param(
            "mbvd",
            CoordinationGame(episode_limit=16, terminate_at=8),
            0.8,
            8,
            marks=pytest.mark.slow,
        ),
    ],
)
def test_length_buckets_take_the_step_of_the_whole_batch(algo, env, td_lambda, steps):
    """train.length_buckets=2 (versions of 1/2 and all of T; a version is a compile, and
    test_length_buckets_are_halves_down_from_the_limit picks among more): the update
    runs the shortest that holds every episode of every run's batch, and its step is
    the step on the whole padded batch, to float32 rounding."""
    cfgs = [small_config(algo, batch_size=8, td_lambda=td_lambda, length_buckets=b) for b in (2, 1)]
    cut, full = (make_train(cfg, env) for cfg in cfgs)
    T = env.episode_limit
    assert cut.learner.length_buckets == (-(-T // 2),)
    assert full.learner.length_buckets == ()
    ts = replay_of_random_play(cut, env)
    _, batch, _ = jax.vmap(sample_step, in_axes=(0, None))(ts, cut.learner)
    longest = int(np.asarray(batch.filled).sum(axis=1).max())
    assert steps == min(n for n in (*cut.learner.length_buckets, T) if n >= longest)
    tx = cut.learner.optimizer(cfgs[0].train.rms_decay, cfgs[0].train.rms_eps)
    step = lambda learner: jax.jit(lambda s: update_step_groups(s, tx, learner, 2))
    ts_cut, m_cut = step(cut.learner)(ts)
    ts_full, m_full = step(full.learner)(ts)
    np.testing.assert_array_equal(m_cut.pop("update_steps"), [steps, steps])
    assert np.asarray(m_full["updated"]).all()
    for a, b in zip(jax.tree.leaves(ts_cut.params), jax.tree.leaves(ts_full.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert m_cut.keys() == m_full.keys()
    for k in m_full:
        np.testing.assert_allclose(m_cut[k], m_full[k], rtol=1e-4, atol=1e-6, err_msg=k)


def test_length_buckets_are_halves_down_from_the_limit():
    assert length_buckets(1, 1000) == ()
    assert length_buckets(2, 1000) == (500,)
    assert length_buckets(3, 1000) == (250, 500)
    assert length_buckets(4, 100) == (13, 25, 50)
    assert length_buckets(6, 4) == (1, 2)  # no repeats, nothing as long as T
    # train.length_buckets = 0: 3 where episodes end early and are long enough to pay.
    auto = lambda **env: resolve_length_buckets(SimpleNamespace(**env))
    assert auto(ends_early=True, episode_limit=1000) == 3
    assert auto(ends_early=True, episode_limit=199) == 1
    assert auto(ends_early=False, episode_limit=1000) == 1
    # The version that runs: the shortest that holds the longest episode (2: all of T).
    longest = (1, 250, 251, 500, 501, 1000)
    versions = [int(length_version((250, 500), jnp.int32(n))) for n in longest]
    assert versions == [0, 0, 1, 1, 2, 2]


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
def test_update_group_trains_the_same_runs():
    """The trainer wired with train.update_group=2: the runs of all at once."""
    env = CoordinationGame(episode_limit=4)
    results = {}
    for group in (0, 2):
        cfg = small_config(seeds=4, batch_size=8, envs_per_seed=2, update_group=group)
        trainer = make_train(cfg, env)
        assert trainer.update_group == (group or 4)
        results[group] = run_chunks(trainer, 1)
    (ts0, m0), (ts2, m2) = results[0], results[2]
    assert np.asarray(ts0.updates).min() > 0
    for a, b in zip(jax.tree.leaves(ts0.params), jax.tree.leaves(ts2.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m2["loss"], m0["loss"], rtol=1e-5)
    np.testing.assert_array_equal(m2["updates"], m0["updates"])


def test_update_group_must_divide_the_runs():
    with pytest.raises(ValueError, match=r"train.update_group=3 does not divide the 4 runs"):
        make_train(small_config(seeds=4, update_group=3), CoordinationGame())


def test_updates_wait_for_a_batch_and_target_syncs():
    env = CoordinationGame(episode_limit=4)
    cfg = small_config(seeds=1, batch_size=16, target_update_episodes=10)
    trainer = make_train(cfg, env)
    ts, m = run_chunks(trainer, 1)  # 100 iterations, one episode each
    updated = ~np.isnan(m["loss_td"][0])
    # The buffer holds 16 episodes after iteration 16: updates start there.
    assert not updated[:15].any() and updated[15:].all()
    assert int(ts.updates[0]) == 100 - 15
    assert int(ts.last_sync[0]) == 100
    online = jax.tree.leaves(ts.params)
    target = jax.tree.leaves(ts.target_params)
    assert all(np.array_equal(a, b) for a, b in zip(online, target, strict=True))


def test_target_period_is_exact_with_several_envs_per_seed():
    """4 episodes and 4 updates per iteration, a copy every 7 episodes: the copy
    follows update 98 (of 100), not the end of iteration 24 (episode 96)."""
    env = CoordinationGame(episode_limit=4)
    cfg = small_config(seeds=1, batch_size=8, target_update_episodes=7, envs_per_seed=4)
    trainer = make_train(cfg, env)
    ts, _ = run_chunks(trainer, 1)  # 25 iterations of 4 episodes
    assert int(ts.episodes[0]) == 100 and int(ts.updates[0]) == 100 - 4
    assert int(ts.last_sync[0]) == 98
    # Updates 99 and 100 came after that copy.
    online = jax.tree.leaves(ts.params)
    target = jax.tree.leaves(ts.target_params)
    assert not all(np.array_equal(a, b) for a, b in zip(online, target, strict=True))


def test_terminated_episodes_end_collection_early():
    env = CoordinationGame(episode_limit=6, terminate_at=2)
    trainer = make_train(small_config(seeds=1), env)
    ts, m = run_chunks(trainer, 1)
    np.testing.assert_array_equal(m["episode_length"][0], 2)
    # Its loop ran one chunk between end checks: 6 steps (check_interval(6)) of 2 taken.
    np.testing.assert_array_equal(m["batch_steps"][0], 6)
    stored = jax.device_get(ts.buffer.data)
    assert stored.filled[0, 0].tolist() == [True, True, False, False, False, False]
    assert stored.terminated[0, 0].tolist() == [False, True, False, False, False, False]
    assert int(ts.env_steps[0]) == 2 * trainer.iterations_per_chunk


@pytest.mark.slow  # minutes of compiling on a 2-core CPU: run with -m slow
def test_agents_with_several_joints_learn_the_joint_optimum():
    """Each agent drives 2 joints (the second agent 1 real + 1 padding slot): random
    play hits all 3 real joints with probability 1/27 per step; the optimum is 4."""
    env = CoordinationGame(num_actions=3, episode_limit=4, joints=2, pad_last=True)
    ts, _ = train_to_optimum(env, "qmix", 12)
    # One Q head per joint: the agent head is J * K wide.
    assert ts.params["agent"]["params"]["head"]["kernel"].shape[-1] == 2 * 3
    # Stored episodes hold one action per slot; the padding slot only ever takes 0.
    actions = np.asarray(ts.buffer.data.actions)
    assert actions.shape[-1] == 4
    assert np.all(actions[..., 3] == 0) and np.any(actions[..., 2] != 0)


def raw_keys(tree):
    """Keys as their raw data, so NumPy compares them."""
    return jax.tree.map(
        lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x,
        tree,
    )


def two_iteration_trainer():
    """QMIX on the coordination game, two seeds, two iterations per chunk, 5 test episodes."""
    env = CoordinationGame(num_actions=4, episode_limit=4)
    cfg = C.from_dict(
        {
            "algo": "qmix",
            "train": {"seeds": 2, "buffer_size": 64, "batch_size": 4, "normalize": False},
            "run": {"log_every": 8, "eval_episodes": 5},
        }
    )
    return make_train(cfg, env)


def test_chunk_eval_plays_the_evaluation_of_its_start_and_trains_as_chunk():
    """Two iterations per chunk: the first iteration's test episodes are the
    evaluation of the parameters the chunk starts from (evaluate_stats's, same
    key), the training is the plain chunk's, and only the first iteration's
    episodes come back."""
    trainer = two_iteration_trainer()
    assert trainer.iterations_per_chunk == 2
    ts, _ = trainer.chunk(trainer.init())  # a start past step 0: a filled replay, moved keys
    key = jax.random.key(4)
    want = jax.device_get(trainer.evaluate_stats(ts, key))
    plain_ts, plain_m = trainer.chunk(jax.tree.map(jnp.copy, ts))
    fused_ts, fused_m, played = trainer.chunk_eval(ts, jax.random.split(key, 2))
    for a, b in zip(jax.tree.leaves(jax.device_get(played)), jax.tree.leaves(want), strict=True):
        assert a.shape == (2, 5)
        np.testing.assert_array_equal(a, b)
    raw = lambda t: jax.tree.leaves(jax.device_get(raw_keys(t)))
    for a, b in zip(raw((plain_ts, plain_m)), raw((fused_ts, fused_m)), strict=True):
        np.testing.assert_array_equal(a, b)


def test_evaluation_compiled_ahead_plays_the_same_episodes():
    """The host loop's standalone evaluation, compiled in a thread for a chunk's
    carry (loop.EvaluateAhead), plays evaluate_stats's episodes exactly; a trainer
    whose ahead-of-time compile fails falls back to evaluate_stats."""
    from mbvd_jax.loop import EvaluateAhead

    trainer = two_iteration_trainer()
    ts, _ = trainer.chunk(trainer.init())
    key = jax.random.key(4)
    want = jax.device_get(trainer.evaluate_stats(ts, key))
    compiles = []

    def counted(spec):
        compiles.append(spec)
        return trainer.compile_evaluate(spec)

    ahead = EvaluateAhead(
        SimpleNamespace(compile_evaluate=counted, evaluate_stats=trainer.evaluate_stats)
    )
    ahead.start(ts)
    thread = ahead._thread
    ahead.start(ts)  # a second start keeps the first compile
    assert ahead._thread is thread
    got = jax.device_get(ahead(ts, key))
    assert len(compiles) == 1 and ahead._compiled is not None
    assert set(got) == set(want)
    for name in want:
        np.testing.assert_array_equal(got[name], want[name])

    def failing(spec):
        raise RuntimeError("no compile")

    broken = SimpleNamespace(compile_evaluate=failing, evaluate_stats=trainer.evaluate_stats)
    fallback = EvaluateAhead(broken)
    fallback.start(ts)
    got = jax.device_get(fallback(ts, key))
    assert fallback._compiled is None
    np.testing.assert_array_equal(got["returns"], want["returns"])
