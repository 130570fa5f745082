"""Learning on a real MuJoCo task: QMIX beats the random policy on hopper_3x1.

About 3 minutes on a 2-core CPU (177 s alone, 230 s in the suite on
2026-12-24). The whole training program runs (MJX physics, collection,
replay, normalisation, learner, target syncs); a break anywhere in it that
stops learning fails this test.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).parent / "learning_run.py"
SCORE_FROM = 12_000  # env steps per seed: chunks ending here or later score the run


@pytest.mark.parametrize(
    "collect",
    # Rolling collection (episodes that span iterations) must learn as well: slow, run
    # with -m slow (docs/benchmarks.md has its 2-core CPU figures).
    ["episodes", pytest.param("rolling", marks=pytest.mark.slow)],
)
def test_qmix_on_hopper_beats_the_random_policy_by_a_margin(tmp_path, collect):
    """Two seeds, 50-step episodes, 20k env steps per seed (tests/learning_run.py).

    The random policy is measured in the same run: the first iteration's 8
    episodes per seed are played at epsilon = 1. It falls after ~20 steps
    (results/random_policy.json: 18.5 over 64 full-length episodes; 13.6 over
    these 16). A trained hopper stays up the 50 steps:
    standing still scores 49.45 here (the zero-action policy,
    benchmarks/results/2026-12-23_cpu_rolling/learning), so the margin asked
    for is learning to stay up, not yet to hop. A seed's score is the mean of
    its training returns from 12k steps on, when epsilon has been at its floor
    of 0.05 (from 10k) for a whole chunk: 40 episodes per chunk and seed.
    Returns swing between chunks (in this run one seed's fell from 70 to 22
    over the last three), so the score takes every chunk of the window. On the
    2-core CPU the seeds scored 51.9 and 68.1, their greedy evaluations
    (16 episodes after each chunk) 45.2 and 67.7.
    """
    out = tmp_path / "learning.json"
    env = dict(os.environ)
    # The suite's XLA_FLAGS turn LLVM's optimisation passes off (conftest.py); without
    # them the hopper's step runs about 80x slower (2-core CPU), so this run has them.
    env["XLA_FLAGS"] = " ".join(
        f for f in env.get("XLA_FLAGS", "").split() if "xla_backend_optimization_level" not in f
    )
    # -P: the script's folder (tests/) not first on sys.path, so `envs` and
    # `mbvd_jax` come from the checkout as the user's would.
    run = subprocess.run(
        [sys.executable, "-P", str(SCRIPT), str(out), collect],
        env=env,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(out.read_text())
    first = result["first_iteration"]
    assert first["epsilon"] == [1.0, 1.0]
    random_return = float(np.mean(first["train_return"]))
    window = [c for c in result["chunks"] if c["env_steps"] >= SCORE_FROM]
    assert len(window) >= 3
    assert all(np.allclose(c["epsilon"], 0.05) for c in window)
    returns = np.array([c["train_return"] for c in window])  # [chunks, seeds]
    assert np.all(np.isfinite(returns))
    scores = returns.mean(axis=0)  # [seeds]
    print(f"random {random_return:.1f}, seeds' mean training returns from 12k steps {scores}")
    assert 5.0 < random_return < 35.0  # the random policy falls early
    assert np.median(scores) > max(2.5 * random_return, random_return + 25.0)
    assert np.min(scores) > random_return + 10.0
