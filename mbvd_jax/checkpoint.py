"""Orbax checkpoints of the whole training carry, for exact resume.

A checkpoint holds every run's parameters, target parameters, optimizer state,
replay buffer (unless ``run.save_buffer`` is off), normaliser statistics, keys
and counters, plus a small JSON record (the last test returns). Saves are
asynchronous (training continues while the files are written) and atomic
(Orbax writes to a temporary directory and renames it when complete), so a run
killed at any moment resumes from its latest complete checkpoint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from mbvd_jax.config import Config


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or from another configuration."""


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_saveable(tree):
    """Typed PRNG keys become their raw uint32 data (what Orbax can write)."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def from_saveable(template, tree):
    return jax.tree.map(
        lambda t, x: jax.random.wrap_key_data(x, impl=jax.random.key_impl(t)) if _is_key(t)
        else x, template, tree)


def _abstract(tree):
    def leaf(x):
        sharding = getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

    return jax.tree.map(leaf, tree)


class CheckpointManager:
    """Checkpoints in ``RUN_DIR/checkpoints/<env step>``, keeping the latest N."""

    def __init__(self, run_dir: Path, cfg: Config, read_only: bool = False):
        self.directory = Path(run_dir).resolve() / "checkpoints"
        self.save_buffer = cfg.run.save_buffer
        options = ocp.CheckpointManagerOptions(
            max_to_keep=cfg.run.keep_checkpoints, create=not read_only,
            enable_async_checkpointing=True, read_only=read_only,
        )
        if read_only and not self.directory.is_dir():
            raise CheckpointError(f"no checkpoints in {run_dir}")
        self._mngr = ocp.CheckpointManager(self.directory, options=options)

    def _strip(self, ts):
        return ts if self.save_buffer else ts.replace(buffer=None)

    def all_steps(self) -> list[int]:
        return sorted(self._mngr.all_steps())

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def save(self, step: int, ts, extra: dict[str, Any]) -> None:
        """Start an asynchronous save of ``ts`` at env step ``step``."""
        record = {k: (np.asarray(v).tolist() if v is not None else None)
                  for k, v in extra.items()}
        self._mngr.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(to_saveable(self._strip(ts))),
            extra=ocp.args.JsonSave(record),
        ))

    def restore(self, template, step: int | None = None):
        """Restore into the structure (and shardings) of ``template``.

        Returns (state, extra). Raises CheckpointError with a one-line reason.
        """
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {self.directory}")
        if step not in self._mngr.all_steps():
            steps = ", ".join(map(str, self.all_steps())) or "none"
            raise CheckpointError(f"no checkpoint at step {step}; saved steps: {steps}")
        target = to_saveable(self._strip(template))
        try:
            out = self._mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(_abstract(target)),
                extra=ocp.args.JsonRestore(),
            ))
        except Exception as err:  # Orbax raises many types for unreadable or mismatched data
            msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise CheckpointError(f"cannot restore checkpoint {step} (corrupt, or saved by "
                                  f"another configuration): {msg[:200]}") from None
        state = from_saveable(self._strip(template), out["state"])
        if not self.save_buffer:
            state = state.replace(buffer=template.buffer)
        extra = dict(out["extra"] or {})
        if extra.get("test_returns") is not None:
            extra["test_returns"] = np.asarray(extra["test_returns"])
        return state, extra

    def wait(self) -> None:
        self._mngr.wait_until_finished()

    def close(self) -> None:
        self._mngr.close()
