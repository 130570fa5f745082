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


def fast_states(ref, count: int, seed: int, low: float = 12.0, high: float = 30.0):
    """(qpos, qvel) pairs of `random_states` with fast joints: about half of the dofs
    (root dofs included), at least two, get |qvel| drawn from U(low, high), so that
    Gymnasium v5's +-10 clip of hopper and walker2d velocities bites."""
    rng = np.random.default_rng(seed)
    pairs = []
    for qpos, qvel in random_states(ref, count, seed=seed):
        qvel = qvel.copy()
        fast = rng.permutation(len(qvel))[: max(2, len(qvel) // 2)]
        qvel[fast] = rng.choice([-1.0, 1.0], len(fast)) * rng.uniform(low, high, len(fast))
        pairs.append((qpos, qvel))
    return pairs


def observe(ref, qpos, qvel) -> tuple[dict, np.ndarray]:
    """MaMuJoCo's agent observations and global state at the physics state (qpos, qvel).

    C data as `env.from_c_state` computes it: `mj_forward` (by `set_state`), then
    `mj_rnePostConstraint`, which `set_state` alone does not run (cfrc_ext would
    stay stale; the other robots observe nothing it computes). MaMuJoCo has no
    public call that observes without stepping, so this reads its `_get_obs`,
    which `step` returns.
    """
    u = ref.single_agent_env.unwrapped
    ref.reset(seed=0)
    u.set_state(qpos, qvel)
    mujoco.mj_rnePostConstraint(u.model, u.data)
    return ref._get_obs(), ref.state()
