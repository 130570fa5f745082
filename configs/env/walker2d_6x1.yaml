# Multi-agent discrete MuJoCo: walker2d_6x1 (31 atomic actions per joint, observation distance 1).
# Loaded by --env walker2d_6x1.
env:
  name: walker2d_6x1
  episode_limit: 1000
  num_bins: 31
  obs_k: 1
