"""Multi-agent discrete MuJoCo (MaMuJoCo v1 semantics) on MJX, pure JAX.

    env = envs.make("halfcheetah_6x1", episode_limit=1000, num_bins=31, obs_k=1)
    state = env.reset(jax.random.key(0))
    state = env.step(state, actions)  # int32 env.action_shape, bins in [0, K)

See docs/envs.md.
"""

import contextlib
import io
import sys


def _import_mjx_quietly() -> None:
    """Import MJX, keeping its note about the optional warp-lang off stdout.

    MJX prints "Failed to import warp" to stdout whenever warp-lang (its
    optional Warp backend) is absent, which is the usual install; stdout stays
    for results. Any other message of that import still goes to stderr.
    """
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        import mujoco.mjx  # noqa: F401
    other = [ln for ln in out.getvalue().splitlines() if "No module named 'warp'" not in ln]
    if other:
        print("\n".join(other), file=sys.stderr)


_import_mjx_quietly()

from envs.env import EnvState, MultiAgentMujocoEnv  # noqa: E402
from envs.physics import PROFILES, PhysicsProfile  # noqa: E402
from envs.protocol import MultiAgentEnv, check_env  # noqa: E402
from envs.scenarios import list_scenarios, resolve, validate  # noqa: E402
from envs.wrappers import AutoReset  # noqa: E402

__all__ = [
    "PROFILES",
    "AutoReset",
    "EnvState",
    "MultiAgentEnv",
    "MultiAgentMujocoEnv",
    "PhysicsProfile",
    "check_env",
    "list_scenarios",
    "make",
]


def make(name: str, **overrides) -> MultiAgentMujocoEnv:
    """Build a scenario. Overrides: episode_limit, num_bins, obs_k, physics, prune_contacts.

    Raises ValueError for an unknown scenario or an invalid override.
    """
    scenario = resolve(name)
    return MultiAgentMujocoEnv(scenario, validate(scenario, overrides))
