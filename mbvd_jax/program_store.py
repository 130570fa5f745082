"""Stored training programs: a later process runs the chunk without tracing it.

JAX's persistent compilation cache (``run.compile_cache``) keeps XLA's
executables, but a process must trace and lower the chunk before the cache can
serve it: about 9 of a cached first chunk's 11 s on the 2-core CPU
(docs/benchmarks.md). With ``run.program_store`` the chunk and the fused
chunk-with-evaluation are serialized with ``jax.export`` the first time they
run, into the compile cache folder's ``programs/``, and a later process with the same
program deserializes them instead: tracing and lowering are skipped, and the
compilation cache serves the rest.

A stored program is found by a key over everything that shapes it: the
resolved config (less the host loop's fields: ``train.total_steps`` and the
``run`` fields other than :data:`RUN_FIELDS`), the shapes and dtypes of the
arguments and their tree, every file of ``mbvd_jax``, ``envs`` (the MuJoCo
models too) and MuJoCo MJX, the versions of the libraries that lower it, the
JAX settings that change what a program computes, and the device kind. An env
from outside those packages (``build(cfg, env=...)``) is keyed by its config
name only: keep the store off for one under development. Any change to those gives a
new key and a fresh export; a stored file that cannot be read is exported
again. Single-device runs only: a sharded run (``run.devices`` > 1) keeps the
traced path.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import importlib.util
import json
import os
import pickle
import sys
from pathlib import Path
from typing import Any

import jax

# Bumped when the stored file's layout changes.
STORE_FORMAT = 1
SOURCE_PACKAGES = ("mbvd_jax", "envs", "mujoco.mjx")
VERSIONED = ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx", "numpy")


# The run fields that shape the compiled chunk (its iterations, its evaluation's
# episodes, the devices); the rest of ``run`` and ``train.total_steps`` are the host
# loop's, so a resumed run with more steps finds its stored program.
RUN_FIELDS = ("log_every", "eval_episodes", "devices")
# JAX settings that change what a traced program computes.
JAX_FLAGS = (
    "jax_enable_x64",
    "jax_threefry_partitionable",
    "jax_default_matmul_precision",
    "jax_default_prng_impl",
)


@functools.cache
def source_digest() -> str:
    """sha256 over every file of :data:`SOURCE_PACKAGES` (sources and the MuJoCo models
    the envs load) and the versions of :data:`VERSIONED`: what a program was traced from."""
    h = hashlib.sha256()
    for name in SOURCE_PACKAGES:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.submodule_search_locations:
            h.update(f"{name}: absent\n".encode())
            continue
        root = Path(next(iter(spec.submodule_search_locations)))
        for path in sorted(root.rglob("*")):
            if path.is_file() and "__pycache__" not in path.parts:
                h.update(f"{name}/{path.relative_to(root).as_posix()}\n".encode())
                h.update(path.read_bytes())
    for dist in VERSIONED:
        try:
            version = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            version = "absent"
        h.update(f"{dist}=={version}\n".encode())
    return h.hexdigest()


def program_config(config: dict) -> dict:
    """The part of a config record that shapes the chunk (see :data:`RUN_FIELDS`)."""
    out = {k: v for k, v in config.items() if k != "run"}
    out["train"] = {k: v for k, v in config.get("train", {}).items() if k != "total_steps"}
    out["run"] = {k: v for k, v in config.get("run", {}).items() if k in RUN_FIELDS}
    return out


def signature(args: tuple) -> tuple[str, list]:
    """``(tree, avals)`` of call arguments: what a program is specialised to."""
    leaves, tree = jax.tree.flatten(args)
    avals = []
    for x in leaves:
        x = x if hasattr(x, "dtype") else jax.numpy.asarray(x)
        avals.append([list(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))])
    return str(tree), avals


def program_key(name: str, config: dict, sig: tuple[str, list]) -> str:
    """The key of program ``name`` of ``config`` (its resolved record) called with
    arguments of signature ``sig`` (:func:`signature`)."""
    tree, avals = sig
    record = {
        "format": STORE_FORMAT,
        "name": name,
        "config": program_config(config),
        "tree": tree,
        "avals": avals,
        "sources": source_digest(),
        "jax": {flag: str(getattr(jax.config, flag, None)) for flag in JAX_FLAGS},
        "device": jax.devices()[0].device_kind,
        "platform": jax.default_backend(),
    }
    return hashlib.sha256(json.dumps(record, sort_keys=True, default=str).encode()).hexdigest()


class StoredProgram:
    """``fn`` (a jitted function whose first argument is donated) behind a stored export.

    A call finds or makes the stored program for its arguments' tree and shapes
    (one per distinct set, as ``jax.jit`` keeps one trace per set) and runs it:
    ``load`` says how the last one prepared came, "loaded" or "exported", or
    "traced" where exporting failed (those arguments then run ``fn`` itself; a
    note says why, once).
    """

    def __init__(self, fn, name: str, folder: Path, config: dict):
        self.fn, self.name, self.folder, self.config = fn, name, Path(folder), config
        self.load: str | None = None
        self._calls: dict[str, Any] = {}

    def __call__(self, *args):
        sig = signature(args)
        seen = json.dumps(sig)
        call = self._calls.get(seen)
        if call is None:
            call = self._calls[seen] = self._prepare(args, sig)
        return call(*args)

    def _prepare(self, args: tuple, sig: tuple[str, list]):
        from jax import export

        leaves, in_tree = jax.tree.flatten(args)
        donated = len(jax.tree.leaves(args[0]))
        path = self.folder / f"{self.name}-{program_key(self.name, self.config, sig)[:40]}.bin"
        exported = out_tree = None
        if path.is_file():
            try:
                blob, out_tree = pickle.loads(path.read_bytes())
                exported = export.deserialize(bytearray(blob))
                self.load = "loaded"
            except Exception:  # a stale or torn file: export it again
                exported = None
        if exported is None:
            fn, traced = self.fn, {}

            def flat(*flat_args):
                # The output's tree, read off the one trace export makes.
                out, traced["tree"] = jax.tree.flatten(
                    fn(*jax.tree.unflatten(in_tree, list(flat_args)))
                )
                return out

            try:
                exported = export.export(jax.jit(flat))(*leaves)
                blob = exported.serialize()
            except Exception as err:  # e.g. a primitive export cannot serialize
                first = str(err).splitlines()[0] if str(err) else type(err).__name__
                print(f"note: run.program_store: {self.name} not stored ({first})", file=sys.stderr)
                self.load = "traced"
                return self.fn
            out_tree = traced["tree"]
            self.load = "exported"
            part = path.with_suffix(f".{os.getpid()}.part")
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
                part.write_bytes(pickle.dumps((bytes(blob), out_tree)))
                part.replace(path)  # whole or absent: a reader never sees half a file
            except OSError as err:  # the program still runs; a later process exports again
                part.unlink(missing_ok=True)
                print(f"note: run.program_store: {path} not written ({err})", file=sys.stderr)
        call = jax.jit(exported.call, donate_argnums=tuple(range(donated)))

        def run(*call_args):
            return jax.tree.unflatten(out_tree, call(*jax.tree.leaves(call_args)))

        return run


def store_folder(compile_cache: str) -> Path | None:
    """Where stored programs live for ``run.compile_cache``: its folder's ``programs/``
    (None for "none": no store)."""
    from mbvd_jax.config import compile_cache_dir

    folder = compile_cache_dir(compile_cache)
    return None if folder is None else folder / "programs"


def with_stored_programs(trainer: Any, config: dict, folder: Path):
    """``trainer`` whose ``chunk`` and ``chunk_eval`` run from stored programs."""
    import dataclasses

    return dataclasses.replace(
        trainer,
        chunk=StoredProgram(trainer.chunk, "chunk", folder, config),
        chunk_eval=StoredProgram(trainer.chunk_eval, "chunk_eval", folder, config),
    )
