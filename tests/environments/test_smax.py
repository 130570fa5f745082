"""SMAX scenarios (envs/smax.py) against JaxMARL's SMAX itself.

The adapter and a HeuristicEnemySMAX built here with the baselines' arguments
start from the same keys and take the same random available actions over whole
episodes (one jitted ``lax.scan`` of each per map, B envs); every step's
observations, world state, masks, reward and end flags are compared, the
adapter's arrays against the raw env's per-agent dicts. The raw env is stepped
with ``step_env`` (no auto-reset) under the adapter's keys: the reset's split,
then the held key folded with the step count.
"""

import importlib.util
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.scenarios import SMAX_SCENARIOS, Overrides

HAS_JAXMARL = importlib.util.find_spec("jaxmarl") is not None
needs_jaxmarl = pytest.mark.skipif(not HAS_JAXMARL, reason="needs the smax extra (jaxmarl)")

B = 4  # envs per map
T = 100  # SMAX's default max_steps: random allies lose or draw well before it
PARITY_MAPS = ["smax_3m", "smax_2s3z"]  # marines; stalkers and zealots


def raw_smax(map_name: str, max_steps: int):
    """JaxMARL's QMIX / VDN baselines' SMAX (config/env/smax.yaml), built here."""
    from jaxmarl.environments.smax import HeuristicEnemySMAX, map_name_to_scenario

    return HeuristicEnemySMAX(
        scenario=map_name_to_scenario(map_name),
        see_enemy_actions=True,
        walls_cause_death=True,
        attack_mode="closest",
        max_steps=max_steps,
    )


def sample(key, avail):
    """A uniform available action per agent: avail [n, K] -> int32 [n]."""
    logits = jnp.where(avail, 0.0, -jnp.inf)
    return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)


def adapter_rollout(env, steps: int):
    """jit(vmap): keys [B] -> the reset's and every step's outputs, and the actions taken."""

    def fields(s):
        return {
            "obs_state": s.obs_state,
            "avail": s.avail_actions,
            "reward": s.reward,
            "terminated": s.terminated,
            "truncated": s.truncated,
            "won": s.won,
            "step": s.step,
            "episode_return": s.episode_return,
        }

    def run(key):
        key, k_act = jax.random.split(key)
        state = env.reset(key)

        def body(state, k):
            actions = sample(k, state.avail_actions)
            state = env.step(state, actions)
            return state, {**fields(state), "actions": actions}

        _, out = jax.lax.scan(body, state, jax.random.split(k_act, steps))
        return fields(state), out

    return jax.jit(jax.vmap(run))


def raw_rollout(raw, steps: int):
    """jit(vmap): (keys [B], actions [B, steps, n]) -> the raw env's outputs, agents stacked."""
    allies = raw.agents
    enemies = slice(raw.num_allies, None)

    def fields(obs, state):
        masks = raw.get_avail_actions(state)
        return {
            "obs": jnp.stack([obs[a] for a in allies]),
            "world_state": obs["world_state"],
            "avail": jnp.stack([masks[a] for a in allies]),
            "allies_alive": state.state.unit_alive[: raw.num_allies],
            "enemies_alive": state.state.unit_alive[enemies],
        }

    def run(key, actions):
        key, _ = jax.random.split(key)  # the adapter's split for its action keys
        key, k_reset = jax.random.split(key)
        obs, state = raw.reset(k_reset)

        def body(state, acts):
            k_step = jax.random.fold_in(key, state.state.step)  # the adapter's step key
            obs, state, rewards, dones, _ = raw.step_env(
                k_step, state, {a: acts[i] for i, a in enumerate(allies)}
            )
            out = fields(obs, state)
            out["rewards"] = jnp.stack([rewards[a] for a in allies])
            out["done"] = dones["__all__"]
            out["ally_dones"] = jnp.stack([dones[a] for a in allies])
            return state, out

        _, out = jax.lax.scan(body, state, actions)
        return fields(obs, state), out

    return jax.jit(jax.vmap(run))


