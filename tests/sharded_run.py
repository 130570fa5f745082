"""Train the coordination game with 4 seeds, sharded over N (fake CPU) devices.

Run as a script so XLA_FLAGS can create the devices before JAX starts:
    XLA_FLAGS=--xla_force_host_platform_device_count=4 \
        python tests/sharded_run.py N OUT.npz [COLLECT]

COLLECT is ``train.collect`` (default episodes; rolling keeps each run's envs in the
carry, sharded with it).
"""

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import jax
import jax.numpy as jnp
import numpy as np
from toy_env import CoordinationGame

from mbvd_jax import config as C
from mbvd_jax.checkpoint import CheckpointManager
from mbvd_jax.core.program import make_train
from mbvd_jax.sharding import shard_runs


def devices_of(tree) -> set:
    return {d.id for leaf in jax.tree.leaves(tree) for d in leaf.sharding.device_set}


def same(a, b) -> bool:
    """Bitwise equal pytrees (PRNG keys compared through their data)."""
    data = lambda x: (
        jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    )
    return all(
        np.array_equal(np.asarray(data(x)), np.asarray(data(y)))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def save_and_restore(cfg, ts):
    """Round trip of a (sharded) carry through a checkpoint, restored into its own shardings."""
    with tempfile.TemporaryDirectory() as run_dir:
        with CheckpointManager(run_dir, cfg) as mngr:
            mngr.save(1, ts, {"note": "sharded"})
            mngr.wait()
        with CheckpointManager(run_dir, cfg, read_only=True) as mngr:
            _, restored, extra = mngr.restore(ts)
    assert extra["note"] == "sharded"
    return restored


def main(devices: int, out: str, collect: str = "episodes") -> None:
    cfg = C.from_dict(
        {
            "algo": "mbvd",
            # Raw states, as the other toy-game tests (test_program.py): normalised, one
            # run per device and four vmapped runs drifted 9e-3 apart in the kernel
            # over this run, past what the rounding bound below allows.
            "train": {
                "seeds": 4,
                "buffer_size": 64,
                "batch_size": 8,
                "normalize": False,
                # Episodes of 2 of 8 steps: every update takes the 2-step version (of
                # 2, 4 and 8), its choice made over the runs of every device.
                "length_buckets": 3,
                "collect": collect,
            },
            "run": {"log_every": 80, "devices": devices},
        }
    )
    trainer = make_train(cfg, CoordinationGame(episode_limit=8, terminate_at=2))
    assert trainer.learner.length_buckets == (2, 4)
    ts = shard_runs(trainer.init(), devices)
    placed = devices_of(ts)
    for _ in range(2):
        ts, metrics = trainer.chunk(ts)
    returns = trainer.evaluate(ts, jax.random.key(0))
    # A checkpoint of the sharded carry restores onto the same devices, bit for bit,
    # and training goes on from it exactly as from the live carry.
    restored = save_and_restore(cfg, ts)
    restored_equal = same(restored, ts)
    restored_devices = len(devices_of(restored))
    # Rolling envs stay on their runs' devices (each run's episodes in progress).
    rolling_devices = 0 if ts.rolling is None else len(devices_of(ts.rolling))
    kernel = ts.params["agent"]["params"]["encoder"]["kernel"]
    out_devices = len(kernel.sharding.device_set)
    kernel = np.asarray(kernel)
    # run.fused_eval's chunk on the sharded carry: its test episodes are the
    # evaluation of the carry it starts from, its training the plain chunk's.
    key = jax.random.key(3)
    wanted = jax.device_get(trainer.evaluate_stats(ts, key))
    fused_ts, _, played = trainer.chunk_eval(
        jax.tree.map(jnp.copy, ts), jax.random.split(key, cfg.train.seeds)
    )
    played = jax.device_get(played)
    # Bit for bit, but rolling envs' mean squared action: their test episodes sum it step
    # by step, evaluate_stats over the whole episode, so it agrees to float32 rounding.
    fused_equal = set(played) == set(wanted) and all(
        np.allclose(played[k], wanted[k], rtol=1e-6, atol=0)
        if collect == "rolling" and k == "action_sq"
        else np.array_equal(played[k], wanted[k])
        for k in wanted
    )
    fused_devices = len(devices_of(fused_ts))
    # chunk donates its input carry: each continuation consumes its own copy.
    next_live, _ = trainer.chunk(ts)
    next_restored, _ = trainer.chunk(restored)
    fused_trains_as_chunk = same(fused_ts, next_live)
    np.savez(
        out,
        devices_used=len(placed),
        kernel=kernel,
        loss=np.asarray(metrics["loss_td"]),
        returns=np.asarray(returns),
        out_devices=out_devices,
        restored_equal=restored_equal,
        restored_devices=restored_devices,
        resumed_equal=same(next_live, next_restored),
        update_steps=np.asarray(metrics["update_steps"]),
        fused_equal=fused_equal,
        fused_devices=fused_devices,
        fused_trains_as_chunk=fused_trains_as_chunk,
        rolling_devices=rolling_devices,
    )


if __name__ == "__main__":
    main(int(sys.argv[1]), *sys.argv[2:4])
