# Multi-agent discrete MuJoCo: humanoid_17x1 (31 atomic actions per joint, observation distance 1).
# Loaded by --env humanoid_17x1.
env:
  name: humanoid_17x1
  episode_limit: 1000
  num_bins: 31
  obs_k: 1
