#!/usr/bin/env bash
# The single-task study of results/small: the nine methods and the two multi-task baselines on all
# of CW10 and DMC6, preset small, one CPU thread per process, from the shipped base
# (results/small/model.pt). Runs go to results/small/runs/finetune/<method>/<task>/ (seed k > 0:
# finetune-s<k>/); their small JSON outputs are committed as they finish, and a rerun skips every
# run whose results.json is there.
#   bash results/small/study_finetune.sh [suite] [method ...]   # default: cw10 then dmc6, all eleven
#   SEEDS="1 2" bash results/small/study_finetune.sh ft lora adapters ia3 prompt-tuning  # more seeds
# STUDY_OUT=<folder> puts the runs elsewhere: a rerun on other data (e.g. DMC6 collected in fp32 on
# a CPU without AMX, results/small/runs/finetune-fp32-data) beside the committed runs.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
root=${STUDY_OUT:-results/small/runs/finetune}
base=(--pretrained results/small/model.pt)  # the shipped base, whatever runs/small/pretrain holds
suites=(cw10 dmc6)
case "${1:-}" in cw10|dmc6) suites=("$1"); shift ;; esac
methods=("$@")
[ ${#methods[@]} -gt 0 ] || methods=(ft lora adapters ia3 ft-last+head prompt-tuning prefix-tuning
                                      p-tuning-v2 ft-head ft-mt-pretrained ft-mt-scratch)
for seed in ${SEEDS:-0}; do
  out=$root; [ "$seed" -gt 0 ] && out=$root-s$seed
  for m in "${methods[@]}"; do
    case "$m" in
      ft-mt-*) python finetune.py --method "$m" --suite cw10+dmc6 --out "$out" "${base[@]}" \
                 --seed "$seed" ;;
      *) for suite in "${suites[@]}"; do
           python finetune.py --method "$m" --suite "$suite" --out "$out" "${base[@]}" --seed "$seed"
         done ;;
    esac
  done
done
