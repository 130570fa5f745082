"""QMIX on hopper_3x1 with short episodes, two seeds: the learning test's run.

    python tests/learning_run.py OUT.json [episodes|rolling]

Run as a script by tests/test_learning.py so that XLA compiles it with its
optimisation passes (the suite compiles without them, under which the hopper's
step runs about 80x slower). Writes the first iteration's training returns, taken at
epsilon = 1 (the uniformly random policy, measured in the same run), and, for
every chunk, the seeds' mean training return over its iterations with the
epsilon of its last iteration. The second argument is ``train.collect`` (default episodes).

The run's score is its own training episodes once epsilon has annealed to 0.05,
not separate greedy evaluations: on the 2-core CPU the physics compile is most of
this run's time (about 50 s for each program holding the hopper's step), and an
evaluation is a second such program; greedy evaluation has its own tests
(tests/test_evaluate.py, tests/test_program.py).
"""

import json
import sys
import time

import numpy as np

from mbvd_jax import config as C
from mbvd_jax.build import make_env
from mbvd_jax.core.program import make_train

TOTAL = 20_000  # env steps per seed
ANNEAL = TOTAL // 2  # epsilon reaches its floor here


def main(out: str, collect: str = "episodes") -> None:
    cfg = C.from_dict(
        {
            "algo": "qmix",
            "env": {"name": "hopper_3x1", "episode_limit": 50},
            "train": {
                "seeds": 2,
                "total_steps": TOTAL,
                "envs_per_seed": 8,
                "batch_size": 8,
                "buffer_size": 500,
                "eps_anneal_steps": ANNEAL,
                "target_update_episodes": 50,
                "collect": collect,
            },
            # A chunk of 5 iterations (8 episodes of at most 50 steps each).
            "run": {"log_every": 2_000},
        }
    )
    env = make_env(cfg)
    trainer = make_train(cfg, env)
    ts = trainer.init()
    first, chunks = None, []
    start = time.perf_counter()
    while int(np.min(np.asarray(ts.env_steps))) < TOTAL:
        ts, metrics = trainer.chunk(ts)
        returns, eps = np.asarray(metrics["train_return"]), np.asarray(metrics["epsilon"])
        if first is None:
            first = {"train_return": returns[:, 0].tolist(), "epsilon": eps[:, 0].tolist()}
        chunks.append(
            {
                "env_steps": int(np.min(np.asarray(ts.env_steps))),
                # [seeds]; under rolling envs an iteration may end no episode of a
                # run (its mean is NaN then), so the mean is over those that did.
                "train_return": np.nanmean(returns, axis=1).tolist(),
                "epsilon": eps[:, -1].tolist(),  # [seeds], the last iteration's
            }
        )
    with open(out, "w") as f:
        wall = time.perf_counter() - start
        json.dump({"first_iteration": first, "chunks": chunks, "wall_s": wall}, f)


if __name__ == "__main__":
    main(*sys.argv[1:3])
