"""The scenario registry and `make`.

A scenario is a robot plus a partition of its joints among agents (labels of
the robot's graph). Within an agent, joints keep MaMuJoCo's order: it is the
order of that agent's action slots.
"""

import importlib.util
from dataclasses import dataclass, fields

from envs import graphs
from envs.physics import PROFILES
from envs.robots import ROBOTS


@dataclass(frozen=True)
class Scenario:
    name: str
    robot: str
    partition: tuple[tuple[str, ...], ...]


def _one_each(*labels: str) -> tuple[tuple[str, ...], ...]:
    return tuple((label,) for label in labels)


_HUMANOID_UPPER = (
    "abdomen_x",
    "abdomen_y",
    "abdomen_z",
    "right_shoulder1",
    "right_shoulder2",
    "right_elbow",
    "left_shoulder1",
    "left_shoulder2",
    "left_elbow",
)
_HUMANOID_LOWER = (
    "right_hip_x",
    "right_hip_y",
    "right_hip_z",
    "right_knee",
    "left_hip_x",
    "left_hip_y",
    "left_hip_z",
    "left_knee",
)

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "halfcheetah_6x1",
            "halfcheetah",
            _one_each(*graphs.HALFCHEETAH.labels),
        ),
        Scenario(
            "halfcheetah_2x3",
            "halfcheetah",
            (("bthigh", "bshin", "bfoot"), ("fthigh", "fshin", "ffoot")),
        ),
        Scenario("hopper_3x1", "hopper", _one_each(*graphs.HOPPER.labels)),
        Scenario(
            "walker2d_6x1",
            "walker2d",
            _one_each(*graphs.WALKER2D.labels),
        ),
        Scenario(
            "walker2d_2x3",
            "walker2d",
            (
                ("foot_joint", "leg_joint", "thigh_joint"),
                ("foot_left_joint", "leg_left_joint", "thigh_left_joint"),
            ),
        ),
        Scenario(
            "ant_2x4",
            "ant",
            (("hip1", "ankle1", "hip2", "ankle2"), ("hip3", "ankle3", "hip4", "ankle4")),
        ),
        Scenario(
            "ant_4x2",
            "ant",
            (("hip1", "ankle1"), ("hip2", "ankle2"), ("hip3", "ankle3"), ("hip4", "ankle4")),
        ),
        # MaMuJoCo's single-agent order of the legs, one joint per agent.
        Scenario(
            "ant_8x1",
            "ant",
            _one_each("hip4", "ankle4", "hip1", "ankle1", "hip2", "ankle2", "hip3", "ankle3"),
        ),
        Scenario(
            "humanoid_17x1",
            "humanoid",
            _one_each(*_HUMANOID_UPPER[:3], *_HUMANOID_LOWER, *_HUMANOID_UPPER[3:]),
        ),
        Scenario("humanoid_9|8", "humanoid", (_HUMANOID_UPPER, _HUMANOID_LOWER)),
    )
}

# Names that are safe in paths.
ALIASES = {"humanoid_9_8": "humanoid_9|8"}


@dataclass(frozen=True)
class Overrides:
    """What `make` accepts besides the scenario name.

    episode_limit: env steps before truncation (>= 1).
    num_bins: K, atomic actions per joint (>= 2; odd K has a zero-torque bin).
    obs_k: graph distance an agent observes (>= 0; MaMuJoCo's agent_obsk).
    physics: physics profile name (None: the robot's default).
    prune_contacts: humanoid only; keep only foot/floor contacts (changes the physics).
    """

    episode_limit: int = 1000
    num_bins: int = 31
    obs_k: int = 1
    physics: str | None = None
    prune_contacts: bool = False


def list_scenarios() -> list[str]:
    """Registered scenario names (aliases not included)."""
    return list(SCENARIOS)


def resolve(name: str) -> Scenario:
    key = ALIASES.get(name, name)
    if key not in SCENARIOS:
        valid = ", ".join([*SCENARIOS, *ALIASES])
        raise ValueError(f"unknown scenario {name!r}; valid names: {valid}")
    return SCENARIOS[key]


def _check_int(field: str, value, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{field} must be an int >= {minimum}, got {value!r}")


def validate(scenario: Scenario, overrides: dict) -> Overrides:
    """Checked overrides; ValueError names the offending field and the valid choices."""
    known = [f.name for f in fields(Overrides)]
    for key in overrides:
        if key not in known:
            raise ValueError(f"unknown override {key!r}; valid overrides: {', '.join(known)}")
    result = Overrides(**overrides)
    _check_int("episode_limit", result.episode_limit, 1)
    _check_int("num_bins", result.num_bins, 2)
    _check_int("obs_k", result.obs_k, 0)
    if result.physics is not None and result.physics not in PROFILES:
        raise ValueError(f"physics must be one of {', '.join(PROFILES)}, got {result.physics!r}")
    physics = PROFILES[result.physics or ROBOTS[scenario.robot].default_physics]
    if physics.impl == "warp" and importlib.util.find_spec("warp") is None:
        raise ValueError(
            f"physics {physics.name!r} runs on MJX's Warp backend, which needs warp-lang: "
            "pip install 'mujoco-mjx[warp]' (or this package's 'warp' extra)"
        )
    if not isinstance(result.prune_contacts, bool):
        raise ValueError(f"prune_contacts must be a bool, got {result.prune_contacts!r}")
    if result.prune_contacts and not ROBOTS[scenario.robot].feet:
        offered = [r.name for r in ROBOTS.values() if r.feet]
        raise ValueError(f"prune_contacts is only offered for robots: {', '.join(offered)}")
    return result
