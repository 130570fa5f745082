"""Typed run configuration: frozen dataclasses, YAML loading, dotted overrides.

A config is a tree of frozen dataclasses. Every field carries its help text in
``metadata["help"]``; fields that may take a list of values in one program
(a sweep along the vmapped run axis) carry ``metadata["sweep"] = True``. Those
are exactly the numeric hyperparameters that change no array shape.

Loading is strict: an unknown key, a wrong type or an out-of-range value raises
:class:`ConfigError` with a one-line message naming the field.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

# How the learner's scan unrolls the target agent beside the online one (learner.agent_forward;
# "auto" picks one per backend, learner.resolve_target_scan).
TARGET_SCANS = ("auto", "stacked", "paired")
# Rollout horizon: one k for every state, or one per state from the world model's uncertainty
# (mbvd_jax/horizon.py), estimated by a learned error predictor or an ensemble of prior heads.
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
        "physics profile: default (the scenario's), faithful, fast, fast_scan (fast with "
        "the solver loop as a scan), fast_rk4loop (fast with RK4's stages in a loop) or "
        "warp (MJX's Warp backend, needs warp-lang); envs.PROFILES lists them",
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

    horizon: int = _f(3, "imagined rollout horizon k (fixed mode)", low=1)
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
    td_through_prior: bool = _f(
        True,
        "TD loss trains the prior through the rollout (paper); false keeps it a pure world model",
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
    batch_size: int = _f(32, "episodes per gradient step", low=1)
    remat: bool = _f(
        False,
        "recompute the agent scan's activations in the backward pass instead of "
        "storing them: same gradients, less update memory (for many seeds on one card)",
    )
    scan_unroll: int = _f(
        1,
        "time steps per loop trip of the learner's agent scan (lax.scan unroll): "
        "same results, fewer sequential trips per update",
        low=1,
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
    save_every: int = _f(200_000, "env steps per seed between checkpoints", low=1)
    keep_checkpoints: int = _f(3, "checkpoints kept (latest N)", low=1)
    save_buffer: bool = _f(True, "include the replay buffer in checkpoints (exact resume)")
    tensorboard: bool = _f(True, "write TensorBoard event files")
    progress: bool = _f(True, "show a progress bar")
    compile_cache: str = _f(
        "auto", "JAX persistent compilation cache: auto (user cache), none, or a directory"
    )
    devices: int = _f(0, "devices to shard the run axis over (0 = all local devices)", low=0)


@dataclass(frozen=True)
class Config:
    """A whole training run."""

    algo: str = _f("mbvd", "algorithm (see `mbvd_jax.algos.ALGOS`)")
    env: EnvConfig = field(default_factory=EnvConfig, metadata={"help": "scenario"})
    model: ModelConfig = field(default_factory=ModelConfig, metadata={"help": "networks"})
    mbvd: MBVDConfig = field(default_factory=MBVDConfig, metadata={"help": "imagination"})
    train: TrainConfig = field(default_factory=TrainConfig, metadata={"help": "training"})
    run: RunConfig = field(default_factory=RunConfig, metadata={"help": "logging and saving"})
    sweep: dict = field(
        default_factory=dict, metadata={"help": "dotted sweepable field -> list of values"}
    )


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_section(tp) -> bool:
    return dataclasses.is_dataclass(tp)


def _coerce(path: str, tp, value, meta: dict):
    """Check ``value`` against the field type and bounds; return the typed value."""
    if tp in (int, float) and isinstance(value, str):
        # YAML 1.1 reads 1e-4 (no dot) as a string; accept any numeric spelling.
        try:
            value = float(value)
        except ValueError:
            pass
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(f"{path}: expected an integer, got {value!r}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
    low = meta.get("low")
    if low is not None and tp in (int, float):
        if value < low or (meta.get("low_open") and value == low):
            rel = ">" if meta.get("low_open") else ">="
            raise ConfigError(f"{path}: must be {rel} {low}, got {value!r}")
    high = meta.get("high")
    if high is None and tp is int:
        high = INT_MAX
    if high is not None and tp in (int, float) and value > high:
        raise ConfigError(f"{path}: must be <= {high}, got {value!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{path}: {value!r} is not one of {', '.join(map(str, choices))}")
    return value


def _build(cls, data: dict, prefix: str = ""):
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a mapping, got {data!r}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = prefix.rstrip(".") or "config"
        raise ConfigError(
            f"unknown key {prefix}{unknown[0]} in {where}; valid keys: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        if _is_section(tp):
            kwargs[name] = _build(tp, value or {}, f"{prefix}{name}.")
        elif name == "sweep" and cls is Config:
            kwargs[name] = _parse_sweep_mapping(value)
        else:
            kwargs[name] = _coerce(prefix + name, tp, value, fields[name].metadata)
    return cls(**kwargs)


def to_dict(cfg) -> dict:
    """Plain nested dict of a config (what ``config.yaml`` holds)."""
    return dataclasses.asdict(cfg)


def from_dict(data: dict) -> Config:
    """Build and validate a config from a nested mapping."""
    cfg = _build(Config, data)
    validate(cfg)
    return cfg


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping, with one-line errors for missing files and bad syntax."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not a UTF-8 text file") from None
    except OSError as err:
        raise ConfigError(f"cannot read {path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"malformed YAML in {path}{where}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def merge(base: dict, extra: dict) -> dict:
    """Deep-merge ``extra`` into a copy of ``base``."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key != "sweep":
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def _field_at(dotted: str):
    """(type, metadata) of a dotted leaf field, or a ConfigError naming it."""
    cls = Config
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if part not in fields or part == "sweep":
            where = ".".join(parts[:i]) or "config"
            valid = ", ".join(sorted(k for k in fields if k != "sweep"))
            raise ConfigError(f"unknown key {dotted} (in {where}; valid keys: {valid})")
        tp = _hints(cls)[part]
        if i == len(parts) - 1:
            if _is_section(tp):
                raise ConfigError(f"{dotted} is a section; set one of its keys")
            return tp, fields[part].metadata
        if not _is_section(tp):
            raise ConfigError(f"unknown key {dotted} ({'.'.join(parts[: i + 1])} has no keys)")
        cls = tp
    raise ConfigError(f"empty key in {dotted!r}")


