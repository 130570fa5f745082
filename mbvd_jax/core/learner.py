"""The learner: loss over a sampled batch of episodes, one update, target sync."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mbvd_jax.core.algos import AlgoSpec
from mbvd_jax.core.collect import Episode
from mbvd_jax.core.horizon import AdaptiveHorizon
from mbvd_jax.core.losses import (
    double_q_next_actions,
    gather_q,
    lambda_targets,
    masked_mean,
    td_loss,
    td_targets,
)
from mbvd_jax.core.model_terms import RolloutSpec, WorldModelInputs, world_model_forward
from mbvd_jax.core.networks import (
    AgentRNN,
    agent_inputs,
    unroll_agent,
    unroll_agent_hoisted,
    unroll_agent_pair,
)
from mbvd_jax.core.normalize import normalize
from mbvd_jax.core.replay import buffer_can_sample, buffer_sample
from mbvd_jax.core.slots import ActionSlots
from mbvd_jax.core.state import HyperParams, TrainState


@dataclass(frozen=True)
class Learner:
    """Static parts of the learner: modules, sizes and options (hashable, not traced)."""

    algo: AlgoSpec
    agent: AgentRNN
    mixer: Any
    world_model: Any  # WorldModel or None
    num_agents: int
    num_actions: int
    # The env's own maps from a stored (observed) state [..., S]: the agents'
    # observations [..., n, O] and the global state [..., S] (envs.MultiAgentEnv).
    obs_from_state: Callable
    global_from_state: Callable
    has_action_masks: bool
    batch_size: int
    horizon: int  # steps imagined: mbvd.horizon (the sweep's largest), or mbvd.max_horizon
    posterior_input: str
    prior_action_loss: str
    prior_input: str
    td_through_prior: bool
    td_through_encoder: bool
    slots: ActionSlots  # one discrete choice per joint (mbvd_jax/core/slots.py)
    scan_unroll: int = 1  # time steps per trip of the agent's time scan
    remat: bool = False  # recompute the agent scan's activations in the backward pass
    target_scan: str = "stacked"  # "stacked" or "paired" (agent_forward)
    agent_scan: str = "cell"  # "cell" or "hoisted" (agent_forward)
    adaptive: AdaptiveHorizon | None = None  # None: fixed horizon (mbvd_jax/core/horizon.py)
    # Whether any run may have train.td_lambda > 0: only then does the loss run the
    # targets' reverse time scan (T more sequential steps per update); else the
    # one-step targets, the program as it was before the option existed.
    td_lambda: bool = False
    # Step counts of the shorter versions of the gradient step, ascending, each below
    # the episode limit (train.length_buckets; :func:`update_step_groups`).
    length_buckets: tuple[int, ...] = ()
    # Whether the runs' fixed horizons differ (a sweep of mbvd.horizon): each run then
    # aggregates its own first ``hp.horizon`` of the ``horizon`` steps imagined.
    per_run_horizon: bool = False

    def optimizer(self, decay: float, eps: float) -> optax.GradientTransformation:
        """RMSProp (PyTorch's form: eps outside the root) after global-norm clipping.

        Learning rate and clip norm are injected hyperparameters so that runs of
        a sweep carry their own values in the optimizer state.
        """

        def make(learning_rate, max_norm):
            return optax.chain(
                optax.clip_by_global_norm(max_norm),
                optax.rmsprop(learning_rate, decay=decay, eps=eps, eps_in_sqrt=False),
            )

        return optax.inject_hyperparams(make)(learning_rate=5e-4, max_norm=10.0)


# train.target_scan = "auto" per backend: paired on a CPU, where it measured faster (an
# MBVD gradient 4.22 -> 2.60 s, docs/benchmarks.md); stacked on the others, the variant
# whose GPU figures exist, until a GPU has measured both.
AUTO_TARGET_SCAN = {"cpu": "paired"}


def resolve_target_scan(choice: str, backend: str) -> str:
    """The target-scan variant ``choice`` stands for on ``backend`` ("cpu", "gpu", ...)."""
    return AUTO_TARGET_SCAN.get(backend, "stacked") if choice == "auto" else choice


# train.scan_unroll = 0 per backend. On an H200 (2026-12-23, docs/benchmarks.md) 8 time
# steps a trip made walker2d's 1000-step gradient 1.8x quicker (QMIX 81.6 -> 45.8 ms,
# MBVD 91.1 -> 51.8 ms) for 1.66x QMIX's scratch memory and 1.04x MBVD's, and the
# humanoid's 250-step one 1.2-1.3x; on the 2-core CPU 4 a trip made the gradient slower
# (2.85 -> 3.48 s).
AUTO_SCAN_UNROLL = {"cpu": 1}
AUTO_SCAN_UNROLL_ELSEWHERE = 8


def resolve_scan_unroll(choice: int, backend: str) -> int:
    """The time steps per trip of the agent scan that ``choice`` stands for on ``backend``."""
    return AUTO_SCAN_UNROLL.get(backend, AUTO_SCAN_UNROLL_ELSEWHERE) if choice == 0 else choice


def time_major(batch: Episode) -> Episode:
    """[B, T, ...] -> [T, B, ...] for every field."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), batch)


def valid_states(filled: jnp.ndarray) -> jnp.ndarray:
    """[T+1, B]: state t is real (t = 0, or step t-1 was taken)."""
    return jnp.concatenate([jnp.ones_like(filled[:1]), filled], axis=0)


def agent_forward(learner: Learner, params, target_params, states, actions):
    """Online and target agent networks over whole episodes in one time scan.

    ``learner.target_scan`` says how the two share the scan (the results are the same):
    "stacked" vmaps one unroll over both parameter sets, so each time step is one set of
    kernels for both; the stacked hidden state has a tangent, so the target half keeps
    its activations and runs a backward pass whose gradient is dropped. "paired" carries
    two hidden states; the target's carry has no tangent, so JAX's partial evaluation of
    the scan keeps it out of the backward pass and its residuals. ``learner.agent_scan``
    says what runs inside the scan: "hoisted" only the GRU's recurrence, the encoder,
    the input products and the Q head outside it over all steps at once
    (`unroll_agent_hoisted`); "cell" the whole network's step (`unroll_agent`).

    Args:
      states: [T+1, B, S] (normalised) observed states, the agents' observations are
        gathers of them; actions: [T, B, m] int slot actions.
    Returns:
      (hs, qs, target_hs, target_qs): hidden states [T+1, B, n, H] and slot Qs
      [T+1, B, m, A].
    """
    T1, B = states.shape[:2]
    n, A, m = learner.num_agents, learner.num_actions, learner.slots.num_slots
    obs = learner.obs_from_state(states)
    last = jnp.concatenate([jnp.full((1, B, m), -1, jnp.int32), actions.astype(jnp.int32)], 0)
    inputs = agent_inputs(obs, last, A)
    h0 = jnp.zeros((B, n, learner.agent.hidden_dim))
    target_params = jax.lax.stop_gradient(target_params)
    u, remat = learner.scan_unroll, learner.remat
    if learner.agent_scan == "hoisted":
        if learner.target_scan == "paired":
            hs, qs, target_hs, target_qs = unroll_agent_hoisted(
                params, inputs, h0, u, remat, target_params=target_params
            )
        else:
            both = jax.tree.map(lambda a, b: jnp.stack([a, b]), params, target_params)
            hs, qs = jax.vmap(lambda p: unroll_agent_hoisted(p, inputs, h0, u, remat))(both)
            hs, target_hs, qs, target_qs = hs[0], hs[1], qs[0], qs[1]
        return hs, learner.slots.slot_q(qs), target_hs, learner.slots.slot_q(target_qs)
    if learner.target_scan == "paired":
        hs, qs, target_hs, target_qs = unroll_agent_pair(
            learner.agent,
            params,
            target_params,
            inputs,
            h0,
            learner.scan_unroll,
            learner.remat,
        )
        return hs, learner.slots.slot_q(qs), target_hs, learner.slots.slot_q(target_qs)
    # One scan for both parameter sets halves the sequential depth of the unroll.
    resets = jnp.zeros((T1, B), jnp.bool_)  # stored episodes start at row 0
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), params, target_params)
    hs, qs = jax.vmap(
        lambda p: unroll_agent(
            learner.agent, p, inputs, resets, h0, learner.scan_unroll, learner.remat
        )
    )(both)
    qs = learner.slots.slot_q(qs)
    return hs[0], qs[0], hs[1], qs[1]


