"""The results report: its statistics on hand-computed values, the marl-eval
layout, the command end to end, and bad input."""

import csv
import json
import sys

import numpy as np
import pytest
import yaml
from PIL import Image

from mbvd_jax import plot, report
from mbvd_jax.cli import UsageError, run_main


def write_run(path, evaluations, algo="qmix", task="hopper_3x1", eval_every=1000):
    """A run directory as train() leaves it, from {run id: [(env steps, test return), ...]},
    evaluated every ``eval_every`` env steps.

    Each evaluation row is preceded by a log row without a test return, as
    between two evaluations of a real run.
    """
    path.mkdir(parents=True)
    cfg = {
        "algo": algo,
        "env": {"name": task, "episode_limit": 1000},
        "train": {"seeds": 1},
        "run": {"eval_every": eval_every},
    }
    (path / "config.yaml").write_text(yaml.safe_dump(cfg))
    with (path / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "seed", "env_steps", "episodes", "train_return", "test_return"])
        count = max(len(e) for e in evaluations.values())
        for k in range(count):
            for run, series in evaluations.items():
                if k < len(series):
                    step, ret = series[k]
                    w.writerow([run, run, step - 50, k, -1.0, ""])
                    w.writerow([run, run, step, k, -1.0, f"{ret:g}"])
    return path


def test_iqm_is_the_mean_of_the_middle_half():
    # 8 seeds: scipy's 25% trimmed mean drops floor(8 / 4) = 2 at each end, so the
    # outlier 100 and the 1 go, with 2 and 7: (3 + 4 + 5 + 6) / 4 = 4.5.
    scores = np.array([7.0, 1, 100, 3, 5, 2, 6, 4])
    from rliable import metrics

    assert report.iqm(scores) == pytest.approx(4.5)
    assert metrics.aggregate_iqm(scores[:, None]) == pytest.approx(4.5)
    assert np.sort(scores)[2:6].mean() == pytest.approx(4.5)
    # 5 seeds: floor(5 / 4) = 1 dropped at each end: (2 + 3 + 4) / 3 = 3.
    assert report.iqm(np.array([1.0, 2, 3, 4, 100])) == pytest.approx(3.0)


def test_iqm_interval_is_repeatable_and_leaves_numpy_rng_alone():
    scores = np.array([7.0, 1, 100, 3, 5, 2, 6, 4])
    np.random.seed(123)  # noqa: NPY002
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    point, low, high = report.iqm_interval(scores, reps=200, seed=0)
    assert np.array_equal(np.random.get_state()[1], before)  # noqa: NPY002
    assert point == pytest.approx(4.5)
    assert 1.0 <= low <= point <= high <= 100.0 and low < high
    assert report.iqm_interval(scores, reps=200, seed=0) == (point, low, high)


@pytest.mark.parametrize(
    "x, y, expected",
    [
        ([5.0, 6, 7], [1.0, 2, 3], 1.0),  # every seed of x above every seed of y
        ([1.0, 2, 3], [5.0, 6, 7], 0.0),
        ([1.0, 2, 3], [1.0, 2, 3], 0.5),  # identical
        # Pairs (x, y): (1, 2) 0, (1, 3) 0, (4, 2) 1, (4, 3) 1: 2 of 4.
        ([1.0, 4], [2.0, 3], 0.5),
    ],
)
def test_probability_of_improvement(x, y, expected):
    p, low, high = report.probability_of_improvement(np.array(x), np.array(y), reps=200)
    assert p == pytest.approx(expected)
    assert 0.0 <= low <= p <= high <= 1.0
    if expected in (0.0, 1.0):
        # Every resample keeps the order, so the interval is the point.
        assert low == pytest.approx(expected) and high == pytest.approx(expected)


