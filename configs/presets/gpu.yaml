# The protocol on a GPU, as the reproduction validated it (docs/results.md):
# 32 envs per seed, so an iteration collects 32 episodes per seed, then makes 32
# updates (still one update per collected episode; level with the paper's one
# env per seed in five seeds each on hopper_3x1 with 50-step episodes on the CPU,
# docs/results.md), and TD(lambda) targets with
# lambda 0.8. Collection is bound by the latency of a step, which barely grows
# with the batch, so more envs per seed is the lever for throughput: MBVD on
# halfcheetah_6x1 with 8 seeds x 32 envs did 28,179 env steps/s with learning
# on one H200 (fast_scan physics; docs/benchmarks.md). lambda 0.8 departs from
# the paper's one-step target: on halfcheetah_6x1 (5 seeds, H200, 0.45-0.83M
# env steps) QMIX, MBVD and VDN ended with median returns of +499, +74 and -32
# with it against -322, -181 and -170 without; only with it did any seed pass
# the zero-action policy (-0.3).
#   python -m mbvd_jax.train --env halfcheetah_6x1 --seeds 8 --config configs/presets/gpu.yaml
# The paper's target on a GPU: add --set train.td_lambda=0.
# Each evaluation's greedy episodes step in the env batch of the next chunk's
# collection (run.fused_eval): the same random numbers, without the latency-bound
# 1000 steps of a collection of their own (benchmarks/eval_cost.py).
train:
  envs_per_seed: 32
  td_lambda: 0.8
run:
  fused_eval: true
