"""``make_train``: the compiled training program of one configuration.

The program works on a batch of *runs* (sweep points x seeds) along a leading
axis: ``chunk = jit(scan(iteration))`` with the carry donated, where an
iteration vmaps each phase over the runs (the gradient steps optionally a group
of runs at a time, ``train.update_group``). A Python
loop (``mbvd_jax.loop``) calls it, and logs, evaluates and checkpoints between
calls. ``chunk_eval`` is the same chunk whose iterations also play greedy test
episodes of the parameters they start from, in the same env batch as their
collection (``run.fused_eval``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from mbvd_jax.config_fields import Config, point_config, resolve_update_group, sweep_points
from mbvd_jax.core.algos import get_algo
from mbvd_jax.core.collect import (
    PolicyGroup,
    action_magnitude,
    collect_groups,
    collect_runs,
    empty_episode,
    split_each,
)
from mbvd_jax.core.horizon import AdaptiveHorizon
from mbvd_jax.core.learner import (
    Learner,
    resolve_scan_unroll,
    resolve_target_scan,
    target_sync,
    update_step_groups,
    valid_states,
)
from mbvd_jax.core.networks import AgentRNN, make_mixer
from mbvd_jax.core.normalize import norm_init, norm_update
from mbvd_jax.core.replay import buffer_add, buffer_add_first, buffer_init
from mbvd_jax.core.rolling import (
    ROLLING_CHECK_EVERY,
    collect_rolling,
    rolling_init,
)
from mbvd_jax.core.slots import ActionSlots
from mbvd_jax.core.state import HyperParams, TrainState, epsilon_at, hyper_from_config

# train.collect=rolling: the fold of a run's key its rolling envs draw from.
ROLLING_KEY = 0x726F6C6C

STATE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


@dataclass(frozen=True)
class RunInfo:
    """What distinguishes one run of the batch: its seed and its sweep values."""

    index: int
    seed: int
    point: dict[str, Any]


def enumerate_runs(cfg: Config) -> list[RunInfo]:
    """Sweep points (outer) times seeds (inner)."""
    runs = []
    for point in sweep_points(cfg):
        for s in range(cfg.train.seeds):
            runs.append(RunInfo(len(runs), cfg.train.seed + s, point))
    return runs


class UnsupportedConfig(ValueError):
    """A configuration the trainer cannot run on the env it is given (one line)."""


def check_supported(cfg: Config, env) -> None:
    """:class:`UnsupportedConfig` for a configuration the trainer cannot run on ``env``."""
    joints = ActionSlots.from_env(env).joints
    if cfg.mbvd.fa_head and joints > 1:
        raise UnsupportedConfig(
            f"{cfg.env.name}: mbvd.fa_head predicts one mask per agent; it needs one "
            f"joint per agent (agents here drive up to {joints})"
        )
    if cfg.mbvd.fa_head and not env.has_action_masks:
        # Every action is always available here: the head would learn a constant mask.
        raise UnsupportedConfig(
            f"{cfg.env.name}: mbvd.fa_head learns the env's action masks, and this env has "
            "none (every action is always available); leave mbvd.fa_head=false"
        )


def build_learner(cfg: Config, env) -> Learner:
    from envs.protocol import check_env

    check_env(env)  # once, here: the rest of the program reads the env's members directly
    check_supported(cfg, env)
    algo = get_algo(cfg.algo)
    slots = ActionSlots.from_env(env)
    world_model, adaptive, estimator_fields = None, None, {}
    # A swept fixed horizon: every run imagines the largest and aggregates its own.
    horizons = [point_config(cfg, p).mbvd.rollout_steps for p in sweep_points(cfg)]
    if cfg.mbvd.horizon_mode == "adaptive":
        adaptive = AdaptiveHorizon(cfg.mbvd.horizon_estimate)
        estimator_fields = adaptive.estimator.world_model_fields(cfg.mbvd)
    if algo.aggregate is not None:
        from mbvd_jax.core.imagination import WorldModel

        world_model = WorldModel(
            residual_prior=cfg.mbvd.prior_residual,
            num_agents=env.num_agents,
            num_actions=env.num_actions,
            hidden_dim=cfg.model.hidden_dim,
            latent_dim=cfg.mbvd.latent_per_agent,
            state_dim=env.state_size,
            mlp_dim=cfg.mbvd.mlp_dim,
            use_fa_head=cfg.mbvd.fa_head,
            aggregate_states=algo.aggregate == "real_states",
            num_action_slots=slots.num_slots,
            **estimator_fields,
        )
    mixer_kw = {}
    if algo.mixer == "qmix":
        mixer_kw = {
            "embed_dim": cfg.model.mixer_embed_dim,
            "hypernet_dim": cfg.model.hypernet_dim,
            "param_init": cfg.model.mixer_init,
        }
    return Learner(
        algo=algo,
        # One Q head per joint of an agent (mbvd_jax/core/slots.py).
        agent=AgentRNN(num_actions=slots.joints * env.num_actions, hidden_dim=cfg.model.hidden_dim),
        mixer=make_mixer(algo.mixer, **mixer_kw),
        world_model=world_model,
        num_agents=env.num_agents,
        num_actions=env.num_actions,
        obs_from_state=env.obs_from_state,
        global_from_state=env.global_from_state,
        has_action_masks=bool(env.has_action_masks),
        batch_size=cfg.train.batch_size,
        horizon=max(horizons),
        per_run_horizon=len(set(horizons)) > 1,
        posterior_input=cfg.mbvd.posterior_input,
        prior_action_loss=cfg.mbvd.prior_action_loss,
        prior_input=cfg.mbvd.prior_input,
        td_through_prior=cfg.mbvd.td_through_prior,
        td_through_encoder=cfg.mbvd.td_through_encoder,
        slots=slots,
        scan_unroll=resolve_scan_unroll(cfg.train.scan_unroll, jax.default_backend()),
        remat=cfg.train.remat,
        target_scan=resolve_target_scan(cfg.train.target_scan, jax.default_backend()),
        agent_scan=cfg.train.agent_scan,
        adaptive=adaptive,
        td_lambda=any(point_config(cfg, p).train.td_lambda > 0 for p in sweep_points(cfg)),
        length_buckets=length_buckets(
            cfg.train.length_buckets or resolve_length_buckets(env), env.episode_limit
        ),
    )


# Below this episode limit train.length_buckets = 0 compiles one version: the shorter
# batches' saving is small beside the compile of another gradient step.
AUTO_BUCKETS_MIN_LIMIT = 200


def resolve_length_buckets(env) -> int:
    """train.length_buckets = 0: 3 versions where the env's episodes can end before its
    limit (``env.ends_early``) and the limit is at least :data:`AUTO_BUCKETS_MIN_LIMIT`,
    else 1."""
    return 3 if env.ends_early and env.episode_limit >= AUTO_BUCKETS_MIN_LIMIT else 1


def length_buckets(count: int, limit: int) -> tuple[int, ...]:
    """The step counts of train.length_buckets' shorter gradient steps: ceil(T / 2^i)
    for i = count-1 .. 1, ascending, without repeats or the full T.

    Halves, not smaller steps: over a run the batches' longest episode passes a
    quarter of T early and stays below T for long (the hopper on an H200,
    docs/benchmarks.md: a 1/16 version ran in the first three iterations only, and
    batches between 1/4 and all of T took the whole T's step), and a version costs
    a gradient step's compile."""
    steps = {-(-limit // 2**i) for i in range(1, count)}
    return tuple(sorted(n for n in steps if n < limit))


@dataclass(frozen=True)
class Trainer:
    """The compiled pieces of one configuration (built by :func:`make_train`).

    Attributes:
      init: ``init() -> TrainState`` with a leading run axis [R].
      chunk: ``chunk(ts) -> (ts, metrics)``; metrics leaves are [R, iterations].
      chunk_eval: ``chunk_eval(ts, keys [R], active=True) -> (ts, metrics, evaluation)``:
        the chunk, and beside its first iteration's collection the greedy episodes of
        the parameters it starts from, those ``evaluate_stats(ts, key)`` plays when
        ``keys = jax.random.split(key, R)`` (the same random numbers; the same
        episodes where the env's arithmetic does not depend on the batch size).
        ``active`` False: no evaluation (its episodes start as ended).
      evaluate: ``evaluate(ts, key) -> returns [R, eval_episodes]`` (greedy).
      evaluate_stats: the same episodes' ``{"returns", "lengths", "action_sq", "won"}``,
        each [R, eval_episodes] (``action_sq``: ``collect.action_magnitude``, for envs
        without action masks; ``won``: for envs that report wins).
      compile_evaluate: ``compile_evaluate(spec) -> evaluate_stats`` for carries shaped
        and placed as ``spec`` (a TrainState of arrays or ``jax.ShapeDtypeStruct``s),
        compiled now rather than at its first call, so that a caller can compile it
        off the critical path (the host loop does, in a thread).
      runs: the R runs, in axis order.
      iterations_per_chunk: iterations (each E episodes) per chunk call.
      update_group: runs whose gradient steps run side by side (resolved
        ``train.update_group``).
      hypers: the runs' ``HyperParams`` (leaves [R]), those ``init`` gives them: what a
        checkpoint of an earlier version lacks of them is read from here.
    """

    init: Any
    chunk: Any
    chunk_eval: Any
    evaluate: Any
    evaluate_stats: Any
    compile_evaluate: Any
    runs: list[RunInfo]
    iterations_per_chunk: int
    learner: Learner
    update_group: int
    hypers: HyperParams


def init_params(learner: Learner, env, key):
    """Fresh parameters ``{"agent", "mixer"[, "world_model"]}`` of one run."""
    k_agent, k_mixer, k_wm = jax.random.split(key, 3)
    n = env.num_agents
    in_dim = env.obs_size + learner.slots.joints * env.num_actions + n
    h = jnp.zeros((1, n, learner.agent.hidden_dim))
    params = {"agent": learner.agent.init(k_agent, h, jnp.zeros((1, n, in_dim)))}
    mixer_state = env.state_size * (2 if learner.algo.aggregate is not None else 1)
    params["mixer"] = learner.mixer.init(k_mixer, jnp.zeros((1, n)), jnp.zeros((1, mixer_state)))
    if learner.world_model is not None:
        params["world_model"] = learner.world_model.init(k_wm, h)
    return params


def make_train(cfg: Config, env) -> Trainer:
    """Bind a configuration and an env into the compiled training program."""
    learner = build_learner(cfg, env)
    runs = enumerate_runs(cfg)
    tc = cfg.train
    tx = learner.optimizer(tc.rms_decay, tc.rms_eps)
    state_dtype = STATE_DTYPES[tc.state_dtype]
    E, V = tc.envs_per_seed, cfg.run.eval_episodes
    hypers = jax.tree.map(
        lambda *xs: jnp.stack(xs), *[hyper_from_config(point_config(cfg, r.point)) for r in runs]
    )
    keys = jnp.stack([jax.random.key(r.seed) for r in runs])

    rolling = tc.collect == "rolling"
    if rolling and not env.state_is_selectable:
        raise UnsupportedConfig(
            f"{cfg.env.name}: train.collect=rolling keeps each env's own episode, which "
            "needs env states that can be selected per env (MJX's Warp data cannot); use "
            "train.collect=episodes"
        )

    def init_run(params, k_run, hp):
        opt_state = tx.init(params)
        opt_state.hyperparams["learning_rate"] = hp.lr
        opt_state.hyperparams["max_norm"] = hp.grad_clip
        # Its own key stream, so that the episodes protocol's random numbers stay as
        # they were without the option.
        k_roll = jax.random.fold_in(k_run, ROLLING_KEY)
        return TrainState(
            params=params,
            target_params=params,
            opt_state=opt_state,
            buffer=buffer_init(empty_episode(env, state_dtype), tc.buffer_size),
            norm=norm_init(env.state_size) if tc.normalize else None,
            hp=hp,
            key=k_run,
            env_steps=jnp.int32(0),
            episodes=jnp.int32(0),
            updates=jnp.int32(0),
            last_sync=jnp.int32(0),
            rolling=rolling_init(env, learner.agent.hidden_dim, E, k_roll, state_dtype)
            if rolling
            else None,
        )

    group = resolve_update_group(cfg.train.update_group, len(runs))

    def collect_store(ts: TrainState, eval_keys=None, eval_active=None):
        """All runs' collection of E episodes each into their replays (leaves [R, ...]).

        With ``eval_keys`` [R], also ``run.eval_episodes`` greedy episodes per run in
        the same env batch, returned as :func:`evaluation`'s dict (else None); with
        ``eval_active`` False they start as ended, so they add no steps to the loop.
        """
        key, k_collect = split_each(ts.key)
        eps = jax.vmap(epsilon_at)(ts.hp, ts.env_steps)
        # One env batch of R x E, not a vmap of each run's collection (collect_runs).
        groups = [PolicyGroup(ts.params["agent"], ts.norm, eps, k_collect, E)]
        if eval_keys is not None:
            greedy = jnp.zeros(len(runs))
            groups.append(
                PolicyGroup(ts.params["agent"], ts.norm, greedy, eval_keys, V, eval_active)
            )
        played, batch_steps = collect_groups(env, learner.agent, groups, state_dtype)
        episodes, stats = played[0]
        test = evaluation(*played[1]) if eval_keys is not None else None
        ts = jax.vmap(store)(ts, episodes, stats, key)
        # Update j of the E that follow stands for episode (episodes before) + j + 1.
        first_episode = ts.episodes - E + 1
        valid = jnp.ones(stats.ret.shape, jnp.bool_)
        return ts, stats, valid, eps, test, first_episode, batch_steps

    def collect_store_rolling(ts: TrainState, eval_keys=None, eval_active=None):
        """``collect_store`` under train.collect=rolling: the episodes that end in this
        iteration, at least each run's quota (core/rolling.py); ``valid`` [R, C] marks
        the slots of ``stats`` that hold one."""
        key, k_collect = split_each(ts.key)
        eps = jax.vmap(epsilon_at)(ts.hp, ts.env_steps)
        test = None
        if eval_keys is not None:
            greedy = jnp.zeros(len(runs))
            test = PolicyGroup(ts.params["agent"], ts.norm, greedy, eval_keys, V, eval_active)
        roll, fin, played = collect_rolling(
            env,
            learner.agent,
            ts.params["agent"],
            ts.norm,
            eps,
            k_collect,
            ts.rolling,
            E,
            ROLLING_CHECK_EVERY,
            state_dtype,
            test,
        )
        ts = jax.vmap(store_first)(
            ts.replace(rolling=roll), fin.episodes, fin.count, fin.steps, key
        )
        # The E updates that follow pay for the oldest unpaid episodes.
        first_episode = ts.episodes - ts.rolling.pending + 1
        ts = ts.replace(rolling=ts.rolling.replace(pending=ts.rolling.pending - E))
        test = None if played is None else rolling_evaluation(played)
        return ts, fin.stats, fin.valid(), eps, test, first_episode, fin.trips

    def store_first(ts: TrainState, episodes, count, steps, key):
        """One run's first ``count`` finished episodes into its replay and statistics."""
        norm = ts.norm
        if norm is not None:
            valid = jax.vmap(valid_states)(episodes.filled)
            valid = valid & (jnp.arange(valid.shape[0]) < count)[:, None]
            norm = norm_update(norm, episodes.state, valid)
        return ts.replace(
            buffer=buffer_add_first(ts.buffer, episodes, count),
            norm=norm,
            key=key,
            env_steps=ts.env_steps + steps,
            episodes=ts.episodes + count,
        )

    def rolling_evaluation(played):
        """:func:`evaluation`'s dict from the rolling loop's test episodes."""
        out = {"returns": played["ret"], "lengths": played["length"]}
        if not env.has_action_masks:
            out["action_sq"] = played["action_sq"]
        if played["won"] is not None:
            out["won"] = played["won"]
        return out

    collect_phase = collect_store_rolling if rolling else collect_store

    def store(ts: TrainState, episodes, stats, key):
        """One run's E new episodes into its replay and state statistics."""
        norm = ts.norm
        if norm is not None:
            valid = jax.vmap(valid_states)(episodes.filled)
            norm = norm_update(norm, episodes.state, valid)
        return ts.replace(
            buffer=buffer_add(ts.buffer, episodes),
            norm=norm,
            key=key,
            env_steps=ts.env_steps + stats.length.sum(),
            episodes=ts.episodes + E,
        )

    def summarize(ts: TrainState, upd, stats, valid, eps, batch_steps):
        """One run's metrics of an iteration; ``upd`` leaves are [E] (one per update);
        ``stats`` of the iteration's episodes, those where ``valid``; ``batch_steps`` the
        steps its collection loop ran (each a step of the whole env batch)."""
        done = upd.pop("updated")
        metrics = {k: _mean_where(v, done) for k, v in upd.items()}
        metrics["nonfinite"] = jnp.any((done > 0) & ~jnp.isfinite(upd["loss"]))
        won = {} if stats.won is None else {"train_win_rate": _mean_where(stats.won, valid)}
        metrics.update(
            train_return=_mean_where(stats.ret, valid),
            episode_length=_mean_where(stats.length.astype(jnp.float32), valid),
            **won,
            epsilon=eps,
            batch_steps=batch_steps.astype(jnp.float32),
            env_steps=ts.env_steps,
            episodes=ts.episodes,
            updates=ts.updates,
        )
        return metrics

    def iteration(ts: TrainState, evals):
        """All runs' iteration: collect and store, then E updates, each with its target check.

        ``evals``: None, or ``(keys [R], active)`` of greedy test episodes beside the
        collection (:func:`collect_store`), returned second.
        """
        ts, stats, valid, eps, test, first_episode, batch_steps = collect_phase(
            ts, *(evals or (None, None))
        )

        def update_then_sync(s, j):
            s, m = update_step_groups(s, tx, learner, group)
            return jax.vmap(target_sync)(s, first_episode + j), m

        ts, upd = jax.lax.scan(update_then_sync, ts, jnp.arange(E, dtype=jnp.int32))
        # upd leaves are [E, R]: the run axis is their second.
        metrics = jax.vmap(summarize, in_axes=(0, 1, 0, 0, 0, None))(
            ts, upd, stats, valid, eps, batch_steps
        )
        return ts, (metrics, test)

    steps_per_iter = E * env.episode_limit
    iters = max(1, cfg.run.log_every // steps_per_iter)

    def chunk_runs(ts):
        ts, (metrics, _) = jax.lax.scan(lambda s, _: iteration(s, None), ts, None, length=iters)
        return ts, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), metrics)  # [R, iters]

    def chunk_eval_runs(ts, eval_keys, active=True):
        # Every iteration of the scan has test envs (one body); only the first
        # iteration's play, and only when ``active``: the others start as ended, so
        # they cost their share of each env step (little on a GPU, where a step's
        # time is mostly latency) but never hold the loop open.
        # The later iterations' test envs never play, so any keys serve them.
        keys = jnp.broadcast_to(eval_keys, (iters, *eval_keys.shape))
        playing = jnp.zeros(iters, jnp.bool_).at[0].set(active)
        ts, (metrics, test) = jax.lax.scan(iteration, ts, (keys, playing))
        metrics = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), metrics)  # [R, iters]
        return ts, metrics, jax.tree.map(lambda x: x[0], test)

    def evaluation(episodes, stats):
        """Greedy episodes' returns, lengths, action magnitudes, wins [R, eval_episodes]."""
        out = {"returns": stats.ret, "lengths": stats.length}
        if not env.has_action_masks:
            # The bins' torque magnitude (MuJoCo's tasks); actions of masked envs are choices.
            out["action_sq"] = action_magnitude(episodes, learner.slots.valid, env.num_actions)
        if stats.won is not None:
            out["won"] = stats.won
        return out

    def eval_runs(ts, keys):
        """Every run's greedy episodes on their own (:func:`evaluation`'s dict)."""
        greedy = jnp.zeros(len(runs))
        played = collect_runs(
            env, learner.agent, ts.params["agent"], ts.norm, greedy, keys, V, state_dtype
        )
        return evaluation(*played)

    # One run's parameter init, compiled once and called for each run: the flax
    # inits' many small random draws compile in about half the time unbatched
    # (MBVD on the 2-core CPU: 8.6 s against 19.5 s under a vmap), and the draws
    # are the same per key either way.
    init_one = jax.jit(lambda k: init_params(learner, env, k))

    @jax.jit
    def init_all(params, k_run, hp):
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *params)
        return jax.vmap(init_run)(stacked, k_run, hp)

    def init():
        k_params, k_run = split_each(keys)
        return init_all([init_one(k) for k in k_params], k_run, hypers)

    chunk = jax.jit(chunk_runs, donate_argnums=0)
    chunk_eval = jax.jit(chunk_eval_runs, donate_argnums=0)
    evaluate_v = jax.jit(eval_runs)

    def evaluate_stats(ts, key):
        return evaluate_v(ts, jax.random.split(key, len(runs)))

    def evaluate(ts, key):
        return evaluate_stats(ts, key)["returns"]

    def compile_evaluate(ts):
        # The executable evaluate_v compiles for such a carry (the same program, so the
        # same episodes bit for bit), built ahead of its first call.
        keys = jax.ShapeDtypeStruct((len(runs),), jax.random.key(0).dtype)
        exe = evaluate_v.lower(ts, keys).compile()
        return lambda ts, key: exe(ts, jax.random.split(key, len(runs)))

    return Trainer(
        init=init,
        chunk=chunk,
        chunk_eval=chunk_eval,
        evaluate=evaluate,
        evaluate_stats=evaluate_stats,
        compile_evaluate=compile_evaluate,
        runs=runs,
        iterations_per_chunk=iters,
        learner=learner,
        update_group=group,
        hypers=hypers,
    )


def _mean_where(x, w):
    """Mean of ``x`` over entries with ``w > 0``; NaN when there are none (no update)."""
    total = w.sum()
    return jnp.where(total > 0, (jnp.where(w > 0, x, 0.0)).sum() / jnp.maximum(total, 1), jnp.nan)
