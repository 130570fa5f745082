"""Rolling collection: envs that never wait for each other (``train.collect=rolling``).

:func:`collect.collect_groups` runs every env from reset to the end of its episode, so an
iteration's physics lasts as long as its longest episode, and an env whose episode
ended early steps masked until then. Where episode lengths spread (the hopper's,
walker2d's and humanoid's, once a policy stays up for hundreds of steps in some
episodes and falls early in others), most of the batch's steps are such padding.

Here each env keeps its episode across iterations (:class:`Rolling`, in the training
carry) and starts a new one as soon as the end check after its episode's end sees it.
An iteration steps the envs until each run has finished its quota of episodes, stores
every finished episode, and pays the same E gradient steps; episodes finished past the
quota are stored too and counted as ``pending``, which lowers the next quota, so over a
run there is exactly one gradient step per stored episode, as under the episodes
protocol. What differs from it: an episode may span iterations, so its later steps act
under parameters (and an epsilon) updated since it began, and an iteration's episodes
are those that ended in it, not E that began together.

Greedy test episodes play beside the rolling envs, from reset to their end, in the same
env batch, as ``collect_groups`` plays them; while they run the rolling envs keep
going (their extra episodes are banked), up to the finished-episode buffer's room.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mbvd_jax.core.collect import Episode, EpisodeStats, empty_episode, policy_step, split_each
from mbvd_jax.core.normalize import NormStats, normalize
from mbvd_jax.core.slots import ActionSlots

# Finished episodes an iteration can hold per run, in multiples of E, pending ones from
# earlier iterations counted: the quota (up to E), one more end check's worth (up to E
# envs end at once), and one more E for the episodes that end while test episodes or
# slower runs still play. A run whose pending and finished episodes could pass this at
# the next check pauses (its envs keep their episodes) until the next iteration, so a
# run banks at most 2E pending episodes after its E gradient steps, however much faster
# its episodes end than another run's.
ROOM_PER_ENV = 3
# Steps between end checks. No divisor of T is needed (episodes do not start together);
# 10 as the episodes protocol's GPU default: a check is one device-to-host sync there,
# and an ended env waits at most this many steps for its restart.
ROLLING_CHECK_EVERY = 10


@struct.dataclass
class Rolling:
    """One run's envs between iterations (leaves ``[E, ...]`` but ``pending``).

    Attributes:
      env_state: the envs' states, each in the middle of an episode (or just reset).
      h: ``[E, n, H]`` the agents' hidden states; last_a: ``[E, m]`` int32 the slot
        actions of the previous step (-1 at an episode's first step).
      ep: ``Episode`` records ``[E, ...]`` of the episodes in progress: steps
        ``[0, length)`` filled, zeros after.
      ret: ``[E]`` return so far; length: ``[E]`` int32 steps taken so far.
      won: ``[E]`` bool (envs that report wins; else None).
      pending: ``[]`` int32, stored episodes not yet paid with a gradient step.
    """

    env_state: Any
    h: jnp.ndarray
    last_a: jnp.ndarray
    ep: Episode
    ret: jnp.ndarray
    length: jnp.ndarray
    won: jnp.ndarray | None
    pending: jnp.ndarray


def _first_records(env, first, state_dtype, lead):
    """Empty records ``lead + [T+1, ...]`` holding only the first observation."""
    ep = empty_episode(env, state_dtype, lead)
    ep = ep.replace(state=ep.state.at[..., 0, :].set(first.obs_state.astype(state_dtype)))
    if env.has_action_masks:
        ep = ep.replace(avail=ep.avail.at[..., 0, :, :].set(first.avail_actions > 0))
    return ep


def rolling_init(env, hidden_dim: int, num_envs: int, key, state_dtype=jnp.float32) -> Rolling:
    """One run's ``num_envs`` envs at the start of their first episodes."""
    if not env.state_is_selectable:
        raise ValueError(
            "train.collect=rolling keeps each env's own episode, which needs env states "
            "that can be selected per env; this env's (MJX's Warp data) cannot: use "
            "train.collect=episodes"
        )
    E, n = num_envs, env.num_agents
    m = ActionSlots.from_env(env).num_slots
    state = jax.vmap(lambda k: env.reset(k, forward=False))(jax.random.split(key, E))
    return Rolling(
        env_state=state,
        h=jnp.zeros((E, n, hidden_dim)),
        last_a=jnp.full((E, m), -1, jnp.int32),
        ep=_first_records(env, state, state_dtype, (E,)),
        ret=jnp.zeros(E),
        length=jnp.zeros(E, jnp.int32),
        won=jnp.zeros(E, jnp.bool_) if env.reports_wins else None,
        pending=jnp.zeros((), jnp.int32),
    )


@struct.dataclass
class Finished:
    """The episodes an iteration finished, per run, in the order they were seen.

    Attributes:
      episodes: ``Episode`` records ``[R, C, ...]``; slots ``[0, count)`` hold episodes.
      stats: their ``EpisodeStats`` ``[R, C]``; count: ``[R]`` int32.
      steps: ``[R]`` int32 env steps taken in the iteration, the unfinished
        episodes' included.
      trips: ``[]`` int32 steps the loop ran, each one step of the whole env batch
        (``steps / (trips * E)`` is the share of a run's batch that did work).
    """

    episodes: Episode
    stats: EpisodeStats
    count: jnp.ndarray
    steps: jnp.ndarray
    trips: jnp.ndarray

    def valid(self) -> jnp.ndarray:
        """``[R, C]`` bool: the slot holds a finished episode."""
        return jnp.arange(self.stats.ret.shape[1]) < self.count[:, None]


def _flat(x):
    """``[R, E, ...]`` -> ``[R * E, ...]``, sizes spelled out: some env state leaves have
    a zero-sized axis, which ``reshape(-1, ...)`` cannot infer."""
    return x.reshape((x.shape[0] * x.shape[1], *x.shape[2:]))


def _put_rows(buf, t, x):
    """``buf [R, E, T', ...]`` with row ``t [R, E]`` of each env set to ``x [R, E, ...]``
    (rows out of range dropped). Vmapped over runs and envs rather than indexed by them:
    a batch axis of the scatter, so a run axis sharded over devices stays local."""
    one = lambda b, i, v: b.at[i].set(v.astype(b.dtype), mode="drop")
    return jax.vmap(jax.vmap(one))(buf, t, x)


def _put_slots(buf, pos, x):
    """One run's ``buf [C, ...]`` with slots ``pos [E]`` set to ``x [E, ...]`` (slots out
    of range dropped, each its own so that the indices stay unique)."""
    return buf.at[pos].set(x.astype(buf.dtype), mode="drop", unique_indices=True)


def _where_env(mask, new, old):
    """Per env ``new`` where ``mask [N]`` else ``old``, for pytrees of ``[N, ...]`` leaves."""
    return jax.tree.map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old
    )


