"""Seed sharding over devices: 4 seeds on 4 (fake CPU) devices = 4 seeds on one."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mbvd_jax.sharding import ShardingError, choose_device_count

SCRIPT = Path(__file__).parent / "sharded_run.py"


def test_device_count_choice():
    assert choose_device_count(8, 0, 4) == 4
    assert choose_device_count(6, 0, 4) == 3
    assert choose_device_count(5, 0, 4) == 1
    assert choose_device_count(8, 2, 4) == 2
    with pytest.raises(ShardingError, match="cannot be split evenly"):
        choose_device_count(6, 4, 4)
    with pytest.raises(ShardingError, match="only 4 devices"):
        choose_device_count(8, 8, 4)


# Minutes on a 2-core CPU (two training subprocesses); run with -m slow.
@pytest.mark.slow
@pytest.mark.parametrize("collect", ["episodes", "rolling"])
def test_four_devices_match_one(tmp_path, collect):
    env = {
        **os.environ,
        # The session's flags (conftest.py) and four CPU devices.
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4",
        "JAX_PLATFORMS": "cpu",
    }
    results = {}
    for devices in (1, 4):
        out = tmp_path / f"d{devices}.npz"
        subprocess.run(
            [sys.executable, str(SCRIPT), str(devices), str(out), collect],
            env=env,
            check=True,
            capture_output=True,
            text=True,
        )
        results[devices] = np.load(out)
    assert int(results[1]["devices_used"]) == 1
    assert int(results[4]["devices_used"]) == 4
    assert int(results[4]["out_devices"]) == 4  # the carry stays sharded across chunks
    for devices, r in results.items():
        # Checkpoints restore into the run's shardings and resume exactly.
        assert bool(r["restored_equal"]) and bool(r["resumed_equal"]), devices
        assert int(r["restored_devices"]) == devices
        # The fused evaluation plays on the sharded carry as on its own, and keeps it sharded.
        assert bool(r["fused_equal"]) and bool(r["fused_trains_as_chunk"]), devices
        assert int(r["fused_devices"]) == devices
        assert int(r["rolling_devices"]) == (devices if collect == "rolling" else 0)
        assert (r["update_steps"] == 2).all()  # the short version, chosen across devices
    # One run per device instead of four vmapped on one changes XLA's batching of
    # the float32 kernels, so values agree to rounding (amplified by training), not
    # bit for bit; greedy returns are identical. The losses of the last iterations
    # drifted apart by up to 5.3e-3 (relative) with the mixer's PyTorch-style init.
    np.testing.assert_allclose(results[4]["kernel"], results[1]["kernel"], atol=5e-5)
    np.testing.assert_allclose(results[4]["loss"], results[1]["loss"], rtol=1e-2, atol=1e-5)
    np.testing.assert_array_equal(results[4]["returns"], results[1]["returns"])