def normalized_states(learner: Learner, norm, stored):
    """The agents' and the mixer's views of stored states ``[..., S]``, standardised.

    Agents gather from the observed state; the mixer and the world model read the
    global state, the observed one clipped (walker2d's qvel). Both are standardised
    with the statistics of the stored (observed) state (mbvd_jax/core/normalize.py).
    """
    obs_states = normalize(norm, stored)
    global_raw = learner.global_from_state(stored)
    # An env whose global state is the stored one returns its input: normalised once.
    return obs_states, (obs_states if global_raw is stored else normalize(norm, global_raw))


def loss_fn(params, target_params, batch: Episode, norm, hp: HyperParams, key, learner: Learner):
    """Total loss of one batch and its metrics.

    Args:
      batch: sampled episodes, time-major: state [T+1, B, S] (observed states),
        actions [T, B, m], ...
    """
    obs_states, states = normalized_states(learner, norm, batch.state)
    actions = batch.actions.astype(jnp.int32)
    hs, qs, target_hs, target_qs = agent_forward(
        learner, params["agent"], target_params["agent"], obs_states, actions
    )
    slots = learner.slots
    avail = slot_avail(learner, batch.avail, qs.shape[:-2])
    chosen = slots.utilities(gather_q(qs[:-1], actions))
    next_actions = double_q_next_actions(jax.lax.stop_gradient(qs[1:]), avail[1:])
    target_chosen = slots.utilities(gather_q(target_qs[1:], next_actions))

    metrics = {}
    aux_total = 0.0
    s_roll = None
    if learner.algo.aggregate is not None:
        s_roll, aux, wm_metrics = world_model_terms(
            learner, params, hs, qs, target_hs, actions, avail, states, batch.filled, key, hp
        )
        if learner.algo.world_model:
            aux_total = world_model_loss(aux, hp)
            metrics.update({f"loss_{name}": value for name, value in aux.items()})
            metrics.update(wm_metrics)
    mixer_state = mixer_states(states, s_roll)

    mixer_now = mixer_state[:-1]  # [T, B, D]: the mixer's input at each judged step
    q_tot = learner.mixer.apply(params["mixer"], chosen, mixer_now)
    next_q_tot = learner.mixer.apply(
        target_params["mixer"], target_chosen, jax.lax.stop_gradient(mixer_state[1:])
    )
    terminated = batch.terminated.astype(jnp.float32)
    reward = batch.reward * hp.reward_scale
    if learner.td_lambda:
        y = lambda_targets(
            reward, terminated, next_q_tot, hp.gamma, hp.td_lambda, learner.scan_unroll
        )
    else:
        y = td_targets(reward, terminated, next_q_tot, hp.gamma)
    mask = batch.filled.astype(jnp.float32)
    td = td_loss(q_tot, y, mask)
    metrics["loss_td"] = td
    metrics["q_tot_mean"] = masked_mean(q_tot, mask)
    metrics["q_tot_agent_slope"] = mixer_agent_slope(
        learner.mixer, params["mixer"], chosen, mixer_now, mask
    )
    if s_roll is not None:
        metrics.update(
            mixer_input_effect(learner.mixer, params["mixer"], chosen, states, s_roll, q_tot, mask)
        )
    return td + aux_total, metrics


