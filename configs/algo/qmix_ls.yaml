# ablation: aggregate posterior latents of the real next k steps.
# Loaded by --algo qmix_ls; the fields below are this algorithm's defaults.
algo: qmix_ls
mbvd:
  horizon: 3
  kl_alpha: 0.3
