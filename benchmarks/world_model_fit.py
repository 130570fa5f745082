"""Can MBVD's world model forecast when its latent space holds still?

    python benchmarks/world_model_fit.py --env halfcheetah_6x1 --episode-limit 100 \
        [--episodes 512 128] [--steps 3000] [--eval-every 250] [--epsilon 1.0] \
        [--set mbvd.prior_residual=true mbvd.w_kl_std=0] [--seed 0] [--json OUT.json]

In training, the latents the prior forecasts move: the posterior encodes the
target agents' hidden states, which change with every target copy and with
the running state normalisation, and the prior gets one gradient step per
update (1000 per million env steps on 1000-step episodes). This experiment
takes both away. It collects a fixed set of episodes with a fixed, untrained
agent (``--epsilon`` greedy; 1.0 is uniform random joints), standardises the
states with that set's own statistics, computes the agent's hidden states once,
and then trains the world model alone on the paper's world-model losses (no TD
loss, so nothing else moves the latents but the encoder itself), with the
trainer's optimizer (RMSProp, lr 5e-4, clip 10), ``--steps`` gradient steps on
batches of 32 episodes.

Every ``--eval-every`` steps it reports, on held-out episodes (the second
number of ``--episodes``) and on the batch it trained on: ``prior_err``, the
distance of the prior's mean (given the real latent and action of t-1) to the
posterior mean of t; ``still``, the distance of the posterior means of t-1 and
t (the forecast "nothing changes"); and their ratio, below 1 where the prior
forecasts better than that. If the ratio stays above 1 here, the moving latent
space and the few updates are not the whole reason the prior fails in training.
"""

from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp
import optax
from _args import add_overrides, check_epsilons, check_scenarios, positive_int

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.cli import OneLineParser, assemble_config, run_main
from mbvd_jax.core.collect import collect
from mbvd_jax.core.learner import (
    agent_forward,
    normalized_states,
    slot_avail,
    time_major,
    valid_states,
    world_model_loss,
    world_model_terms,
)
from mbvd_jax.core.normalize import norm_init, norm_update
from mbvd_jax.core.program import build_learner, init_params
from mbvd_jax.core.state import hyper_from_config


def frozen_inputs(learner, agent_params, episodes):
    """The world model's inputs of ``episodes`` [E, ...] under a frozen agent, time-major:
    the agent's hidden states are computed once (online = target: nothing moves them),
    the states standardised with the episodes' own statistics."""
    batch = time_major(episodes)
    norm = norm_update(norm_init(batch.state.shape[-1]), batch.state, valid_states(batch.filled))
    obs_states, states = normalized_states(learner, norm, batch.state)
    actions = batch.actions.astype(jnp.int32)
    hs, qs, _, _ = agent_forward(learner, agent_params, agent_params, obs_states, actions)
    avail = slot_avail(learner, batch.avail, qs.shape[:-2])
    return {
        "hs": hs,
        "qs": qs,
        "actions": actions,
        "avail": avail,
        "states": states,
        "filled": batch.filled,
    }


def take(inputs: dict, idx) -> dict:
    """Episodes ``idx`` of time-major inputs (batch is axis 1)."""
    return {k: jnp.take(v, idx, axis=1) for k, v in inputs.items()}


def wm_loss(wm_params, params, inputs, key, learner, hp):
    """The world-model loss of one batch and its metrics, the agent frozen."""
    p = {**params, "world_model": wm_params}
    _, aux, metrics = world_model_terms(
        learner,
        p,
        inputs["hs"],
        inputs["qs"],
        inputs["hs"],
        inputs["actions"],
        inputs["avail"],
        inputs["states"],
        inputs["filled"],
        key,
        hp,
    )
    return world_model_loss(aux, hp), {**metrics, **{f"loss_{k}": v for k, v in aux.items()}}


# Besides the forecast's error: the latents' scale and spread, and each loss term.
SCALES = ("latent_norm", "post_std", "prior_std")
TERMS = ("loss_rc", "loss_rc_prior", "loss_kl_prior_std", "loss_kl_balance")