def test_grid_takes_each_seeds_last_evaluation_at_or_before_a_point():
    a = (np.array([100.0, 200, 300]), np.array([1.0, 2, 3]))
    b = (np.array([102.0, 205, 303, 400]), np.array([10.0, 20, 30, 40]))
    grid = report.evaluation_grid([a[0], b[0]])
    # Point e is the later of the two e-th steps, up to a's last evaluation (300):
    # at 303 a's value would be one it scored by 300 steps.
    np.testing.assert_array_equal(grid, [102, 205, 300])
    np.testing.assert_array_equal(report.align(*a, grid), [1, 2, 3])
    np.testing.assert_array_equal(report.align(*b, grid), [10, 20, 20])
    # A seed that lags: nothing before its first evaluation, then its latest one.
    late = (np.array([150.0, 250]), np.array([7.0, 8]))
    np.testing.assert_array_equal(report.align(*late, grid), [np.nan, 7, 8])
    # Seeds whose steps diverge (short episodes): the grid stops at the slowest
    # seed's last evaluation, not at the fastest seed's.
    fast = np.array([100.0, 300, 500, 700])
    slow = np.array([100.0, 200, 300, 400])
    np.testing.assert_array_equal(report.evaluation_grid([fast, slow]), [100, 300, 400])
    np.testing.assert_array_equal(
        report.align(*a, np.array([99.0, 100, 299, 1000])), [np.nan, 1, 2, 3]
    )
    # One evaluation each at unequal steps: the earliest last evaluation (267) comes
    # before the latest first (295); the one point is 295, where every seed has one.
    once = [np.array([267.0]), np.array([272.0]), np.array([295.0])]
    grid = report.evaluation_grid(once)
    np.testing.assert_array_equal(grid, [295])
    values = [report.align(s, np.array([float(i)]), grid) for i, s in enumerate(once)]
    np.testing.assert_array_equal(np.concatenate(values), [0, 1, 2])


def test_runs_evaluated_on_other_intervals_meet_at_the_same_steps(tmp_path):
    # One env per seed, evaluated every 5,000 steps to 55,000; 32 envs per seed every
    # 25,000, on 32,000-step chunks (32k, 64k, ...): marks 25,000, 50,000, ...
    e1 = write_run(
        tmp_path / "qmix_e1",
        {"0": [(5000 * e, float(e)) for e in range(1, 12)]},
        eval_every=5000,
    )
    e32 = write_run(
        tmp_path / "qmix_e32",
        {"0": [(32000 * e, 100.0 * e) for e in range(1, 27)]},
        eval_every=25000,
    )
    groups = report.group_seeds([*report.read_seeds(e1), *report.read_seeds(e32)])
    summary = report.summarize_task(groups["hopper_3x1"], "qmix_e1", "qmix_e32", reps=50)
    # The span both were evaluated in: from e32's first mark (25,000) to e1's last
    # evaluation (55,000); e32's evaluation at 64,000 (mark 50,000) is inside it.
    assert (summary.auc_from, summary.auc_until) == (25000, 55000)
    finals = {a.label: a.final[0] for a in summary.algos}
    # e1: its evaluations at 45k, 50k, 55k; e32: at 32k and 64k (marks 25k and 50k).
    assert finals == {"qmix_e1": pytest.approx(10.0), "qmix_e32": pytest.approx(150.0)}
    # AUC on the marks 25k, 30k, ..., 55k: e1 has 5, ..., 11; e32 100 until 50k, then 200.
    aucs = {a.label: a.auc[0] for a in summary.algos}
    assert aucs["qmix_e1"] == pytest.approx(8.0)
    assert aucs["qmix_e32"] == pytest.approx((5 * 100 + 2 * 200) / 7)
    # Spans that do not overlap: one point, the earliest last evaluation.
    grid = report.comparison_grid([np.array([1000.0, 2000]), np.array([5000.0, 6000])])
    np.testing.assert_array_equal(grid, [2000])
    np.testing.assert_array_equal(
        report.evaluation_marks(np.array([26328.0, 63503]), 25000), [25000, 50000]
    )
    np.testing.assert_array_equal(report.evaluation_marks(np.array([7.0]), None), [7])
    # One program evaluates all its runs once the slowest passed the mark: a run at
    # 83,546 when the slowest was at 56,950 was evaluated for the mark 50,000.
    fast, slow = np.array([35475.0, 83546]), np.array([26449.0, 56950])
    marks = report.program_marks([fast, slow], 25000)
    for m in marks:
        np.testing.assert_array_equal(m, [25000, 50000])
    # Spans that do not overlap: no comparison, and the summary says why.
    late = write_run(tmp_path / "late", {"0": [(60000.0, 5.0)]}, eval_every=5000)
    early = write_run(tmp_path / "mbvd", {"0": [(5000.0, 1.0)]}, algo="mbvd", eval_every=5000)
    groups = report.group_seeds([*report.read_seeds(early), *report.read_seeds(late)])
    summary = report.summarize_task(groups["hopper_3x1"], "mbvd", "late", reps=20)
    assert summary.comparisons == [] and "do not overlap" in summary.note


