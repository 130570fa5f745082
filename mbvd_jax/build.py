"""The host side's one path from a config, or a run directory, to a running program.

Every command goes through here: ``train`` builds the env and the trainer of a
fresh config; ``evaluate`` and ``latents`` (and video) read a run directory's
saved config, build the same and restore its checkpoint. :func:`make_env` is
the one place a config becomes an env, so tests replace it here to run the
commands on a toy env.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mbvd_jax import config as C
from mbvd_jax.cli import UsageError, check_run_dir


def make_env(cfg: C.Config):
    """The config's env, or a one-line UsageError naming what is wrong with it.

    Only the overrides the scenario takes are passed (SMAX's: the episode limit);
    a field of ``env`` that it does not take and that is not at its default is an
    error, not ignored.
    """
    import envs

    try:
        accepted = envs.scenario_overrides(cfg.env.name)
    except ValueError as err:
        raise UsageError(str(err).splitlines()[0]) from None
    given, defaults = cfg.env.overrides(), C.EnvConfig().overrides()
    for key, value in given.items():
        if key not in accepted and value != defaults.get(key):
            raise UsageError(
                f"env.{key} does not apply to {cfg.env.name}; its env fields: "
                + ", ".join(f"env.{k}" for k in accepted)
            )
    try:
        env = envs.make(cfg.env.name, **{k: v for k, v in given.items() if k in accepted})
    except ValueError as err:
        message = str(err).splitlines()[0]
        # The env suite names its own options; the user set them as config fields.
        field = next((k for k in accepted if message.startswith(f"{k} ")), None)
        if field is not None:  # "physics must be ..." -> "env.physics: must be ..."
            message = f"env.{field}: {message[len(field) + 1 :]}"
        raise UsageError(message) from None
    return env


def build(cfg: C.Config, env=None):
    """``(env, trainer)`` of a config; ``env`` given, the trainer is built on it.

    A config the trainer cannot run on the env (``check_supported``'s) is a one-line
    UsageError. Nothing is compiled yet: the program compiles at its first call.
    """
    from mbvd_jax.core.program import UnsupportedConfig, make_train

    env = env if env is not None else make_env(cfg)
    try:
        trainer = make_train(cfg, env)
    except UnsupportedConfig as err:
        raise UsageError(str(err)) from None
    return env, stored(cfg, trainer)


def stored(cfg: C.Config, trainer):
    """``trainer`` with its chunks from stored programs where ``run.program_store`` asks
    for them and the run is on one device; else ``trainer`` itself."""
    from mbvd_jax import program_store

    folder = program_store.store_folder(cfg.run.compile_cache)
    if not cfg.run.program_store or folder is None:
        return trainer
    import jax

    if (cfg.run.devices or jax.local_device_count()) != 1:
        return trainer
    return program_store.with_stored_programs(trainer, C.config_record(cfg), folder)


def run_labels(runs) -> list[str]:
    """One label per run, its sweep values and seed: ``train.lr=0.001/seed0``."""
    labels = []
    for r in runs:
        parts = [f"{k}={v}" for k, v in r.point.items()]
        labels.append("/".join([*parts, f"seed{r.seed}"]))
    return labels


def load_run_config(run_dir: Path) -> C.Config:
    """The saved config of a run directory (UsageError unless it holds a run)."""
    check_run_dir(run_dir)
    return C.from_dict(C.load_yaml(run_dir / "config.yaml"))


def restore(run_dir: Path, cfg: C.Config, trainer, step: int | None):
    """``(step, ts)``: the checkpointed carry of every run, without the replay buffers.

    ``step`` None: the newest checkpoint that restores, with a one-line note
    naming the ones skipped; a step named is that one or a UsageError.
    """
    import jax

    from mbvd_jax import checkpoint as ckpt

    # An abstract template: init() would allocate every run's replay buffer for nothing.
    # Its hyperparameters concrete: a checkpoint of an earlier version may lack some.
    template = jax.eval_shape(trainer.init).replace(buffer=None, hp=trainer.hypers)
    try:
        with ckpt.CheckpointManager(run_dir, cfg, read_only=True) as manager:
            if step is not None:  # named by the user: that one or an error, no fallback
                step, ts, _ = manager.restore(template, step=step, with_buffer=False)
                return step, ts
            got = manager.restore_readable(template, with_buffer=False)
    except ckpt.CheckpointError as err:
        raise UsageError(str(err)) from None
    if got.unreadable:  # left as they are: evaluation changes nothing in the run
        print(ckpt.fallback_note(manager.directory, got.unreadable, got.step), file=sys.stderr)
    return got.step, got.state
