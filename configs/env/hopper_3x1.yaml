# Multi-agent discrete MuJoCo: hopper_3x1 (31 atomic actions per joint, observation distance 1).
# Loaded by --env hopper_3x1.
env:
  name: hopper_3x1
  episode_limit: 1000
  num_bins: 31
  obs_k: 1
