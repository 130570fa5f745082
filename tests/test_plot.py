"""Learning curves from run directories: a PNG of the right size, and bad input."""

import csv

import numpy as np
import pytest
import yaml
from PIL import Image

from mbvd_jax import config as C
from mbvd_jax import plot
from mbvd_jax.cli import run_main


def fake_run(path, algo="qmix", env="hopper_3x1", sweep=None, seeds=3, evals=4):
    """A run directory as train() leaves it: config.yaml and metrics.csv.

    Seed s of sweep point p logs test return 10 * e + s + 100 * p at its e-th
    evaluation (every other log row), at env step 1000 * (e + 1) + s.
    """
    path.mkdir(parents=True)
    data = {"algo": algo, "env": {"name": env}, "train": {"seeds": seeds}}
    if sweep:
        data["sweep"] = sweep
    cfg = C.from_dict(data)
    (path / "config.yaml").write_text(yaml.safe_dump(C.to_dict(cfg)))
    keys = list(cfg.sweep)
    points = C.sweep_points(cfg)
    with (path / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "run",
                "seed",
                *keys,
                "env_steps",
                "episodes",
                "train_return",
                "test_return",
                "loss_td",
            ]
        )
        for e in range(2 * evals):
            for p, point in enumerate(points):
                for s in range(seeds):
                    run = p * seeds + s
                    test = f"{10 * (e // 2) + s + 100 * p:g}" if e % 2 else ""
                    w.writerow([run, s, *point.values(), 500 * (e + 1) + s, e, 1.0, test, 0.1])
    return path


def test_curves_are_the_median_and_quartiles_over_seeds(tmp_path):
    (curve,) = plot.read_curves(fake_run(tmp_path / "a"))
    assert curve.label == "QMIX hopper_3x1" and curve.seeds == 3
    # Returns at evaluation e are 10e + {0, 1, 2}: median 10e + 1, quartiles +-0.5.
    np.testing.assert_allclose(curve.median, [1, 11, 21, 31])
    np.testing.assert_allclose(curve.low, [0.5, 10.5, 20.5, 30.5])
    np.testing.assert_allclose(curve.high, [1.5, 11.5, 21.5, 31.5])
    np.testing.assert_allclose(curve.steps, [1001, 2001, 3001, 4001])


def test_sweep_points_are_separate_lines(tmp_path):
    run = fake_run(tmp_path / "s", algo="mbvd", sweep={"train.lr": [1e-4, 1e-3]}, seeds=2)
    curves = plot.read_curves(run)
    assert [c.label for c in curves] == [
        "MBVD hopper_3x1 (lr=0.0001)",
        "MBVD hopper_3x1 (lr=0.001)",
    ]
    np.testing.assert_allclose(curves[1].median - curves[0].median, 100)


def test_png_opens_with_the_figure_size(tmp_path, capsys):
    a = fake_run(tmp_path / "a")
    b = fake_run(tmp_path / "b", algo="vdn", sweep={"train.lr": [1e-4, 1e-3]})
    out = tmp_path / "fig" / "curves.png"
    assert run_main(plot.main, [str(a), str(b), "--out", str(out), "--title", "t"]) == 0
    assert "3 curves" in capsys.readouterr().err
    with Image.open(out) as img:
        assert img.format == "PNG"
        assert img.size == (round(plot.FIG_SIZE[0] * plot.DPI), round(plot.FIG_SIZE[1] * plot.DPI))
        assert np.asarray(img.convert("L")).std() > 0  # something was drawn


def test_a_curve_of_one_evaluation_is_drawn(tmp_path):
    # One evaluation: a single point, which a plain line would not draw. Matplotlib
    # centres a lone point in its axes (the legend goes to a corner), so the point
    # is looked for in the middle of the image, in the first line colour.
    run = fake_run(tmp_path / "r", seeds=1, evals=1)
    out = plot.plot_curves(plot.read_curves(run), tmp_path / "one.png")
    with Image.open(out) as img:
        rgb = np.asarray(img.convert("RGB")).astype(int)
    h, w = rgb.shape[:2]
    middle = rgb[int(0.35 * h) : int(0.65 * h), int(0.35 * w) : int(0.65 * w)]
    first_colour = np.array([0x1F, 0x77, 0xB4])  # matplotlib's C0
    assert (np.abs(middle - first_colour).sum(-1) < 60).sum() >= 10


