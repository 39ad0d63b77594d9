#!/usr/bin/env bash
# Every stage of the pipeline in order at one preset: collect -> pretrain -> finetune -> continual -> analyze.
#   bash reproduce.sh tiny    # minutes on 2 CPU cores: every stage end to end on small data and models
#   bash reproduce.sh small   # hours on 2 CPU cores: the study the README reports
#   bash reproduce.sh paper   # the paper's settings, for GPUs (use torchrun for pre-training, see README)
# --preset P means the same in every stage: data in data/P, runs in runs/P/<stage>. Each stage skips
# what is already complete (datasets, finished runs), so a killed run resumes by running the same
# command again. The small study writes its runs into results/small/runs (committed, see README).
set -euo pipefail
cd "$(dirname "$0")"
preset=${1:-tiny}
case "$preset" in tiny|small|paper) ;; *) echo "usage: bash reproduce.sh [tiny|small|paper]" >&2; exit 2 ;; esac
start=$(date +%s)
step() { echo; echo "== $* ($(( $(date +%s) - start )) s)"; }

step "1/5 data"
case "$preset" in
  tiny)  # scripted experts (random -> expert) for Meta-World, random behaviour for DMControl
    python collect.py --suite mt50 --policy scripted --episodes 4 --preset tiny
    python collect.py --suite dmc16 --policy random --episodes 1 --preset tiny ;;
  small)  # holding scripted experts for Meta-World, the shipped SAC experts for DMControl
    python collect.py --suite mt50 --policy scripted --preset small
    python collect.py --suite dmc16 --policy expert --preset small ;;
  paper)
    python collect.py --suite mt50+dmc16 --policy sac --preset paper ;;
esac

step "2/5 pre-training on MT40 + DMC10"
resume=(); [ -f "runs/$preset/pretrain/ckpt.pt" ] && resume=(--resume)
if [ "$preset" = small ]; then   # the small base trains on both cores
  torchrun --standalone --nproc_per_node 2 pretrain.py --preset small "${resume[@]}"
else
  python pretrain.py --preset "$preset" "${resume[@]}"
fi

case "$preset" in
  tiny)
    step "3/5 single-task fine-tuning"
    python finetune.py --method all --tasks hammer,cheetah-run --preset tiny
    step "4/5 continual fine-tuning"
    for m in l2m ft; do python continual.py --method "$m" --tasks hammer,push-wall --preset tiny; done
    step "5/5 tables and figures"
    python analyze.py --runs runs/tiny --out results/tiny --resamples 2000 --data data/tiny \
      --tsne-checkpoint runs/tiny/pretrain/ckpt.pt --tsne-sequences 32 ;;
  small)  # the studies start from the shipped base (results/small/model.pt), as the README reports
    step "3-4/5 single-task and continual fine-tuning, and the ablations"
    python results/small/study.py
    step "5/5 tables and figures"
    cp runs/small/pretrain/{config.json,metrics.jsonl} results/small/runs/pretrain/
    python analyze.py --runs results/small/runs --out results/small --data data/small \
      --tsne-checkpoint results/small/model.pt ;;
  paper)
    step "3/5 single-task fine-tuning"
    python finetune.py --method all --suite cw10+dmc6 --preset paper
    step "4/5 continual fine-tuning"
    for suite in cw10 dmc6; do
      for m in ft ewc l2p-pt; do python continual.py --method "$m" --suite "$suite" --preset paper --eval-pretrain; done
      python continual.py --method l2m --suite "$suite" --preset paper --eval-pretrain --identity-keys 100
      python continual.py --method all --suite "$suite" --preset paper
    done
    step "5/5 tables and figures"
    python analyze.py --runs runs/paper --out results/paper --data data/paper \
      --tsne-checkpoint runs/paper/pretrain/ckpt.pt ;;
esac

echo
echo "done in $(( $(date +%s) - start )) s: tables and figures in results/$preset/"
