"""Every field of the run configuration, typed and documented: the schema.

A config is a tree of frozen dataclasses. Every field carries its help text in
``metadata["help"]``; fields that may take a list of values in one program
(a sweep along the vmapped run axis) carry ``metadata["sweep"] = True``. Those
are exactly the numeric hyperparameters that change no array shape. Loading,
overrides and validation are in mbvd_jax/config.py, which re-exports these.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass, field
from typing import Any

# How the learner's scan unrolls the target agent beside the online one (learner.agent_forward;
# "auto" picks one per backend, learner.resolve_target_scan).
TARGET_SCANS = ("auto", "stacked", "paired")
# What runs inside that scan: the GRU's recurrence alone, the rest over all steps at once
# ("hoisted"), or the agent network's whole step ("cell"); learner.agent_forward.
AGENT_SCANS = ("cell", "hoisted")
# How an iteration collects: E episodes from reset to their end, or envs that keep their
# episodes across iterations and never wait for each other (mbvd_jax/core/rolling.py).
COLLECT_MODES = ("episodes", "rolling")
# Rollout horizon: one k for every state, or one per state from the world model's uncertainty
# (mbvd_jax/core/horizon.py), estimated by a learned error predictor or an ensemble of prior heads.
HORIZON_MODES = ("fixed", "adaptive")
HORIZON_ESTIMATES = ("error", "ensemble")


# The largest integer a field takes unless it says otherwise: counts and sizes become
# int32 arrays and shapes on the device, where a larger value would wrap around.
INT_MAX = 2**31 - 1
# Seeds of the runs stay below this: JAX's keys take a 32-bit seed, so 2**32 would give
# seed 0's run again; the rest of the 32-bit range is left to the evaluation keys
# (train.seed + 10,007).
SEED_LIMIT = 2**32 - 2**16


class ConfigError(ValueError):
    """A config problem, reported to users as one line."""


def _f(
    default,
    help: str,
    sweep: bool = False,
    choices: tuple | None = None,
    low=None,
    low_open: bool = False,
    high=None,
):
    """A documented field. ``low`` is the smallest valid value (exclusive if ``low_open``),
    ``high`` the largest (integers default to :data:`INT_MAX`)."""
    meta = {
        "help": help,
        "sweep": sweep,
        "choices": choices,
        "low": low,
        "low_open": low_open,
        "high": high,
    }
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class EnvConfig:
    """The scenario and its overrides, passed to ``envs.make``."""

    name: str = _f("halfcheetah_6x1", "scenario name (see `envs.list_scenarios()`)")
    episode_limit: int = _f(1000, "steps before an episode is truncated", low=1)
    num_bins: int = _f(31, "atomic actions per joint (K)", low=2)
    obs_k: int = _f(1, "observation distance in the joint graph", low=0)
    physics: str = _f(
        "default",
        "physics profile: default (the scenario's), faithful, faithful_ls8 (the model's "
        "solver, 8 line-search trips), fast, fast_scan (fast with the solver loop as a "
        "scan), fast_rk4loop (fast with RK4's stages in a loop) or warp (MJX's Warp "
        "backend, needs warp-lang); envs.PROFILES lists them",
    )

    def overrides(self) -> dict[str, Any]:
        out = {"episode_limit": self.episode_limit, "num_bins": self.num_bins, "obs_k": self.obs_k}
        if self.physics != "default":
            out["physics"] = self.physics
        return out


@dataclass(frozen=True)
class ModelConfig:
    """Agent network and mixer sizes."""

    hidden_dim: int = _f(64, "agent GRU hidden size (H)", low=1)
    mixer_embed_dim: int = _f(32, "QMIX mixing embedding width", low=1)
    hypernet_dim: int = _f(64, "QMIX hypernetwork hidden width", low=1)
    mixer_init: str = _f(
        "pytorch",
        "initialisation of the QMIX hypernetworks: pytorch (kernel and bias uniform in "
        "+-1/sqrt(fan_in), as PyMARL's) or flax (LeCun normal, zero bias: a 6.6x larger "
        "initial gain from agent Qs to Q_tot; docs/results.md)",
        choices=("pytorch", "flax"),
    )


@dataclass(frozen=True)
class MBVDConfig:
    """The imagination module (used by mbvd, qmix_rs and qmix_ls)."""

    horizon: int = _f(
        3,
        "imagined rollout horizon k (fixed mode; swept, every run imagines the sweep's "
        "largest k and aggregates its own first k steps, as a rollout of k would)",
        sweep=True,
        low=1,
    )
    latent_per_agent: int = _f(8, "latent size per agent z (joint latent n*z)", low=1)
    mlp_dim: int = _f(128, "hidden width of the world-model MLPs (M)", low=1)
    kl_alpha: float = _f(0.3, "KL balancing: weight of the posterior side", sweep=True, low=0.0)
    posterior_input: str = _f(
        "target", "hidden states the posterior encodes", choices=("target", "online")
    )
    prior_input: str = _f(
        "sample",
        "posterior latent the prior learns from: sample (paper) or mean (what rollouts feed it)",
        choices=("sample", "mean"),
    )
    fa_head: bool = _f(False, "learn a feasible-action head and act on its mask in imagination")
    prior_action_loss: str = _f("ce", "prior action reconstruction loss", choices=("ce", "mse"))
    w_rc: float = _f(1.0, "weight of the posterior reconstruction loss", sweep=True, low=0.0)
    w_rc_prior: float = _f(1.0, "weight of the prior reconstruction loss", sweep=True, low=0.0)
    w_kl: float = _f(1.0, "weight of the KL terms", sweep=True, low=0.0)
    w_kl_std: float = _f(
        1.0,
        "factor on KL(prior || N(0, I)) within the KL terms (it pulls imagined latents to 0)",
        sweep=True,
        low=0.0,
    )
    prior_residual: bool = _f(
        False,
        "the prior predicts the latent's change: its mean is s_hat_{t-1}'s mean plus the "
        "network's output, so an untrained prior forecasts 'nothing changes' (a departure "
        "from the paper; docs/mbvd.md)",
    )
    td_through_prior: bool = _f(
        True,
        "TD loss trains the prior through the rollout (paper); false keeps it a pure world model",
    )
    td_through_encoder: bool = _f(
        True,
        "TD loss trains the posterior encoder through the rollout's start latents, or the "
        "real latents of qmix_ls (paper); false: the encoder learns from the world-model "
        "losses alone and, within the world model, the TD loss trains the aggregator (and "
        "the prior, unless td_through_prior is false)",
    )
    w_fa: float = _f(1.0, "weight of the feasible-action loss", sweep=True, low=0.0)
    horizon_mode: str = _f(
        "fixed",
        "fixed: every rollout imagines `horizon` steps (paper); adaptive: rollouts imagine "
        "`max_horizon` steps and each (episode, step) keeps those before its uncertainty "
        "estimate passes the threshold (docs/mbvd.md); mbvd only",
        choices=HORIZON_MODES,
    )
    max_horizon: int = _f(8, "adaptive mode only: steps every rollout imagines", low=1)
    horizon_target: float = _f(
        3.0,
        "adaptive mode only: mean chosen horizon over the batch's states; the threshold is "
        "the quantile of the estimates that gives it (1 to max_horizon)",
        sweep=True,
        low=1.0,
    )
    horizon_estimate: str = _f(
        "error",
        "adaptive mode only: uncertainty of an imagined step, error (a learned predictor of "
        "the imagination error) or ensemble (disagreement of prior mean heads)",
        choices=HORIZON_ESTIMATES,
    )
    ensemble_size: int = _f(
        5, "adaptive mode with horizon_estimate=ensemble only: prior mean heads", low=2
    )
    w_horizon: float = _f(
        1.0, "adaptive mode only: weight of the uncertainty estimator's loss", sweep=True, low=0.0
    )

    @property
    def rollout_steps(self) -> int:
        """Steps every imagined rollout takes: ``horizon``, or ``max_horizon`` in adaptive mode."""
        return self.max_horizon if self.horizon_mode == "adaptive" else self.horizon


@dataclass(frozen=True)
class TrainConfig:
    """Collection, replay and optimisation."""

    seeds: int = _f(1, "independent seeds trained side by side (vmapped)", low=1)
    seed: int = _f(
        0,
        "first seed; seed i of the run uses seed + i (a 32-bit PRNG seed: seed + seeds "
        f"must not exceed {SEED_LIMIT})",
        low=0,
        high=SEED_LIMIT - 1,
    )
    total_steps: int = _f(2_000_000, "env steps per seed", low=1)
    envs_per_seed: int = _f(
        1, "parallel envs per seed (E); E episodes and E updates an iteration", low=1
    )
    collect: str = _f(
        "episodes",
        "episodes: each iteration runs its E envs from reset until every episode has "
        "ended (the longest sets the iteration's physics); rolling: each env keeps its "
        "episode across iterations and starts the next as soon as one ends, an iteration "
        "stores the episodes that ended in it (at least E over time, one gradient step "
        "per stored episode either way): less padding where episode lengths spread, "
        "episodes that span parameter updates (mbvd_jax/core/rolling.py)",
        choices=COLLECT_MODES,
    )
    batch_size: int = _f(32, "episodes per gradient step", low=1)
    remat: bool = _f(
        False,
        "recompute the agent scan's activations in the backward pass instead of "
        "storing them: same gradients, less update memory (for many seeds on one card)",
    )
    scan_unroll: int = _f(
        0,
        "time steps per loop trip of the learner's agent scan and of its TD(lambda) "
        "targets' backward scan (lax.scan unroll): the same arithmetic in fewer "
        "sequential trips per update (rounding may differ), more update memory. 0: auto, "
        "1 on a CPU (where more measured slower), 8 on other backends (an H200's "
        "1000-step gradient 1.8x quicker)",
        low=0,
    )
    target_scan: str = _f(
        "auto",
        "how the learner unrolls the target agent beside the online one: stacked "
        "(one vmapped scan of both parameter sets, one kernel chain) or paired (one "
        "scan, two carries: the target half keeps no activations and gets no backward "
        "pass); same results. auto: paired on a CPU, where it is faster, stacked on "
        "other backends",
        choices=TARGET_SCANS,
    )
    agent_scan: str = _f(
        "cell",
        "what runs inside the learner's agent time scan: cell (the agent network's "
        "whole step each trip, as collection runs it) or hoisted (only the GRU's "
        "recurrent product and gates; the encoder, the GRU's input products and the Q "
        "head run outside it as one matrix product each over all steps: a shorter "
        "sequential chain per update; on a CPU about the cell's gradient time, not yet "
        "timed on a GPU); same results up to rounding",
        choices=AGENT_SCANS,
    )
    length_buckets: int = _f(
        0,
        "versions b of the gradient step, on the first ceil(T / 2^i) steps of a batch "
        "(i = b-1 .. 0); an update runs the shortest that holds every episode of every "
        "run's batch: the same losses (the rest is padding), less work where episodes "
        "end early; each version adds a gradient step's compile. 1: the whole T only; "
        "0: 3 where episodes can end early (all robots but halfcheetah) and T >= 200, "
        "else 1",
        low=0,
        high=6,
    )
    update_group: int = _f(
        0,
        "runs (sweep points x seeds) whose gradient steps run side by side, the rest "
        "waiting in a loop; must divide the runs. 0: all at once. Same results; the "
        "update's scratch memory grows with this, not with the runs (for many seeds on "
        "one card)",
        low=0,
    )
    buffer_size: int = _f(5000, "replay capacity in episodes", low=1)
    lr: float = _f(5e-4, "RMSProp learning rate", sweep=True, low=0.0, low_open=True)
    rms_decay: float = _f(0.99, "RMSProp decay (alpha)", low=0.0, high=1.0)
    rms_eps: float = _f(1e-5, "RMSProp epsilon", low=0.0, low_open=True)
    grad_clip: float = _f(10.0, "global-norm gradient clip", sweep=True, low=0.0, low_open=True)
    gamma: float = _f(0.99, "discount", sweep=True, low=0.0, high=1.0)
    reward_scale: float = _f(
        1.0,
        "factor on the rewards in the TD targets; 1 is the paper's unscaled rewards. "
        "Q values and the TD loss are then in scaled units (returns in metrics.csv stay "
        "the env's); with MBVD it sets the TD loss's weight against the world model's "
        "in their one clipped gradient",
        sweep=True,
        low=0.0,
        low_open=True,
    )
    td_lambda: float = _f(
        0.0,
        "TD(lambda) targets over the stored episode: 0 is the paper's one-step target, "
        "1 the discounted return to the episode's end (bootstrapped there)",
        sweep=True,
        low=0.0,
        high=1.0,
    )
    target_update_episodes: int = _f(
        200, "hard target update interval in episodes", sweep=True, low=1
    )
    eps_start: float = _f(1.0, "epsilon at the start of annealing", sweep=True, low=0.0)
    eps_finish: float = _f(0.05, "epsilon after annealing", sweep=True, low=0.0)
    eps_anneal_steps: int = _f(50_000, "env steps of linear epsilon annealing", sweep=True, low=1)
    normalize: bool = _f(
        True,
        "running mean/variance normalisation of the state, and so of the observations gathered "
        "from it (the paper: all state features normalised); statistics are checkpointed",
    )
    state_dtype: str = _f(
        "float32", "dtype of stored states in replay", choices=("float32", "bfloat16", "float16")
    )


@dataclass(frozen=True)
class RunConfig:
    """Logging, evaluation and checkpoints (the Python side between chunks)."""

    log_every: int = _f(10_000, "env steps per seed between log points (one jitted chunk)", low=1)
    eval_every: int = _f(50_000, "env steps per seed between greedy evaluations", low=1)
    eval_episodes: int = _f(8, "greedy episodes per seed at each evaluation", low=1)
    fused_eval: bool = _f(
        False,
        "play each evaluation's greedy episodes in the env batch of the next chunk's "
        "iterations instead of on their own: the same random numbers (the same episodes "
        "where the env's arithmetic does not depend on the batch size, which MJX's does), "
        "nearly free on a GPU (an env "
        "step's time is mostly latency), about eval_episodes / envs_per_seed more collection "
        "per iteration on a CPU; evaluations where a checkpoint is saved or training ends "
        "play on their own",
    )
    save_every: int = _f(200_000, "env steps per seed between checkpoints", low=1)
    keep_checkpoints: int = _f(3, "checkpoints kept (latest N)", low=1)
    save_buffer: bool = _f(True, "include the replay buffer in checkpoints (exact resume)")
    tensorboard: bool = _f(True, "write TensorBoard event files")
    progress: bool = _f(True, "show a progress bar")
    compile_cache: str = _f(
        "auto", "JAX persistent compilation cache: auto (user cache), none, or a directory"
    )
    devices: int = _f(0, "devices to shard the run axis over (0 = all local devices)", low=0)
    program_store: bool = _f(
        False,
        "store the training chunk as a serialized program in the compile cache folder, so a "
        "later process with the same program skips tracing and lowering it (single-device "
        "runs; mbvd_jax/program_store.py)",
    )


@dataclass(frozen=True)
class Config:
    """A whole training run."""

    algo: str = _f("mbvd", "algorithm (see `mbvd_jax.core.algos.ALGOS`)")
    env: EnvConfig = field(default_factory=EnvConfig, metadata={"help": "scenario"})
    model: ModelConfig = field(default_factory=ModelConfig, metadata={"help": "networks"})
    mbvd: MBVDConfig = field(default_factory=MBVDConfig, metadata={"help": "imagination"})
    train: TrainConfig = field(default_factory=TrainConfig, metadata={"help": "training"})
    run: RunConfig = field(default_factory=RunConfig, metadata={"help": "logging and saving"})
    sweep: dict = field(
        default_factory=dict, metadata={"help": "dotted sweepable field -> list of values"}
    )


# Runs of one config: its sweep points, each point's own config. Here, beside the
# schema, so the compiled core enumerates runs without the host side's YAML loading.


def replace_dotted(cfg, key: str, value):
    head, _, rest = key.partition(".")
    if not rest:
        return dataclasses.replace(cfg, **{head: value})
    return dataclasses.replace(cfg, **{head: replace_dotted(getattr(cfg, head), rest, value)})


def resolve_update_group(group: int, num_runs: int) -> int:
    """Runs whose gradient steps run side by side: ``group`` (0 = all ``num_runs``).

    ConfigError unless it divides the runs (sweep points x seeds)."""
    group = group or num_runs
    if num_runs % group:
        raise ConfigError(
            f"train.update_group={group} does not divide the {num_runs} runs (sweep points "
            f"x seeds); choose a divisor of {num_runs} (0 = all at once)"
        )
    return group


def sweep_points(cfg: Config) -> list[dict[str, Any]]:
    """Every combination of swept values, as ``{dotted key: value}`` (one entry if no sweep)."""
    keys = list(cfg.sweep)
    return [
        dict(zip(keys, combo, strict=True))
        for combo in itertools.product(*(cfg.sweep[k] for k in keys))
    ]


def run_count(cfg: Config) -> int:
    """Runs trained side by side: sweep points times seeds (the leading axis R)."""
    return len(sweep_points(cfg)) * cfg.train.seeds


def point_config(cfg: Config, point: dict[str, Any]) -> Config:
    """The config of one sweep point: its swept values set, no sweep left."""
    for key, value in point.items():
        cfg = replace_dotted(cfg, key, value)
    return dataclasses.replace(cfg, sweep={})
