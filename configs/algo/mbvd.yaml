# MBVD: QMIX whose mixer also sees k imagined latent steps.
# Loaded by --algo mbvd; the fields below are this algorithm's defaults.
algo: mbvd
mbvd:
  horizon: 3
  kl_alpha: 0.3
