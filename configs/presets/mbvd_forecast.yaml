# MBVD whose prior is trained by the balanced KL to the posterior alone: no
# reconstruction of the prior's inputs from its sample and no KL(prior || N(0, I)),
# the KL at a tenth so that the posterior does not collapse. On fixed halfcheetah
# episodes (CPU, 3000 world-model steps) this is the one setting measured whose
# prior forecasts better than "nothing changes": 0.54 and 0.55 of its error on
# two seeds, where the paper's losses end 3.2 and 5.0 times worse (docs/mbvd.md,
# "The world model on a latent space that holds still"). In training it does not
# forecast: at 1M steps (halfcheetah, ten seeds, H200) its returns are level with
# the paper's losses and its rollouts drift. On the CPU the TD gradient through
# the rollout is what keeps its prior from forecasting: with
# --set mbvd.td_through_prior=false as well, the forecast improves through a run
# (two seeds; docs/mbvd.md, "The world model in training"), and so it does on the
# GPU: at 1M steps (ten seeds, H100) its three-step rollout ends below "nothing
# changes" in 8 of 10 seeds, its returns still level with the paper's losses
# (docs/results.md, "the forecast setting without the TD gradient").
#   python -m mbvd_jax.train --env halfcheetah_6x1 --config configs/presets/mbvd_forecast.yaml
algo: mbvd
mbvd:
  w_rc_prior: 0.0
  w_kl: 0.1
  w_kl_std: 0.0
