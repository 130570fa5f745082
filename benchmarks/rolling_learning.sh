#!/usr/bin/env bash
# Rolling envs (train.collect=rolling) against episodes from reset, learning side by
# side at a size a 2-core CPU trains in minutes: QMIX on hopper_3x1 with 50-step
# episodes, five seeds, the learning test's settings (tests/learning_run.py), greedy
# evaluations of 16 episodes every 2,000 steps; the random policy's return at the same
# episode limit; the report's IQM and probability of improvement of rolling over
# episodes.
#
#     bash benchmarks/rolling_learning.sh OUT [SEEDS] [TOTAL_STEPS]
#
# (PYTHON=.venv/bin/python to use a venv not activated; about 16 minutes on a 2-core CPU.)
# OUT gets hopper_3x1/qmix_episodes/ and hopper_3x1/qmix_rolling/ (each run's
# metrics.csv and config.yaml) with reproduce's records and logs beside them,
# random_policy.json, and report/ (figure, summary.md, marl-eval JSON).
set -euo pipefail
out=${1:?usage: bash benchmarks/rolling_learning.sh OUT [SEEDS] [TOTAL_STEPS]}
seeds=${2:-5}
total=${3:-20000}
py=${PYTHON:-python}
work=$(mktemp -d)
mkdir -p "$out"
common=(
  --env hopper_3x1 --algos qmix --seeds "$seeds" --total-steps "$total"
  --envs-per-seed 8 --eval-every 2000 --eval-episodes 16
  --set env.episode_limit=50 --set train.batch_size=8 --set train.buffer_size=500
  --set train.eps_anneal_steps=$((total / 2)) --set train.target_update_episodes=50
  --set run.log_every=2000 --results "$out" --work "$work"
)
for mode in episodes rolling; do
  mkdir -p "$out/hopper_3x1"
  "$py" benchmarks/reproduce.py "${common[@]}" --set train.collect=$mode --tag "$mode" \
    2>&1 | tee "$out/hopper_3x1/reproduce_${mode}.log"
done
"$py" benchmarks/random_policy.py --envs hopper_3x1 --episodes 64 --episode-limit 50 \
  --out "$out/random_policy.json"
"$py" -m mbvd_jax.report "$out/hopper_3x1" --candidate qmix_rolling --baseline qmix_episodes \
  --out "$out/report"
rm -rf "$work"
