"""The five robots as data: model file, timing, state layout, observation
categories, reset noise and default physics profile (Gymnasium v5 / MaMuJoCo v1).
"""

from dataclasses import dataclass

from envs import graphs
from envs.layout import Block

_PLANAR_QPOS = Block("qpos", skip=1)  # root x is left out
_FREE_QPOS = Block("qpos", skip=2)  # root x, y are left out
_JOINT = ("qpos", "qvel")
_NEIGHBOUR = ("qpos",)


@dataclass(frozen=True)
class Robot:
    """One robot.

    xml: file in envs/assets (the Gymnasium v5 model).
    frame_skip: MuJoCo substeps per env step.
    graph: MaMuJoCo body graph.
    state: blocks of the global state (= Gymnasium v5 observation), each saying
        whether the agents' observations share its clip (envs/layout.py).
    categories: observed items of a joint at distance 0, 1 (deeper levels use the last).
    reset_noise: scale of the reset noise on qpos (uniform) and qvel.
    qvel_noise: "uniform" (U(+-scale)) or "normal" (scale * N(0, 1)).
    contact_forces: whether state or reward reads cfrc_ext (needs rne_postconstraint).
    default_physics: profile used unless `physics=` is given.
    feet: foot geoms kept by the `prune_contacts` option (empty: option not offered).
    """

    name: str
    xml: str
    frame_skip: int
    graph: graphs.Graph
    state: tuple[Block, ...]
    categories: tuple[tuple[str, ...], ...]
    reset_noise: float
    qvel_noise: str
    contact_forces: bool
    default_physics: str
    feet: tuple[str, ...] = ()


ROBOTS: dict[str, Robot] = {
    r.name: r
    for r in (
        Robot(
            name="halfcheetah",
            xml="half_cheetah.xml",
            frame_skip=5,
            graph=graphs.HALFCHEETAH,
            state=(_PLANAR_QPOS, Block("qvel")),
            categories=(_JOINT, _NEIGHBOUR),
            reset_noise=0.1,
            qvel_noise="normal",
            contact_forces=False,
            default_physics="fast",
        ),
        Robot(
            name="hopper",
            xml="hopper.xml",
            frame_skip=4,
            graph=graphs.HOPPER,
            state=(_PLANAR_QPOS, Block("qvel", clip=10.0)),
            categories=(_JOINT, _NEIGHBOUR),
            reset_noise=5e-3,
            qvel_noise="uniform",
            contact_forces=False,
            default_physics="fast",
        ),
        Robot(
            name="walker2d",
            xml="walker2d_v5.xml",
            frame_skip=4,
            graph=graphs.WALKER2D,
            # MaMuJoCo v1's walker2d nodes and root read qvel raw, while v5's state
            # clips it (its hopper clips both, so the hopper's block keeps the default).
            state=(_PLANAR_QPOS, Block("qvel", clip=10.0, agents_clip=False)),
            categories=(_JOINT, _NEIGHBOUR),
            reset_noise=5e-3,
            qvel_noise="uniform",
            contact_forces=False,
            default_physics="fast",
        ),
        Robot(
            name="ant",
            xml="ant.xml",
            frame_skip=5,
            graph=graphs.ANT,
            state=(_FREE_QPOS, Block("qvel"), Block("cfrc_ext", skip=1, clip=1.0)),
            categories=(("qpos", "qvel", "cfrc_ext"), _NEIGHBOUR),
            reset_noise=0.1,
            qvel_noise="normal",
            contact_forces=True,
            # The model's steps with 8 line-search trips (docs/envs.md, default profiles).
            default_physics="faithful_ls8",
        ),
        Robot(
            name="humanoid",
            xml="humanoid.xml",
            frame_skip=5,
            graph=graphs.HUMANOID,
            state=(
                _FREE_QPOS,
                Block("qvel"),
                Block("cinert", skip=1),
                Block("cvel", skip=1),
                Block("qfrc_actuator", skip=6),
                Block("cfrc_ext", skip=1),
            ),
            categories=(
                ("qpos", "qvel", "cinert", "cvel", "qfrc_actuator", "cfrc_ext"),
                _NEIGHBOUR,
            ),
            reset_noise=1e-2,
            qvel_noise="uniform",
            contact_forces=True,
            # The model's steps with 8 line-search trips (docs/envs.md, default profiles).
            default_physics="faithful_ls8",
            feet=("right_foot", "left_foot"),
        ),
    )
}
