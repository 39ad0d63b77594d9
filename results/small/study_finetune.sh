#!/usr/bin/env bash
# The single-task study of results/small (issue 4): all eleven methods, 1 seed, preset small, one CPU thread,
# on three tasks: hammer (CW10's first, hard), faucet-close (CW10, one a few hundred updates can learn, so
# that methods can differ) and cartpole-swingup (DMC6, with 100K-step SAC data).
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
tasks=hammer-v3,cartpole-swingup,faucet-close-v3
for t in hammer-v3 cartpole-swingup; do python finetune.py --method all --task "$t" --preset small; done
for m in ft-mt-pretrained ft-mt-scratch; do python finetune.py --method "$m" --task "$tasks" --preset small; done
python finetune.py --method all --task faucet-close-v3 --preset small
