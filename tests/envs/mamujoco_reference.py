"""Gymnasium-Robotics MaMuJoCo v1 built with the same factorization as an env."""

import mujoco
import numpy as np
from gymnasium_robotics import mamujoco_v1
from gymnasium_robotics.envs.multiagent_mujoco import obsk

from envs.scenarios import resolve

REFERENCE_NAME = {
    "halfcheetah": "HalfCheetah",
    "hopper": "Hopper",
    "walker2d": "Walker2d",
    "ant": "Ant",
    "humanoid": "Humanoid",
}
# Built-in MaMuJoCo configurations of our standard scenarios.
BUILT_IN = {
    "halfcheetah_6x1": "6x1",
    "halfcheetah_2x3": "2x3",
    "hopper_3x1": "3x1",
    "walker2d_2x3": "2x3",
    "ant_2x4": "2x4",
    "ant_4x2": "4x2",
    "humanoid_9|8": "9|8",
}


def fix_humanoid_abdomen(nodes: dict) -> None:
    """Point MaMuJoCo's abdomen_y/abdomen_z nodes at the model joints of those names.

    MaMuJoCo gives the node labelled abdomen_y the ids of qpos[7] / qvel[6],
    which the model names abdomen_z (and the reverse); its actuator ids are right.
    """
    y, z = nodes["abdomen_y"], nodes["abdomen_z"]
    y.qpos_ids, z.qpos_ids = z.qpos_ids, y.qpos_ids
    y.qvel_ids, z.qvel_ids = z.qvel_ids, y.qvel_ids


def reference(env, fix_labels: bool = True):
    """A MaMuJoCo v1 parallel env with the env's partition and obs_k.

    With `fix_labels` (default) the humanoid's abdomen nodes are corrected as
    in `envs`; the humanoid model runs Newton (MJX has no PGS).
    """
    robot = env.robot.name
    parts, edges, globals_ = obsk.get_parts_and_edges(REFERENCE_NAME[robot], None)
    nodes = {node.label: node for node in parts[0]}
    if robot == "humanoid" and fix_labels:
        fix_humanoid_abdomen(nodes)
    partition = [tuple(nodes[label] for label in p) for p in resolve(env.name).partition]
    ref = mamujoco_v1.parallel_env(
        REFERENCE_NAME[robot],
        "custom",  # any non-None string; None would make the env single-agent
        agent_obsk=env.obs_k,
        agent_factorization={"partition": partition, "edges": edges, "globals": globals_},
    )
    model = ref.single_agent_env.unwrapped.model
    if model.opt.solver == mujoco.mjtSolver.mjSOL_PGS:
        model.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    return ref


def ref_actions(ref, ctrl: np.ndarray) -> dict:
    """Per-agent action vectors of the reference that make up the controls `ctrl` [nu]."""
    return {
        agent: np.array([ctrl[node.act_ids] for node in part])
        for agent, part in zip(ref.possible_agents, ref.agent_action_partitions, strict=True)
    }


def random_states(ref, count: int, seed: int, steps: int = 15):
    """(qpos, qvel) pairs reached by random-action rollouts of the reference."""
    u = ref.single_agent_env.unwrapped
    rng = np.random.default_rng(seed)
    low, high = u.model.actuator_ctrlrange.T
    states = []
    while len(states) < count:
        ref.reset(seed=int(rng.integers(1 << 30)))
        for _ in range(steps):
            ctrl = rng.uniform(low, high)
            _, _, term, _, _ = ref.step(ref_actions(ref, ctrl))
            if next(iter(term.values())):
                break
        states.append((u.data.qpos.copy(), u.data.qvel.copy()))
    return states


def expected_obs(env, agent: int, ref_obs: np.ndarray) -> np.ndarray:
    """The reference observation of one agent as our env defines it.

    MaMuJoCo's walker observes qvel unclipped while the v5 state clips it to
    +-10; ours are gathers of the state, so they carry the clipped value.
    """
    if env.robot.name != "walker2d":
        return ref_obs
    is_qvel = env.obs_index[agent, : env.obs_sizes[agent]] >= env.mj_model.nq - 1
    return np.where(is_qvel, np.clip(ref_obs, -10, 10), ref_obs)