def slot_q_fn(learner: Learner, agent_params):
    """The online agent's Q head in slot form, ``h [..., n, H] -> [..., m, A]``: what
    imagination acts greedily on."""

    def q_fn(h):
        q = learner.agent.apply(agent_params, h, method=AgentRNN.q_values)
        return learner.slots.slot_q(q)

    return q_fn


def slot_avail(learner: Learner, avail, lead: tuple[int, ...]) -> jnp.ndarray:
    """Available actions of each slot ``[*lead, m, A]`` (float 0/1): the env's masks
    ``avail [*lead, n, A]`` where it has them, else every action."""
    if not learner.has_action_masks:
        avail = jnp.ones((*lead, learner.num_agents, learner.num_actions), jnp.float32)
    return learner.slots.slot_avail(jnp.asarray(avail, jnp.float32))


def rollout_spec(learner: Learner) -> RolloutSpec:
    """The world model's static options of this learner."""
    return RolloutSpec(
        mode=learner.algo.aggregate,
        horizon=learner.horizon,
        action_loss=learner.prior_action_loss,
        prior_input=learner.prior_input,
        td_through_prior=learner.td_through_prior,
        td_through_encoder=learner.td_through_encoder,
        adaptive=learner.adaptive,
        per_run_horizon=learner.per_run_horizon,
    )


