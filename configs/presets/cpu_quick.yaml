# A first run that finishes on a 2-core CPU in about 10 minutes: MBVD on
# halfcheetah_6x1 with the paper's 1000-step episodes, but fewer of them and
# smaller update batches. Learning curves worth reading need the GPU and the
# paper protocol (the defaults): see README.
env:
  name: halfcheetah_6x1
train:
  total_steps: 150000
  batch_size: 16
  buffer_size: 1000
  eps_anneal_steps: 50000
run:
  log_every: 10000
  eval_every: 50000
  eval_episodes: 2
  save_every: 50000
