# Multi-agent discrete MuJoCo: humanoid_9_8 (31 atomic actions per joint, observation distance 1).
# Loaded by --env humanoid_9_8.
env:
  name: "humanoid_9|8"
  episode_limit: 1000
  num_bins: 31
  obs_k: 1
