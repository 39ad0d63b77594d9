"""The hold study's tables (results/README.md, "The imitable hold"), from the committed runs:

    python results/hold/tables.py [--data data/small]   # --data: the data's action-repeat share

Each cell: success at the last step / at any step, the mean over the runs' last evaluations
(their episodes a task given in each table's header).
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import collect  # noqa: E402
import model as M  # noqa: E402
import pretrain  # noqa: E402

HERE = Path(__file__).resolve().parent
CW10 = collect.SUITES["cw10"]


def last(run: Path) -> dict | None:
    ev = pretrain.last_evaluation(run) if (run / "results.json").exists() else None
    return next(iter(ev["tasks"].values())) if ev else None


def cell(results: list) -> str:
    if not results:
        return "-"
    lastc = np.mean([r["success_rate"] for r in results])
    anyc = np.mean([r["success_rate_any"] for r in results])
    return f"{lastc:.2f} / {anyc:.2f}"


def runs_of(root: Path, folders: list, task: str) -> list:
    return [r for f in folders if (r := last(root / f / "ft" / task))]


def data_repeat(data: Path, task: str) -> float:
    """The share of the steps of the data's noise-free episodes whose tokenized action (64 bins,
    every dim) repeats the step before's: the policy's action-repeat share, on the data."""
    d = collect.load_dataset(data / "metaworld" / task, verify=False)
    m = d.meta
    eps = collect.noise_schedule(m["episodes"], m["noise_start"], m["noise_end"], m["noise_frac"])
    bins = M.MinMaxTokenizer().encode(torch.from_numpy(np.array(d.actions))).numpy()
    same = np.zeros(len(bins), bool)
    same[1:] = (bins[1:] == bins[:-1]).all(1)
    same[d.episode_starts] = False   # an episode's first step repeats nothing
    clean = np.flatnonzero(eps == 0)
    steps = [np.arange(d.episode_starts[e] + 1, d.episode_ends[e]) for e in clean]
    return float(same[np.concatenate(steps)].mean())


def table(title: str, rows: list, header: list) -> None:
    print(f"\n{title}\n\n| " + " | ".join(header) + " |\n|" + "---|" * len(header))
    for r in rows:
        print("| " + " | ".join(r) + " |")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--data", default=None)
    args = p.parse_args()
    probe = HERE / "probe"
    arms = [("A", "A"), ("B", "B"), ("C before the horizon rule", "C0"), ("C", "C")]
    d_arm = [f"D{s}" for s in ("", "-s1", "-s2")]
    tasks = ["push-v3", "push-wall-v3", "peg-unplug-side-v3"]
    table("The hold probe: single-task FT, seed 0, 40 episodes, fp32 training and acting",
          [[name] + [cell(runs_of(probe, [f], t)) for t in tasks] for name, f in arms],
          ["hold"] + tasks)
    runs = HERE / "runs"
    four = tasks + ["handle-press-side-v3"]
    c_arm = ["finetune", "finetune-s1", "finetune-s2"]
    table("C against D: single-task FT, 3 seeds, 10 episodes a task and seed",
          [["C (the CW10 runs below)"] + [cell(runs_of(runs, c_arm, t)) for t in four],
           ["D"] + [cell(runs_of(probe, d_arm, t)) for t in four]], ["hold"] + four)
    seeds = {"finetune": ["finetune", "finetune-s1", "finetune-s2"],
             "cosine": ["cosine", "cosine-s1", "cosine-s2"]}
    old = HERE.parent / "small" / "runs"
    rows = []
    for t in CW10 + ["mean"]:
        ts = CW10 if t == "mean" else [t]
        rows.append([t] + [cell([r for x in ts for r in runs_of(root, fs, x)]) for root, fs in (
            (old, seeds["finetune"]), (runs, seeds["finetune"]), (runs, seeds["cosine"]))])
    table("Single-task FT on CW10, 10 episodes a task and seed", rows,
          ["task", "data before (3 seeds)", "imitable hold (3 seeds)", "imitable hold, "
           "--lr-schedule cosine (3 seeds)"])
    six = ["push-v3", "push-wall-v3", "peg-unplug-side-v3", "push-back-v3", "shelf-place-v3",
           "hammer-v3"]
    rows = []
    for name, folder in (("0 (the paper's)", "history-drop-0"), ("0.5 (small's base)", "finetune"),
                         ("0.9", "history-drop-0.9")):
        res = [r for t in six for r in runs_of(runs, [folder], t)]
        repeat = np.mean([r["action_repeat"] for r in res]) if res else float("nan")
        rows.append([name, f"{repeat:.2f}", cell(res)] +
                    [cell(runs_of(runs, [folder], t)) for t in six])
    if args.data:
        rate = np.mean([data_repeat(Path(args.data), t) for t in six])
        rows.append(["the data", f"{rate:.2f}", "-"] + ["-"] * len(six))
    table("Copying the action history: FT seed 0 on six CW10 tasks, 2000 updates of 64 each arm, "
          "10 episodes a task", rows, ["--history-drop", "action repeat", "mean"] + six)


if __name__ == "__main__":
    main()
