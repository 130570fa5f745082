"""Wall-clock seconds of a jitted call, its compile excluded (shared by the benchmarks)."""

import statistics
import time

import jax


def timed(fn, *args, repeats: int = 5, reduce=statistics.median) -> tuple[float, float]:
    """``reduce`` of the seconds of ``repeats`` calls ``fn(*args)``, and of the first call.

    The first call (compile included) comes before the repeats and is not among them.
    """
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return reduce(times), first