def forecast_row(metrics, extra=()) -> dict:
    """``prior_err``, ``still`` and their ratio from one batch's metrics, with ``extra``."""
    prior, still = float(metrics["prior_err"]), float(metrics["imagine_still_1"])
    return {
        "prior_err": prior,
        "still": still,
        "ratio": prior / still,
        **{k: float(metrics[k]) for k in extra},
    }


def main(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="halfcheetah_6x1")
    p.add_argument("--episode-limit", type=positive_int, default=100)
    p.add_argument(
        "--episodes",
        type=positive_int,
        nargs=2,
        default=[512, 128],
        metavar=("TRAIN", "TEST"),
        help="episodes to train on and held-out episodes to evaluate on",
    )
    p.add_argument("--steps", type=positive_int, default=3000, help="gradient steps")
    p.add_argument("--eval-every", type=positive_int, default=250)
    p.add_argument("--batch", type=positive_int, default=32)
    p.add_argument("--epsilon", type=float, default=1.0, help="the collecting agent's epsilon")
    p.add_argument("--seed", type=int, default=0)
    add_overrides(p, "config overrides, e.g. mbvd.prior_action_loss=mse mbvd.w_kl=0.1")
    p.add_argument("--json")
    args = p.parse_args(argv)
    check_scenarios(p, "--env", [args.env])
    check_epsilons(p, "--epsilon", [args.epsilon])
    train_n, test_n = args.episodes
    if args.batch > train_n:
        p.error(f"--batch {args.batch}: more than the {train_n} training episodes")
    overrides = dict(C.parse_assignment(text) for text in args.sets)  # for the record
    cfg = assemble_config(
        env_name=args.env,
        algo="mbvd",
        config_files=[],
        sets=[f"env.episode_limit={args.episode_limit}", *args.sets],
        sweeps=[],
        extra={},
    )
    env = build.make_env(cfg)
    learner = build_learner(cfg, env)
    hp = hyper_from_config(cfg)
    key = jax.random.key(args.seed)
    k_params, k_collect, k_fit = jax.random.split(key, 3)
    params = init_params(learner, env, k_params)

    episodes, stats = jax.jit(
        lambda k: collect(
            env, learner.agent, params["agent"], None, args.epsilon, k, train_n + test_n
        )
    )(k_collect)
    inputs = jax.jit(lambda e: frozen_inputs(learner, params["agent"], e))(episodes)
    train_in = take(inputs, jnp.arange(train_n))
    test_in = take(inputs, jnp.arange(train_n, train_n + test_n))

    tx = learner.optimizer(cfg.train.rms_decay, cfg.train.rms_eps)
    wm_params = params["world_model"]
    opt_state = tx.init(wm_params)

    # The data are arguments, not closed-over constants, which XLA would try to fold.
    @jax.jit
    def step(wm_params, opt_state, data, key):
        k_idx, k_loss = jax.random.split(key)
        idx = jax.random.choice(k_idx, train_n, (args.batch,), replace=False)
        (loss, metrics), grads = jax.value_and_grad(wm_loss, has_aux=True)(
            wm_params, params, take(data, idx), k_loss, learner, hp
        )
        updates, opt_state = tx.update(grads, opt_state, wm_params)
        return optax.apply_updates(wm_params, updates), opt_state, loss, metrics

    @jax.jit
    def evaluate(wm_params, data):
        return wm_loss(wm_params, params, data, jax.random.key(7), learner, hp)[1]

    rows, last = [], None  # last: the latest step's (loss, metrics) on its batch
    for i in range(args.steps + 1):
        if i % args.eval_every == 0 or i == args.steps:
            test = evaluate(wm_params, test_in)
            row = {"step": i, "test": forecast_row(test, SCALES + TERMS)}
            if last is not None:
                row["train"] = forecast_row(last[1])
                row["loss"] = float(last[0])
            rows.append(row)
            print(json.dumps(row), flush=True)
        if i < args.steps:
            wm_params, opt_state, *last = step(
                wm_params, opt_state, train_in, jax.random.fold_in(k_fit, i)
            )
    result = {
        "env": args.env,
        "episode_limit": args.episode_limit,
        "episodes": args.episodes,
        "epsilon": args.epsilon,
        "mean_return": float(stats.ret.mean()),
        "set": overrides,
        "seed": args.seed,
        "device": jax.devices()[0].device_kind,
        "rows": rows,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    sys.exit(run_main(main))
