"""Multi-agent discrete MuJoCo (MaMuJoCo v1 semantics) on MJX, and JaxMARL's SMAX; pure JAX.

    env = envs.make("halfcheetah_6x1", episode_limit=1000, num_bins=31, obs_k=1)
    state = env.reset(jax.random.key(0))
    state = env.step(state, actions)  # int32 env.action_shape, bins in [0, K)

    env = envs.make("smax_3m", episode_limit=100)  # the smax extra (jaxmarl)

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
from envs.protocol import MultiAgentEnv, RenderableEnv, check_env  # noqa: E402
from envs.scenarios import (  # noqa: E402
    SmaxScenario,
    list_scenarios,
    resolve,
    scenario_defaults,
    scenario_has_action_masks,
    scenario_overrides,
    validate,
)
from envs.smax import SmaxEnv, SmaxState  # noqa: E402  (jaxmarl only once one is built)
from envs.wrappers import AutoReset  # noqa: E402

__all__ = [
    "PROFILES",
    "AutoReset",
    "EnvState",
    "MultiAgentEnv",
    "MultiAgentMujocoEnv",
    "PhysicsProfile",
    "RenderableEnv",
    "SmaxEnv",
    "SmaxState",
    "check_env",
    "list_scenarios",
    "make",
    "scenario_defaults",
    "scenario_has_action_masks",
    "scenario_overrides",
]


def make(name: str, **overrides) -> MultiAgentMujocoEnv | SmaxEnv:
    """Build a scenario.

    Overrides (``scenario_overrides(name)``): MuJoCo scenarios take episode_limit,
    num_bins, obs_k, physics, prune_contacts; SMAX scenarios (``smax_<map>``,
    the smax extra) take episode_limit.

    Raises ValueError for an unknown scenario, an invalid override, or a SMAX
    scenario without JaxMARL installed.
    """
    scenario = resolve(name)
    options = validate(scenario, overrides)
    if isinstance(scenario, SmaxScenario):
        return SmaxEnv(scenario, options)
    return MultiAgentMujocoEnv(scenario, options)