def test_curves_are_median_and_quartiles_on_the_grid():
    seeds = report.Seeds(
        task="t",
        label="qmix",
        steps=(np.array([100.0, 200]), np.array([101.0, 202]), np.array([99.0, 201, 300])),
        returns=(np.array([0.0, 10]), np.array([1.0, 11]), np.array([2.0, 12, 50])),
    )
    (curve,) = report.task_curves([seeds])
    assert curve.label == "qmix" and curve.seeds == 3
    # Each seed's own evaluations come along, the third's past the median's end.
    assert len(curve.runs) == 3
    np.testing.assert_array_equal(curve.runs[2][0], [99, 201, 300])
    np.testing.assert_array_equal(curve.runs[2][1], [2, 12, 50])
    # Up to the first seed's last evaluation (200): by then the other two had
    # been evaluated only once (their second evaluations came at 202 and 201).
    np.testing.assert_array_equal(curve.steps, [101, 200])
    # Values {0, 1, 2} then {10, 1, 2}: medians 1 and 2, quartiles halfway.
    np.testing.assert_allclose(curve.median, [1, 2])
    np.testing.assert_allclose(curve.low, [0.5, 1.5])
    np.testing.assert_allclose(curve.high, [1.5, 6])


def test_final_and_auc_from_a_metrics_csv(tmp_path):
    run = write_run(
        tmp_path / "results" / "hopper_3x1" / "qmix",
        {
            "0": [(1000, 10), (2000, 20), (3000, 30), (4000, 40)],
            "1": [(1001, 1), (2001, 2), (3001, 3)],
        },
    )
    (seeds,) = report.read_seeds(run)
    assert (seeds.task, seeds.label) == ("hopper_3x1", "qmix")
    np.testing.assert_array_equal(seeds.steps[1], [1001, 2001, 3001])
    np.testing.assert_array_equal(seeds.returns[0], [10, 20, 30, 40])
    summary = report.summarize_task([seeds], "qmix", "vdn", reps=200)
    (algo,) = summary.algos
    # Evaluated every 1000 steps: seed 1's evaluations at 1001, 2001, 3001 are those of
    # the marks 1000, 2000, 3000, as seed 0's at 1000, 2000, 3000.
    np.testing.assert_array_equal(seeds.marks[1], [1000, 2000, 3000])
    # Final: the mean of the last 3 evaluations up to the last mark both seeds reached
    # (3000): (10 + 20 + 30) / 3, seed 0's 40 at 4000 left out, and (1 + 2 + 3) / 3.
    np.testing.assert_allclose(algo.final, [20, 2])
    # AUC over the task grid [1000, 2000, 3000]: seed 0 has 10, 20, 30 there (its
    # evaluation at 4000 is past the last common mark), seed 1 has 1, 2, 3.
    np.testing.assert_allclose(algo.auc, [20, 2])
    assert (summary.auc_from, summary.auc_until, summary.auc_points) == (1000, 3000, 3)
    assert algo.steps_reached == (3001, 4000)
    assert summary.note == "no comparison: qmix is the only algorithm on this task"
    absent = report.summarize_task([seeds], "mbvd", "qmix", reps=200)
    assert absent.note == "no comparison: the candidate mbvd has no runs on this task"
    # One evaluation only: the final return is that evaluation.
    assert report.final_return(np.array([5.0])) == 5.0
    # Without a step bound, the last 3 of them all.
    assert report.final_return(np.array([10.0, 20, 30, 40])) == 30.0


