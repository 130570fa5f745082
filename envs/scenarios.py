"""The scenario registry and `make`.

A MuJoCo scenario is a robot plus a partition of its joints among agents
(labels of the robot's graph). Within an agent, joints keep MaMuJoCo's order:
it is the order of that agent's action slots.

A SMAX scenario is a map of JaxMARL's SMAX (envs/smax.py, the ``smax`` extra):
the agents are the allied units, the enemies play SMAX's built-in heuristic.
"""

import importlib.util
from dataclasses import dataclass, fields, replace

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
class SmaxScenario:
    """A SMAX map: ``map_name`` is JaxMARL's (``map_name_to_scenario``).

    allies / enemies: the teams' units, as SMAC names them (m marine, s stalker,
    z zealot, h hydralisk); the SMACv2-like maps draw unit types and start
    positions per episode.
    """

    name: str
    map_name: str
    num_allies: int
    num_enemies: int
    allies: str
    enemies: str


def _smax(map_name: str, num_allies: int, num_enemies: int, allies: str, enemies: str):
    return SmaxScenario(f"smax_{map_name}", map_name, num_allies, num_enemies, allies, enemies)


_RANDOM_UNITS = "random types, SMACv2-like start positions"

# Every map of jaxmarl 0.2's MAP_NAME_TO_SCENARIO (tests/environments/test_smax.py checks it).
SMAX_SCENARIOS: dict[str, SmaxScenario] = {
    s.name: s
    for s in (
        _smax("3m", 3, 3, "3 marines", "3 marines"),
        _smax("8m", 8, 8, "8 marines", "8 marines"),
        _smax("25m", 25, 25, "25 marines", "25 marines"),
        _smax("5m_vs_6m", 5, 6, "5 marines", "6 marines"),
        _smax("10m_vs_11m", 10, 11, "10 marines", "11 marines"),
        _smax("27m_vs_30m", 27, 30, "27 marines", "30 marines"),
        _smax("2s3z", 5, 5, "2 stalkers, 3 zealots", "2 stalkers, 3 zealots"),
        _smax("3s5z", 8, 8, "3 stalkers, 5 zealots", "3 stalkers, 5 zealots"),
        _smax("3s5z_vs_3s6z", 8, 9, "3 stalkers, 5 zealots", "3 stalkers, 6 zealots"),
        _smax("3s_vs_5z", 3, 5, "3 stalkers", "5 zealots"),
        _smax("6h_vs_8z", 6, 8, "6 hydralisks", "8 zealots"),
        _smax("smacv2_5_units", 5, 5, f"5 units, {_RANDOM_UNITS}", "5 units"),
        _smax("smacv2_10_units", 10, 10, f"10 units, {_RANDOM_UNITS}", "10 units"),
        _smax("smacv2_20_units", 20, 20, f"20 units, {_RANDOM_UNITS}", "20 units"),
    )
}

# Scenario families, for list_scenarios.
FAMILIES = {"mujoco": SCENARIOS, "smax": SMAX_SCENARIOS}


@dataclass(frozen=True)
class Overrides:
    """What `make` accepts besides the scenario name.

    episode_limit: env steps before truncation (>= 1).
    num_bins: K, atomic actions per joint (>= 2; odd K has a zero-torque bin).
    obs_k: graph distance an agent observes (>= 0; MaMuJoCo's agent_obsk).
    physics: physics profile name (None or "default": the robot's default).
    prune_contacts: humanoid only; keep only foot/floor contacts (changes the physics).
    """

    episode_limit: int = 1000
    num_bins: int = 31
    obs_k: int = 1
    physics: str | None = None
    prune_contacts: bool = False


@dataclass(frozen=True)
class SmaxOverrides:
    """What `make` accepts besides the name of a SMAX scenario.

    episode_limit: env steps before truncation (>= 1): SMAX's ``max_steps``,
        whose default (100) JaxMARL's own QMIX / VDN baselines keep.
    """

    episode_limit: int = 100


