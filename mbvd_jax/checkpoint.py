"""Orbax checkpoints of the whole training carry, for exact resume.

A checkpoint ``RUN_DIR/checkpoints/<env step>/`` holds four items:

- ``state``: every run's parameters, target parameters, optimizer state,
  normaliser statistics, keys, counters and hyperparameters;
- ``buffer``: the replay buffers (only with ``run.save_buffer``, the default;
  kept apart so evaluation can restore the parameters without reading it);
- ``extra``: JSON with what the Python loop needs to continue exactly (the
  evaluation key, the last test returns);
- ``config``: the resolved config as JSON, so a checkpoint restored under
  another configuration is refused with the field that differs.

Saves are asynchronous (Orbax copies the arrays off the device, then writes in
a background thread while training continues) and atomic (written to a
temporary directory that is renamed when complete), so a run killed at any
moment resumes from its latest complete checkpoint.

A step directory can still be damaged afterwards (a truncated or lost file);
:meth:`CheckpointManager.restore_readable` then falls back to the newest step
that restores, and a resume moves the unreadable newer ones aside (see
:meth:`CheckpointManager.set_aside`) rather than deleting them.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
import sys
import traceback
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from mbvd_jax import config as C


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or from another configuration."""


class UnreadableCheckpoint(CheckpointError):
    """A checkpoint whose items cannot be read: corrupt or incomplete on disk.

    Unlike a checkpoint of another configuration, an older step may still restore.
    """

    def __init__(self, step: int, directory: Path, reason: str):
        super().__init__(
            f"cannot restore checkpoint {step} in {directory} (corrupt or incomplete): {reason}"
        )
        self.step = step
        self.reason = reason


class Restored(NamedTuple):
    """What :meth:`CheckpointManager.restore_readable` found."""

    step: int
    state: Any
    extra: dict[str, Any]
    unreadable: tuple[tuple[int, str], ...]  # (step, reason) of each newer step skipped


