#!/usr/bin/env bash
# The continual study of results/small: all ten methods on CW10 and on DMC6, preset small, one CPU
# thread per process, from the shipped base (results/small/model.pt). ft, ewc and L2M with the
# paper's 100 identity keys also score the pre-training tasks before and after (retention, at seed 0
# only: the 'before' score alone costs ~45 CPU-min a seed; it is computed once and shared by both
# suites). Runs go to
# results/small/runs/continual/<suite>/<method>/ (seed k > 0: continual-s<k>/); their small JSON
# outputs are committed as they finish, and a rerun skips every run whose results.json is there.
#   bash results/small/study_continual.sh [suite] [method ...]   # default: cw10 then dmc6, all methods
#   SEEDS="1 2" bash results/small/study_continual.sh cw10 l2m l2m-oracle l2p-pv2 ewc ft  # more seeds
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
root=results/small/runs/continual
base=(--pretrained results/small/model.pt)  # the shipped base, whatever runs/small/pretrain holds
suites=(cw10 dmc6)
[ $# -gt 0 ] && { suites=("$1"); shift; }
methods=("$@")
[ ${#methods[@]} -gt 0 ] || methods=(l2m+identity ft ewc l2p-pt l2m l2m-oracle l2 l2p-pret l2p-pv2
                                      ft-head ft-last+head)
for seed in ${SEEDS:-0}; do
  out=$root; [ "$seed" -gt 0 ] && out=$root-s$seed
  for suite in "${suites[@]}"; do
    # the base model's score on its pre-training tasks is one for every suite: continual.py checks
    # the file's key (checkpoint, episodes, seed, bf16) and recomputes it if another made it
    mkdir -p "$out/$suite"
    for f in "$out"/*/pretrain_before.json; do
      [ -f "$f" ] && [ ! -f "$out/$suite/pretrain_before.json" ] && cp "$f" "$out/$suite/"
    done
    for m in "${methods[@]}"; do
      run=(--suite "$suite" --out "$out" --seed "$seed" "${base[@]}")
      case "$m" in
        l2m+identity) python continual.py --method l2m "${run[@]}" --eval-pretrain \
                        --identity-keys 100 ;;
        ft|ewc) retain=(); [ "$seed" -eq 0 ] && retain=(--eval-pretrain)
                python continual.py --method "$m" "${run[@]}" "${retain[@]}" ;;
        *) python continual.py --method "$m" "${run[@]}" ;;
      esac
    done
  done
done
