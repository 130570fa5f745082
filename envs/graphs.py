"""MaMuJoCo v1 body graphs of the five robots, as data.

A node is one actuated joint. Its `label` is what MaMuJoCo sorts by when it
lays out observations; `joint` is the model's joint name, from which qpos,
qvel and actuator ids are resolved at construction (so nothing here depends on
the order of joints or actuators in the XML). `bodies` are the body ids whose
rows of cinert / cvel / cfrc_ext the node observes (MaMuJoCo's integer ids:
some ant bodies have no name).

Facts from Gymnasium-Robotics `obsk.get_parts_and_edges`; one deliberate
difference: MaMuJoCo's humanoid node labelled `abdomen_y` reads the qpos/qvel
of the model joint `abdomen_z` (and the reverse) while driving the
`abdomen_y` motor. Here every node reads and drives the joint it is named
after (docs/envs.md).
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class Node:
    """One actuated joint of the graph."""

    label: str
    joint: str
    bodies: tuple[int, ...] = ()


@dataclass(frozen=True)
class Graph:
    """Nodes, hyperedges (fully connected groups of labels) and global items.

    `global_items` are `(field, rows)` pairs appended to every observation,
    in order: MaMuJoCo emits all global qpos items, then all global qvel items.
    """

    nodes: tuple[Node, ...]
    edges: tuple[tuple[str, ...], ...]
    global_items: tuple[tuple[str, tuple[int, ...]], ...]

    @property
    def labels(self) -> tuple[str, ...]:
        """Node labels in graph order (the agent order of one-joint-per-agent scenarios)."""
        return tuple(node.label for node in self.nodes)

    def node(self, label: str) -> Node:
        for node in self.nodes:
            if node.label == label:
                return node
        raise KeyError(label)


# Planar robots: root x is left out of the observation, root z and angle kept.
_PLANAR_GLOBALS = (("qpos", (1, 2)), ("qvel", (0, 1, 2)))
# Free-joint robots: root z and orientation quaternion, then all 6 root dofs.
_FREE_GLOBALS = (("qpos", (2, 3, 4, 5, 6)), ("qvel", (0, 1, 2, 3, 4, 5)))


def _same(*names: str) -> tuple[Node, ...]:
    return tuple(Node(name, name) for name in names)


HALFCHEETAH = Graph(
    nodes=_same("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"),
    edges=(
        ("bfoot", "bshin"),
        ("bshin", "bthigh"),
        ("bthigh", "fthigh"),
        ("fthigh", "fshin"),
        ("fshin", "ffoot"),
    ),
    global_items=_PLANAR_GLOBALS,
)

HOPPER = Graph(
    nodes=_same("thigh_joint", "leg_joint", "foot_joint"),
    edges=(("foot_joint", "leg_joint"), ("leg_joint", "thigh_joint")),
    global_items=_PLANAR_GLOBALS,
)

WALKER2D = Graph(
    nodes=_same(
        "thigh_joint",
        "leg_joint",
        "foot_joint",
        "thigh_left_joint",
        "leg_left_joint",
        "foot_left_joint",
    ),
    edges=(
        ("foot_joint", "leg_joint"),
        ("leg_joint", "thigh_joint"),
        ("foot_left_joint", "leg_left_joint"),
        ("leg_left_joint", "thigh_left_joint"),
        ("thigh_joint", "thigh_left_joint"),
    ),
    global_items=_PLANAR_GLOBALS,
)

# Ant body ids: 1 torso; legs 1..4 are bodies (2, 3, 4), (5, 6, 7), (8, 9, 10),
# (11, 12, 13) = (leg, aux, ankle) each.
ANT = Graph(
    nodes=(
        Node("hip1", "hip_1", (1, 2)),
        Node("ankle1", "ankle_1", (2, 3, 4)),
        Node("hip2", "hip_2", (1, 5)),
        Node("ankle2", "ankle_2", (5, 6, 7)),
        Node("hip3", "hip_3", (1, 8)),
        Node("ankle3", "ankle_3", (8, 9, 10)),
        Node("hip4", "hip_4", (1, 11)),
        Node("ankle4", "ankle_4", (11, 12, 13)),
    ),
    edges=(
        ("ankle4", "hip4"),
        ("ankle1", "hip1"),
        ("ankle2", "hip2"),
        ("ankle3", "hip3"),
        ("hip4", "hip1", "hip2", "hip3"),
    ),
    global_items=_FREE_GLOBALS,
)

# Humanoid body ids: 1 torso, 2 lwaist, 3 pelvis, 4-6 right thigh/shin/foot,
# 7-9 left thigh/shin/foot, 10-11 right upper/lower arm, 12-13 left.
_ABDOMEN = ("abdomen_x", "abdomen_y", "abdomen_z")
_RIGHT_HIP = ("right_hip_x", "right_hip_y", "right_hip_z")
_LEFT_HIP = ("left_hip_x", "left_hip_y", "left_hip_z")
_RIGHT_SHOULDER = ("right_shoulder1", "right_shoulder2")
_LEFT_SHOULDER = ("left_shoulder1", "left_shoulder2")
HUMANOID = Graph(
    nodes=(
        Node("abdomen_y", "abdomen_y", (1, 2, 3)),
        Node("abdomen_z", "abdomen_z", (1, 2, 3)),
        Node("abdomen_x", "abdomen_x", (3, 4, 7)),
        Node("right_hip_x", "right_hip_x", (4, 5)),
        Node("right_hip_z", "right_hip_z", (4, 5)),
        Node("right_hip_y", "right_hip_y", (4, 5)),
        Node("right_knee", "right_knee", (5, 6)),
        Node("left_hip_x", "left_hip_x", (7, 8)),
        Node("left_hip_z", "left_hip_z", (7, 8)),
        Node("left_hip_y", "left_hip_y", (7, 8)),
        Node("left_knee", "left_knee", (8, 9)),
        Node("right_shoulder1", "right_shoulder1", (1, 10, 11)),
        Node("right_shoulder2", "right_shoulder2", (1, 10, 11)),
        Node("right_elbow", "right_elbow", (11,)),
        Node("left_shoulder1", "left_shoulder1", (1, 12, 13)),
        Node("left_shoulder2", "left_shoulder2", (1, 12, 13)),
        Node("left_elbow", "left_elbow", (13,)),
    ),
    edges=(
        _ABDOMEN,
        _RIGHT_HIP,
        _LEFT_HIP,
        ("left_elbow", *_LEFT_SHOULDER),
        ("right_elbow", *_RIGHT_SHOULDER),
        ("left_knee", *_LEFT_HIP),
        ("right_knee", *_RIGHT_HIP),
        (*_LEFT_SHOULDER, *_ABDOMEN),
        (*_RIGHT_SHOULDER, *_ABDOMEN),
        (*_ABDOMEN, *_LEFT_HIP),
        (*_ABDOMEN, *_RIGHT_HIP),
    ),
    global_items=_FREE_GLOBALS,
)
