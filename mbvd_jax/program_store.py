"""Stored training programs: a later process runs the chunk without tracing it.

JAX's persistent compilation cache (``run.compile_cache``) keeps XLA's
executables, but a process must trace and lower the chunk before the cache can
serve it: about 9 of a cached first chunk's 11 s on the 2-core CPU
(docs/benchmarks.md). With ``run.program_store`` the chunk and the fused
chunk-with-evaluation are serialized with ``jax.export`` the first time they
run, into ``<compile cache>/programs/``, and a later process with the same
program deserializes them instead: tracing and lowering are skipped, and the
compilation cache serves the rest.

A stored program is found by a key over everything that shapes it: the
resolved config, the shapes and dtypes of the arguments and their tree, the
sources of ``mbvd_jax``, ``envs`` and MuJoCo MJX, the versions of the
libraries that lower it, and the device kind. Any change to those gives a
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


@functools.cache
def source_digest() -> str:
    """sha256 over the Python sources of :data:`SOURCE_PACKAGES` and the versions of
    :data:`VERSIONED`: the code a stored program was traced from."""
    h = hashlib.sha256()
    for name in SOURCE_PACKAGES:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.submodule_search_locations:
            h.update(f"{name}: absent\n".encode())
            continue
        root = Path(next(iter(spec.submodule_search_locations)))
        for path in sorted(root.rglob("*.py")):
            h.update(f"{name}/{path.relative_to(root).as_posix()}\n".encode())
            h.update(path.read_bytes())
    for dist in VERSIONED:
        try:
            version = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            version = "absent"
        h.update(f"{dist}=={version}\n".encode())
    return h.hexdigest()


def _aval(x) -> list:
    x = jax.numpy.asarray(x) if not hasattr(x, "dtype") else x
    return [list(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))]


def program_key(name: str, config: dict, args: tuple) -> str:
    """The key of program ``name`` of ``config`` (its resolved record) called on ``args``."""
    leaves, tree = jax.tree.flatten(args)
    record = {
        "format": STORE_FORMAT,
        "name": name,
        "config": config,
        "tree": str(tree),
        "avals": [_aval(x) for x in leaves],
        "sources": source_digest(),
        "device": jax.devices()[0].device_kind,
        "platform": jax.default_backend(),
    }
    return hashlib.sha256(json.dumps(record, sort_keys=True, default=str).encode()).hexdigest()


class StoredProgram:
    """``fn`` (a jitted function whose first argument is donated) behind a stored export.

    The first call finds or makes the stored program for its arguments and uses it
    from then on: ``load`` is "loaded" or "exported" once it has, "traced" where
    exporting failed (the call then runs ``fn`` itself; a note says why, once).
    """

    def __init__(self, fn, name: str, folder: Path, config: dict):
        self.fn, self.name, self.folder, self.config = fn, name, Path(folder), config
        self.load: str | None = None
        self._call = None

    def __call__(self, *args):
        if self._call is None:
            self._call = self._prepare(args)
        return self._call(*args)

    def _prepare(self, args: tuple):
        from jax import export

        leaves, in_tree = jax.tree.flatten(args)
        donated = len(jax.tree.leaves(args[0]))
        path = self.folder / f"{self.name}-{program_key(self.name, self.config, args)[:40]}.bin"
        exported = out_tree = None
        if path.is_file():
            try:
                blob, out_tree = pickle.loads(path.read_bytes())
                exported = export.deserialize(bytearray(blob))
                self.load = "loaded"
            except Exception:  # a stale or torn file: export it again
                exported = None
        if exported is None:
            try:
                fn = self.fn

                def flat(*flat_args):
                    return jax.tree.leaves(fn(*jax.tree.unflatten(in_tree, list(flat_args))))

                out_tree = jax.tree.structure(jax.eval_shape(fn, *args))
                exported = export.export(jax.jit(flat))(*leaves)
                self.folder.mkdir(parents=True, exist_ok=True)
                part = path.with_suffix(f".{os.getpid()}.part")
                part.write_bytes(pickle.dumps((bytes(exported.serialize()), out_tree)))
                part.replace(path)  # whole or absent: a reader never sees half a file
                self.load = "exported"
            except Exception as err:
                first = str(err).splitlines()[0] if str(err) else type(err).__name__
                print(f"note: run.program_store: {self.name} not stored ({first})", file=sys.stderr)
                self.load = "traced"
                return self.fn
        call = jax.jit(exported.call, donate_argnums=tuple(range(donated)))

        def run(*call_args):
            return jax.tree.unflatten(out_tree, call(*jax.tree.leaves(call_args)))

        return run


def store_folder(compile_cache: str) -> Path | None:
    """Where stored programs live for ``run.compile_cache`` (None: "none", no store)."""
    if compile_cache == "none":
        return None
    if compile_cache == "auto":
        base = os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache"))
        return Path(base) / "mbvd_jax" / "programs"
    return Path(compile_cache) / "programs"


def with_stored_programs(trainer: Any, config: dict, folder: Path):
    """``trainer`` whose ``chunk`` and ``chunk_eval`` run from stored programs."""
    import dataclasses

    return dataclasses.replace(
        trainer,
        chunk=StoredProgram(trainer.chunk, "chunk", folder, config),
        chunk_eval=StoredProgram(trainer.chunk_eval, "chunk_eval", folder, config),
    )
