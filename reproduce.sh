#!/usr/bin/env bash
# Every stage of the pipeline in order at one preset: collect -> pretrain -> finetune -> continual -> analyze.
#   bash reproduce.sh tiny    # minutes on 2 CPU cores: every stage end to end on small data and models
#   bash reproduce.sh small   # hours on 2 CPU cores: the study the README reports
#   bash reproduce.sh paper   # the paper's settings, for GPUs (use torchrun for pre-training, see README)
# Each stage skips what is already complete (datasets, finished runs), so a killed run resumes by
# running the same command again. Writes data/<preset>, runs/<preset>/{pretrain,finetune,continual}, results/<preset>.
set -euo pipefail
cd "$(dirname "$0")"
preset=${1:-tiny}
case "$preset" in tiny|small|paper) ;; *) echo "usage: bash reproduce.sh [tiny|small|paper]" >&2; exit 2 ;; esac
data=data/$preset
runs=runs/$preset
pre=$runs/pretrain
start=$(date +%s)
step() { echo; echo "== $* ($(( $(date +%s) - start )) s)"; }

step "1/5 data"
case "$preset" in
  tiny)   # scripted experts (random -> expert) for Meta-World, random behaviour for DMControl
          python collect.py --suite mt50 --policy scripted --episodes 4 --out "$data"
          python collect.py --suite dmc16 --policy random --episodes 1 --out "$data" ;;
  small)  python collect.py --suite mt50 --policy scripted --episodes 100 --out "$data"
          python collect.py --suite dmc16 --policy sac --preset small --out "$data" ;;
  paper)  python collect.py --suite mt50+dmc16 --policy sac --preset paper --out "$data" ;;
esac

step "2/5 pre-training on MT40 + DMC10"
resume=(); [ -f "$pre/ckpt.pt" ] && resume=(--resume)
python pretrain.py --suite mt40+dmc10 --preset "$preset" --data "$data" --out "$pre" "${resume[@]}"

step "3/5 single-task fine-tuning"
if [ "$preset" = tiny ]; then
  python finetune.py --method all --task hammer,cheetah-run --preset tiny
else
  python finetune.py --method all --suite cw10+dmc6 --preset "$preset"
fi

step "4/5 continual fine-tuning"
if [ "$preset" = tiny ]; then
  for m in l2m ft; do python continual.py --method "$m" --tasks hammer,push-wall --preset tiny; done
else
  for suite in cw10 dmc6; do
    for m in ft ewc l2p-pt; do   # these also score the pre-training tasks before and after
      python continual.py --method "$m" --suite "$suite" --preset "$preset" --eval-pretrain
    done
    # task-agnostic retention: L2M with 100 keys that mean 'no modulation'
    python continual.py --method l2m --suite "$suite" --preset "$preset" --eval-pretrain --identity-keys 100
    python continual.py --method all --suite "$suite" --preset "$preset"   # the rest (finished runs are kept)
  done
fi

step "5/5 tables and figures"
resamples=50000; [ "$preset" = tiny ] && resamples=2000
python analyze.py --runs "$runs" --out "results/$preset" --resamples "$resamples" \
  --tsne-checkpoint "$pre/ckpt.pt" --data "$data" $([ "$preset" = tiny ] && echo "--tsne-sequences 32")

echo
echo "done in $(( $(date +%s) - start )) s: tables and figures in results/$preset/"
ls "results/$preset"