@pytest.fixture(scope="module")
def rollouts():
    """Per map: the env and both rollouts (host arrays) from the same keys and actions."""
    cache = {}

    def get(name):
        if name not in cache:
            env = envs.make(name)
            keys = jax.random.split(jax.random.key(7), B)
            first, steps = jax.device_get(adapter_rollout(env, T)(keys))
            raw = raw_smax(env.map_name, T)
            raw_first, raw_steps = jax.device_get(raw_rollout(raw, T)(keys, steps["actions"]))
            cache[name] = env, first, steps, raw_first, raw_steps
        return cache[name]

    return get


def first_end(flags):
    """Index of each env's first True along time (flags [B, T]); T where none."""
    return np.where(flags.any(1), flags.argmax(1), flags.shape[1])


@needs_jaxmarl
@pytest.mark.parametrize("name", PARITY_MAPS)
def test_observations_and_masks_match_smax(rollouts, name):
    env, first, steps, raw_first, raw_steps = rollouts(name)
    n, o = env.num_agents, env.obs_size
    for ours, raw in ((first, raw_first), (steps, raw_steps)):
        obs = env.obs_from_state(ours["obs_state"])
        assert obs.shape[-2:] == (n, o)
        np.testing.assert_array_equal(obs, raw["obs"])
        np.testing.assert_array_equal(env.world_state(ours["obs_state"]), raw["world_state"])
        np.testing.assert_array_equal(ours["obs_state"][..., : n * o].reshape(obs.shape), obs)
        np.testing.assert_array_equal(ours["avail"], raw["avail"] > 0)
        # Every step, past an episode's end included, stays finite; stop stays available.
        assert np.isfinite(ours["obs_state"]).all()
        assert ours["avail"][..., 4].all()
    # The actions were drawn from the masks of the states they were taken in.
    before = np.concatenate([first["avail"][:, None], steps["avail"][:, :-1]], axis=1)
    assert np.take_along_axis(before, steps["actions"][..., None], -1).all()


@needs_jaxmarl
@pytest.mark.parametrize("name", PARITY_MAPS)
def test_rewards_and_episode_ends_match_smax(rollouts, name):
    env, first, steps, _, raw = rollouts(name)
    # SMAX pays every ally the same team reward; the adapter's is that reward.
    rewards = raw["rewards"]
    np.testing.assert_array_equal(rewards, rewards[..., :1].repeat(env.num_agents, -1))
    np.testing.assert_array_equal(steps["reward"], rewards[..., 0])
    assert np.isfinite(steps["reward"]).all() and steps["reward"].dtype == np.float32

    allies_out = ~raw["allies_alive"].any(-1)
    enemies_out = ~raw["enemies_alive"].any(-1)
    np.testing.assert_array_equal(raw["ally_dones"], ~raw["allies_alive"])
    eliminated = allies_out | enemies_out
    count = np.broadcast_to(np.arange(1, T + 1), (B, T))
    np.testing.assert_array_equal(steps["step"], count)
    np.testing.assert_array_equal(steps["terminated"], eliminated)
    np.testing.assert_array_equal(steps["truncated"], (count >= T) & ~eliminated)
    # SMAX's done: an elimination, or its time limit one step after max_steps (= T).
    np.testing.assert_array_equal(raw["done"], eliminated | (count > T))
    np.testing.assert_array_equal(steps["won"], enemies_out & ~allies_out)
    assert not (first["terminated"] | first["truncated"] | first["won"]).any()

    # Whole episodes: each env's first end, its return, and JaxMARL's own win test
    # (SMAXLogWrapper: a reward >= 1 on the last step, the win bonus being 1).
    end = first_end(steps["terminated"] | steps["truncated"])
    assert (end < T).all(), "random allies should not last the 100 steps"
    rows = np.arange(B)
    last_reward = steps["reward"][rows, end]
    np.testing.assert_array_equal(steps["won"][rows, end], last_reward >= 1.0)
    mask = np.arange(T)[None] <= end[:, None]
    np.testing.assert_allclose(
        steps["episode_return"][rows, end], (steps["reward"] * mask).sum(1), rtol=1e-6
    )
    assert (steps["episode_return"][rows, end] > 0).any()  # some damage was dealt