def shorten(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _steps_text(steps) -> str:
    return ", ".join(str(s) for s in steps)


def _reasons_text(unreadable, limit: int = 160) -> str:
    """Why each step could not be read, in one line: the reason once where all share it,
    else ``step: reason`` for each (each shortened, so the line stays short)."""
    # A reason names its own step's files (".../400/state/..."): the same failure at
    # every step differs only there, and is said once.
    same = {re.sub(rf"(?<!\d){step}(?!\d)", "<step>", reason) for step, reason in unreadable}
    if len(same) == 1:
        return shorten(unreadable[0][1], limit)
    each = max(40, limit // len(unreadable))
    return "; ".join(f"{step}: {shorten(reason, each)}" for step, reason in unreadable)


def fallback_note(directory: Path, unreadable, used: int, moved=()) -> str:
    """The one line saying which newer checkpoints were skipped, why, and what was used.

    ``unreadable``: (step, reason) pairs, newest first; ``moved``: where a resume put them.
    """
    steps = [s for s, _ in unreadable]
    reasons = _reasons_text(unreadable)
    if len(steps) == 1:
        what = f"checkpoint {steps[0]} in {directory} cannot be read ({reasons})"
    else:
        what = f"checkpoints {_steps_text(steps)} in {directory} cannot be read ({reasons})"
    note = f"note: {what}; using {used}"
    if moved:
        names = ", ".join(Path(m).name for m in moved)
        note += f"; {'it is' if len(moved) == 1 else 'they are'} kept there as {names}"
    return note


def none_readable_message(directory: Path, unreadable) -> str:
    """The error when no checkpoint restores: every step named, with its reason."""
    if len(unreadable) == 1:
        step, reason = unreadable[0]
        return f"cannot restore checkpoint {step} in {directory} (corrupt or incomplete): {reason}"
    steps = _steps_text(s for s, _ in unreadable)
    return (
        f"none of the {len(unreadable)} checkpoints in {directory} can be read "
        f"(steps {steps}: corrupt or incomplete): {_reasons_text(unreadable)}"
    )


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key)


def _is_empty(x) -> bool:
    return hasattr(x, "shape") and math.prod(x.shape) == 0


def to_saveable(tree):
    """Typed PRNG keys become their raw uint32 data (what Orbax can write), and arrays
    of no elements (an MJX state's fields for what a model lacks, e.g. the hopper's
    actuator activations, in ``train.collect=rolling``'s envs) a one-element stand-in:
    Orbax refuses to write them, and :func:`from_saveable` gives them back empty."""

    def leaf(x):
        if _is_empty(x):
            if isinstance(x, jax.ShapeDtypeStruct):
                return jax.ShapeDtypeStruct((1,), x.dtype)
            return np.zeros((1,), x.dtype)
        if not _is_key(x):
            return x
        if isinstance(x, jax.ShapeDtypeStruct):
            return jax.eval_shape(jax.random.key_data, x)
        return jax.random.key_data(x)

    return jax.tree.map(leaf, tree)


def _key_impl(template):
    if isinstance(template, jax.Array):
        return jax.random.key_impl(template)
    # An abstract template (jax.eval_shape of init) carries only the key dtype;
    # the trainer makes its keys with the default implementation.
    default = jax.random.key(0)
    if template.dtype != default.dtype:
        raise CheckpointError(f"cannot restore keys of type {template.dtype}")
    return jax.random.key_impl(default)


def from_saveable(template, tree):
    def leaf(t, x):
        if _is_empty(t):
            empty = jnp.zeros(t.shape, t.dtype)
            sharding = getattr(t, "sharding", None)
            return empty if sharding is None else jax.device_put(empty, sharding)
        return jax.random.wrap_key_data(x, impl=_key_impl(t)) if _is_key(t) else x

    return jax.tree.map(leaf, template, tree)


def _fields(x) -> dict:
    """A dataclass's fields by name (not copied, unlike ``dataclasses.asdict``)."""
    return {f.name: getattr(x, f.name) for f in dataclasses.fields(x)}


def _hyper_filled(saved: dict, hp):
    """``hp``'s type with the ``saved`` values, and ``hp``'s where none was saved."""
    current = _fields(hp)
    return type(hp)(**{name: saved.get(name, value) for name, value in current.items()})


def key_to_json(key) -> list:
    return np.asarray(jax.random.key_data(key)).tolist()


def key_from_json(data, like) -> jax.Array:
    return jax.random.wrap_key_data(jnp.asarray(data, jnp.uint32), impl=jax.random.key_impl(like))


def _host_target(tree):
    """Host arrays of the template's shapes: Orbax then restores into numpy."""
    return jax.tree.map(lambda x: np.empty(x.shape, x.dtype), tree)


def _to_devices(template, tree):
    """Place restored host arrays where the template's leaves live (default device if abstract)."""
    return jax.tree.map(
        lambda t, x: jax.device_put(x, getattr(t, "sharding", None)), template, tree
    )


@jax.jit
def _finite_per_run(tree):
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    ok = [jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1) for x in leaves]
    return jnp.stack(ok).all(axis=0)


def nonfinite_runs(ts) -> np.ndarray:
    """Indices of the runs whose parameters or optimizer state hold a NaN or inf.

    A finite loss can still produce an infinite update; checking the state
    itself keeps such a state out of every checkpoint.
    """
    ok = np.asarray(_finite_per_run((ts.params, ts.target_params, ts.opt_state)))
    return np.flatnonzero(~ok)


def _is_late_read(unraisable) -> bool:
    """Whether an unraisable report is a read that found Orbax's event loop closed."""
    err = unraisable.exc_value
    if not (isinstance(err, RuntimeError) and str(err) == "Event loop is closed"):
        return False
    frames = traceback.extract_tb(unraisable.exc_traceback)
    return any(frame.name == "call_soon_threadsafe" for frame in frames)


# Step directories this process has started to restore; an unretrieved read error
# naming one of them is a leftover of a restore that failed (see _silence_late_reads).
_RESTORING: set[str] = set()
UNRETRIEVED = ("Future exception was never retrieved", "Task exception was never retrieved")


