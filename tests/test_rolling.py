"""train.collect=rolling: envs that keep their episodes across iterations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_program import small_config
from toy_env import CoordinationGame, MaskedDuel

from mbvd_jax import config as C
from mbvd_jax.config_fields import replace_dotted
from mbvd_jax.core.collect import PolicyGroup, collect
from mbvd_jax.core.networks import AgentRNN
from mbvd_jax.core.program import UnsupportedConfig, make_train
from mbvd_jax.core.replay import buffer_add_first, buffer_init
from mbvd_jax.core.rolling import ROOM_PER_ENV, collect_rolling, rolling_init

R, E, H = 2, 3, 8


def _policy(env):
    agent = AgentRNN(num_actions=env.num_actions, hidden_dim=H)
    D = env.obs_size + env.num_actions + env.num_agents
    p = agent.init(jax.random.key(0), jnp.zeros((env.num_agents, H)), jnp.zeros((2, D)))
    return agent, jax.tree.map(lambda x: jnp.stack([x] * R), p)


def test_rolling_episodes_are_whole_and_every_step_is_in_exactly_one():
    """MaskedDuel's episodes end at 2 hits or 6 steps, so their lengths spread. Over
    iterations every stored episode is a whole one (a prefix of filled steps from its
    reset, its end flagged at its last step, zeros after), its records line up with the
    env's rules (a step pays 1 iff both agents picked the target the state before it
    showed, from the actions available there), each run stores at least its quota, and
    the steps taken are exactly the stored episodes' plus those still in progress."""
    env = MaskedDuel(num_actions=4, episode_limit=6, win_hits=2)
    agent, params = _policy(env)
    K, T = env.num_actions, env.episode_limit
    roll = jax.vmap(lambda k: rolling_init(env, H, E, k))(jax.random.split(jax.random.key(1), R))
    eps = jnp.full(R, 0.7)
    run = jax.jit(
        lambda roll, keys: collect_rolling(env, agent, params, None, eps, keys, roll, E, 2)
    )
    keys = jax.random.split(jax.random.key(2), R)
    taken = np.zeros(R, int)
    stored = np.zeros(R, int)
    lengths = []
    for _ in range(6):
        keys = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
        quota = np.maximum(E - np.asarray(roll.pending), 0)
        pending_before = np.asarray(roll.pending)
        roll, out, test = run(roll, keys)
        assert test is None
        out = jax.device_get(out)
        count = np.asarray(out.count)
        assert (count >= quota).all() and (count <= ROOM_PER_ENV * E).all()
        np.testing.assert_array_equal(np.asarray(roll.pending), pending_before + count)
        roll = roll.replace(pending=roll.pending - E)  # the trainer's E updates
        taken += np.asarray(out.steps)
        for r in range(R):
            for i in range(count[r]):
                ep = jax.tree.map(lambda x, r=r, i=i: np.asarray(x[r, i]), out.episodes)
                L = int(out.stats.length[r, i])
                lengths.append(L)
                assert ep.filled[:L].all() and not ep.filled[L:].any()
                assert not ep.terminated[: L - 1].any() and not ep.terminated[L:].any()
                assert ep.terminated[L - 1] or L == T
                assert (ep.state[L + 1 :] == 0).all() and (ep.reward[L:] == 0).all()
                np.testing.assert_allclose(ep.reward.sum(), out.stats.ret[r, i])
                target = np.argmax(ep.state[:L, :K], axis=-1)
                hit = (ep.actions[:L] == target[:, None]).all(axis=-1)
                np.testing.assert_array_equal(ep.reward[:L], hit.astype(np.float32))
                chosen = np.take_along_axis(ep.avail[:L], ep.actions[:L, :, None], axis=-1)
                assert chosen.all()  # never an unavailable action
                assert out.stats.won[r, i] == (hit.sum() >= env.win_hits)
            stored[r] += out.stats.length[r, : count[r]].sum()
    in_progress = np.asarray(roll.length).sum(axis=1)
    np.testing.assert_array_equal(taken, stored + in_progress)
    assert len(set(lengths)) > 1  # the lengths did spread


