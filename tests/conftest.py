"""Test-wide set-up, done before JAX is imported.

- Importing mbvd_jax first sets the XLA:CPU flags every test needs.
- XLA:CPU compiles without LLVM's optimisation passes
  (``--xla_backend_optimization_level=0``): the suite is bound by compiles of
  programs that then run for a few steps (on the 2-core CPU the ant's step
  compiles in 24 s instead of 38 s). The programs compute the same operations;
  set XLA_FLAGS with another level to test under it.
- One persistent compilation cache for the whole session (and, through the
  environment, its subprocesses): many tests build the same small programs,
  and on a 2-core CPU each compile costs seconds.
"""

import os
import tempfile

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    level = "--xla_backend_optimization_level=0"
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {level}".strip()

import mbvd_jax  # noqa: F401

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="mbvd_jax_test_cache_")
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"

# The longest test files by their time on the 2-core CPU (docs/benchmarks.md, "Test
# suite"), started first: the two workers take one file at a time (--dist loadfile),
# so a long file taken last would leave the other worker idle until it ends.
LONGEST_FIRST = (
    "test_learning.py",
    "environments/test_envs_step.py",
    "test_program.py",
    "test_checkpoint.py",
    "test_rolling.py",
    "test_evaluate.py",
    "test_losses.py",
)


def pytest_collection_modifyitems(config, items):
    def rank(item):
        path = item.path.as_posix()
        names = enumerate(LONGEST_FIRST)
        return next((i for i, name in names if path.endswith(f"tests/{name}")), len(LONGEST_FIRST))

    items.sort(key=rank)  # stable: each file's own order is kept