def _is_unretrieved_read(record: logging.LogRecord) -> bool:
    """Whether an asyncio log record is a failed read of a restore here that nobody awaited."""
    # asyncio's words for a failed future, and for a failed task, that nobody awaited.
    if not record.getMessage().startswith(UNRETRIEVED):
        return False
    err = record.exc_info[1] if record.exc_info else None
    text = str(err) if err is not None else record.getMessage()
    return any(where in text for where in tuple(_RESTORING))


def _silence_late_reads(step_dir: Path | None = None) -> None:
    """Drop the reports of reads that finish after a failed restore gave up on them.

    When one array of a checkpoint cannot be read, Orbax stops waiting and closes
    its event loop while the other reads are still in flight. Each of them then
    either fails to hand its result to the closed loop, reporting "Event loop is
    closed" as an unraisable exception, or, when the loop is still open, leaves a
    failed future or task nobody awaits, which asyncio logs ("Future exception was
    never retrieved", "Task exception ...") whenever it is collected: dozens of
    tracebacks after the one-line error, or, when an older checkpoint is used
    instead, in the middle of the run.
    Only those reports are dropped: unraisables of that kind, and logged read errors
    that name a step directory restored here (``step_dir``). The filters go in
    before a restore starts, since the first late read can land while the failure
    is still unwinding.
    """
    if step_dir is not None:
        _RESTORING.add(f"{step_dir}{os.sep}")
    previous = sys.unraisablehook
    if not getattr(previous, "_drops_late_reads", False):

        def hook(unraisable):
            if not _is_late_read(unraisable):
                previous(unraisable)

        hook._drops_late_reads = True
        sys.unraisablehook = hook
    log = logging.getLogger("asyncio")
    if not any(getattr(f, "_drops_late_reads", False) for f in log.filters):

        def keep(record):
            return not _is_unretrieved_read(record)

        keep._drops_late_reads = True
        log.addFilter(keep)


def _drop_save_wait_warning(record: logging.LogRecord) -> bool:
    """False for Orbax's warning that a save waited for the one before it.

    Saves are asynchronous and the host loop waits for the previous one only
    when it saves again; that wait is part of the run's measured throughput
    (``sps``), and the warning, whose length depends on the machine's load, would
    otherwise be the one stray line in a command's stderr.
    """
    return not str(record.msg).startswith("Waiting for previous save to complete")


_drop_save_wait_warning._mbvd = True
if not any(getattr(f, "_mbvd", False) for f in logging.getLogger("absl").filters):
    logging.getLogger("absl").addFilter(_drop_save_wait_warning)


