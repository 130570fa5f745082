# Multi-agent discrete MuJoCo: ant_8x1 (31 atomic actions per joint, observation distance 1).
# Loaded by --env ant_8x1.
env:
  name: ant_8x1
  episode_limit: 1000
  num_bins: 31
  obs_k: 1