# The overrides each kind of scenario accepts.
OVERRIDES = {Scenario: Overrides, SmaxScenario: SmaxOverrides}

SMAX_INSTALL = 'pip install -e ".[smax]"'


def list_scenarios(family: str | None = "mujoco") -> list[str]:
    """Registered scenario names of a family (aliases not included).

    family: "mujoco" (the default), "smax", or None for every family (MuJoCo first).
    """
    if family is None:
        return [name for registry in FAMILIES.values() for name in registry]
    if family not in FAMILIES:
        raise ValueError(f"unknown scenario family {family!r}; valid: {', '.join(FAMILIES)}")
    return list(FAMILIES[family])


def resolve(name: str) -> Scenario | SmaxScenario:
    key = ALIASES.get(name, name)
    if key in SMAX_SCENARIOS:
        return SMAX_SCENARIOS[key]
    if key not in SCENARIOS:
        valid = ", ".join([*SCENARIOS, *ALIASES, *SMAX_SCENARIOS])
        raise ValueError(f"unknown scenario {name!r}; valid names: {valid}")
    return SCENARIOS[key]


def scenario_overrides(name: str) -> tuple[str, ...]:
    """The overrides `make` accepts for scenario ``name`` (ValueError if unknown)."""
    return tuple(f.name for f in fields(OVERRIDES[type(resolve(name))]))


def scenario_defaults(name: str) -> dict:
    """``{override: default}`` of scenario ``name``: what `make` uses where it is not
    given (SMAX's 100-step episodes, MuJoCo's 1000). ValueError if unknown."""
    return {f.name: f.default for f in fields(OVERRIDES[type(resolve(name))])}


# Which kinds of scenario have action masks that can hold zeros (their envs'
# ``has_action_masks``), known from the name alone, before an env is built.
MASKED = {Scenario: False, SmaxScenario: True}


def scenario_has_action_masks(name: str) -> bool:
    """Whether scenario ``name``'s envs mask actions (ValueError if unknown)."""
    return MASKED[type(resolve(name))]


def _check_int(field: str, value, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{field} must be an int >= {minimum}, got {value!r}")


def _validate_smax(scenario: SmaxScenario, overrides: dict) -> SmaxOverrides:
    known = [f.name for f in fields(SmaxOverrides)]
    for key in overrides:
        if key not in known:
            raise ValueError(
                f"unknown override {key!r} for SMAX scenario {scenario.name!r}; "
                f"valid overrides for SMAX scenarios: {', '.join(known)}"
            )
    result = SmaxOverrides(**overrides)
    _check_int("episode_limit", result.episode_limit, 1)
    if importlib.util.find_spec("jaxmarl") is None:
        raise ValueError(
            f"scenario {scenario.name!r} runs JaxMARL's SMAX, which is not installed: "
            f"{SMAX_INSTALL} (this package's 'smax' extra)"
        )
    return result


def validate(scenario: Scenario | SmaxScenario, overrides: dict) -> Overrides | SmaxOverrides:
    """Checked overrides; ValueError names the offending field and the valid choices.

    For a SMAX scenario also ValueError when JaxMARL is not installed.
    """
    if isinstance(scenario, SmaxScenario):
        return _validate_smax(scenario, overrides)
    known = [f.name for f in fields(Overrides)]
    for key in overrides:
        if key not in known:
            raise ValueError(f"unknown override {key!r}; valid overrides: {', '.join(known)}")
    result = Overrides(**overrides)
    _check_int("episode_limit", result.episode_limit, 1)
    _check_int("num_bins", result.num_bins, 2)
    _check_int("obs_k", result.obs_k, 0)
    if result.physics == "default":
        result = replace(result, physics=None)
    if result.physics is not None and result.physics not in PROFILES:
        valid = ", ".join(["default", *PROFILES])
        raise ValueError(f"physics must be one of {valid}, got {result.physics!r}")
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