class CheckpointManager:
    """Checkpoints in ``RUN_DIR/checkpoints/<env step>``, keeping the latest N."""

    def __init__(self, run_dir: Path, cfg: C.Config, read_only: bool = False):
        self.directory = Path(run_dir).resolve() / "checkpoints"
        self.cfg = cfg
        self.save_buffer = cfg.run.save_buffer
        if read_only and not self.directory.is_dir():
            raise CheckpointError(f"no checkpoints in {run_dir}")
        self.read_only = read_only
        # Orbax's own read_only option logs warnings on every open, which would break
        # the CLIs' one-line errors; a reader simply never saves (see `save`) and keeps
        # every checkpoint it finds.
        options = ocp.CheckpointManagerOptions(
            max_to_keep=None if read_only else cfg.run.keep_checkpoints,
            create=not read_only,
            enable_async_checkpointing=not read_only,
        )
        self._mngr = ocp.CheckpointManager(self.directory, options=options)

    def all_steps(self) -> list[int]:
        return sorted(self._mngr.all_steps())

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def save(self, step: int, ts, extra: dict[str, Any]) -> None:
        """Start an asynchronous save of ``ts`` at env step ``step``.

        ``extra`` must be JSON data (arrays are written as nested lists).
        """
        if self.read_only:
            raise CheckpointError(f"{self.directory} was opened read-only")
        record = {
            k: (np.asarray(v).tolist() if isinstance(v, np.ndarray | jax.Array) else v)
            for k, v in extra.items()
        }
        items = {
            "state": ocp.args.StandardSave(to_saveable(ts.replace(buffer=None))),
            "extra": ocp.args.JsonSave(record),
            "config": ocp.args.JsonSave(C.config_record(self.cfg)),
        }
        if self.save_buffer:
            items["buffer"] = ocp.args.StandardSave(ts.buffer)
        self._mngr.save(step, args=ocp.args.Composite(**items))

    def _restore_items(self, step: int, **items):
        _silence_late_reads(self.directory / str(step))
        try:
            return self._mngr.restore(step, args=ocp.args.Composite(**items))
        except Exception as err:  # Orbax raises many types for unreadable or mismatched data
            text = str(err).strip()
            msg = text.splitlines()[0] if text else type(err).__name__
            # Paths relative to the checkpoints folder, which the message names once.
            msg = msg.replace(f"{self.directory}{os.sep}", "")
            raise UnreadableCheckpoint(step, self.directory, msg[:200]) from None

    def check_step(self, step: int | None) -> int:
        """``step`` (latest if None) if it exists and was saved by this configuration."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {self.directory}")
        if step not in self._mngr.all_steps():
            steps = ", ".join(map(str, self.all_steps())) or "none"
            raise CheckpointError(f"no checkpoint at step {step}; saved steps: {steps}")
        saved = self._restore_items(step, config=ocp.args.JsonRestore())["config"]
        if not isinstance(saved, dict):
            raise UnreadableCheckpoint(step, self.directory, "no config record")
        diff = C.config_difference(saved, self.cfg)
        if diff is not None:
            raise CheckpointError(f"checkpoint {step} was saved by another configuration ({diff})")
        return step

    def restore(self, template, step: int | None = None, with_buffer: bool = True):
        """Restore into the structure (and shardings) of ``template`` (concrete or abstract).

        The replay buffer is read when ``with_buffer`` and the checkpoint holds
        one; otherwise the result keeps ``template.buffer``.

        Returns (step, state, extra). Raises CheckpointError with a one-line reason.
        """
        step = self.check_step(step)
        core = to_saveable(template.replace(buffer=None))
        # Empty where the metadata does not say: the restore then reports what is wrong.
        saved = self._saved_fields(step) or {}
        saved_hp = saved.get("hp")
        older_hp = saved_hp is not None and saved_hp != set(_fields(core.hp))
        target = core
        if older_hp:
            target = core.replace(hp=self._hyper_target(step, template.hp, saved_hp))
        # A checkpoint from before a state field that defaults to None (``rolling``,
        # train.collect=rolling's envs) lacks it: restore the fields it has.
        absent = [
            name
            for name, value in _fields(core).items()
            if saved and value is None and name not in saved
        ]
        if absent:
            target = {k: v for k, v in _fields(target).items() if k not in absent}
        # Restored to host memory and placed on devices here: Orbax building the
        # device arrays itself (from its worker threads) intermittently left the
        # next computation on them waiting forever on the CPU backend.
        items = {
            "state": ocp.args.StandardRestore(_host_target(target)),
            "extra": ocp.args.JsonRestore(),
        }
        has_buffer = (self.directory / str(step) / "buffer").is_dir()
        if with_buffer and has_buffer and template.buffer is not None:
            items["buffer"] = ocp.args.StandardRestore(_host_target(template.buffer))
        out = self._restore_items(step, **items)
        restored = out["state"]
        if absent:
            restored = type(core)(**restored, **dict.fromkeys(absent))
        if older_hp:
            restored = restored.replace(hp=_hyper_filled(restored.hp, template.hp))
        state = from_saveable(template.replace(buffer=None), _to_devices(core, restored))
        if "buffer" in items:
            state = state.replace(buffer=_to_devices(template.buffer, out["buffer"]))
        else:
            state = state.replace(buffer=template.buffer)
        extra = dict(out["extra"] or {})
        if extra.get("test_returns") is not None:
            extra["test_returns"] = np.asarray(extra["test_returns"])
        return step, state, extra

    def _saved_fields(self, step: int) -> dict[str, set[str] | None] | None:
        """The state fields checkpoint ``step`` holds, each with the names of its own
        fields where it is a mapping (the hyperparameters'); None: its metadata does not
        say."""
        try:
            # The handler's own reading of the item's metadata: the manager's needs its
            # handlers registered, which only a first restore does.
            metadata = ocp.StandardCheckpointHandler().metadata(
                self.directory / str(step) / "state"
            )
            return {
                name: set(value.keys()) if hasattr(value, "keys") else None
                for name, value in metadata.items()
            }
        except Exception:  # Orbax raises many types for unreadable metadata
            return None

    def _hyper_target(self, step: int, hp, saved: set[str]) -> dict:
        """The restore target of a checkpoint whose hyperparameters are not this
        version's: the saved ones as they are. Those it lacks (fields added since) are
        functions of the configuration, which :meth:`check_step` found the same, so
        ``hp`` (the template's, concrete) supplies them; saved ones this version no
        longer has are read and dropped."""
        current = _fields(hp)
        missing = sorted(set(current) - saved)
        if any(not isinstance(current[name], jax.Array) for name in missing):
            raise CheckpointError(
                f"checkpoint {step} predates the hyperparameters {', '.join(missing)}; "
                "restore it into a template with concrete ones (Trainer.hypers)"
            )
        like = next(iter(current.values()))
        return {name: current.get(name, like) for name in saved}

    def restore_readable(self, template, with_buffer: bool = True) -> Restored:
        """The newest checkpoint that restores (as :meth:`restore` with no step).

        Unreadable newer steps are skipped and listed in ``unreadable``; nothing on
        disk changes. A checkpoint of another configuration stops the search (an
        older one of the same run would be refused alike). Raises CheckpointError
        when there is no checkpoint or none restores.
        """
        steps = sorted(self.all_steps(), reverse=True)
        if not steps:
            raise CheckpointError(f"no complete checkpoint in {self.directory}")
        unreadable = []
        for step in steps:
            try:
                _, state, extra = self.restore(template, step, with_buffer)
            except UnreadableCheckpoint as err:
                unreadable.append((step, err.reason))
                continue
            return Restored(step, state, extra, tuple(unreadable))
        raise CheckpointError(none_readable_message(self.directory, unreadable))

    def set_aside(self, steps, prefix: str) -> list[Path]:
        """Move step directories to ``<prefix>-<step>`` beside them; returns the new paths.

        Left in place, steps newer than the one a run resumed from would break its
        saves: Orbax skips, with only a log warning, every save at or below its
        latest step, and its keep-N policy deletes the oldest steps first (the good
        one resumed from, not the unreadable newer ones). Renamed, they leave
        Orbax's view, and nothing is deleted.
        """
        if self.read_only:
            raise CheckpointError(f"{self.directory} was opened read-only")
        self.wait()
        moved = []
        for step in steps:
            target = self.directory / f"{prefix}-{step}"
            n = 1
            while target.exists():  # set aside before, by an earlier resume
                n += 1
                target = self.directory / f"{prefix}-{step}-{n}"
            try:
                os.rename(self.directory / str(step), target)
            except OSError as err:
                self._mngr.reload()
                done = f"; moved so far: {', '.join(p.name for p in moved)}" if moved else ""
                raise CheckpointError(
                    f"cannot move checkpoint {step} in {self.directory} aside to "
                    f"{target.name}: {err.strerror}{done}"
                ) from None
            moved.append(target)
        self._mngr.reload()
        return moved

    def wait(self) -> None:
        self._mngr.wait_until_finished()

    def close(self) -> None:
        self._mngr.close()

    def __enter__(self) -> CheckpointManager:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
