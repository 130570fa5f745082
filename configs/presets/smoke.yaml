# Seconds-long plumbing check: short episodes, tiny batches.
env:
  episode_limit: 20
train:
  total_steps: 200
  batch_size: 2
  buffer_size: 8
run:
  log_every: 40
  eval_every: 100
  eval_episodes: 2
  save_every: 100
