# Multi-agent discrete MuJoCo: ant_4x2 (31 atomic actions per joint, observation distance 1).
# Loaded by --env ant_4x2.
env:
  name: ant_4x2
  episode_limit: 1000
  num_bins: 31
  obs_k: 1