@pytest.fixture(scope="module")
def duel():
    """MaskedDuel (3 hits in 6 steps) and a rolling trainer of it: the learning test's,
    whose compiled chunk and evaluation the test-episode check reuses."""
    env = MaskedDuel(num_actions=4, episode_limit=6, win_hits=3)
    cfg = small_config(
        collect="rolling", envs_per_seed=4, buffer_size=64, batch_size=8, target_update_episodes=7
    )
    return env, make_train(cfg, env)


def _check_test_episodes(trainer):
    ts, _ = trainer.chunk(trainer.init())
    key = jax.random.key(4)
    want = jax.device_get(trainer.evaluate_stats(ts, key))
    _, _, played = trainer.chunk_eval(ts, jax.random.split(key, 2))
    played = jax.device_get(played)
    assert set(played) == set(want)
    for name in want:
        np.testing.assert_allclose(played[name], want[name], rtol=1e-6, err_msg=name)


def test_rolling_test_episodes_are_the_standalone_evaluation(duel):
    """Greedy test episodes played inside the rolling loop are evaluate_stats's episodes
    (the same keys; the toy's arithmetic does not depend on the batch), masks and wins
    included."""
    _check_test_episodes(duel[1])


@pytest.mark.slow  # the same check without masks or wins: another three compiles
def test_rolling_test_episodes_without_masks_are_the_standalone_evaluation():
    env = CoordinationGame(num_actions=4, episode_limit=4)
    cfg = small_config(collect="rolling", envs_per_seed=4, buffer_size=64, batch_size=4)
    _check_test_episodes(make_train(cfg, env))


