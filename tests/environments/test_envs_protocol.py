"""The env contract (envs.MultiAgentEnv): every env the trainer runs keeps it."""

import sys
import types
from pathlib import Path

import pytest

import envs
from envs.protocol import MEMBERS

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from toy_env import CoordinationGame


@pytest.mark.parametrize("name", ["hopper_3x1", "halfcheetah_2x3"])
def test_the_mujoco_envs_keep_the_contract(name):
    env = envs.make(name, episode_limit=10)  # an AutoReset around the MJX env
    envs.check_env(env)
    assert isinstance(env, envs.MultiAgentEnv)
    assert isinstance(env, envs.RenderableEnv) and env.dt > 0  # evaluate's --video
    assert len(env.action_shape) == (1 if name.endswith("x1") else 2)


def test_the_toy_env_keeps_the_contract():
    envs.check_env(CoordinationGame())
    assert isinstance(CoordinationGame(), envs.MultiAgentEnv)
    assert not isinstance(CoordinationGame(), envs.RenderableEnv)


def test_a_missing_member_is_named():
    env = CoordinationGame()
    partial = types.SimpleNamespace(**{k: getattr(env, k) for k in MEMBERS[:-2]})
    with pytest.raises(TypeError, match=r"it has no obs_from_state, global_from_state$"):
        envs.check_env(partial)
    assert not isinstance(partial, envs.MultiAgentEnv)


def test_the_trainer_checks_the_env_once_it_is_built():
    from mbvd_jax import config as C
    from mbvd_jax.core.program import make_train

    broken = CoordinationGame()
    del broken.episode_limit  # an env of one's own that forgot a member
    with pytest.raises(TypeError, match="it has no episode_limit"):
        make_train(C.from_dict({"algo": "vdn"}), broken)