def world_model_terms(
    learner: Learner,
    params,
    hs,
    qs,
    target_hs,
    actions,
    avail,
    states,
    filled,
    key,
    hp: HyperParams,
):
    """Aggregated rollout state [T+1, B, S] and the world-model losses."""
    h_post = target_hs if learner.posterior_input == "target" else jax.lax.stop_gradient(hs)
    inputs = WorldModelInputs(
        h_post=h_post,
        h_online=hs,
        actions=actions,
        avail=avail,
        states=states,
        valid=valid_states(filled),
        q_online=qs,
    )
    return world_model_forward(
        learner.world_model,
        params["world_model"],
        slot_q_fn(learner, params["agent"]),
        inputs,
        key,
        rollout_spec(learner),
        alpha=hp.kl_alpha,
        horizon_target=hp.horizon_target,
        fixed_horizon=hp.horizon,
    )


def world_model_loss(aux: dict, hp: HyperParams):
    """The weighted sum of the world model's loss terms (docs/mbvd.md, the total loss):
    L_rc + L_rc_prior + w_kl (w_kl_std KL(prior || N(0, I)) + balanced KL) + L_FA, each
    with its weight, and the adaptive horizon's estimator loss where it has one."""
    weights = {
        "rc": hp.w_rc,
        "rc_prior": hp.w_rc_prior,
        "kl_prior_std": hp.w_kl * hp.w_kl_std,
        "kl_balance": hp.w_kl,
        "fa": hp.w_fa,
        "horizon": hp.w_horizon,  # adaptive horizon only
    }
    return sum(weights[name] * value for name, value in aux.items())


def mixer_states(states, s_roll):
    """The mixer's state: the global state, with the rollout aggregate concatenated
    where the algorithm has one (MBVD: concat(s_t, s_roll_t)) [T+1, B, S or 2S]."""
    return states if s_roll is None else jnp.concatenate([states, s_roll], axis=-1)


def mixer_agent_slope(mixer, mixer_params, chosen, mixer_in, mask):
    """The mixer's mean slope in the agents' utilities (a diagnostic, no gradient).

    The mean over agents and filled steps of dQ_tot/dQ_a: 1 for VDN's sum, and for
    QMIX's monotonic mixer how much of a change in the utilities reaches Q_tot. A
    mixer that explains the TD targets from its own inputs (a state or an aggregate
    that reveals the reward) can do with a small slope, and then the agents' greedy
    actions get little of the TD loss's credit.

    Args:
      chosen: ``[T, B, n]`` the chosen actions' utilities; ``mixer_in``: ``[T, B, D]``
        the mixer's state input; ``mask``: ``[T, B]``.
    """
    params, chosen, mixer_in = jax.lax.stop_gradient((mixer_params, chosen, mixer_in))
    # One forward-mode pass: the directional derivative along (1/n, ..., 1/n).
    _, slope = jax.jvp(
        lambda c: mixer.apply(params, c, mixer_in),
        (chosen,),
        (jnp.full_like(chosen, 1.0 / chosen.shape[-1]),),
    )
    return masked_mean(slope, mask)


def mixer_input_effect(mixer, mixer_params, chosen, states, s_roll, q_tot, mask):
    """How much Q_tot depends on each half of the mixer's input (diagnostics, no gradient).

    Each episode's aggregate, or its state, is replaced by the next episode's of the
    batch at the same step (the batch rolled by one along B), the rest kept; the mean
    absolute change of Q_tot over the steps filled in both episodes. An aggregate the
    mixer ignores reads 0 in ``q_tot_agg_swap`` whatever the state reads in
    ``q_tot_state_swap``; both are 0 for a batch of one episode.

    Args:
      chosen: ``[T, B, n]`` the chosen actions' utilities; ``states``: ``[T+1, B, S]``
        the mixer's view of the global states; ``s_roll``: ``[T+1, B, S']`` the
        aggregate; ``q_tot``: ``[T, B]`` the mixer's output on them; ``mask``: ``[T, B]``.
    Returns:
      ``{"q_tot_agg_swap", "q_tot_state_swap"}``: scalars.
    """
    sg = jax.lax.stop_gradient
    params, chosen, q_tot = sg(mixer_params), sg(chosen), sg(q_tot)
    state, agg = sg(states[:-1]), sg(s_roll[:-1])
    both = mask * jnp.roll(mask, 1, axis=1)

    def change(state_in, agg_in):
        swapped = mixer.apply(params, chosen, mixer_states(state_in, agg_in))
        return masked_mean(jnp.abs(swapped - q_tot), both)

    return {
        "q_tot_agg_swap": change(state, jnp.roll(agg, 1, axis=1)),
        "q_tot_state_swap": change(jnp.roll(state, 1, axis=1), agg),
    }


