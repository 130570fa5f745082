"""Multi-agent discrete MuJoCo (MaMuJoCo v1 semantics) on MJX, pure JAX.

    env = envs.make("halfcheetah_6x1", episode_limit=1000, num_bins=31, obs_k=1)
    state = env.reset(jax.random.key(0))
    state = env.step(state, actions)  # int32 env.action_shape, bins in [0, K)

See docs/envs.md.
"""

from envs.env import EnvState, MultiAgentMujocoEnv
from envs.physics import PROFILES, PhysicsProfile
from envs.scenarios import list_scenarios, resolve, validate
from envs.wrappers import AutoReset

__all__ = [
    "PROFILES",
    "AutoReset",
    "EnvState",
    "MultiAgentMujocoEnv",
    "PhysicsProfile",
    "list_scenarios",
    "make",
]


def make(name: str, **overrides) -> MultiAgentMujocoEnv:
    """Build a scenario. Overrides: episode_limit, num_bins, obs_k, physics, prune_contacts.

    Raises ValueError for an unknown scenario or an invalid override.
    """
    scenario = resolve(name)
    return MultiAgentMujocoEnv(scenario, validate(scenario, overrides))
