# VDN: sum of agent utilities.
# Loaded by --algo vdn; the fields below are this algorithm's defaults.
algo: vdn
