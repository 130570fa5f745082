# ablation: aggregate the real next-k global states.
# Loaded by --algo qmix_rs; the fields below are this algorithm's defaults.
algo: qmix_rs
mbvd:
  horizon: 3
  kl_alpha: 0.3