@needs_jaxmarl
def test_the_env_keeps_the_contract():
    env = envs.make("smax_2s3z")
    envs.check_env(env)
    assert isinstance(env, envs.MultiAgentEnv)
    assert env.reports_wins is True and env.has_action_masks and env.state_is_selectable
    n, o, k = 5, 13 * 4 + 13 * 5 + 10, 5 + 5  # SMAX's unit_list observation, 5 enemies
    w = 12 * 10  # own features and team and type of every unit
    assert (env.num_agents, env.obs_size, env.num_actions, env.world_state_size) == (n, o, k, w)
    assert env.state_size == n * o + w and env.episode_limit == 100
    assert env.action_shape == (n,)
    np.testing.assert_array_equal(env.agent_actuators, np.arange(n, dtype=np.int32)[:, None])
    assert env.agent_actuators.dtype == np.int32 and env.obs_index.dtype == np.int32
    np.testing.assert_array_equal(env.obs_index, np.arange(n * o).reshape(n, o))
    np.testing.assert_array_equal(env.obs_mask, np.ones((n, o), np.float32))
    assert env.state_clip.shape == (env.state_size,) and np.isposinf(env.state_clip).all()
    s = np.arange(2 * env.state_size, dtype=np.float32).reshape(2, -1)
    assert env.global_from_state(s) is s
    assert env.obs_from_state(s).shape == (2, n, o)
    assert env.smax_kwargs["max_steps"] == 100 and env.smax.max_steps == 100
    assert {k: env.smax_kwargs[k] for k in ("see_enemy_actions", "walls_cause_death")} == {
        "see_enemy_actions": True,
        "walls_cause_death": True,
    }
    assert env.smax.attack_mode == "closest" and env.smax.enemy_shoots


@needs_jaxmarl
def test_episode_limit_truncates():
    limit, steps = 5, 7
    env = envs.make("smax_3m", episode_limit=limit)
    assert env.episode_limit == limit and env.smax.max_steps == limit

    def run(key):
        def body(state, _):
            state = env.step(state, jnp.full(env.action_shape, 4))  # everyone stops
            return state, (state.terminated, state.truncated, state.episode_length, state.step)

        return jax.lax.scan(body, env.reset(key), None, length=steps)[1]

    terminated, truncated, length, step = jax.device_get(jax.jit(run)(jax.random.key(0)))
    # Standing still, neither team is in range of the other within 7 steps. SMAX's
    # own done would come at step limit + 1 (its time test reads the count before
    # the step's increment); the adapter's episodes last episode_limit steps.
    assert not terminated.any()
    np.testing.assert_array_equal(truncated, np.arange(1, steps + 1) >= limit)
    np.testing.assert_array_equal(step, np.arange(1, steps + 1))
    # A step taken from an ended episode starts counting a new one.
    np.testing.assert_array_equal(length, [1, 2, 3, 4, 5, 1, 1])


@needs_jaxmarl
def test_win_loss_and_draw():
    """Teams eliminated by hand: SMAX's bonus (1) and ``won`` only for a win."""
    env = envs.make("smax_3m")
    state = jax.jit(env.reset)(jax.random.key(1))
    n = env.num_agents

    def eliminate(allies: bool, enemies: bool):
        game = state.env_state.state
        out = jnp.array([allies] * n + [enemies] * env.num_enemies)
        game = game.replace(unit_health=jnp.where(out, 0.0, game.unit_health))
        return state.replace(env_state=state.env_state.replace(state=game))

    cases = [eliminate(False, True), eliminate(True, False), eliminate(True, True)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *cases)
    stepped = jax.jit(jax.vmap(env.step))(batch, jnp.full((3, n), 4))
    np.testing.assert_array_equal(stepped.won, [True, False, False])
    np.testing.assert_array_equal(stepped.terminated, [True, True, True])
    np.testing.assert_array_equal(stepped.truncated, [False, False, False])
    # No health was lost in the step (it was zeroed before): only the win bonus.
    np.testing.assert_allclose(stepped.reward, [1.0, 0.0, 0.0])


@needs_jaxmarl
def test_the_registry_is_jaxmarls_maps():
    from jaxmarl.environments.smax.smax_env import MAP_NAME_TO_SCENARIO

    assert set(SMAX_SCENARIOS) == {f"smax_{m}" for m in MAP_NAME_TO_SCENARIO}
    for s in SMAX_SCENARIOS.values():
        ref = MAP_NAME_TO_SCENARIO[s.map_name]
        assert (s.num_allies, s.num_enemies) == (ref.num_allies, ref.num_enemies), s.name