@pytest.mark.parametrize(
    "case, needle",
    [
        ("missing", "not found"),
        ("no_config", "no config.yaml"),
        ("no_metrics", "has no metrics.csv"),
        ("no_tests", "has no test returns yet"),
        ("no_out", "--out"),
        ("bad_out", "unknown image format .txt; valid: "),
        ("out_is_dir", "is a directory"),
        ("out_under_a_file", "cannot make folder"),
    ],
)
def test_bad_input_is_one_line_exit_2(case, needle, tmp_path, capsys):
    run = tmp_path / "run"
    if case != "missing":
        fake_run(run)
    if case == "no_config":
        (run / "config.yaml").unlink()
    if case == "no_metrics":
        (run / "metrics.csv").unlink()
    if case == "no_tests":
        rows = (run / "metrics.csv").read_text().splitlines()
        (run / "metrics.csv").write_text(rows[0] + "\n")
    out = {
        "bad_out": tmp_path / "x.txt",
        "out_is_dir": tmp_path / "x.png",
        "out_under_a_file": tmp_path / "afile" / "x.png",
    }.get(case)
    (tmp_path / "afile").write_text("precious\n")
    if case == "out_is_dir":
        out.mkdir()
    # A folder still to be made: a refused command must not leave it behind.
    out = out or tmp_path / "new" / "x.png"
    argv = [str(run)] + ([] if case == "no_out" else ["--out", str(out)])
    assert run_main(plot.main, argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "x.png").is_file() and not (tmp_path / "x.txt").exists()
    assert not (tmp_path / "new").exists()
    assert (tmp_path / "afile").read_text() == "precious\n"


def test_win_rate_curves_and_report(tmp_path, capsys):
    """--metric test_win_rate reads that column: seed s wins (e + s) / 10 at evaluation e."""
    from mbvd_jax import report

    run = tmp_path / "results" / "smax_3m" / "qmix"
    run.mkdir(parents=True)
    cfg = C.from_dict({"algo": "qmix", "env": {"name": "smax_3m"}})
    (run / "config.yaml").write_text(yaml.safe_dump(C.to_dict(cfg)))
    lines = ["run,seed,env_steps,test_return,test_win_rate"]
    lines += [f"{s},{s},{1000 * e + s},{e},{(e + s) / 10}" for e in (1, 2) for s in range(3)]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    (curve,) = plot.read_curves(run, "test_win_rate")
    np.testing.assert_allclose(curve.median, [0.2, 0.3])
    out = tmp_path / "wins.png"
    assert run_main(plot.main, [str(run), "--out", str(out), "--metric", "test_win_rate"]) == 0
    assert out.is_file()
    argv = [str(tmp_path / "results"), "--out", str(tmp_path / "r"), "--reps", "50"]
    assert run_main(report.main, [*argv, "--metric", "test_win_rate"]) == 0
    text = (tmp_path / "r" / "summary.md").read_text()
    assert "Every figure below is of the test win rate." in text
    # Finals: the mean of the 2 evaluations, (1 + s + 2 + s) / 20 = 0.15, 0.25, 0.35.
    assert "| qmix | 3 | 2,000-2,002 | 0.25 [0.20, 0.30] |" in text
    capsys.readouterr()


def test_seed_lines_are_drawn_thin_under_the_median():
    plt = plot._pyplot()
    runs = (
        (np.array([1.0, 2, 3]), np.array([0.0, 1, 2])),
        (np.array([1.0, 2]), np.array([3.0, 4])),
    )
    curve = plot.Curve(
        "a", np.array([1.0, 2]), np.array([1.5, 2.5]), np.zeros(2), np.ones(2), 2, runs
    )
    fig, ax = plt.subplots()
    plot.draw_curves(ax, [curve])
    median, *seeds = ax.lines
    assert len(seeds) == 2 and all(line.get_linewidth() < median.get_linewidth() for line in seeds)
    np.testing.assert_array_equal(seeds[0].get_xdata(), [1, 2, 3])
    assert all(line.get_color() == median.get_color() for line in seeds)
    assert "each seed" in ax.get_ylabel()
    plt.close(fig)
    # Past SEED_LINES_UP_TO curves on one axes, the medians alone.
    fig, ax = plt.subplots()
    plot.draw_curves(ax, [curve] * (plot.SEED_LINES_UP_TO + 1))
    assert len(ax.lines) == plot.SEED_LINES_UP_TO + 1 and "each seed" not in ax.get_ylabel()
    plt.close(fig)
