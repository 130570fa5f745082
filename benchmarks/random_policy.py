"""The returns of two fixed policies on each task: the results' reference lines.

    python benchmarks/random_policy.py --envs halfcheetah_6x1 hopper_3x1 --episodes 64

The random policy: every agent draws each joint's bin uniformly from the K bins
at every step (what epsilon-greedy with epsilon = 1 does at the start of
training). The zero-action policy: every joint's middle bin (torque exactly 0
for odd K) at every step. On halfcheetah uniform bins cost 0.1 x 6 joints x
E[u^2] = 0.213 per step in control alone (E[u^2] = (K + 1) / (3 (K - 1)) = 0.356
at K = 31), 213 per 1000 steps: a greedy policy can beat the random one by
that much without moving, so the second line says what moving is worth. Both
over whole episodes of the paper's 1000-step limit, from the same fresh reset
keys. Writes (or updates)
``results/random_policy.json``: {task: {mean, std, median, episodes,
mean_length, episode_limit, seed, zero_action: {mean, std, median,
mean_length}}}, which ``python -m mbvd_jax.report`` draws as dashed lines.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

import envs
from mbvd_jax.core.collect import collect
from mbvd_jax.core.slots import ActionSlots

ROOT = Path(__file__).resolve().parent.parent


class FixedBinAgent(nn.Module):
    """An agent network whose Q prefers bin ``favourite`` of every joint, whatever it
    sees: collection's greedy policy (epsilon 0) then plays that bin at every step,
    and its epsilon 1 draws every joint's bin uniformly. Both policies are thus run
    by the trainer's own rollout (mbvd_jax.core.collect), episode ends included."""

    num_actions: int
    joints: int
    favourite: int
    hidden_dim: int = 1

    @nn.compact
    def __call__(self, h, x):
        q = jnp.tile(jax.nn.one_hot(self.favourite, self.num_actions), self.joints)
        return h, jnp.broadcast_to(q, (*x.shape[:-1], q.shape[-1]))


def policy_returns(
    env, episodes: int, seed: int, zero: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths float32 [episodes] of uniformly random episodes (or, with
    ``zero``, of the middle bin everywhere), run as one batch."""
    joints = ActionSlots.from_env(env).joints
    agent = FixedBinAgent(env.num_actions, joints, favourite=env.num_actions // 2)
    epsilon = 0.0 if zero else 1.0
    run = jax.jit(lambda key: collect(env, agent, {}, None, epsilon, key, episodes)[1])
    stats = run(jax.random.key(seed))
    return np.asarray(stats.ret), np.asarray(stats.length)


def summary(ret: np.ndarray, length: np.ndarray) -> dict[str, float]:
    """Mean, std and median return and mean length of a batch of episodes."""
    return {
        "mean": round(float(ret.mean()), 3),
        "std": round(float(ret.std()), 3),
        "median": round(float(np.median(ret)), 3),
        "mean_length": round(float(length.mean()), 1),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--envs",
        nargs="+",
        default=["halfcheetah_6x1", "hopper_3x1", "walker2d_6x1", "humanoid_17x1"],
    )
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--episode-limit", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "results" / "random_policy.json"))
    args = p.parse_args(argv)
    out = Path(args.out)
    table = json.loads(out.read_text()) if out.is_file() else {}
    for name in args.envs:
        env = envs.make(name, episode_limit=args.episode_limit)
        t0 = time.time()
        table[name] = {
            **summary(*policy_returns(env, args.episodes, args.seed)),
            "episodes": args.episodes,
            "episode_limit": args.episode_limit,
            "seed": args.seed,
            "device": jax.devices()[0].device_kind,
            "zero_action": summary(*policy_returns(env, args.episodes, args.seed, zero=True)),
        }
        print(f"{name}: {table[name]} ({time.time() - t0:.0f} s)", flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(table, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
