#!/usr/bin/env bash
# The single-task study of results/small (issue 4): all eleven methods, 1 seed, preset small, on the first
# two tasks of CW10 and two of DMC6 (the two with 100K-step SAC data), one CPU thread.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
tasks=hammer-v3,cartpole-swingup,push-wall-v3,reacher-easy
for t in hammer-v3 cartpole-swingup; do python finetune.py --method all --task "$t" --preset small; done
for m in ft-mt-pretrained ft-mt-scratch; do python finetune.py --method "$m" --task "$tasks" --preset small; done
for t in push-wall-v3 reacher-easy; do python finetune.py --method all --task "$t" --preset small; done
