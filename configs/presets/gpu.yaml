# The paper protocol on a GPU with 32 envs per seed: an iteration collects 32
# episodes per seed, then makes 32 updates (still one update per collected
# episode). Collection is bound by the latency of a step, which barely grows
# with the batch, so more envs per seed is the lever for throughput: MBVD on
# halfcheetah_6x1 with 8 seeds x 32 envs did 28,179 env steps/s with learning
# on one H200 (fast_scan physics; docs/benchmarks.md).
#   python -m mbvd_jax.train --env halfcheetah_6x1 --seeds 8 --config configs/presets/gpu.yaml
train:
  envs_per_seed: 32
