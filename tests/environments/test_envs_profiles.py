"""The `faithful_ls8` profile: the model's solver with 8 line-search trips, the model's steps."""

import sys
from pathlib import Path

import pytest

import envs
from envs import solver_loop

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import solver_trips

pytestmark = pytest.mark.skipif(not solver_loop.AVAILABLE, reason="MJX internals moved")


@pytest.mark.parametrize("scenario", ["hopper_3x1", "ant_8x1", "humanoid_17x1"])
def test_faithful_ls8_keeps_the_model_solver_and_caps_its_line_search(scenario):
    model = envs.make(scenario, physics="faithful").mj_model.opt
    ls8 = envs.make(scenario, physics="faithful_ls8").mj_model.opt
    assert (ls8.solver, ls8.iterations, ls8.tolerance) == (
        model.solver,
        model.iterations,
        model.tolerance,
    )
    assert model.ls_iterations == 50 and ls8.ls_iterations == 8


@pytest.mark.parametrize("scenario", ["humanoid_17x1", "ant_8x1", "ant_4x2"])
def test_the_humanoid_and_the_ant_run_faithful_ls8_unless_asked(scenario):
    assert envs.make(scenario).physics.name == "faithful_ls8"
    assert envs.make(scenario, physics="faithful").physics.name == "faithful"


def _check_same_steps(scenario, batch, steps):
    out = solver_trips.run(scenario, "faithful", ["faithful_ls8"], batch, steps, seed=0)
    ls8 = out["compare"]["faithful_ls8"]
    # The model's line searches went past 8 trips, so the cap bit; yet every step is
    # the model's, bit for bit.
    assert out["line_search_iterations"]["max"] > 8
    assert ls8["line_search_over_its_cap"] > 0.01
    assert ls8["steps_differing"] == 0.0 and ls8["max_abs_diff"] == 0.0
    assert out["episodes_ended"] > 0  # steps from fresh resets and falls alike
    return out


@pytest.mark.slow  # about 100 s of compiling and counting on a 2-core CPU
def test_line_search_trips_past_eight_change_no_hopper_step():
    _check_same_steps("hopper_3x1", batch=4, steps=15)


@pytest.mark.slow  # the humanoid's step compiles for minutes on a 2-core CPU
def test_line_search_trips_past_eight_change_no_humanoid_step():
    out = _check_same_steps("humanoid_17x1", batch=8, steps=30)
    assert out["solver_at_cap"] == 0.0  # every solve converged before the model's cap
