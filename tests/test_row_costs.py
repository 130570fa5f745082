"""benchmarks/row_costs.py: the fit of a run's row times recovers known costs."""

import csv
import importlib.util
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "row_costs.py"
spec = importlib.util.spec_from_file_location("row_costs", SCRIPT)
row_costs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(row_costs)

COLUMNS = ["run", "seed", "env_steps", "test_return", "wall_time", "batch_steps", "update_steps"]


def write_metrics(path, iterations, cost, runs=2, update=None, restart_at=None):
    """Rows of ``runs`` runs whose times follow ``cost(batch, update, evaluation)``.

    Run r's batch steps are ``batch - 10 r`` (the loop runs to the largest, run 0's) and
    its update steps ``update + 8 r`` (the fit reads their mean). A process restart at
    ``restart_at`` sets the clock back, as a resumed run's does.
    """
    rng = np.random.default_rng(0)
    rows, clock = [], 0.0
    for i in range(iterations):
        batch = float(rng.integers(50, 400))
        upd = float(rng.choice([250, 500, 1000])) if update is None else update
        evaluation = i % 3 == 0
        mean_update = upd + 8 * (runs - 1) / 2
        clock = 5.0 if i == restart_at else clock + cost(batch, mean_update, evaluation)
        for r in range(runs):
            rows.append(
                {
                    "run": r,
                    "seed": r,
                    "env_steps": 1000 * (i + 1),
                    "test_return": "12.5" if evaluation else "",
                    "wall_time": f"{clock:.6f}",
                    "batch_steps": batch - 10 * r,
                    "update_steps": upd + 8 * r,
                }
            )
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return path


def test_the_fit_recovers_the_costs_and_skips_a_restart(tmp_path):
    def cost(b, u, e):
        return 0.2 + 0.016 * b + 0.0017 * u + 0.25 * e

    path = write_metrics(tmp_path / "metrics.csv", 40, cost, restart_at=20)
    table = row_costs.row_table(path)
    # The first row and the restarted process's first row have no time of their own.
    assert len(table["seconds"]) == 38
    result = row_costs.fit(table)
    assert result["coef"]["batch_steps"] == pytest.approx(0.016, rel=1e-6)
    assert result["coef"]["update_steps"] == pytest.approx(0.0017, rel=1e-6)
    assert result["coef"]["evaluation"] == pytest.approx(0.25, rel=1e-6)
    assert result["intercept"] == pytest.approx(0.2, abs=1e-6)
    assert result["r2"] == pytest.approx(1.0)
    assert result["constant"] == []


def test_a_constant_column_goes_to_the_intercept(tmp_path):
    def cost(b, u, e):
        return 1.0 + 0.03 * b + 0.004 * u + 1.5 * e

    path = write_metrics(tmp_path / "metrics.csv", 30, cost, update=250.0, runs=1)
    result = row_costs.fit(row_costs.row_table(path))
    assert result["constant"] == ["update_steps"]
    assert result["coef"]["batch_steps"] == pytest.approx(0.03, rel=1e-6)
    assert result["intercept"] == pytest.approx(1.0 + 0.004 * 250, abs=1e-6)
    text = row_costs.describe(path, last=10)
    assert "update_steps: the same in every row (250), in the intercept" in text
    assert "last 10 rows" in text


def test_a_file_without_the_columns_is_refused_in_one_line(tmp_path, capsys):
    path = tmp_path / "metrics.csv"
    path.write_text("run,seed,env_steps,wall_time\n0,0,1000,1.0\n")
    assert row_costs.main([str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no column batch_steps" in err
