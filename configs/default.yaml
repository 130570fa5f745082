# mbvd_jax: every config field with its default (paper hyperparameters).
# Override with --config FILE.yaml, --set section.key=value or --sweep.

# algorithm (see `mbvd_jax.core.algos.ALGOS`)
algo: mbvd

env:  # scenario
  # scenario name (see `envs.list_scenarios()`)
  name: halfcheetah_6x1
  # steps before an episode is truncated
  episode_limit: 1000
  # atomic actions per joint (K)
  num_bins: 31
  # observation distance in the joint graph
  obs_k: 1
  # physics profile: default (the scenario's), faithful, faithful_ls8 (the model's solver, 8 line-search trips), fast, fast_scan (fast with the solver loop as a scan), fast_rk4loop (fast with RK4's stages in a loop) or warp (MJX's Warp backend, needs warp-lang); envs.PROFILES lists them
  physics: default

model:  # networks
  # agent GRU hidden size (H)
  hidden_dim: 64
  # QMIX mixing embedding width
  mixer_embed_dim: 32
  # QMIX hypernetwork hidden width
  hypernet_dim: 64
  # initialisation of the QMIX hypernetworks: pytorch (kernel and bias uniform in +-1/sqrt(fan_in), as PyMARL's) or flax (LeCun normal, zero bias: a 6.6x larger initial gain from agent Qs to Q_tot; docs/results.md) (one of pytorch, flax)
  mixer_init: pytorch

mbvd:  # imagination
  # imagined rollout horizon k (fixed mode; swept, every run imagines the sweep's largest k and aggregates its own first k steps, as a rollout of k would) (sweepable)
  horizon: 3
  # latent size per agent z (joint latent n*z)
  latent_per_agent: 8
  # hidden width of the world-model MLPs (M)
  mlp_dim: 128
  # KL balancing: weight of the posterior side (sweepable)
  kl_alpha: 0.3
  # hidden states the posterior encodes (one of target, online)
  posterior_input: target
  # posterior latent the prior learns from: sample (paper) or mean (what rollouts feed it) (one of sample, mean)
  prior_input: sample
  # learn a feasible-action head and act on its mask in imagination
  fa_head: false
  # prior action reconstruction loss (one of ce, mse)
  prior_action_loss: ce
  # weight of the posterior reconstruction loss (sweepable)
  w_rc: 1.0
  # weight of the prior reconstruction loss (sweepable)
  w_rc_prior: 1.0
  # weight of the KL terms (sweepable)
  w_kl: 1.0
  # factor on KL(prior || N(0, I)) within the KL terms (it pulls imagined latents to 0) (sweepable)
  w_kl_std: 1.0
  # the prior predicts the latent's change: its mean is s_hat_{t-1}'s mean plus the network's output, so an untrained prior forecasts 'nothing changes' (a departure from the paper; docs/mbvd.md)
  prior_residual: false
  # TD loss trains the prior through the rollout (paper); false keeps it a pure world model
  td_through_prior: true
  # TD loss trains the posterior encoder through the rollout's start latents, or the real latents of qmix_ls (paper); false: the encoder learns from the world-model losses alone and, within the world model, the TD loss trains the aggregator (and the prior, unless td_through_prior is false)
  td_through_encoder: true
  # weight of the feasible-action loss (sweepable)
  w_fa: 1.0
  # fixed: every rollout imagines `horizon` steps (paper); adaptive: rollouts imagine `max_horizon` steps and each (episode, step) keeps those before its uncertainty estimate passes the threshold (docs/mbvd.md); mbvd only (one of fixed, adaptive)
  horizon_mode: fixed
  # adaptive mode only: steps every rollout imagines
  max_horizon: 8
  # adaptive mode only: mean chosen horizon over the batch's states; the threshold is the quantile of the estimates that gives it (1 to max_horizon) (sweepable)
  horizon_target: 3.0
  # adaptive mode only: uncertainty of an imagined step, error (a learned predictor of the imagination error) or ensemble (disagreement of prior mean heads) (one of error, ensemble)
  horizon_estimate: error
  # adaptive mode with horizon_estimate=ensemble only: prior mean heads
  ensemble_size: 5
  # adaptive mode only: weight of the uncertainty estimator's loss (sweepable)
  w_horizon: 1.0

