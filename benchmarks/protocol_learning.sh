#!/usr/bin/env bash
# The paper's loop (one env per seed: one episode, then one gradient step) against the
# batched loop of the GPU preset (E envs per seed: E episodes, then E gradient steps), at
# the same env steps, at a size a 2-core CPU trains in minutes: QMIX on hopper_3x1 with
# 50-step episodes, five seeds, the paper's batch of 32 episodes and target copy every
# 200 episodes, TD(lambda) targets with lambda 0.8 (the GPU preset's, in both loops),
# greedy evaluations of 16 episodes every 2,500 steps; the random policy's return at the
# same episode limit; the report's IQM and probability of improvement of the batched loop
# over the paper's.
#
#     bash benchmarks/protocol_learning.sh OUT [SEEDS] [TOTAL_STEPS] [ENVS]
#
# (PYTHON=.venv/bin/python to use a venv not activated; ENVS defaults to 32, the GPU
# preset's; 67 minutes on a 2-core CPU at the defaults, 2026-12-24, the one-env loop the
# longest: 3,982 s, the 32-env one 751 s beside it.) OUT gets hopper_3x1/qmix_e1/ and
# hopper_3x1/qmix_e<ENVS>/ (each run's metrics.csv and config.yaml) with reproduce's
# record and log beside them, random_policy.json, and report/ (figure, summary.md,
# marl-eval JSON).
set -euo pipefail
out=${1:?usage: bash benchmarks/protocol_learning.sh OUT [SEEDS] [TOTAL_STEPS] [ENVS]}
seeds=${2:-5}
total=${3:-50000}
envs=${4:-32}
py=${PYTHON:-python}
work=$(mktemp -d)
mkdir -p "$out/hopper_3x1"
"$py" benchmarks/reproduce.py --env hopper_3x1 --algos qmix --seeds "$seeds" \
  --total-steps "$total" --envs-per-seed 1 "$envs" --eval-every 2500 --eval-episodes 16 \
  --set env.episode_limit=50 --set train.buffer_size=500 --set train.td_lambda=0.8 \
  --set train.eps_anneal_steps=$((total / 2)) --set train.target_update_episodes=200 \
  --set run.log_every=2500 --results "$out" --work "$work" \
  2>&1 | tee "$out/hopper_3x1/reproduce.log"
"$py" benchmarks/random_policy.py --envs hopper_3x1 --episodes 64 --episode-limit 50 \
  --out "$out/random_policy.json"
"$py" -m mbvd_jax.report "$out/hopper_3x1" --candidate "qmix_e$envs" --baseline qmix_e1 \
  --out "$out/report"
rm -rf "$work"
