"""Test-wide set-up: importing mbvd_jax first sets the XLA:CPU flags every test needs."""

import mbvd_jax  # noqa: F401
