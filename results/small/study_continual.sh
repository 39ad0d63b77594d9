#!/usr/bin/env bash
# The continual study of results/small (issue 5): all ten methods on CW10, 1 seed, preset small, one CPU
# thread; ft, ewc, l2p-pt and L2M (with the paper's 100 identity keys) also score the 50 pre-training tasks
# before and after (the 'before' score is computed once and shared).
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
python continual.py --method ft --suite cw10 --preset small --eval-pretrain
python continual.py --method l2m --suite cw10 --preset small --eval-pretrain --identity-keys 100
for m in ewc l2p-pt; do python continual.py --method "$m" --suite cw10 --preset small --eval-pretrain; done
for m in l2m l2m-oracle ft-head ft-last+head l2p-pv2 l2p-pret l2; do
  python continual.py --method "$m" --suite cw10 --preset small
done
