#!/usr/bin/env bash
# The ablations of results/small, seed 0, one CPU thread per process, from the shipped base
# (results/small/model.pt). Each changes one default: L2M's on CW10 (section 3.4; appendices 'Query
# Representation Ablations', 'Alternative Modulators'; the pool size), LoRA's rank in the
# single-task study (appendix 'What rank is required in LoRA?') or its learning rate
# (lora-lr-scale-x: --lr-scale x instead of the small preset's 10, on two tasks of each suite), or
# the history dropout that fine-tuning inherits from the small base (0.5; history-drop-0: FT and
# LoRA without it, on CW10 and DMC6; not in the paper, whose base has none), or the updates per
# task (steps-2000: L2M with twice the small preset's 1000 per task; ft-steps-6000: single-task FT
# with three times its 2000, evaluated every 1000, on three CW10 and two DMC6 tasks), or the
# learning-rate schedule (ft-lr-schedule-cosine: single-task FT on CW10 with the rate decayed to 0
# over its updates, not the authors' constant one; lr-schedule-cosine: L2M on CW10, over each
# task's updates), or the state scale (ft-state-stats-task: FT on CW10 with states standardised by
# the task's own data, not the base's; ft-cosine+state-stats-task: both changes), or the optimizer
# (reset-optimizer: a new AdamW for every task; the authors keep one; this one, steps-2000 and
# query-layer-first on CW10 and DMC6). The defaults' runs are the continual and single-task studies'
# own. Each ablation has its folder, results/small/runs/ablations/<name>/; a rerun skips every run
# whose results.json is there.
#   bash results/small/study_ablations.sh [name ...]   # default: all, in the order below
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
out=results/small/runs/ablations
base=(--pretrained results/small/model.pt)  # the shipped base, whatever runs/small/pretrain holds
declare -A flags=(
  [query-token-action]="--query-token action"  [query-token-reward]="--query-token reward"
  [query-token-rtg]="--query-token rtg"  [query-token-state+action]="--query-token state+action"
  [query-token-state+rtg]="--query-token state+rtg"
  [query-layer-first]="--query-layer first"  [query-layer-middle]="--query-layer middle"
  [query-layer-last]="--query-layer last"  [query-history-1]="--query-history 1"
  [no-query-timestep]="--no-query-timestep"  [modulator-ia3]="--modulator ia3"
  [pool-size-10]="--pool-size 10"  [pool-size-60]="--pool-size 60"
  [steps-2000]="--steps 2000"  [reset-optimizer]="--reset-optimizer"
  [lr-schedule-cosine]="--lr-schedule cosine"
)
declare -A ft_flags=([ft-lr-schedule-cosine]="--lr-schedule cosine"
  [ft-state-stats-task]="--state-stats task"
  [ft-cosine+state-stats-task]="--lr-schedule cosine --state-stats task")
# the rest of L2M's: CW10 only. query-layer-first on DMC6 too: DMC6's queries are told apart worst
# at the start of an episode (results/small/query_separation.md), the first block's a little less
declare -A dmc6_too=([steps-2000]=1 [reset-optimizer]=1 [query-layer-first]=1)
names=("$@")
# not query-layer-middle: the small base has 2 blocks; its middle block (n_layer // 2) is the first
[ ${#names[@]} -gt 0 ] || names=(no-query-timestep modulator-ia3 query-layer-first query-token-rtg
  query-token-action query-token-state+rtg query-layer-last query-history-1 query-token-reward
  query-token-state+action pool-size-10 pool-size-60
  lora-rank-1 lora-rank-4 lora-rank-32 lora-rank-2 lora-rank-16 lora-lr-scale-30 lora-lr-scale-100
  history-drop-0 steps-2000 ft-steps-6000 ft-lr-schedule-cosine
  ft-state-stats-task ft-cosine+state-stats-task reset-optimizer lr-schedule-cosine)
for n in "${names[@]}"; do
  case "$n" in
    lora-rank-*) for suite in cw10 dmc6; do
                   python finetune.py --method lora --suite "$suite" --lora-rank "${n#lora-rank-}" \
                     --out "$out/$n" "${base[@]}"
                 done ;;
    ft-steps-6000)  # a probe: the curve at 1000..6000 updates says how many a task needs
      python finetune.py --method ft --steps 6000 \
        --tasks push-back-v3,shelf-place-v3,push-v3,cheetah-run,walker-walk \
        --out "$out/$n" "${base[@]}" ;;
    ft-*)  # the other single-task FT probes on CW10: one of ft_flags
      [ -n "${ft_flags[$n]:-}" ] || { echo "unknown ablation $n" >&2; exit 2; }
      # shellcheck disable=SC2086
      python finetune.py --method ft --suite cw10 ${ft_flags[$n]} --out "$out/$n" "${base[@]}" ;;
    lora-lr-scale-*)  # a probe: the first two tasks of CW10 and of DMC6
      python finetune.py --method lora --lr-scale "${n#lora-lr-scale-}" \
        --tasks hammer-v3,push-wall-v3,ball_in_cup-catch,cartpole-swingup \
        --out "$out/$n" "${base[@]}" ;;
    history-drop-0) for m in ft lora; do for suite in cw10 dmc6; do
                      python finetune.py --method "$m" --suite "$suite" --history-drop 0 \
                        --out "$out/$n" "${base[@]}"
                    done; done ;;
    *) [ -n "${flags[$n]:-}" ] || { echo "unknown ablation $n" >&2; exit 2; }
       suites=(cw10); [ -n "${dmc6_too[$n]:-}" ] && suites=(cw10 dmc6)
       for suite in "${suites[@]}"; do
         # shellcheck disable=SC2086
         python continual.py --method l2m --suite "$suite" ${flags[$n]} --out "$out/$n" "${base[@]}"
       done ;;
  esac
done
