"""Reward and termination of each robot: Gymnasium v5 with default arguments.

Every task is `task(model, prev, data, dt) -> (reward [] float32, terminated [] bool)`
where `prev` and `data` are the mjx.Data before and after one env step and
`data.ctrl` holds the controls applied (MaMuJoCo passes actions straight to
ctrl, so Gymnasium's `action` and `ctrl` are the same vector). Positions are
read from the same Data fields as Gymnasium (e.g. ant's torso `xpos`, which
MuJoCo computes before the last substep's integration) so that rewards match.
Tasks are looked up by robot name in `TASKS`; `PREV_FIELDS` names the fields of
`prev` each one reads (a reset may skip MJX's forward pass when those are only
qpos and qvel, envs/env.py); `TERMINATES` whether it can end an episode early.
"""

from collections.abc import Callable

import jax.numpy as jnp

from envs.layout import read_field

Task = Callable[..., tuple[jnp.ndarray, jnp.ndarray]]
TASKS: dict[str, Task] = {}
PREV_FIELDS: dict[str, frozenset[str]] = {}
TERMINATES: dict[str, bool] = {}


def register(
    name: str, prev_fields: tuple[str, ...] = ("qpos",), terminates: bool = True
) -> Callable[[Task], Task]:
    def wrap(fn: Task) -> Task:
        TASKS[name] = fn
        PREV_FIELDS[name] = frozenset(prev_fields)
        TERMINATES[name] = terminates
        return fn

    return wrap


def _ctrl_cost(data, weight: float) -> jnp.ndarray:
    return weight * jnp.sum(jnp.square(data.ctrl))


def _x_velocity(prev, data, dt: float) -> jnp.ndarray:
    return (data.qpos[0] - prev.qpos[0]) / dt


@register("halfcheetah", terminates=False)
def halfcheetah(model, prev, data, dt):
    reward = _x_velocity(prev, data, dt) - _ctrl_cost(data, 0.1)
    return reward, jnp.array(False)


@register("hopper")
def hopper(model, prev, data, dt):
    z, angle = data.qpos[1], data.qpos[2]
    # v5 checks the raw (unclipped) qpos[2:] and qvel against (-100, 100).
    rest = jnp.concatenate([data.qpos[2:], data.qvel])
    healthy = jnp.all(jnp.abs(rest) < 100.0) & (z > 0.7) & (jnp.abs(angle) < 0.2)
    reward = _x_velocity(prev, data, dt) + healthy - _ctrl_cost(data, 1e-3)
    return reward, ~healthy


@register("walker2d")
def walker2d(model, prev, data, dt):
    z, angle = data.qpos[1], data.qpos[2]
    healthy = (z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0)
    reward = _x_velocity(prev, data, dt) + healthy - _ctrl_cost(data, 1e-3)
    return reward, ~healthy


@register("ant", prev_fields=("xpos",))
def ant(model, prev, data, dt):
    x_velocity = (data.xpos[1, 0] - prev.xpos[1, 0]) / dt
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    healthy = finite & (data.qpos[2] >= 0.2) & (data.qpos[2] <= 1.0)
    contact = jnp.clip(read_field(data, "cfrc_ext"), -1.0, 1.0)
    contact_cost = 5e-4 * jnp.sum(jnp.square(contact))
    reward = x_velocity + healthy - _ctrl_cost(data, 0.5) - contact_cost
    return reward, ~healthy


def _mass_center_x(model, data) -> jnp.ndarray:
    mass = model.body_mass
    return jnp.sum(mass * data.xipos[:, 0]) / jnp.sum(mass)


@register("humanoid", prev_fields=("xipos",))
def humanoid(model, prev, data, dt):
    x_velocity = (_mass_center_x(model, data) - _mass_center_x(model, prev)) / dt
    healthy = (data.qpos[2] > 1.0) & (data.qpos[2] < 2.0)
    contact_cost = jnp.minimum(5e-7 * jnp.sum(jnp.square(read_field(data, "cfrc_ext"))), 10.0)
    reward = 1.25 * x_velocity + 5.0 * healthy - _ctrl_cost(data, 0.1) - contact_cost
    return reward, ~healthy
