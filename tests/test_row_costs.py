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


def write_metrics(
    folder, iterations, cost, runs=2, update=None, restart_at=None, fused=None, missing_at=()
):
    """A metrics.csv of ``runs`` runs whose row times follow ``cost(batch, update, played)``.

    Run r's batch steps are ``batch - 10 r`` (the loop runs to the largest, run 0's) and
    its update steps ``update + 8 r`` (the fit reads their mean). Every third row logs an
    evaluation; with ``fused`` (a config.yaml beside it says so) the next row plays it.
    A process restart at ``restart_at`` sets the clock back, as a resumed run's does, and
    the first and last rows of each process take 100 s more (compile, the end of a call).
    Rows in ``missing_at`` have no ``update_steps``.
    """
    rng = np.random.default_rng(0)
    rows, clock, logged_before = [], 0.0, False
    ends = {iterations - 1} | ({restart_at - 1} if restart_at else set())
    for i in range(iterations):
        batch = float(rng.integers(50, 400))
        upd = float(rng.choice([250, 500, 1000])) if update is None else update
        logged = i % 3 == 0
        played = logged_before if fused else logged
        mean_update = upd + 8 * (runs - 1) / 2
        step = cost(batch, mean_update, played) + (100.0 if i in ends else 0.0)
        clock = 150.0 if i == restart_at else clock + step
        for r in range(runs):
            rows.append(
                {
                    "run": r,
                    "seed": r,
                    "env_steps": 1000 * (i + 1),
                    "test_return": "12.5" if logged else "",
                    "wall_time": f"{clock:.6f}",
                    "batch_steps": batch - 10 * r,
                    "update_steps": "" if i in missing_at else upd + 8 * r,
                }
            )
        logged_before = logged
    folder.mkdir(parents=True, exist_ok=True)
    if fused is not None:
        (folder / "config.yaml").write_text(f"run:\n  fused_eval: {str(fused).lower()}\n")
    path = folder / "metrics.csv"
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return path


def cost(b, u, played):
    return 0.2 + 0.016 * b + 0.0017 * u + 0.25 * played


@pytest.mark.parametrize("fused", [None, False, True])
def test_the_fit_recovers_the_costs_past_a_restart(tmp_path, fused):
    path = write_metrics(tmp_path / "run", 40, cost, restart_at=20, fused=fused)
    table = row_costs.row_table(path)
    # Left out: each process's first row (0, 20) and last row (19, 39), whose extra
    # 100 s would otherwise pull the fit.
    assert len(table["seconds"]) == 36
    assert 20_000 not in table["env_steps"] and 40_000 not in table["env_steps"]
    result = row_costs.fit(table)
    # The evaluation's cost is found in the row that played it: the next one when fused.
    assert result["coef"]["batch_steps"] == pytest.approx(0.016, rel=1e-6)
    assert result["coef"]["update_steps"] == pytest.approx(0.0017, rel=1e-6)
    assert result["coef"]["evaluation"] == pytest.approx(0.25, rel=1e-6)
    assert result["intercept"] == pytest.approx(0.2, abs=1e-6)
    assert result["r2"] == pytest.approx(1.0)
    assert result["constant"] == [] and result["dropped"] == 0


def test_fused_evaluations_read_unshifted_give_a_worse_fit(tmp_path):
    path = write_metrics(tmp_path / "run", 40, cost, fused=True)
    shifted = row_costs.fit(row_costs.row_table(path))
    unshifted = row_costs.fit(row_costs.row_table(path, fused=False))
    assert shifted["r2"] == pytest.approx(1.0)
    assert unshifted["r2"] < 0.999
    assert unshifted["coef"]["evaluation"] != pytest.approx(0.25, rel=0.05)


def test_a_row_missing_a_term_is_left_out_not_the_term(tmp_path):
    path = write_metrics(tmp_path / "run", 30, cost, runs=1, missing_at=(5, 11))
    result = row_costs.fit(row_costs.row_table(path))
    assert result["dropped"] == 2
    assert result["coef"]["update_steps"] == pytest.approx(0.0017, rel=1e-6)
    assert "2 rows missing a term left out" in row_costs.describe(path, last=5)


def test_a_constant_column_goes_to_the_intercept(tmp_path):
    def cost2(b, u, played):
        return 1.0 + 0.03 * b + 0.004 * u + 1.5 * played

    path = write_metrics(tmp_path / "run", 30, cost2, update=250.0, runs=1)
    result = row_costs.fit(row_costs.row_table(path))
    assert result["constant"] == ["update_steps"]
    assert result["coef"]["batch_steps"] == pytest.approx(0.03, rel=1e-6)
    assert result["intercept"] == pytest.approx(1.0 + 0.004 * 250, abs=1e-6)
    text = row_costs.describe(path, last=10)
    assert "update_steps: the same in every row (250), in the intercept" in text
    # The tail's medians: 10 rows ending at the last fitted one (row 28 of 0..29).
    table = row_costs.row_table(path)
    median = float(np.median(table["batch_steps"][-10:]))
    assert f"batch_steps {median:g} -> {0.03 * median:.2f} s" in text
    assert "last 10 rows (from env step 20,000)" in text


def test_a_file_without_the_columns_is_refused_in_one_line(tmp_path, capsys):
    path = tmp_path / "metrics.csv"
    path.write_text("run,seed,env_steps,wall_time\n0,0,1000,1.0\n")
    assert row_costs.main([str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no column batch_steps" in err


def test_a_term_not_logged_is_named_and_the_rest_fitted(tmp_path):
    # The updates' cost is the same in every row (250 steps), as where it is not logged.
    path = write_metrics(tmp_path / "run", 30, cost, runs=1, update=250.0, missing_at=range(30))
    result = row_costs.fit(row_costs.row_table(path))
    assert result["constant"] == ["update_steps"] and result["dropped"] == 0
    assert result["coef"]["batch_steps"] == pytest.approx(0.016, rel=1e-6)
    assert result["intercept"] == pytest.approx(0.2 + 0.0017 * 250, abs=1e-6)
    assert "update_steps: not logged" in row_costs.describe(path, last=5)


def test_an_unreadable_clock_starts_a_new_process(tmp_path):
    path = write_metrics(tmp_path / "run", 30, cost, runs=1)
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    row = lines[11].split(",")  # data row 10
    row[head.index("wall_time")] = "nan"
    lines[11] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")
    table = row_costs.row_table(path)
    # Row 10 has no time and row 11's would be measured from it: each is taken as a
    # process's start, and rows 0, 9 (before the break) and 29 as starts or ends, so 25
    # rows are fitted and the fit is unmoved.
    assert len(table["seconds"]) == 25
    assert row_costs.fit(table)["r2"] == pytest.approx(1.0)


@pytest.mark.parametrize(
    "text, message",
    [("run: [1, 2\n", "malformed YAML in"), ("- x\n", "expected a mapping at the top level")],
)
def test_a_bad_config_beside_it_is_one_line_naming_the_file(tmp_path, capsys, text, message):
    good = write_metrics(tmp_path / "good", 30, cost, runs=1)
    bad = write_metrics(tmp_path / "bad", 30, cost, runs=1)
    (bad.parent / "config.yaml").write_text(text)
    assert row_costs.main([str(bad), str(good)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.count("\n") == 0 and message in err and str(bad.parent) in err
    assert str(good) in captured.out  # the next file is still read