def parse_assignment(text: str) -> tuple[str, Any]:
    """``section.key=value`` with the value read as YAML (so 1e-4, true, [1, 2] work)."""
    if "=" not in text:
        raise ConfigError(f"expected section.key=value, got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    _field_at(key)
    try:
        value = yaml.safe_load(raw) if raw.strip() else raw
    except yaml.YAMLError:
        value = raw
    return key, value


def set_dotted(data: dict, key: str, value) -> dict:
    """Copy of ``data`` with the dotted ``key`` set."""
    parts = key.split(".")
    out = dict(data)
    node = out
    for i, part in enumerate(parts[:-1]):
        inner = node.get(part) or {}
        if not isinstance(inner, dict):
            where = ".".join(parts[: i + 1])
            raise ConfigError(f"{where}: expected a mapping of fields, got {inner!r}")
        node[part] = dict(inner)
        node = node[part]
    node[parts[-1]] = value
    return out


def _parse_sweep_mapping(value) -> dict:
    if not isinstance(value, dict):
        raise ConfigError(f"sweep: expected a mapping of dotted keys to lists, got {value!r}")
    out = {}
    for key, values in value.items():
        tp, meta = _field_at(key)
        if not meta.get("sweep"):
            sweepable = ", ".join(sweepable_fields())
            raise ConfigError(
                f"{key} cannot be swept in one program (it changes shapes or "
                f"structure); sweepable: {sweepable}"
            )
        if not isinstance(values, list | tuple) or not values:
            raise ConfigError(f"sweep {key}: expected a non-empty list of values")
        out[key] = [_coerce(key, tp, v, meta) for v in values]
    return out


def parse_sweep(text: str) -> tuple[str, list]:
    """``section.key=v1,v2,...`` -> (key, values)."""
    if "=" not in text:
        raise ConfigError(f"expected section.key=v1,v2,..., got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    values = []
    for item in raw.split(","):
        try:
            values.append(yaml.safe_load(item))
        except yaml.YAMLError:
            raise ConfigError(f"sweep {key}: cannot read value {item!r}") from None
    return key, values


def sweepable_fields() -> list[str]:
    out = []
    for sec in dataclasses.fields(Config):
        tp = _hints(Config)[sec.name]
        if _is_section(tp):
            out += [f"{sec.name}.{f.name}" for f in dataclasses.fields(tp) if f.metadata["sweep"]]
    return out


def replace_dotted(cfg, key: str, value):
    head, _, rest = key.partition(".")
    if not rest:
        return dataclasses.replace(cfg, **{head: value})
    return dataclasses.replace(cfg, **{head: replace_dotted(getattr(cfg, head), rest, value)})


def _check_point(cfg: Config, where: str) -> None:
    if cfg.train.eps_finish > cfg.train.eps_start:
        raise ConfigError(f"train.eps_finish must not exceed train.eps_start{where}")
    if cfg.train.eps_start > 1.0:
        raise ConfigError(f"train.eps_start must be <= 1{where}")
    if cfg.mbvd.kl_alpha > 1.0:
        raise ConfigError(f"mbvd.kl_alpha must be in [0, 1]{where}")
    adaptive = cfg.mbvd.horizon_mode == "adaptive"
    if adaptive and cfg.mbvd.horizon_target > cfg.mbvd.max_horizon:
        raise ConfigError(
            f"mbvd.horizon_target must not exceed mbvd.max_horizon ({cfg.mbvd.max_horizon}), "
            f"got {cfg.mbvd.horizon_target}{where}"
        )


def validate(cfg: Config) -> None:
    """Cross-field checks that single fields cannot make, at every sweep point."""
    from mbvd_jax.algos import ALGOS

    if cfg.algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {cfg.algo!r}; valid: {', '.join(sorted(ALGOS))}")
    if cfg.train.batch_size > cfg.train.buffer_size:
        raise ConfigError("train.batch_size must not exceed train.buffer_size")
    if cfg.train.seed + cfg.train.seeds > SEED_LIMIT:
        raise ConfigError(
            f"train.seed + train.seeds must not exceed {SEED_LIMIT} (32-bit PRNG seeds), "
            f"got {cfg.train.seed} + {cfg.train.seeds}"
        )
    if cfg.mbvd.horizon_mode == "adaptive" and ALGOS[cfg.algo].aggregate != "imagine":
        raise ConfigError(
            f"mbvd.horizon_mode=adaptive cuts imagined rollouts; algo {cfg.algo} imagines none "
            "(use algo mbvd)"
        )
    resolve_update_group(cfg.train.update_group, run_count(cfg))
    for point in sweep_points(cfg):
        where = f" (at sweep point {point})" if point else ""
        _check_point(point_config(cfg, point), where)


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


def describe(cls=Config, prefix: str = "") -> list[str]:
    """Lines ``key (type, default): help`` for every field, for ``--help`` and docs."""
    lines = []
    default = cls()
    for f in dataclasses.fields(cls):
        tp = _hints(cls)[f.name]
        if _is_section(tp):
            lines += describe(tp, f"{prefix}{f.name}.")
        elif f.name != "sweep":
            tname = tp.__name__ if isinstance(tp, type) else str(tp)
            extra = " [sweepable]" if f.metadata.get("sweep") else ""
            choices = f.metadata.get("choices")
            if choices:
                extra += f" {{{'|'.join(choices)}}}"
            lines.append(
                f"{prefix}{f.name} ({tname}, default {getattr(default, f.name)!r})"
                f"{extra}: {f.metadata['help']}"
            )
    return lines


def default_yaml() -> str:
    """The documented default config as YAML (``configs/default.yaml``)."""
    lines = [
        "# mbvd_jax: every config field with its default (paper hyperparameters).",
        "# Override with --config FILE.yaml, --set section.key=value or --sweep.",
        "",
    ]
    default = Config()
    for f in dataclasses.fields(Config):
        if f.name == "sweep":
            continue
        tp = _hints(Config)[f.name]
        if not _is_section(tp):
            lines += [f"# {f.metadata['help']}", f"{f.name}: {getattr(default, f.name)}", ""]
            continue
        lines.append(f"{f.name}:  # {f.metadata['help']}")
        section = getattr(default, f.name)
        for g in dataclasses.fields(tp):
            meta = g.metadata
            notes = []
            if meta.get("choices"):
                notes.append("one of " + ", ".join(meta["choices"]))
            if meta.get("sweep"):
                notes.append("sweepable")
            note = f" ({'; '.join(notes)})" if notes else ""
            lines.append(f"  # {meta['help']}{note}")
            lines.append(f"  {g.name}: {yaml.safe_dump(getattr(section, g.name)).splitlines()[0]}")
        lines.append("")
    lines += [
        "# dotted sweepable field -> list of values, trained in one program, e.g.",
        "#   sweep: {train.lr: [1.0e-4, 5.0e-4]}",
        "sweep: {}",
        "",
    ]
    return "\n".join(lines)