def test_names_and_overrides():
    smax = envs.list_scenarios("smax")
    assert smax == list(SMAX_SCENARIOS) and {"smax_3m", "smax_2s3z", "smax_27m_vs_30m"} <= set(smax)
    assert envs.list_scenarios(None) == envs.list_scenarios() + smax
    assert not set(envs.list_scenarios()) & set(smax)  # the default: the MuJoCo scenarios
    with pytest.raises(ValueError, match=r"'atari'.*mujoco, smax$"):
        envs.list_scenarios("atari")
    assert envs.scenario_overrides("smax_3m") == ("episode_limit",)
    mujoco = ("episode_limit", "num_bins", "obs_k", "physics", "prune_contacts")
    assert envs.scenario_overrides("hopper_3x1") == mujoco
    assert tuple(Overrides.__dataclass_fields__) == mujoco
    assert envs.scenario_overrides("humanoid_9_8") == mujoco  # aliases resolve
    with pytest.raises(ValueError, match=r"unknown scenario 'smax_4m'; valid names: .*smax_3m"):
        envs.scenario_overrides("smax_4m")


def test_unknown_name_is_one_line_listing_every_name():
    with pytest.raises(ValueError) as err:
        envs.make("smax_4m")
    message = str(err.value)
    assert "\n" not in message and message.startswith("unknown scenario 'smax_4m'; valid names: ")
    assert "halfcheetah_6x1" in message and "smax_6h_vs_8z" in message


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_bins": 5}, "unknown override 'num_bins'"),
        ({"obs_k": 0}, "unknown override 'obs_k'"),
        ({"physics": "fast"}, "unknown override 'physics'"),
        ({"prune_contacts": True}, "unknown override 'prune_contacts'"),
        ({"episode_limit": 0}, "episode_limit must be an int >= 1, got 0"),
        ({"episode_limit": True}, "episode_limit must be an int >= 1, got True"),
    ],
)
def test_overrides_other_than_the_episode_limit_are_refused(overrides, message):
    with pytest.raises(ValueError, match=message) as err:
        envs.make("smax_3m", **overrides)
    if "unknown" in message:
        assert str(err.value).endswith("valid overrides for SMAX scenarios: episode_limit")


def test_without_jaxmarl_make_says_what_to_install(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "jaxmarl" else real(name, *a)
    )
    with pytest.raises(ValueError) as err:
        envs.make("smax_3m")
    message = str(err.value)
    assert "\n" not in message and 'pip install -e ".[smax]"' in message
    assert message.startswith("scenario 'smax_3m' runs JaxMARL's SMAX, which is not installed")
    # The registry itself needs nothing installed.
    assert envs.scenario_overrides("smax_3m") == ("episode_limit",)


def test_a_failing_jaxmarl_import_says_what_to_install(monkeypatch):
    from envs.smax import import_smax

    monkeypatch.setitem(sys.modules, "jaxmarl.environments.smax", None)  # an import that fails
    with pytest.raises(
        ValueError, match=r'^SMAX scenarios need JaxMARL .*pip install -e "\.\[smax\]"'
    ):
        import_smax()


def test_import_envs_leaves_jaxmarl_unimported_and_jaxmarl_keeps_stdout():
    """The registry imports nothing of jaxmarl. Building an env imports it, its notes
    off stdout, with sys.stdout and sys.stderr kept (jaxmarl's import resets both)."""
    code = (
        "import sys; out, err = sys.stdout, sys.stderr; import envs; envs.list_scenarios(None);"
        " envs.resolve('smax_3m'); envs.scenario_overrides('smax_3m');"
        " assert 'jaxmarl' not in sys.modules"
    )
    if HAS_JAXMARL:
        code += (
            "; from envs.smax import import_smax; import_smax();"
            " assert sys.stdout is out and sys.stderr is err"
        )
    proc = subprocess.run(
        [sys.executable, "-c", code + "; print('ok')"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "ok\n", proc.stdout
