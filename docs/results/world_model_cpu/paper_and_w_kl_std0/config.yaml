algo: mbvd
env:
  name: halfcheetah_6x1
  episode_limit: 100
  num_bins: 31
  obs_k: 1
  physics: default
model:
  hidden_dim: 64
  mixer_embed_dim: 32
  hypernet_dim: 64
  mixer_init: pytorch
mbvd:
  horizon: 3
  latent_per_agent: 8
  mlp_dim: 128
  kl_alpha: 0.3
  posterior_input: target
  prior_input: sample
  fa_head: false
  prior_action_loss: ce
  w_rc: 1.0
  w_rc_prior: 1.0
  w_kl: 1.0
  w_kl_std: 1.0
  td_through_prior: true
  w_fa: 1.0
  horizon_mode: fixed
  max_horizon: 8
  horizon_target: 3.0
  horizon_estimate: error
  ensemble_size: 5
  w_horizon: 1.0
train:
  seeds: 2
  seed: 0
  total_steps: 40000
  envs_per_seed: 1
  batch_size: 32
  remat: false
  scan_unroll: 1
  target_scan: auto
  update_group: 0
  buffer_size: 5000
  lr: 0.0005
  rms_decay: 0.99
  rms_eps: 1.0e-05
  grad_clip: 10.0
  gamma: 0.99
  td_lambda: 0.8
  target_update_episodes: 200
  eps_start: 1.0
  eps_finish: 0.05
  eps_anneal_steps: 50000
  normalize: true
  state_dtype: float32
run:
  log_every: 2000
  eval_every: 10000
  eval_episodes: 4
  fused_eval: false
  save_every: 1000000
  keep_checkpoints: 3
  save_buffer: false
  tensorboard: false
  progress: false
  compile_cache: auto
  devices: 0
sweep:
  mbvd.w_kl_std:
  - 1.0
  - 0.0
