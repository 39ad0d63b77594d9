"""The rows of results/README's "The base in training": one a closed-loop evaluation in the
run's metrics.jsonl (pretrain.py logs one every --eval-every updates).

    python results/base/table.py                     # the shipped base, results/small/runs/pretrain
    python results/base/table.py --run results/base  # the run in training

loss: the mean of the logged losses over the 5K updates before the evaluation; MT40: the success
rate at the last step of each task (mean, and the IQM over tasks with its 95% CI), at any step, and
the tasks at 0 and at >= 0.5; DMC10: the normalized score by the paper's constants.
"""
import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))
import analyze  # noqa: E402
import collect  # noqa: E402
import plumbing  # noqa: E402
import pretrain  # noqa: E402


def mean_iqm(by_task: dict) -> str:
    ci = analyze.aggregate(by_task, 10_000)
    return "{:.2f}, {:.2f} [{:.2f}, {:.2f}]".format(analyze.pooled_mean(by_task), *ci)


def row(ev: dict, losses: list) -> str:
    mt = {t: [r["success_rate"]] for t, r in ev["tasks"].items()
          if collect.domain_of(t) == "metaworld"}
    dmc = {t: [pretrain.task_score(t, r)] for t, r in ev["tasks"].items() if t not in mt}
    any_step = np.mean([r["success_rate_any"] for t, r in ev["tasks"].items() if t in mt])
    last = np.array([s for s, in mt.values()])
    return (f"| {ev['step']:,} | {np.mean(losses):.3f} | {mean_iqm(mt)} | {any_step:.2f} | "
            f"{(last == 0).sum()} / {(last >= 0.5).sum()} | {mean_iqm(dmc)} |")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", default=str(HERE.parents[1] / "results/small/runs/pretrain"),
                   help="a pre-training run folder")
    lines = plumbing.read_jsonl(Path(p.parse_args().run) / "metrics.jsonl")
    print("| update | loss (mean of the 5K before) | MT40 last step: mean, IQM [95% CI] | "
          "MT40 any step | MT40 tasks at 0 / >= 0.5 | DMC10: mean, IQM [95% CI] |")
    print("|---|---|---|---|---|---|")
    for ev in (x for x in lines if "eval" in x):
        losses = [x["loss"] for x in lines if "loss" in x and ev["step"] - 5000 < x["step"]
                  <= ev["step"]]
        print(row(ev, losses))


if __name__ == "__main__":
    main()
