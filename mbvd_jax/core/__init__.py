"""The compiled core: pure JAX functions on pytrees, traced into one training program.

Nothing here reads files, parses arguments or prints; the host side (the
commands, configs, checkpoints and logs in ``mbvd_jax``) builds it with
:func:`mbvd_jax.core.program.make_train` and runs its chunks.
"""
