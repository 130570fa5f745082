"""QMIX on hopper_3x1 with short episodes, two seeds: the learning test's run.

    python tests/learning_run.py OUT.json [episodes|rolling]

Run as a script by tests/test_learning.py so that XLA compiles it with its
optimisation passes (the suite compiles without them, under which this run is
several times slower). Writes the first iteration's training returns, taken at
epsilon = 1 (the uniformly random policy, measured in the same run), and the
greedy test returns of every evaluation. The second argument is ``train.collect``
(default episodes).
"""

import json
import sys
import time

import jax
import numpy as np

from mbvd_jax import config as C
from mbvd_jax.build import make_env
from mbvd_jax.core.program import make_train

TOTAL = 20_000  # env steps per seed
EVAL_FROM = 12_000  # greedy evaluations after each chunk from here on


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
                "eps_anneal_steps": TOTAL // 2,
                "target_update_episodes": 50,
                "collect": collect,
            },
            # A chunk of 5 iterations (8 episodes of at most 50 steps each).
            "run": {"log_every": 2_000, "eval_episodes": 16},
        }
    )
    env = make_env(cfg)
    trainer = make_train(cfg, env)
    ts = trainer.init()
    first, evals, key = None, [], jax.random.key(7)
    start = time.perf_counter()
    while int(np.min(np.asarray(ts.env_steps))) < TOTAL:
        ts, metrics = trainer.chunk(ts)
        if first is None:
            first = {k: np.asarray(metrics[k])[:, 0].tolist() for k in ("train_return", "epsilon")}
        steps = int(np.min(np.asarray(ts.env_steps)))
        if steps >= EVAL_FROM:
            key, k = jax.random.split(key)
            returns = np.asarray(trainer.evaluate(ts, k)).mean(axis=1)  # [seeds]
            evals.append({"env_steps": steps, "test_return": returns.tolist()})
    with open(out, "w") as f:
        wall = time.perf_counter() - start
        json.dump({"first_iteration": first, "evaluations": evals, "wall_s": wall}, f)


if __name__ == "__main__":
    main(*sys.argv[1:3])
