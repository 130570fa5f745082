# Multi-agent discrete MuJoCo: ant_2x4 (31 atomic actions per joint, observation distance 1).
# Loaded by --env ant_2x4.
env:
  name: ant_2x4
  episode_limit: 1000
  num_bins: 31
  obs_k: 1