def collect_rolling(
    env,
    agent,
    agent_params,
    norm: NormStats | None,
    epsilon,
    keys,
    rolling: Rolling,
    num_envs: int,
    check_every: int,
    state_dtype=jnp.float32,
    test=None,
):
    """Step every run's rolling envs until each run has finished its quota of episodes.

    A run's quota is ``num_envs - rolling.pending`` (at least 0). The loop checks for
    ended episodes every ``check_every`` steps: it moves them to the finished buffer and
    resets their envs; an env whose episode ended waits, masked, for that check. A
    run whose pending and finished episodes could pass ``ROOM_PER_ENV * num_envs`` at
    the next check pauses: each run stores at most that many less its pending ones, and
    keeps at most ``2 * num_envs`` pending after the trainer's ``num_envs`` updates.

    Args:
      agent_params, norm, epsilon, keys: each run's (leaves ``[R, ...]``), as
        ``collect.PolicyGroup`` has them; rolling: each run's envs (leaves ``[R, E, ...]``).
      check_every: steps between end checks (any positive number: episodes need not
        start together).
      test: optional ``collect.PolicyGroup`` of greedy test episodes, played from reset
        to their end in the same env batch; the loop runs until they end too.

    Returns:
      ``(rolling, finished, test_out)``: the envs after the loop, a :class:`Finished`,
      and for ``test`` its ``(Episode-less stats dict)``: ``{"ret", "length",
      "action_sq_sum", "action_count", "won"}`` ``[R, V]`` (else None).
    """
    T, E = env.episode_limit, num_envs
    R = keys.shape[0]
    C = ROOM_PER_ENV * E
    slots = ActionSlots.from_env(env)
    wins = env.reports_wins
    V = 0 if test is None else test.num_envs
    valid_slots = jnp.asarray(slots.valid, bool).reshape(-1)  # [m]
    quota = jnp.maximum(E - rolling.pending, 0)  # [R]

    def joined(a, b):  # [R, E, ...] and [R, V, ...] -> [R * (E + V), ...]
        x = a if b is None else jnp.concatenate([a, b], axis=1)
        return _flat(x)

    def split(x):  # [R * (E + V), ...] -> [R, E, ...], [R, V, ...] (None without test)
        x = x.reshape((R, E + V, *x.shape[1:]))
        return x[:, :E], (x[:, E:] if V else None)

    def policy(params, norm, h, obs_state, last_a, avail, eps, key):  # one run's envs
        obs = env.obs_from_state(normalize(norm, obs_state))
        return policy_step(env, agent, params, h, obs, last_a, avail, eps, key)

    k_roll, k_reset = split_each(keys)
    test_carry = None
    test_keys = None
    if test is not None:
        # The same random numbers as collect_groups' for this group alone.
        test_keys, k_test_reset = split_each(test.keys)
        resets = jax.vmap(lambda k: jax.random.split(k, V))(k_test_reset)
        t_state = jax.vmap(jax.vmap(lambda k: env.reset(k, forward=False)))(resets)
        active = jnp.asarray(True if test.active is None else test.active, jnp.bool_)
        test_carry = {
            "env_state": t_state,
            "h": jnp.zeros((R, V, env.num_agents, agent.hidden_dim)),
            "last_a": jnp.full((R, V, slots.num_slots), -1, jnp.int32),
            "done": jnp.broadcast_to(~active, (R, V)),
            "ret": jnp.zeros((R, V)),
            "length": jnp.zeros((R, V), jnp.int32),
            "u2": jnp.zeros((R, V)),
            "u_count": jnp.zeros((R, V), jnp.int32),
            "won": jnp.zeros((R, V), jnp.bool_) if wins else None,
        }
    out = Finished(
        episodes=empty_episode(env, state_dtype, (R, C)),
        stats=EpisodeStats(
            ret=jnp.zeros((R, C)),
            length=jnp.zeros((R, C), jnp.int32),
            won=jnp.zeros((R, C), jnp.bool_) if wins else None,
        ),
        count=jnp.zeros(R, jnp.int32),
        steps=jnp.zeros(R, jnp.int32),
        trips=jnp.zeros((), jnp.int32),
    )
    ended = jnp.zeros((R, E), jnp.bool_)  # the episode ended, waiting for the next check
    e_idx = jnp.arange(E)[None, :]

    def step(c):
        roll, ended, out, k_roll, tc, k_test = c
        # Room for one more check's E episodes, pending ones counted: a run that has
        # met its quota goes on while others catch up, but banks at most 2E.
        paused = rolling.pending + out.count + E > C  # [R]
        live = ~ended & ~paused[:, None]  # [R, E]
        k_roll, k_act = split_each(k_roll)
        rs = roll.env_state
        h, actions, env_actions = jax.vmap(policy)(
            agent_params,
            norm,
            roll.h,
            rs.obs_state,
            roll.last_a,
            rs.avail_actions,
            epsilon,
            k_act,
        )
        if tc is not None:
            k_test, k_t = split_each(k_test)
            th, t_actions, t_env_actions = jax.vmap(policy)(
                test.agent_params,
                test.norm,
                tc["h"],
                tc["env_state"].obs_state,
                tc["last_a"],
                tc["env_state"].avail_actions,
                test.epsilon,
                k_t,
            )
            both = jax.tree.map(joined, rs, tc["env_state"])
            acts = joined(env_actions, t_env_actions)
        else:
            both = jax.tree.map(_flat, rs)
            acts = _flat(env_actions)
        stepped = jax.vmap(env.step)(both, acts)
        new_rs = jax.tree.map(lambda x: split(x)[0], stepped)
        # Ended and paused envs keep their state: a paused env's episode goes on later.
        flat_live = live.reshape(-1)
        keep = _where_env(
            flat_live,
            jax.tree.map(_flat, new_rs),
            jax.tree.map(_flat, rs),
        )
        new_rs = jax.tree.map(lambda x: x.reshape((R, E, *x.shape[1:])), keep)
        t = roll.length  # [R, E]: each env writes its own step
        drop = T + 1  # out of range: the scatter drops the write
        t_act = jnp.where(live, t, drop)
        t_obs = jnp.where(live, t + 1, drop)
        ep = roll.ep
        ep = ep.replace(
            state=_put_rows(ep.state, t_obs, new_rs.obs_state),
            actions=_put_rows(ep.actions, t_act, actions),
            reward=_put_rows(ep.reward, t_act, new_rs.reward),
            terminated=_put_rows(ep.terminated, t_act, new_rs.terminated),
            filled=_put_rows(ep.filled, t_act, jnp.ones_like(live)),
        )
        if env.has_action_masks:
            ep = ep.replace(avail=_put_rows(ep.avail, t_obs, new_rs.avail_actions > 0))
        roll = roll.replace(
            env_state=new_rs,
            h=jnp.where(live[..., None, None], h, roll.h),
            last_a=jnp.where(live[..., None], actions, roll.last_a),
            ep=ep,
            # where, not a product: an ended env's reward may be anything.
            ret=roll.ret + jnp.where(live, new_rs.reward, 0.0),
            length=roll.length + live.astype(jnp.int32),
            won=None if roll.won is None else roll.won | (live & new_rs.won),
        )
        ended = ended | (live & (new_rs.terminated | new_rs.truncated))
        out = out.replace(steps=out.steps + live.sum(axis=1, dtype=jnp.int32))
        if tc is not None:
            t_new = jax.tree.map(lambda x: split(x)[1], stepped)
            t_live = ~tc["done"]
            u = 2.0 * t_actions.astype(jnp.float32) / (env.num_actions - 1) - 1.0
            tc = {
                "env_state": t_new,
                "h": th,
                "last_a": t_actions,
                "done": tc["done"] | t_new.terminated | t_new.truncated,
                "ret": tc["ret"] + jnp.where(t_live, t_new.reward, 0.0),
                "length": tc["length"] + t_live.astype(jnp.int32),
                "u2": tc["u2"] + jnp.where(t_live, jnp.sum(u * u * valid_slots, axis=-1), 0.0),
                "u_count": tc["u_count"] + t_live.astype(jnp.int32) * valid_slots.sum(),
                "won": None if tc["won"] is None else tc["won"] | (t_live & t_new.won),
            }
        return roll, ended, out, k_roll, tc, k_test

    def check(roll, ended, out, k_reset):
        """Move the ended episodes to the finished buffer and start their envs afresh."""
        pos = out.count[:, None] + jnp.cumsum(ended, axis=1, dtype=jnp.int32) - 1
        pos = jnp.where(ended, pos, C + e_idx)  # out of range: dropped
        put = lambda buf, x: jax.vmap(_put_slots)(buf, pos, x)
        out = out.replace(
            episodes=jax.tree.map(put, out.episodes, roll.ep),
            stats=EpisodeStats(
                ret=put(out.stats.ret, roll.ret),
                length=put(out.stats.length, roll.length),
                won=None if roll.won is None else put(out.stats.won, roll.won),
            ),
            count=out.count + ended.sum(axis=1, dtype=jnp.int32),
        )
        k_reset, k_new = split_each(k_reset)
        fresh = jax.vmap(
            lambda k: jax.vmap(lambda k: env.reset(k, forward=False))(jax.random.split(k, E))
        )(k_new)
        flat = lambda tree: jax.tree.map(_flat, tree)
        env_state = jax.tree.map(
            lambda x: x.reshape((R, E, *x.shape[1:])),
            _where_env(ended.reshape(-1), flat(fresh), flat(roll.env_state)),
        )
        first = _first_records(env, fresh, state_dtype, (R, E))
        em = lambda x: ended.reshape(ended.shape + (1,) * (x.ndim - 2))
        roll = roll.replace(
            env_state=env_state,
            h=jnp.where(em(roll.h), 0.0, roll.h),
            last_a=jnp.where(em(roll.last_a), -1, roll.last_a),
            ep=jax.tree.map(lambda a, b: jnp.where(em(a), a, b), first, roll.ep),
            ret=jnp.where(ended, 0.0, roll.ret),
            length=jnp.where(ended, 0, roll.length),
            won=None if roll.won is None else roll.won & ~ended,
        )
        return roll, jnp.zeros_like(ended), out, k_reset

    def cond(c):
        _, _, out, _, tc, _, _ = c
        more = jnp.any(out.count < quota)
        if tc is not None:
            more = more | ~jnp.all(tc["done"])
        return more

    def body(c):
        roll, ended, out, k_roll, tc, k_test, k_reset = c
        roll, ended, out, k_roll, tc, k_test = jax.lax.fori_loop(
            0, check_every, lambda _, x: step(x), (roll, ended, out, k_roll, tc, k_test)
        )
        roll, ended, out, k_reset = check(roll, ended, out, k_reset)
        out = out.replace(trips=out.trips + check_every)
        return roll, ended, out, k_roll, tc, k_test, k_reset

    carry = (rolling, ended, out, k_roll, test_carry, test_keys, k_reset)
    rolling, _, out, _, test_carry, _, _ = jax.lax.while_loop(cond, body, carry)
    rolling = rolling.replace(pending=rolling.pending + out.count)
    test_out = None
    if test_carry is not None:
        test_out = {
            "ret": test_carry["ret"],
            "length": test_carry["length"],
            "action_sq": test_carry["u2"] / jnp.maximum(test_carry["u_count"], 1),
            "won": test_carry["won"],
        }
    return rolling, out, test_out
