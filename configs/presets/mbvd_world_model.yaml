# MBVD whose prior is trained as a world model only: the TD loss still reaches
# the posterior encoder and the aggregator, but not the prior through the
# rollout. With the paper's gradient path the imagined latents become TD
# features rather than predictions (docs/mbvd.md has the measurements).
#   python -m mbvd_jax.train --env halfcheetah_6x1 --config configs/presets/mbvd_world_model.yaml
algo: mbvd
mbvd:
  td_through_prior: false
