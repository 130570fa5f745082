"""mbvd_jax: QMIX, VDN and model-based value decomposition (MBVD) on MJX, in one JAX program."""

import os

# XLA:CPU's concurrency-optimised scheduler intermittently deadlocks the
# world-model programs (all runtime threads idle, the result never ready) with
# jaxlib 0.10; the default scheduler does not. The flag must be set before the
# CPU backend starts, and it does nothing on GPUs.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if "xla_cpu_enable_concurrency_optimized_scheduler" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FLAG}".strip()