def test_where_keeps_the_points_and_runs_of_a_field_value(tmp_path):
    """--where train.td_lambda=0.8: a sweep's point of that value, a run whose config
    has it, not a run whose config lacks the field; labels drop the field."""
    sweep = tmp_path / "qmix_lambda"
    sweep.mkdir()
    cfg = {"algo": "qmix", "env": {"name": "t"}, "sweep": {"train.td_lambda": [0.0, 0.8]}}
    (sweep / "config.yaml").write_text(yaml.safe_dump(cfg))
    (sweep / "metrics.csv").write_text(
        "run,seed,train.td_lambda,env_steps,test_return\n0,0,0,100,1\n1,0,0.8,100,2\n"
    )
    plain = write_run(tmp_path / "vdn", {"0": [(100, 3)]}, algo="vdn", task="t")
    old = write_run(tmp_path / "mbvd", {"0": [(100, 4)]}, algo="mbvd", task="t")
    cfg = yaml.safe_load((plain / "config.yaml").read_text())
    cfg["train"]["td_lambda"] = 0.8
    (plain / "config.yaml").write_text(yaml.safe_dump(cfg))
    where = {"train.td_lambda": 0.8}
    (point,) = report.read_seeds(sweep, "algo", where)
    assert point.label == "qmix" and [r.tolist() for r in point.returns] == [[2.0]]
    assert [s.label for s in report.read_seeds(plain, "algo", where)] == ["vdn"]
    assert report.read_seeds(old, "algo", where) == []
    assert [s.label for s in report.read_seeds(sweep, "algo", {"train.td_lambda": 0})] == ["qmix"]
    # The command: nothing matching is one line.
    code = run_main(
        report.main, [str(tmp_path), "--out", str(tmp_path / "o"), "--where", "train.lr=7"]
    )
    assert code == 2


