"""Test-wide set-up, done before JAX is imported.

- Importing mbvd_jax first sets the XLA:CPU flags every test needs.
- One persistent compilation cache for the whole session (and, through the
  environment, its subprocesses): many tests build the same small programs,
  and on a 2-core CPU each compile costs seconds.
"""

import os
import tempfile

import mbvd_jax  # noqa: F401

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="mbvd_jax_test_cache_")
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
