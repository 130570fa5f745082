"""Train the coordination game with 4 seeds, sharded over N (fake CPU) devices.

Run as a script so XLA_FLAGS can create the devices before JAX starts:
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharded_run.py N OUT.npz
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import jax
import numpy as np
from toy_env import CoordinationGame

from mbvd_jax import config as C
from mbvd_jax.sharding import shard_runs
from mbvd_jax.trainer import make_train


def main(devices: int, out: str) -> None:
    cfg = C.from_dict(
        {
            "algo": "mbvd",
            "train": {"seeds": 4, "buffer_size": 64, "batch_size": 8},
            "run": {"log_every": 80, "devices": devices},
        }
    )
    trainer = make_train(cfg, CoordinationGame())
    ts = shard_runs(trainer.init(), devices)
    placed = {d.id for leaf in jax.tree.leaves(ts) for d in leaf.sharding.device_set}
    for _ in range(2):
        ts, metrics = trainer.chunk(ts)
    returns = trainer.evaluate(ts, jax.random.key(0))
    kernel = ts.params["agent"]["params"]["encoder"]["kernel"]
    np.savez(
        out,
        devices_used=len(placed),
        kernel=np.asarray(kernel),
        loss=np.asarray(metrics["loss_td"]),
        returns=np.asarray(returns),
        out_devices=len(kernel.sharding.device_set),
    )


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2])
