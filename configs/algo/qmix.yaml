# QMIX: monotonic hypernetwork mixer on the state.
# Loaded by --algo qmix; the fields below are this algorithm's defaults.
algo: qmix
