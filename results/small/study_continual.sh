#!/usr/bin/env bash
# The continual study of results/small (issue 5): all ten methods on CW10, 1 seed, preset small, one CPU
# thread; ft, ewc, l2p-pt and L2M (with 100 identity keys) also score the pre-training tasks before/after.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
for m in ft ewc l2p-pt; do python continual.py --method "$m" --suite cw10 --preset small --eval-pretrain; done
python continual.py --method l2m --suite cw10 --preset small --eval-pretrain --identity-keys 100
python continual.py --method all --suite cw10 --preset small   # the other methods; finished runs are kept
