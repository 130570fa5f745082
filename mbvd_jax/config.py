"""Run configuration: YAML loading, dotted overrides, sweeps, validation, comparison.

The fields themselves, typed and documented, are mbvd_jax/config_fields.py
(re-exported here, so ``config.Config`` and the rest are one import away).

Loading is strict: an unknown key, a wrong type or an out-of-range value raises
:class:`ConfigError` with a one-line message naming the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import typing
from pathlib import Path
from typing import Any

import yaml

from mbvd_jax.config_fields import (  # noqa: F401 (the schema, re-exported)
    AGENT_SCANS,
    COLLECT_MODES,
    HORIZON_ESTIMATES,
    HORIZON_MODES,
    INT_MAX,
    SEED_LIMIT,
    TARGET_SCANS,
    Config,
    ConfigError,
    EnvConfig,
    MBVDConfig,
    ModelConfig,
    RunConfig,
    TrainConfig,
    point_config,
    replace_dotted,
    resolve_update_group,
    run_count,
    sweep_points,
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


def from_dict(data: dict, flags: dict[str, str] | None = None) -> Config:
    """Build and validate a config from a nested mapping.

    ``flags``: ``{dotted field: command-line flag}`` of the fields a flag set; an
    error in one of them names the flag first (``--seeds (train.seeds): ...``).
    """
    try:
        cfg = _build(Config, data)
        validate(cfg)
    except ConfigError as err:
        message = str(err)
        for key, flag in (flags or {}).items():
            if message.startswith(f"{key}:"):
                raise ConfigError(f"{flag} ({key}){message[len(key) :]}") from None
        raise
    return cfg


def with_values(cfg: Config, values: dict[str, Any], flags: dict[str, str] | None = None) -> Config:
    """``cfg`` with ``{dotted field: value}`` set, coerced and validated as a loaded config
    is (the one way a command changes a saved config; ``flags`` as in :func:`from_dict`)."""
    data = to_dict(cfg)
    for key, value in values.items():
        data = set_dotted(data, key, value)
    return from_dict(data, flags)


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


def get_dotted(data: dict, key: str):
    """The value at dotted ``key`` of a nested dict, None where it is absent."""
    node = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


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
    from mbvd_jax.core.algos import ALGOS

    if cfg.algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {cfg.algo!r}; valid: {', '.join(sorted(ALGOS))}")
    if cfg.train.batch_size > cfg.train.buffer_size:
        raise ConfigError("train.batch_size must not exceed train.buffer_size")
    from mbvd_jax.core.rolling import ROOM_PER_ENV

    room = ROOM_PER_ENV * cfg.train.envs_per_seed
    if cfg.train.collect == "rolling" and room > cfg.train.buffer_size:
        raise ConfigError(
            f"train.collect=rolling stores up to {room} episodes an iteration "
            f"({ROOM_PER_ENV} x train.envs_per_seed); train.buffer_size={cfg.train.buffer_size} "
            "holds fewer: raise it or use train.collect=episodes"
        )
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
    swept_mbvd = sorted(k for k in cfg.sweep if k.startswith("mbvd."))
    if swept_mbvd and ALGOS[cfg.algo].aggregate is None:
        with_module = ", ".join(sorted(a for a, spec in ALGOS.items() if spec.aggregate))
        raise ConfigError(
            f"sweep {swept_mbvd[0]}: algo {cfg.algo} has no imagination module, so its runs "
            f"would differ only by label (algos with one: {with_module})"
        )
    if "mbvd.horizon" in cfg.sweep and cfg.mbvd.horizon_mode == "adaptive":
        raise ConfigError(
            "sweep mbvd.horizon: that is the fixed mode's horizon; adaptive rollouts imagine "
            "mbvd.max_horizon steps (sweep mbvd.horizon_target instead)"
        )
    if (
        cfg.mbvd.prior_residual
        and cfg.mbvd.horizon_mode == "adaptive"
        and cfg.mbvd.horizon_estimate == "ensemble"
    ):
        raise ConfigError(
            "mbvd.prior_residual: the ensemble's extra mean heads predict the latent itself; "
            "with a residual prior use mbvd.horizon_estimate=error"
        )
    resolve_update_group(cfg.train.update_group, run_count(cfg))
    for point in sweep_points(cfg):
        where = f" (at sweep point {point})" if point else ""
        _check_point(point_config(cfg, point), where)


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


# Config entries that may change between a checkpoint and its restore: the run
# length, the Python-side cadence of logging, evaluation and saving, and the
# update's speed knobs (how the gradient is computed, not its value; a run
# saved before they existed has none). Every other field shapes the carry or
# its meaning.
CONFIG_FREE_KEYS = (
    "train.total_steps",
    "train.remat",
    "train.scan_unroll",
    "train.target_scan",
    "train.agent_scan",
    "train.update_group",
    "train.length_buckets",
)
CONFIG_FREE_SECTIONS = ("run",)


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def compile_cache_dir(where: str) -> Path | None:
    """The folder ``run.compile_cache`` names: None for "none", the user cache's
    ``mbvd_jax/jax_cache`` for "auto" (``$XDG_CACHE_HOME``, else ``~/.cache``), else itself."""
    if where == "none":
        return None
    if where == "auto":
        base = os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache"))
        return Path(base) / "mbvd_jax" / "jax_cache"
    return Path(where)


def config_record(cfg: Config) -> dict:
    """The config as JSON data (what a checkpoint's ``config`` item holds)."""
    return json.loads(json.dumps(to_dict(cfg)))


def config_difference(saved: dict, cfg: Config, where: str = "the checkpoint") -> str | None:
    """The first field where ``saved`` (a config record, from ``where``) and ``cfg`` differ.

    None when they agree on every field outside CONFIG_FREE_KEYS / _SECTIONS. A field
    the saved record lacks (one added since it was saved) agrees where ``cfg`` holds
    its default: fields are added with the behaviour before them as their default.
    """
    there, here = _flatten(saved), _flatten(config_record(cfg))
    defaults = _flatten(config_record(Config()))
    for key in sorted(set(there) | set(here)):
        if key in CONFIG_FREE_KEYS or key.split(".")[0] in CONFIG_FREE_SECTIONS:
            continue
        if key not in there and key in defaults and here.get(key) == defaults[key]:
            continue
        if key not in there or key not in here or there[key] != here[key]:
            return (
                f"{key}: {there.get(key, '(absent)')!r} in {where}, "
                f"{here.get(key, '(absent)')!r} here"
            )
    return None