def test_rolling_trainer_learns_and_pays_one_update_per_episode(duel):
    """Random play wins MaskedDuel (3 hits in 6 steps) rarely; the greedy policy
    trained with rolling collection wins most episodes, both rates measured here."""
    env, trainer = duel
    ts = trainer.init()
    random_play = jax.vmap(lambda p, k: collect(env, trainer.learner.agent, p, None, 1.0, k, 256))
    random_rate = float(
        jnp.mean(random_play(ts.params["agent"], jax.random.split(jax.random.key(9), 2))[1].won)
    )
    iterations = 0
    for _ in range(6):
        ts, m = trainer.chunk(ts)
        iterations += trainer.iterations_per_chunk
    m = jax.device_get(m)
    greedy_rate = np.asarray(trainer.evaluate_stats(ts, jax.random.key(1))["won"]).mean(axis=1)
    assert random_rate < 0.2
    assert (greedy_rate > random_rate + 0.4).all(), (random_rate, greedy_rate)
    # E gradient steps an iteration, each paying for one stored episode.
    paid = np.asarray(ts.episodes) - np.asarray(ts.rolling.pending)
    np.testing.assert_array_equal(paid, 4 * iterations)
    assert ((0 <= ts.rolling.pending) & (ts.rolling.pending <= (ROOM_PER_ENV - 1) * 4)).all()
    # Updates start once 8 episodes are stored: at most the first iteration's 4 ran none.
    unpaid = paid - np.asarray(ts.updates)
    assert ((unpaid == 0) | (unpaid == 4)).all()
    # The last copy follows the update that paid for the last multiple of 7 episodes.
    np.testing.assert_array_equal(np.asarray(ts.last_sync), paid // 7 * 7)
    assert (np.asarray(m["episode_length"]) <= env.episode_limit).all()
    # The loop's steps: whole chunks between end checks, the same for every run.
    steps = np.asarray(m["batch_steps"])
    assert (steps % 10 == 0).all() and (steps == steps[:1]).all()
    assert np.isfinite(np.asarray(m["train_win_rate"])).any()


class QuitGame(CoordinationGame):
    """Terminates as soon as the first agent picks action 0."""

    def __init__(self):
        super().__init__(num_actions=2, episode_limit=50)
        self.ends_early = True

    def step(self, state, actions):
        out = super().step(state, actions)
        quit_ = actions.reshape(-1)[0] == 0
        return out.replace(terminated=quit_, truncated=out.truncated & ~quit_)


def test_rolling_pending_stays_bounded_when_runs_differ_in_speed():
    """Run 0 plays at random (its episodes end after 2 steps on average), run 1 greedily
    never quits (50 steps). Run 0 keeps playing while run 1 meets its quota, but banks
    no more than 2E pending episodes, however many iterations go by."""
    env = QuitGame()
    agent, params = _policy(env)
    params["params"]["head"]["bias"] = params["params"]["head"]["bias"].at[:, 0].set(-100.0)
    roll = jax.vmap(lambda k: rolling_init(env, H, E, k))(jax.random.split(jax.random.key(1), R))
    eps = jnp.array([1.0, 0.0])
    run = jax.jit(
        lambda roll, keys: collect_rolling(env, agent, params, None, eps, keys, roll, E, 5)
    )
    keys = jax.random.split(jax.random.key(2), R)
    pendings = []
    for _ in range(8):
        keys = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
        before = np.asarray(roll.pending)
        roll, out, _ = run(roll, keys)
        count = np.asarray(out.count)
        assert (count >= np.maximum(E - before, 0)).all()
        assert (before + count <= ROOM_PER_ENV * E).all(), (before, count)
        np.testing.assert_array_equal(np.asarray(out.stats.length)[1, : count[1]], 50)
        roll = roll.replace(pending=roll.pending - E)  # the trainer's E updates
        pendings.append(np.asarray(roll.pending))
    pendings = np.array(pendings)
    assert (pendings >= 0).all() and (pendings <= (ROOM_PER_ENV - 1) * E).all(), pendings
    assert pendings[:, 0].max() > 0  # the fast run did bank episodes past its quota
    np.testing.assert_array_equal(pendings[:, 1], 0)  # the slow one finished exactly E


def test_rolling_refuses_a_replay_smaller_than_an_iteration():
    with pytest.raises(C.ConfigError, match=r"train\.buffer_size=11 holds fewer"):
        small_config(collect="rolling", envs_per_seed=4, buffer_size=11, batch_size=4)


def test_rolling_refuses_envs_whose_state_cannot_be_selected():
    env = CoordinationGame()
    env.state_is_selectable = False
    with pytest.raises(UnsupportedConfig, match=r"train\.collect=episodes"):
        make_train(small_config(collect="rolling"), env)


def test_rolling_test_group_keeps_the_loop_open():
    """An active test group's episodes end before the loop does, even when the runs'
    quotas are already met (pending episodes from earlier iterations)."""
    env = CoordinationGame(num_actions=4, episode_limit=4)
    agent, params = _policy(env)
    roll = jax.vmap(lambda k: rolling_init(env, H, E, k))(jax.random.split(jax.random.key(1), R))
    roll = roll.replace(pending=jnp.full(R, E))  # quota 0
    keys = jax.random.split(jax.random.key(2), R)
    test = PolicyGroup(params, None, jnp.zeros(R), jax.random.split(jax.random.key(3), R), 5)
    _, out, played = collect_rolling(
        env, agent, params, None, jnp.ones(R), keys, roll, E, 3, test=test
    )
    np.testing.assert_array_equal(played["length"], 4)
    assert (np.asarray(out.steps) > 0).all()  # the rolling envs kept going meanwhile
    _, out0, _ = collect_rolling(env, agent, params, None, jnp.ones(R), keys, roll, E, 3)
    np.testing.assert_array_equal(out0.steps, 0)  # no test, no quota: no steps


def test_buffer_add_first_writes_only_the_first_count_in_order():
    buf = buffer_init(jnp.zeros(2), 5)
    buf = buf.replace(insert_pos=jnp.int32(3), num_stored=jnp.int32(3))
    new = jnp.arange(8, dtype=jnp.float32).reshape(4, 2) + 1
    out = jax.jit(buffer_add_first)(buf, new, jnp.int32(3))
    np.testing.assert_array_equal(out.data[3], new[0])
    np.testing.assert_array_equal(out.data[4], new[1])
    np.testing.assert_array_equal(out.data[0], new[2])  # wrapped around
    np.testing.assert_array_equal(out.data[1:3], 0)  # the fourth was not written
    assert int(out.insert_pos) == 1 and int(out.num_stored) == 5
    none = jax.jit(buffer_add_first)(buf, new, jnp.int32(0))
    np.testing.assert_array_equal(none.data, buf.data)
    assert int(none.insert_pos) == 3 and int(none.num_stored) == 3


def test_a_stopped_and_resumed_rolling_run_matches_a_straight_run(tmp_path):
    """The envs' episodes in progress are in the checkpoint: a run stopped between
    chunks and resumed is the straight run, bit for bit, rows and evaluations too."""
    from test_checkpoint import leaves, metric_rows, new_dir, toy_config

    from mbvd_jax.loop import train

    cfg = toy_config(total_steps=240)
    cfg = replace_dotted(replace_dotted(cfg, "train.collect", "rolling"), "train.envs_per_seed", 2)
    # Episodes of 4 to 30 steps against end checks every 10: some span iterations.
    env = lambda: MaskedDuel(num_actions=4, episode_limit=30, win_hits=4)
    straight = train(cfg, new_dir(cfg, tmp_path / "straight"), env=env())
    run_dir = new_dir(cfg, tmp_path / "stopped")
    first = train(cfg, run_dir, env=env(), max_chunks=3)
    assert 0 < first.env_steps < straight.env_steps
    assert int(np.asarray(first.state.rolling.length).sum()) > 0  # saved mid-episode
    resumed = train(cfg, run_dir, env=env(), resume=True)
    assert resumed.env_steps == straight.env_steps
    for x, y in zip(leaves(straight.state), leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(x, y)
    assert metric_rows(straight.run_dir) == metric_rows(run_dir)
    np.testing.assert_allclose(straight.test_returns, resumed.test_returns)


def test_empty_arrays_survive_the_checkpoint_format():
    """MJX states hold arrays of no elements (the hopper's actuator activations), which
    Orbax cannot write: they are saved as a stand-in and come back empty."""
    from mbvd_jax import checkpoint as ckpt

    tree = {"act": jnp.zeros((2, 3, 0)), "q": jnp.ones((2, 3))}
    saved = ckpt.to_saveable(tree)
    assert saved["act"].shape == (1,) and saved["q"].shape == (2, 3)
    back = ckpt.from_saveable(tree, saved)
    assert back["act"].shape == (2, 3, 0) and back["act"].dtype == tree["act"].dtype
    np.testing.assert_array_equal(back["q"], tree["q"])
    abstract = ckpt.to_saveable(jax.eval_shape(lambda: tree))
    assert abstract["act"].shape == (1,)


@pytest.mark.slow  # two swept MBVD runs (25 s): options each tested alone above
def test_rolling_mbvd_sweep_trains_every_run_and_pays_its_episodes():
    """MBVD under rolling envs, over a sweep of the horizon (each run its own envs):
    every run's world model and TD losses and imagination errors are finite, and each
    run pays one gradient step per stored episode."""
    env = MaskedDuel(num_actions=4, episode_limit=6, win_hits=3)
    cfg = C.from_dict(
        {
            "algo": "mbvd",
            "train": {
                "seeds": 1,
                "collect": "rolling",
                "envs_per_seed": 4,
                "buffer_size": 32,
                "batch_size": 8,
            },
            "run": {"log_every": 240},
        }
    )
    cfg = replace_dotted(cfg, "sweep", {"mbvd.horizon": [1, 3]})
    trainer = make_train(cfg, env)
    ts = trainer.init()
    for _ in range(2):
        ts, m = trainer.chunk(ts)
    m = jax.device_get(m)
    iterations = 2 * trainer.iterations_per_chunk
    paid = np.asarray(ts.episodes) - np.asarray(ts.rolling.pending)
    np.testing.assert_array_equal(paid, 4 * iterations)
    assert (np.asarray(ts.updates) > 0).all()
    for name in ("loss_td", "loss_rc", "loss_kl_balance"):
        assert np.isfinite(m[name][:, -1]).all(), name
    # Every run imagines the sweep's largest k and logs each step's error.
    for i in (1, 2, 3):
        assert np.isfinite(m[f"imagine_err_{i}"][:, -1]).all(), i
    assert sorted(run.point["mbvd.horizon"] for run in trainer.runs) == [1, 3]