def sample_step(ts: TrainState, learner: Learner):
    """The update's draw from the replay: ``(ts with its key advanced, batch, loss key)``.

    ``batch`` is time-major (:func:`time_major`); ``ts.buffer`` is only read.
    """
    key, k_sample, k_loss = jax.random.split(ts.key, 3)
    batch = time_major(buffer_sample(ts.buffer, k_sample, learner.batch_size))
    return ts.replace(key=key), batch, k_loss


@struct.dataclass
class LearnSlice:
    """What one gradient step reads and writes of a run: no replay, so that
    groups of runs can be sliced out of it cheaply (:func:`update_step_groups`)."""

    params: Any
    target_params: Any
    opt_state: Any
    norm: Any
    hp: HyperParams
    batch: Episode  # time-major [T+1, B, ...]
    k_loss: jax.Array
    ready: jax.Array  # bool []: the buffer holds a batch


def gradient_step(x: LearnSlice, tx: optax.GradientTransformation, learner: Learner):
    """``(params, opt_state, metrics)`` after one gradient step (unchanged if not ready)."""
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    (loss, metrics), grads = grad_fn(
        x.params, x.target_params, x.batch, x.norm, x.hp, x.k_loss, learner
    )
    updates, opt_state = tx.update(grads, x.opt_state, x.params)
    params = optax.apply_updates(x.params, updates)
    # Under vmap a cond runs both branches anyway; a select says the same plainly.
    pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(x.ready, a, b), new, old)
    metrics = {
        **metrics,
        "loss": loss,
        "grad_norm": optax.tree.norm(grads),
        "updated": x.ready.astype(jnp.float32),
    }
    return pick(params, x.params), pick(opt_state, x.opt_state), metrics


def learn_slice(ts: TrainState, batch: Episode, k_loss, learner: Learner) -> LearnSlice:
    """The part of one run's carry that its gradient step needs, with its batch."""
    return LearnSlice(
        params=ts.params,
        target_params=ts.target_params,
        opt_state=ts.opt_state,
        norm=ts.norm,
        hp=ts.hp,
        batch=batch,
        k_loss=k_loss,
        ready=buffer_can_sample(ts.buffer, learner.batch_size),
    )


def apply_step(ts: TrainState, params, opt_state, metrics) -> TrainState:
    """One run's carry after its gradient step (:func:`gradient_step`'s outputs)."""
    return ts.replace(
        params=params,
        opt_state=opt_state,
        updates=ts.updates + metrics["updated"].astype(jnp.int32),
    )


def update_step(ts: TrainState, tx: optax.GradientTransformation, learner: Learner):
    """One gradient step on a fresh batch (a no-op until the buffer holds a batch)."""
    ts, batch, k_loss = sample_step(ts, learner)
    params, opt_state, metrics = gradient_step(learn_slice(ts, batch, k_loss, learner), tx, learner)
    return apply_step(ts, params, opt_state, metrics), metrics