def test_one_seed_in_two_directories_is_not_pooled(tmp_path, capsys):
    # Two programs of seeds 0-4 each start from the same networks and random
    # streams: pooling them under one label would count each seed twice.
    a = write_run(tmp_path / "qmix_lambda", {"0": [(100, 1)], "1": [(100, 2)]})
    b = write_run(tmp_path / "qmix_l08", {"1": [(100, 3)], "2": [(100, 4)]})
    sets = [*report.read_seeds(a, "algo"), *report.read_seeds(b, "algo")]
    assert [o[1] for s in sets for o in s.origins] == [0, 1, 1, 2]
    with pytest.raises(UsageError, match=r"seed 1 is in both .*qmix_lambda and .*qmix_l08"):
        report.group_seeds(sets)
    # Labelled by folder they are two algorithms; the command says it in one line.
    by_folder = report.group_seeds([*report.read_seeds(a), *report.read_seeds(b)])
    assert [g.label for g in by_folder["hopper_3x1"]] == ["qmix_l08", "qmix_lambda"]
    out = tmp_path / "o"
    args = [str(a), str(b), "--out", str(out), "--labels", "algo", "--reps", "10"]
    assert run_main(report.main, args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "seed 1" in err and "--labels folder" in err
    assert not (out / "summary.md").exists()


def test_labels_folders_sweep_points_and_algos(tmp_path):
    a = write_run(tmp_path / "qmix_e1", {"0": [(100, 1)]})
    b = write_run(tmp_path / "runs" / "h-qmix-1", {"1": [(100, 2)], "2": [(100, 3)]})
    by_folder = report.group_seeds([*report.read_seeds(a), *report.read_seeds(b)])
    assert [g.label for g in by_folder["hopper_3x1"]] == ["h-qmix-1", "qmix_e1"]
    sets = [*report.read_seeds(a, "algo"), *report.read_seeds(b, "algo")]
    (joined,) = report.group_seeds(sets)["hopper_3x1"]
    assert joined.label == "qmix" and len(joined.steps) == 3
    # A sweep: one label per point, its values joined without commas (marl-eval
    # refuses algorithm names with one).
    sweep = tmp_path / "mbvd"
    sweep.mkdir()
    cfg = {"algo": "mbvd", "env": {"name": "ant_2x4"}, "sweep": {"train.lr": [1e-4, 1e-3]}}
    (sweep / "config.yaml").write_text(yaml.safe_dump(cfg))
    (sweep / "metrics.csv").write_text(
        "run,seed,train.lr,env_steps,test_return\n0,0,0.0001,100,1\n1,0,0.001,100,2\n"
    )
    assert [g.label for g in report.read_seeds(sweep)] == ["mbvd[lr=0.0001]", "mbvd[lr=0.001]"]


def test_random_policy_applies_only_at_its_episode_limit():
    def seeds(limit):
        return report.Seeds("t", "qmix", (np.array([1.0]),), (np.array([0.0]),), frozenset([limit]))

    ref = {"mean": -3.0, "std": 1.0, "episodes": 64, "episode_limit": 1000}
    assert report.random_reference(ref, [seeds(1000)]) == (ref, "")
    assert report.random_reference(ref, [seeds(None)]) == (ref, "")  # a limit not recorded
    assert report.random_reference({"mean": 1.0}, [seeds(50)]) == ({"mean": 1.0}, "")
    assert report.random_reference(ref, [seeds(1000), seeds(50)]) == (
        None,
        "Random policy not shown: it was measured with 1000-step episodes, the runs use 50, 1000",
    )
    assert report.random_reference(None, [seeds(50)]) == (None, "")


def test_marl_eval_layout_of_two_seeds():
    groups = [
        report.Seeds(
            task="hopper_3x1",
            label="mbvd",
            steps=(np.array([100.0, 200, 300]), np.array([101.0, 203])),
            returns=(np.array([1.0, 5, 3]), np.array([2.0, 4])),
        )
    ]
    # Every run keeps the 2 evaluations all runs have; absolute_metrics holds each
    # run's best evaluation over all of its evaluations.
    assert report.marl_eval_data(groups) == {
        "MaMuJoCo-MJX": {
            "hopper_3x1": {
                "mbvd": {
                    "run_0": {
                        "step_0": {"step_count": 100, "return": [1.0]},
                        "step_1": {"step_count": 200, "return": [5.0]},
                        "absolute_metrics": {"return": [5.0]},
                    },
                    "run_1": {
                        "step_0": {"step_count": 101, "return": [2.0]},
                        "step_1": {"step_count": 203, "return": [4.0]},
                        "absolute_metrics": {"return": [4.0]},
                    },
                }
            }
        }
    }


def results_tree(root):
    """results/hopper_3x1/{mbvd,qmix}: 4 seeds each, every MBVD seed above every QMIX one.

    QMIX seed s returns 10 * e + s at evaluation e = 1..4 (steps 1000 e + s), MBVD
    100 more. Final (evaluations 2, 3, 4): QMIX 30 + s, MBVD 130 + s; AUC over all
    4 (the grid is the marks [1000, 2000, 3000, 4000]): QMIX 25 + s, MBVD 125 + s.
    """
    for algo, offset in (("qmix", 0), ("mbvd", 100)):
        write_run(
            root / "hopper_3x1" / algo,
            {str(s): [(1000 * e + s, 10 * e + s + offset) for e in range(1, 5)] for s in range(4)},
            algo=algo,
        )
    (root / "random_policy.json").write_text(
        json.dumps(
            {
                "hopper_3x1": {
                    "mean": 18.0,
                    "std": 2.5,
                    "episodes": 100,
                    "zero_action": {"mean": 9.25, "std": 0.5},
                }
            }
        )
    )
    return root


def test_command_writes_figure_summary_and_json(tmp_path, capsys):
    results = results_tree(tmp_path / "results")
    # A user's run directory beside the results, labelled by its folder's name.
    user = write_run(tmp_path / "runs" / "my_vdn", {"0": [(1000, 5), (2000, 6)]}, algo="vdn")
    out = tmp_path / "report"
    argv = [str(results), str(user), "--out", str(out), "--reps", "200"]
    assert run_main(report.main, argv) == 0
    assert "1 task figure(s)" in capsys.readouterr().err
    width, height = round(plot.FIG_SIZE[0] * plot.DPI), round(plot.FIG_SIZE[1] * plot.DPI)
    for name in ("hopper_3x1.png", report.TASKS_FIGURE):  # one task: one panel in both
        with Image.open(out / name) as img:
            assert img.format == "PNG" and img.size == (width, height)
    text = (out / "summary.md").read_text()
    # The VDN run ends at 2000: finals and AUCs are over the task grid's 2 points, up to
    # 2003. MBVD's finals (110 + s + 120 + s) / 2 = 115..118 (median 116.5, quartiles
    # 115.75 and 117.25), QMIX's 15..18; VDN's (5 + 6) / 2.
    assert "| mbvd | 4 | 4,000-4,003 | 116.50 [115.75, 117.25] |" in text
    assert "| qmix | 4 | 4,000-4,003 | 16.50 [15.75, 17.25] |" in text
    assert "| my_vdn | 1 | 2,000 | 5.50 [5.50, 5.50] | 5.50 [5.50, 5.50] |" in text
    assert "Final returns up to the evaluation mark at env step 2,000; AUC over 2 mark(s) " in text
    assert "| mbvd > qmix | 1.00 [1.00, 1.00] |" in text
    assert "| mbvd > my_vdn | 1.00 [1.00, 1.00] |" in text
    assert text.index("mbvd > qmix") < text.index("mbvd > my_vdn")  # the baseline first
    assert "Random policy: 18.00 ± 2.50 over 100 episodes." in text
    assert "Zero-action policy (every joint's middle bin): 9.25 ± 0.50 over 100 episodes." in text
    # Each seed's whole run, by its config seed: QMIX seed 3 ends at 4,003 with 43.
    assert "| qmix | 3 | 4,003 | 43.00 | 43.00 (4,003) |" in text
    assert "| my_vdn | 0 | 2,000 | 6.00 | 6.00 (2,000) |" in text
    data = json.loads((out / "marl_eval.json").read_text())
    tasks = data["MaMuJoCo-MJX"]
    assert set(tasks["hopper_3x1"]) == {"mbvd", "qmix", "my_vdn"}
    assert tasks["hopper_3x1"]["qmix"]["run_3"]["step_1"] == {"step_count": 2003, "return": [23.0]}


def test_summary_numbers_for_auc_over_the_whole_grid(tmp_path):
    results = results_tree(tmp_path / "results")
    out = tmp_path / "report"
    json_out = tmp_path / "elsewhere" / "m.json"
    argv = [str(results), "--out", str(out), "--reps", "200", "--json", str(json_out)]
    assert run_main(report.main, argv) == 0
    text = (out / "summary.md").read_text()
    assert "AUC over 4 mark(s) from 1,000 to 4,000." in text
    assert "| 131.50 [130.75, 132.25] | 126.50 [125.75, 127.25] | 131.50 [" in text
    assert json_out.is_file() and not (out / "marl_eval.json").exists()


@pytest.mark.parametrize(
    "case, needle",
    [
        ("missing", "not found"),
        ("a_file", "is a file, not a directory"),
        ("empty", "no metrics.csv in it or its sub-folders"),
        ("no_config", "has a metrics.csv but no config.yaml"),
        ("no_evaluations", "has no test returns yet"),
        ("out_under_a_file", "cannot make folder"),
        ("out_is_a_file", "is a file, not a folder"),
        ("random_missing", "--random"),
        ("random_bad", 'has no numeric "mean"'),
        ("zero_bad", '"zero_action" has no numeric "mean"'),
        ("unknown_candidate", "--candidate sac: no such algorithm"),
        ("no_rliable", 'pip install -e ".[report]"'),
    ],
)
def test_bad_input_is_one_line_exit_2(case, needle, tmp_path, capsys, monkeypatch):
    results = results_tree(tmp_path / "results")
    qmix = results / "hopper_3x1" / "qmix"
    target, extra = results, []
    out = tmp_path / "new" / "report"
    (tmp_path / "afile").write_text("precious\n")
    if case == "missing":
        target = tmp_path / "nowhere"
    if case == "a_file":
        target = tmp_path / "afile"
    if case == "empty":
        target = tmp_path / "empty"
        target.mkdir()
    if case == "no_config":
        (qmix / "config.yaml").unlink()
    if case == "no_evaluations":
        rows = (qmix / "metrics.csv").read_text().splitlines()
        # Only the log rows between evaluations, which have no test return.
        (qmix / "metrics.csv").write_text(
            "\n".join([rows[0], *(r for r in rows if r.endswith(","))]) + "\n"
        )
    if case == "out_under_a_file":
        out = tmp_path / "afile" / "report"
    if case == "out_is_a_file":
        out = tmp_path / "afile"
    if case == "random_missing":
        extra = ["--random", str(tmp_path / "none.json")]
    if case == "random_bad":
        (results / "random_policy.json").write_text('{"hopper_3x1": {"std": 1}}')
    if case == "zero_bad":
        (results / "random_policy.json").write_text(
            '{"hopper_3x1": {"mean": 1, "zero_action": {"mean": "x"}}}'
        )
    if case == "unknown_candidate":
        extra = ["--candidate", "sac"]
    if case == "no_rliable":
        monkeypatch.setitem(sys.modules, "rliable", None)
    argv = [str(target), "--out", str(out), "--reps", "200", *extra]
    assert run_main(report.main, argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    # A refused command makes no folder and writes nothing.
    assert not (tmp_path / "new").exists()
    assert (tmp_path / "afile").read_text() == "precious\n"


def test_the_tasks_figure_has_a_panel_per_task_in_shared_colours(tmp_path, monkeypatch):
    """Two tasks: one figure of two panels side by side; an algorithm keeps its colour
    across panels although the second task lacks one of the first's algorithms."""
    results = results_tree(tmp_path / "results")
    cheetah = {"0": [(1000, 1), (2000, 2)]}
    write_run(results / "halfcheetah_6x1" / "qmix", cheetah, algo="qmix", task="halfcheetah_6x1")
    drawn = []
    real = plot.draw_curves

    def record(ax, curves, title=None, references=(), metric="test_return", colors=None):
        drawn.append((title, {c.label: (colors or {}).get(c.label) for c in curves}))
        return real(ax, curves, title, references, metric, colors)

    monkeypatch.setattr(plot, "draw_curves", record)
    out = tmp_path / "report"
    assert run_main(report.main, [str(results), "--out", str(out), "--reps", "50"]) == 0
    with Image.open(out / report.TASKS_FIGURE) as img:
        assert img.size == (
            2 * round(plot.FIG_SIZE[0] * plot.DPI),
            round(plot.FIG_SIZE[1] * plot.DPI),
        )
    panels = dict(drawn[-2:])  # the tasks figure's two panels, after the per-task figures
    assert set(panels) == {"hopper_3x1", "halfcheetah_6x1"}
    assert panels["halfcheetah_6x1"]["qmix"] == panels["hopper_3x1"]["qmix"] is not None
    assert panels["hopper_3x1"]["mbvd"] != panels["hopper_3x1"]["qmix"]


def test_seed_rows_give_each_seeds_last_and_best_evaluation():
    seeds = report.Seeds(
        task="t",
        label="qmix",
        steps=(np.array([100.0, 200, 300]), np.array([105.0, 210])),
        returns=(np.array([1.0, 9, 3]), np.array([4.0, 2])),
        origins=(("runs/a", 7), ("runs/a", None)),
    )
    # The config seed where known (7), else the seed's index (1).
    assert report.seed_rows(seeds) == ((7, 300, 3.0, 9.0, 200), (1, 210, 2.0, 4.0, 105))