train:  # training
  # independent seeds trained side by side (vmapped)
  seeds: 1
  # first seed; seed i of the run uses seed + i (a 32-bit PRNG seed: seed + seeds must not exceed 4294901760)
  seed: 0
  # env steps per seed
  total_steps: 2000000
  # parallel envs per seed (E); E episodes and E updates an iteration
  envs_per_seed: 1
  # episodes: each iteration runs its E envs from reset until every episode has ended (the longest sets the iteration's physics); rolling: each env keeps its episode across iterations and starts the next as soon as one ends, an iteration stores the episodes that ended in it (at least E over time, one gradient step per stored episode either way): less padding where episode lengths spread, episodes that span parameter updates (mbvd_jax/core/rolling.py) (one of episodes, rolling)
  collect: episodes
  # episodes per gradient step
  batch_size: 32
  # recompute the agent scan's activations in the backward pass instead of storing them: same gradients, less update memory (for many seeds on one card)
  remat: false
  # time steps per loop trip of the learner's agent scan and of its TD(lambda) targets' backward scan (lax.scan unroll): the same arithmetic in fewer sequential trips per update (rounding may differ), more update memory. 0: auto, 1 on a CPU (where more measured slower), 8 on other backends (an H200's 1000-step gradient 1.8x quicker)
  scan_unroll: 0
  # how the learner unrolls the target agent beside the online one: stacked (one vmapped scan of both parameter sets, one kernel chain) or paired (one scan, two carries: the target half keeps no activations and gets no backward pass); same results. auto: paired on a CPU, where it is faster, stacked on other backends (one of auto, stacked, paired)
  target_scan: auto
  # what runs inside the learner's agent time scan: cell (the agent network's whole step each trip, as collection runs it) or hoisted (only the GRU's recurrent product and gates; the encoder, the GRU's input products and the Q head run outside it as one matrix product each over all steps: a shorter sequential chain per update; on a CPU about the cell's gradient time, not yet timed on a GPU); same results up to rounding (one of cell, hoisted)
  agent_scan: cell
  # versions b of the gradient step, on the first ceil(T / 2^i) steps of a batch (i = b-1 .. 0); an update runs the shortest that holds every episode of every run's batch: the same losses (the rest is padding), less work where episodes end early; each version adds a gradient step's compile. 1: the whole T only; 0: 3 where episodes can end early (all robots but halfcheetah) and T >= 200, else 1
  length_buckets: 0
  # runs (sweep points x seeds) whose gradient steps run side by side, the rest waiting in a loop; must divide the runs. 0: all at once. Same results; the update's scratch memory grows with this, not with the runs (for many seeds on one card)
  update_group: 0
  # replay capacity in episodes
  buffer_size: 5000
  # RMSProp learning rate (sweepable)
  lr: 0.0005
  # RMSProp decay (alpha)
  rms_decay: 0.99
  # RMSProp epsilon
  rms_eps: 1.0e-05
  # global-norm gradient clip (sweepable)
  grad_clip: 10.0
  # discount (sweepable)
  gamma: 0.99
  # factor on the rewards in the TD targets; 1 is the paper's unscaled rewards. Q values and the TD loss are then in scaled units (returns in metrics.csv stay the env's); with MBVD it sets the TD loss's weight against the world model's in their one clipped gradient (sweepable)
  reward_scale: 1.0
  # TD(lambda) targets over the stored episode: 0 is the paper's one-step target, 1 the discounted return to the episode's end (bootstrapped there) (sweepable)
  td_lambda: 0.0
  # hard target update interval in episodes (sweepable)
  target_update_episodes: 200
  # epsilon at the start of annealing (sweepable)
  eps_start: 1.0
  # epsilon after annealing (sweepable)
  eps_finish: 0.05
  # env steps of linear epsilon annealing (sweepable)
  eps_anneal_steps: 50000
  # running mean/variance normalisation of the state, and so of the observations gathered from it (the paper: all state features normalised); statistics are checkpointed
  normalize: true
  # dtype of stored states in replay (one of float32, bfloat16, float16)
  state_dtype: float32

run:  # logging and saving
  # env steps per seed between log points (one jitted chunk)
  log_every: 10000
  # env steps per seed between greedy evaluations
  eval_every: 50000
  # greedy episodes per seed at each evaluation
  eval_episodes: 8
  # play each evaluation's greedy episodes in the env batch of the next chunk's iterations instead of on their own: the same random numbers (the same episodes where the env's arithmetic does not depend on the batch size, which MJX's does), nearly free on a GPU (an env step's time is mostly latency), about eval_episodes / envs_per_seed more collection per iteration on a CPU; evaluations where a checkpoint is saved or training ends play on their own
  fused_eval: false
  # env steps per seed between checkpoints
  save_every: 200000
  # checkpoints kept (latest N)
  keep_checkpoints: 3
  # include the replay buffer in checkpoints (exact resume)
  save_buffer: true
  # write TensorBoard event files
  tensorboard: true
  # show a progress bar
  progress: true
  # JAX persistent compilation cache: auto (user cache), none, or a directory
  compile_cache: auto
  # devices to shard the run axis over (0 = all local devices)
  devices: 0
  # store the training chunk as a serialized program in the compile cache folder, so a later process with the same program skips tracing and lowering it (single-device runs; mbvd_jax/program_store.py)
  program_store: false

# dotted sweepable field -> list of values, trained in one program, e.g.
#   sweep: {train.lr: [1.0e-4, 5.0e-4]}
sweep: {}
