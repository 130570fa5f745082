# Multi-agent discrete MuJoCo: halfcheetah_6x1 (31 atomic actions per joint, observation distance 1).
# Loaded by --env halfcheetah_6x1.
env:
  name: halfcheetah_6x1
  episode_limit: 1000
  num_bins: 31
  obs_k: 1
