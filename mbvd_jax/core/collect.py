"""Collect whole episodes with an epsilon-greedy GRU policy.

One call runs ``E`` envs from reset (for each of R runs' policies, in
:func:`collect_runs`) until every one of them has terminated or reached the
episode limit and returns them as :class:`Episode` records ready for replay.
The loop checks for the end every ``check_every`` steps (by default at most 10
on a GPU, 50 on a CPU), not every step: on a GPU each check of a
`lax.while_loop` condition is a device-to-host sync, while steps taken after
every env has ended are masked and cost only their compute (docs/benchmarks.md).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mbvd_jax.core.networks import agent_inputs
from mbvd_jax.core.normalize import NormStats, normalize
from mbvd_jax.core.slots import ActionSlots


@struct.dataclass
class Episode:
    """One stored episode; what the learner needs, once.

    Observations are not stored: they are gathers of ``state`` (``env.obs_from_state``),
    and the global state is a clip of it (``env.global_from_state``).

    Attributes:
      state: [T+1, S] observed state (the env's ``obs_state``) before each step and
        after the last one. It equals the global state except where the global
        state clips an entry the agents observe raw (walker2d's joint velocities).
      actions: [T, m] joint action, one entry per action slot (m = n with one
        joint per agent; mbvd_jax/core/slots.py), uint8 when K <= 256.
      reward: [T] shared reward.
      terminated: [T] the step ended the episode by termination (not truncation).
      filled: [T] the step was taken (False after the episode ended).
      avail: [T+1, n, K] action masks, only for envs with real masks (else None).
    """

    state: jnp.ndarray
    actions: jnp.ndarray
    reward: jnp.ndarray
    terminated: jnp.ndarray
    filled: jnp.ndarray
    avail: jnp.ndarray | None = None


@struct.dataclass
class EpisodeStats:
    """Per-env summaries of a collection call: ``ret [..., E]``, ``length [..., E]``, and
    ``won [..., E]`` bool (the episode ended in a win) for envs that report wins
    (``reports_wins``, SMAX), else None."""

    ret: jnp.ndarray
    length: jnp.ndarray
    won: jnp.ndarray | None = None


def action_magnitude(ep: Episode, valid, num_actions: int) -> jnp.ndarray:
    """Mean squared action of each episode, [...]: the bin's place in its range,
    u = 2 b / (K - 1) - 1 in [-1, 1], squared and averaged over the valid slots
    (``ActionSlots.valid``, flattened [m]) of the steps taken.

    (K + 1) / (3 (K - 1)) for uniform random bins (0.356 at K = 31, 1/3 in the
    limit), 0 for the middle bin (zero torque), 1 for the end bins only. The
    control cost is proportional to it on the MuJoCo tasks, so it tells a greedy
    policy that thrashes between end bins from one that moves little.
    """
    u = 2.0 * ep.actions.astype(jnp.float32) / (num_actions - 1) - 1.0  # [..., T, m]
    w = ep.filled[..., None] & jnp.asarray(valid, bool).reshape(-1)  # [..., T, m]
    total = (u * u * w).sum(axis=(-2, -1))
    return total / jnp.maximum(w.sum(axis=(-2, -1)), 1)


def action_dtype(num_actions: int):
    return jnp.uint8 if num_actions <= 256 else jnp.int32


def empty_episode(env, state_dtype, lead: tuple[int, ...] = ()) -> Episode:
    """Zero episode record(s) with leading shape ``lead``."""
    T, n = env.episode_limit, env.num_agents
    avail = None
    if env.has_action_masks:
        avail = jnp.zeros((*lead, T + 1, n, env.num_actions), jnp.bool_)
    m = ActionSlots.from_env(env).num_slots
    return Episode(
        state=jnp.zeros((*lead, T + 1, env.state_size), state_dtype),
        actions=jnp.zeros((*lead, T, m), action_dtype(env.num_actions)),
        reward=jnp.zeros((*lead, T), jnp.float32),
        terminated=jnp.zeros((*lead, T), jnp.bool_),
        filled=jnp.zeros((*lead, T), jnp.bool_),
        avail=avail,
    )


def epsilon_greedy(key, q: jnp.ndarray, avail: jnp.ndarray, epsilon) -> jnp.ndarray:
    """Per slot: a uniform available action with probability ``epsilon``, else the argmax.

    Args:
      q: [..., m, A] slot Qs; avail: [..., m, A] (nonzero = available).
    Returns:
      int32 [..., m].
    """
    k_explore, k_random = jax.random.split(key)
    ok = avail > 0
    greedy = jnp.argmax(jnp.where(ok, q, -jnp.inf), axis=-1)
    uniform = jax.random.categorical(k_random, jnp.where(ok, 0.0, -jnp.inf), axis=-1)
    explore = jax.random.uniform(k_explore, greedy.shape) < epsilon
    return jnp.where(explore, uniform, greedy).astype(jnp.int32)


# Steps between end checks, at most, per backend. On a GPU a check costs one
# device-to-host sync, and the steps run past the last episode's end half an interval
# on average; where an env step is slow that waste dominates: with 50-step intervals
# the humanoid's iterations (its episodes 23-41 steps long) took either about 7 or
# about 14 s on an H200, as one or two intervals of its 5 x 32 envs would
# (docs/benchmarks.md); 100 syncs per 1000 steps should cost milliseconds (not yet
# timed: `run_gpu.sh humanoid` compares 10 with 50). On the 2-core CPU 50 stays: the
# hopper learning test's run took 187 s with it, 210 s with 10.
CHECK_EVERY_AT_MOST = {"cpu": 50}
CHECK_EVERY_AT_MOST_ELSEWHERE = 10


def check_interval(
    episode_limit: int, at_most: int | None = None, backend: str | None = None
) -> int:
    """The largest divisor of ``episode_limit`` that is at most ``at_most``
    (default: :data:`CHECK_EVERY_AT_MOST` for ``backend``, default JAX's).

    A divisor, so that a whole number of fixed-length chunks ends exactly at the limit.
    """
    if at_most is None:
        backend = backend or jax.default_backend()
        at_most = CHECK_EVERY_AT_MOST.get(backend, CHECK_EVERY_AT_MOST_ELSEWHERE)
    return max(c for c in range(1, min(at_most, episode_limit) + 1) if episode_limit % c == 0)


def policy_step(env, agent, agent_params, h, obs, last_actions, avail, epsilon, key):
    """One step of the epsilon-greedy policy for every agent.

    Args:
      h: [..., n, H] hidden states; obs: [..., n, O] (normalised) observations.
      last_actions: [..., m] slot actions of the previous step (-1 at t = 0).
      avail: [..., n, K] the env's available actions.
    Returns:
      ``(h [..., n, H], slot actions int32 [..., m], env actions [..., *action_shape])``.
    """
    slots = ActionSlots.from_env(env)
    h, q = agent.apply(agent_params, h, agent_inputs(obs, last_actions, env.num_actions))
    actions = epsilon_greedy(key, slots.slot_q(q), slots.slot_avail(avail), epsilon)
    return h, actions, slots.env_actions(actions)


def split_each(keys) -> tuple[jax.Array, jax.Array]:
    """``key, sub = jax.random.split(key)`` for each of the keys [R]: two arrays [R]."""
    both = jax.vmap(jax.random.split)(keys)
    return both[:, 0], both[:, 1]


def collect(
    env,
    agent,
    agent_params: Any,
    norm: NormStats | None,
    epsilon,
    key,
    num_envs: int,
    state_dtype=jnp.float32,
    check_every: int | None = None,
) -> tuple[Episode, EpisodeStats]:
    """Run ``num_envs`` episodes of one policy to their end.

    :func:`collect_runs` for a single run; the arguments are one run's (no run axis).
    Callers may vmap this over runs (seeds), so ``check_every`` defaults to T for
    envs whose state cannot be selected (below).

    Returns:
      ``Episode`` records with leading axis [E] and their returns and lengths [E].
    """
    if check_every is None:
        # Under a vmap a while loop's predicate is batched, and JAX selects between
        # whole carries, env state included; MJX's Warp data (contacts shared by all
        # worlds) cannot be selected that way, so such envs run one fixed-length loop.
        selectable = env.state_is_selectable
        check_every = check_interval(env.episode_limit) if selectable else env.episode_limit
    one = partial(jax.tree.map, lambda x: x[None])
    episodes, stats = collect_runs(
        env,
        agent,
        one(agent_params),
        one(norm),
        jnp.asarray(epsilon)[None],
        key[None],
        num_envs,
        state_dtype,
        check_every,
    )
    return jax.tree.map(lambda x: x[0], (episodes, stats))


@dataclass(frozen=True)
class PolicyGroup:
    """One set of policies and the envs they act on, in a shared env batch
    (:func:`collect_groups`).

    Attributes:
      agent_params: the ``AgentRNN``'s parameters, leaves [R, ...] (one per run).
      norm: statistics of the observed state for the agent's inputs, leaves [R, ...]
        (None: raw).
      epsilon: [R] exploration rates (0: greedy); may be traced.
      keys: [R] PRNG keys, one per run.
      num_envs: E, the envs (episodes) of each run.
      active: optional bool (may be traced): False starts every env of the group as
        ended, so its steps are masked and the loop does not wait for them (None: True).
    """

    agent_params: Any
    norm: NormStats | None
    epsilon: Any
    keys: Any
    num_envs: int
    active: Any = None


def collect_runs(
    env,
    agent,
    agent_params: Any,
    norm: NormStats | None,
    epsilon,
    keys,
    num_envs: int,
    state_dtype=jnp.float32,
    check_every: int | None = None,
    trace=None,
):
    """Run ``num_envs`` episodes for each of R runs (policies) to their end.

    Each run's policy acts on its own envs, while the env steps of all runs'
    R x E envs are one batch of R * E, in one loop whose end check reads every
    run's envs. The same random numbers as ``jax.vmap`` of :func:`collect` over
    the runs, so the same episodes; but under a vmap the loop's predicate is
    batched (JAX then selects between whole carries, episode records and env
    state included, after every trip), and the env step's batching rules are
    traced twice, over envs and over runs, which makes the program slower to
    trace (docs/benchmarks.md).

    Args:
      env: an ``envs`` environment.
      agent: the ``AgentRNN`` module; ``agent_params`` its parameters, leaves [R, ...].
      norm: statistics of the observed state, used for the agent's inputs, leaves
        [R, ...] (None: raw).
      epsilon: [R] exploration rates (0 for greedy evaluation); may be traced.
      keys: [R] PRNG keys, one per run.
      check_every: steps between checks for the end of every episode; must
        divide the episode limit (default: ``check_interval(T)``, 50 for T = 1000).
        ``T`` runs one fixed-length loop of T steps and never checks. The runs
        are an axis here, so nothing needs a vmap of this function; under one,
        envs whose state cannot be selected (``state_is_selectable``, MJX's Warp
        backend) need ``T``, as :func:`collect` explains.
      trace: optional ``env_state -> pytree`` of one env's state, kept for every
        step (video keeps the physics state this way); it runs one fixed-length
        loop of T steps, and entries after an episode's end repeat its last state.
    Returns:
      ``Episode`` records with leading axes [R, E] and their returns and lengths [R, E];
      with ``trace``, also the traced pytree with leading axes [R, E, T+1].
    """
    group = PolicyGroup(agent_params, norm, epsilon, keys, num_envs)
    (out,), _ = collect_groups(env, agent, [group], state_dtype, check_every, trace)
    return out


def collect_groups(
    env,
    agent,
    groups: Sequence[PolicyGroup],
    state_dtype=jnp.float32,
    check_every: int | None = None,
    trace=None,
) -> list[tuple]:
    """:func:`collect_runs` for several policy groups whose envs step as one batch.

    The training program plays its greedy test episodes this way, beside the
    next iteration's epsilon-greedy ones: on a GPU an env step's time is mostly
    latency, which barely grows with the batch, so the test episodes cost little
    of the time a collection of their own takes. Each group draws its random
    numbers from its own keys exactly as :func:`collect_runs` of that group alone
    would: its episodes are the same where the env's arithmetic does not depend on the
    batch size (tests/test_collect.py); MJX's rounding does, and chaotic physics makes
    such episodes drift apart over hundreds of steps. The loop runs until every
    active group's episodes have ended.

    All groups act for the same R runs (their ``keys`` [R]); each run's envs lie
    side by side in the batch ([R, E_1 + E_2, ...] flattened), so a run axis sharded
    over devices keeps every run's envs on its device.

    Returns:
      ``(results, steps)``: one ``(Episode, EpisodeStats)`` per group (with ``trace``,
      the traced pytree third), leading axes [R, E_g], as :func:`collect_runs` returns
      them; and the steps the loop ran, [] int32, each a step of the whole env batch.
    """
    T, n, H = env.episode_limit, env.num_agents, agent.hidden_dim
    if trace is not None:
        check_every = T
    elif check_every is None:
        check_every = check_interval(T)
    if check_every < 1 or T % check_every:
        raise ValueError(f"check_every must divide the episode limit {T}, got {check_every}")
    R = groups[0].keys.shape[0]
    if any(g.keys.shape[0] != R for g in groups):
        runs = [g.keys.shape[0] for g in groups]
        raise ValueError(f"every group acts for the same runs; got run counts {runs}")
    shapes = [(R, g.num_envs) for g in groups]
    env_bounds = np.cumsum([0] + [g.num_envs for g in groups])
    wins = env.reports_wins
    m = ActionSlots.from_env(env).num_slots

    def parts(x):  # [R * sum E_g, ...] -> one [R, E_g, ...] per group
        x = x.reshape((R, int(env_bounds[-1]), *x.shape[1:]))
        return [x[:, a:b] for a, b in itertools.pairwise(env_bounds)]

    def joined(xs):  # one [R, E_g, ...] per group -> [R * sum E_g, ...]
        x = jnp.concatenate(xs, axis=1) if len(xs) > 1 else xs[0]
        return x.reshape((-1, *x.shape[2:]))

    def per_group(s):
        # The fields read here, not the whole state: MJX's Warp data holds arrays
        # shared by all worlds, without a leading env axis.
        fields = ("obs_state", "avail_actions", "reward", "terminated", "truncated")
        fields += ("won",) if wins else ()
        split = {f: parts(getattr(s, f)) for f in fields}
        return [{f: split[f][i] for f in fields} for i in range(len(groups))]

    def traced(s):  # env states -> one [R, E_g, ...] traced pytree per group
        out = jax.vmap(trace)(s)
        return [jax.tree.map(lambda x, i=i: parts(x)[i], out) for i in range(len(groups))]

    def policy(params, norm, h, obs_state, last_a, avail, eps, key):  # one run's E envs
        obs = env.obs_from_state(normalize(norm, obs_state))
        return policy_step(env, agent, params, h, obs, last_a, avail, eps, key)

    keys, reset_keys = [], []
    for g in groups:
        k, k_reset = split_each(g.keys)
        keys.append(k)
        reset_keys.append(jax.vmap(lambda k, e=g.num_envs: jax.random.split(k, e))(k_reset))
    # Nothing here reads the reset's derived physics (envs' `reset`): where the env
    # can skip its forward pass, the program is a forward pass smaller.
    env_state = jax.vmap(lambda k: env.reset(k, forward=False))(joined(reset_keys))

    def fresh(r, e, first, active):  # one group's empty records, its first observations
        ep = empty_episode(env, state_dtype, (r, e))
        ep = ep.replace(state=ep.state.at[:, :, 0].set(first["obs_state"].astype(state_dtype)))
        if env.has_action_masks:
            ep = ep.replace(avail=ep.avail.at[:, :, 0].set(first["avail_actions"] > 0))
        return {
            "h": jnp.zeros((r, e, n, H)),
            "last_a": jnp.full((r, e, m), -1, jnp.int32),
            "done": jnp.zeros((r, e), jnp.bool_)
            if active is None
            else jnp.broadcast_to(~jnp.asarray(active, jnp.bool_), (r, e)),
            "ep": ep,
            "ret": jnp.zeros((r, e)),
            "length": jnp.zeros((r, e), jnp.int32),
            "won": jnp.zeros((r, e), jnp.bool_) if wins else None,
        }

    firsts = per_group(env_state)
    carries = [
        fresh(r, e, f, g.active) for (r, e), f, g in zip(shapes, firsts, groups, strict=True)
    ]
    kept = None
    if trace is not None:
        kept = [
            jax.tree.map(
                lambda x, r=r, e=e: (
                    jnp.zeros((r, e, T + 1, *x.shape[2:]), x.dtype).at[:, :, 0].set(x)
                ),
                tr,
            )
            for (r, e), tr in zip(shapes, traced(env_state), strict=True)
        ]

    def record(g, t, c, nxt, actions, h, kept_g, traced_g):
        """One group's records after step ``t``; ``nxt`` its fields of the new states."""
        live = ~c["done"]
        ep = c["ep"]
        # Steps after an episode's end are recorded as zeros: masked everywhere,
        # and never a source of non-finite values in masked arithmetic.
        new_state = jnp.where(live[..., None], nxt["obs_state"], 0.0).astype(state_dtype)
        ep = ep.replace(
            state=ep.state.at[:, :, t + 1].set(new_state),
            actions=ep.actions.at[:, :, t].set(
                jnp.where(live[..., None], actions, 0).astype(ep.actions.dtype)
            ),
            reward=ep.reward.at[:, :, t].set(jnp.where(live, nxt["reward"], 0.0)),
            terminated=ep.terminated.at[:, :, t].set(live & nxt["terminated"]),
            filled=ep.filled.at[:, :, t].set(live),
        )
        if env.has_action_masks:
            ep = ep.replace(avail=ep.avail.at[:, :, t + 1].set(nxt["avail_actions"] > 0))
        won = c["won"]
        if won is not None:
            won = won | (live & nxt["won"])
        if kept_g is not None:
            r, e = shapes[g]
            kept_g = jax.tree.map(
                lambda buf, new: buf.at[:, :, t + 1].set(
                    jnp.where(live.reshape(r, e, *(1,) * (new.ndim - 2)), new, buf[:, :, t])
                ),
                kept_g,
                traced_g,
            )
        carry = {
            "h": h,
            "last_a": actions,
            "done": c["done"] | nxt["terminated"] | nxt["truncated"],
            "ep": ep,
            "ret": c["ret"] + jnp.where(live, nxt["reward"], 0.0),
            "length": c["length"] + live.astype(jnp.int32),
            "won": won,
        }
        return carry, kept_g

    def cond(c):
        t, _, _, carries, _ = c
        done = jnp.all(jnp.stack([jnp.all(g["done"]) for g in carries]))
        return (t < T) & ~done

    def step(c):
        t, env_state, keys, carries, kept = c
        now = per_group(env_state)
        acts, env_acts, hs, new_keys = [], [], [], []
        for g, k, cg, nw in zip(groups, keys, carries, now, strict=True):
            k, k_act = split_each(k)
            h, actions, env_actions = jax.vmap(policy)(
                g.agent_params,
                g.norm,
                cg["h"],
                nw["obs_state"],
                cg["last_a"],
                nw["avail_actions"],
                g.epsilon,
                k_act,
            )
            acts.append(actions)
            env_acts.append(env_actions)
            hs.append(h)
            new_keys.append(k)
        nxt_state = jax.vmap(env.step)(env_state, joined(env_acts))
        nxt = per_group(nxt_state)
        new_traced = traced(nxt_state) if kept is not None else [None] * len(groups)
        out = [
            record(
                i,
                t,
                carries[i],
                nxt[i],
                acts[i],
                hs[i],
                None if kept is None else kept[i],
                new_traced[i],
            )
            for i in range(len(groups))
        ]
        carries = [c for c, _ in out]
        if kept is not None:
            kept = [k for _, k in out]
        return t + 1, nxt_state, new_keys, carries, kept

    def body(c):
        # A fixed-length chunk: XLA runs it without reading anything back.
        return jax.lax.fori_loop(0, check_every, lambda _, c: step(c), c)

    carry = (jnp.int32(0), env_state, keys, carries, kept)
    if check_every == T:
        steps, _, _, carries, kept = body(carry)
    else:
        steps, _, _, carries, kept = jax.lax.while_loop(cond, body, carry)
    results = []
    for i, c in enumerate(carries):
        stats = EpisodeStats(ret=c["ret"], length=c["length"], won=c["won"])
        results.append((c["ep"], stats) if trace is None else (c["ep"], stats, kept[i]))
    return results, steps
