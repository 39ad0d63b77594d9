"""The base's learning per CPU-hour (results/README.md, "Learning per CPU-hour of pre-training"):
the table and the figure from the committed arms of results/sweep/run.py.

    python results/sweep/tables.py      # -> results/sweep/sweep.md, results/sweep/sweep.png

CPU-hours: the arm's training time, summed from its metrics.jsonl (one thread an arm, two arms
side by side; evaluations not counted). Scores: MT40 success at the last step and DMC10 by the
paper's constants, means over the 50 tasks' 3 episodes each; IQM [95% CI] at the end.
"""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import analyze  # noqa: E402
import collect  # noqa: E402
import model as M  # noqa: E402
import pretrain  # noqa: E402

HERE = Path(__file__).resolve().parent


def arm(folder: Path) -> dict | None:
    cfg = json.loads((folder / "config.json").read_text())
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    losses, evals, t = [], [], 0.0
    for r in records:
        if "loss" in r:   # each log window's training seconds: its updates / its rate
            t += cfg["train"]["log_every"] / r["steps_per_s"]
            losses.append((r["step"], t / 3600, r["loss"]))
        elif "eval" in r:
            mt = [v["success_rate"] for k, v in r["tasks"].items() if collect.domain_of(k) ==
                  "metaworld"]
            dmc = [pretrain.task_score(k, v) for k, v in r["tasks"].items()
                   if collect.domain_of(k) == "dmcontrol"]
            evals.append({"step": r["step"], "cpu_h": t / 3600, "mt40": np.mean(mt),
                          "mt40_any": r["eval"]["metaworld_success_rate_any"],
                          "dmc10": np.mean(dmc), "mt_tasks": mt, "dmc_tasks": dmc})
    if not evals or evals[-1]["step"] != cfg["train"]["steps"]:
        return None   # still running
    size = cfg["run"]["model_size"]
    params = M.n_params(M.MDDT(M.config_for(size, state_dim=collect.STATE_DIM)))
    return {"name": folder.name, "size": size, "batch": cfg["train"]["batch_size"],
            "steps": cfg["train"]["steps"], "params": params, "losses": losses, "evals": evals}


def main():
    arms = [a for f in sorted(HERE.glob("*x*-b*")) if (a := arm(f))]
    rows = ["| model | params | batch | updates | sequences | CPU-h at the end | loss at the end |"
            " MT40 last step @ 1/4, 1/2, 3/4, 1 of the budget | DMC10 (paper constants) @ the same "
            "| MT40 any step at the end | MT40 IQM [95% CI] at the end | DMC10 IQM [95% CI] |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a in arms:
        end = a["evals"][-1]
        mt_ci = analyze.aggregate({i: [s] for i, s in enumerate(end["mt_tasks"])}, 10_000)
        dmc_ci = analyze.aggregate({i: [s] for i, s in enumerate(end["dmc_tasks"])}, 10_000)
        rows.append(
            f"| {a['size']} | {a['params'] / 1e6:.2f}M | {a['batch']} | {a['steps']:,} | "
            f"{a['steps'] * a['batch'] / 1e6:.1f}M | {end['cpu_h']:.2f} | "
            f"{np.mean([x[2] for x in a['losses'][-5:]]):.3f} | "
            + ", ".join(f"{e['mt40']:.2f}" for e in a["evals"]) + " | "
            + ", ".join(f"{e['dmc10']:.2f}" for e in a["evals"]) + f" | {end['mt40_any']:.2f} | "
            f"{mt_ci.iqm:.2f} [{mt_ci.low:.2f}, {mt_ci.high:.2f}] | "
            f"{dmc_ci.iqm:.2f} [{dmc_ci.low:.2f}, {dmc_ci.high:.2f}] |")
    (HERE / "sweep.md").write_text("\n".join(rows) + "\n")
    print("\n".join(rows))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    colors = {}
    for a in arms:
        c = colors.setdefault(a["size"], f"C{len(colors)}")
        style = dict(color=c, ls="-" if a["batch"] == 128 else "--", marker="o",
                     label=f"{a['size']}, batch {a['batch']}")
        axes[0].plot([e["cpu_h"] for e in a["evals"]], [e["mt40"] for e in a["evals"]], **style)
        axes[1].plot([e["cpu_h"] for e in a["evals"]], [e["dmc10"] for e in a["evals"]], **style)
        axes[2].plot([x[1] for x in a["losses"]], [x[2] for x in a["losses"]], color=c,
                     ls=style["ls"], lw=0.8, label=style["label"])
    for ax, title in zip(axes, ("MT40 success at the last step", "DMC10 normalized score "
                                "(paper constants)", "training loss")):
        ax.set(xlabel="CPU-hours of training", title=title)
    axes[2].set_ylim(top=3.0)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "sweep.png", dpi=110)


if __name__ == "__main__":
    main()