def update_step_groups(
    ts: TrainState, tx: optax.GradientTransformation, learner: Learner, group: int
):
    """:func:`update_step` of R runs (a leading run axis), ``group`` of them at a time.

    The replay is sampled for all runs at once (a batch is small beside the
    replay); the gradient steps, whose scratch memory grows with the runs side by
    side, run ``group`` at a time in a loop. Group ``g`` holds the runs
    ``g, g + R/group, ...``, so that with the runs sharded in contiguous blocks
    over devices each group spreads over all of them. Same results as vmapping
    :func:`update_step` over the runs.

    With ``learner.length_buckets``, the gradient steps read the shortest prefix of
    the batches (:func:`batch_prefix`) that holds every episode of every run, one of
    those lengths or the whole T (``metrics["update_steps"]`` says which): the same
    losses to rounding, a fraction of the work while episodes end early.
    """
    runs = jax.tree.leaves(ts.params)[0].shape[0]
    ts, batch, k_loss = jax.vmap(sample_step, in_axes=(0, None))(ts, learner)
    x = jax.vmap(learn_slice, in_axes=(0, 0, 0, None))(ts, batch, k_loss, learner)

    def steps_on(prefix: int | None):
        """The runs' gradient steps on their batches' first ``prefix`` steps (None: all),
        ``group`` runs at a time."""

        def one(s: LearnSlice):
            if prefix is not None:
                s = s.replace(batch=batch_prefix(s.batch, prefix))
            return gradient_step(s, tx, learner)

        return lambda x: in_groups(jax.vmap(one), x, group, runs)

    if not learner.length_buckets:
        params, opt_state, metrics = steps_on(None)(x)
    else:
        # One choice for all runs, made outside their vmap so that it stays a branch
        # (a per-run choice would be a select that runs every version).
        which = length_version(learner.length_buckets, longest_episode(x.batch))
        versions = [steps_on(n) for n in learner.length_buckets] + [steps_on(None)]
        params, opt_state, metrics = jax.lax.switch(which, versions, x)
        lengths = jnp.asarray((*learner.length_buckets, x.batch.filled.shape[1]), jnp.float32)
        metrics = {**metrics, "update_steps": jnp.broadcast_to(lengths[which], (runs,))}
    return jax.vmap(apply_step)(ts, params, opt_state, metrics), metrics


def in_groups(step, x, group: int, runs: int):
    """``step`` (vmapped over the run axis) of the ``runs`` runs in ``x``, ``group`` at
    a time in a loop. Group k holds the runs k, k + loops, k + 2 * loops, ...: run
    r = i * loops + k sits at [k, i] of the [loops, group, ...] split."""
    if group >= runs:
        return step(x)
    loops = runs // group
    split = lambda a: jnp.swapaxes(a.reshape(group, loops, *a.shape[1:]), 0, 1)
    join = lambda a: jnp.swapaxes(a, 0, 1).reshape(runs, *a.shape[2:])
    return jax.tree.map(join, jax.lax.map(step, jax.tree.map(split, x)))


def length_version(buckets: tuple[int, ...], longest: jax.Array) -> jax.Array:
    """int32 []: which version of the gradient step runs a batch whose longest episode
    took ``longest`` steps: the first of ``buckets`` (ascending) that holds it, else
    ``len(buckets)``, the whole T."""
    return jnp.searchsorted(jnp.asarray(buckets, jnp.int32), longest, side="left")


def longest_episode(batch: Episode) -> jax.Array:
    """int32 []: the most steps taken by an episode of a batch (any leading axes;
    time-major ``filled [..., T, B]``): the prefix that holds every real step."""
    return jnp.max(jnp.sum(batch.filled, axis=-2, dtype=jnp.int32))


def batch_prefix(batch: Episode, steps: int) -> Episode:
    """A time-major batch cut to its first ``steps`` steps and the state after them.

    The loss on it equals the loss on the whole batch when no episode is longer
    (everything after an episode's last step is masked padding). MBVD's latent noise
    over the shorter batch is the first rows of the whole batch's because JAX's
    threefry keys are partitionable (``jax_threefry_partitionable``, the default
    since JAX 0.5); with that flag off the two draw other noise.
    """
    return batch.replace(
        state=batch.state[: steps + 1],
        actions=batch.actions[:steps],
        reward=batch.reward[:steps],
        terminated=batch.terminated[:steps],
        filled=batch.filled[:steps],
        avail=None if batch.avail is None else batch.avail[: steps + 1],
    )


def target_sync(ts: TrainState, episode: jax.Array) -> TrainState:
    """Hard copy of the online parameters every ``target_update_episodes`` episodes.

    ``episode``: the episode count the update just made stands for. Checked after
    each update, as PyMARL does after each episode's update, so the period stays
    exact when an iteration collects several episodes (a check once per iteration
    of 32 would copy every 224 episodes, not 200).
    """
    due = episode - ts.last_sync >= ts.hp.target_update_episodes
    target = jax.tree.map(lambda p, t: jnp.where(due, p, t), ts.params, ts.target_params)
    return ts.replace(target_params=target, last_sync=jnp.where(due, episode, ts.last_sync))
