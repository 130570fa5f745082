# Multi-agent discrete MuJoCo: walker2d_2x3 (31 atomic actions per joint, observation distance 1).
# Loaded by --env walker2d_2x3.
env:
  name: walker2d_2x3
  episode_limit: 1000
  num_bins: 31
  obs_k: 1
