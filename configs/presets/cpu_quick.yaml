# A first run that finishes on a 2-core CPU in about 10 minutes: MBVD on
# halfcheetah_6x1 with the paper's 1000-step episodes, but fewer of them and
# smaller update batches, and TD(lambda) targets (lambda 0.8, as the GPU preset):
# greedy returns -106, -169 and -151 at 50k, 100k and 150k env steps (seed 0,
# 2026-12-20, 518 s), above the random policy's -293; with the paper's one-step
# target -432, -516 and -722. Learning curves worth reading need the GPU and
# the paper protocol (the defaults): see README.
env:
  name: halfcheetah_6x1
train:
  total_steps: 150000
  batch_size: 16
  buffer_size: 1000
  eps_anneal_steps: 50000
  td_lambda: 0.8
run:
  log_every: 10000
  eval_every: 50000
  eval_episodes: 2
  save_every: 50000
