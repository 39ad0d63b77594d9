"""Stage 5 of the L2M pipeline: the paper's tables and figures from the runs of stages 2-4.

    python analyze.py --runs runs --out results
    python analyze.py --runs runs --out results --resamples 5000          # faster, coarser intervals
    python analyze.py --runs runs --out results --tsne-checkpoint runs/pretrain/small/ckpt.pt --data data

Every run under --runs is found by what it wrote, not by where it lies (seeds and ablations live in
folders of their own choosing): a pre-training run is a `config.json` of pretrain.py (with `eval.json`
and `metrics.jsonl`), a single-task run an `eval.json` with a `method` (finetune.py), a continual run a
`results.json` (continual.py). Missing parts are reported one line each and left out.

Writes into --out, as Markdown and CSV: `pretrain`, `pretrain_per_task`, `single_task`, `single_task_per_task`,
`continual`, `continual_per_task`, `ablations`; as PNG: `pretrain_curves`, `single_task_<suite>`,
`score_vs_params`, `learning_curves_<suite>`, `continual_<suite>`, `pretrain_retention`,
`ablation_<stage>_<suite>_<method>_<field>`, `tsne_<layer>`. Each of them is written only when its runs exist.

Aggregates follow the paper (section 3, after Agarwal et al. 2021): the interquartile mean over tasks x
seeds with a 95% stratified bootstrap confidence interval (50K resamples). `iqm`, `bootstrap_iqms` and
`stratified_bootstrap_ci` are plain functions to import.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
from collections import Counter, defaultdict
from itertools import zip_longest
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np
import torch

import collect
import continual
import finetune
import model as M
import pretrain

# ----------------------------------------------------------------------------------------------------
# The paper's numbers (appendix tables 'Single-Task Fine-Tuning', 'Continual Fine-Tuning', 'Pre-training')

PAPER_SINGLE = {  # method: (CW10 success rate, CW10 mean reward, DMC6 normalized score, DMC6 mean reward)
    "ft": (0.83, 1449.15, 1.14, 832.46), "ft-last+head": (0.70, 1232.9, 0.69, 547.76),
    "ft-head": (0.03, 127.23, 0.08, 81.23), "adapters": (0.76, 1330.29, 0.85, 662.63),
    "lora": (0.75, 1319.89, 0.79, 616.8), "ia3": (0.64, 1131.7, 0.23, 195.95),
    "p-tuning-v2": (0.31, 556.97, 0.11, 102.33), "prefix-tuning": (0.12, 282.6, 0.12, 112.24),
    "prompt-tuning": (0.09, 178.25, 0.07, 76.27), "ft-mt-scratch": (0.85, 1476.61, 0.92, 648.49),
    "ft-mt-pretrained": (0.92, 1491.76, 1.04, 764.38),
}
PAPER_CONTINUAL = {  # method: (CW10 success, mean reward, forgetting, DMC6 normalized, mean reward, forgetting)
    "ft": (0.09, 234.57, 0.75, 0.27, 225.81, 0.83), "ft-last+head": (0.12, 266.59, 0.65, 0.25, 204.49, 0.51),
    "ft-head": (0.07, 95.34, 0.08, 0.06, 58.84, -0.02), "l2m-oracle": (0.77, 1294.72, 0.05, 0.70, 549.29, -0.02),
    "l2m": (0.65, 1136.17, 0.07, 0.56, 401.65, 0.11), "l2p-pv2": (0.40, 707.84, 0.03, 0.32, 271.39, 0.02),
    "l2p-pret": (0.34, 606.33, 0.01, 0.20, 182.33, -0.03), "l2p-pt": (0.23, 390.28, 0.11, 0.18, 158.09, -0.06),
    "ewc": (0.17, 257.48, 0.78, 0.30, 244.7, 0.49), "l2": (0.10, 237.07, 0.00, 0.20, 192.8, -0.01),
}
# the 40M model: MT40 success and DMC10 score from section 3.1's text (its table says 0.84 for DMC10)
PAPER_PRETRAIN = {"metaworld_success_rate": 0.60, "dmcontrol_normalized_score": 0.94, "mean_return": 983.92}
PAPER_FRACTION = {"ft": 1.0, "adapters": 0.021, "lora": 0.01, "ia3": 0.0021, "prompt-tuning": 0.0021}  # section 3.2
PAPER_SUITES = ("cw10", "dmc6")  # the fine-tuning suites, the columns of the paper's tables

# Config fields an ablation changes (DESIGN section 9). A run whose fields differ from the defaults is
# labelled with them, e.g. 'lora [lora_rank=4]'. 'pretrained' (the base checkpoint) is no config field:
# its default is the one most runs of a stage started from.
ABLATIONS = ("lora_rank", "lora_targets", "adapter_reduction", "prompt_length", "modulator", "pool_size",
             "query_token", "query_layer", "query_history", "ewc_lambda", "identity_keys", "pretrained")
DEFAULTS = {f.name: f.default for cls in (finetune.FinetuneConfig, continual.ContinualConfig)
            for f in dataclasses.fields(cls) if f.name in ABLATIONS}
MEASURE = {"metaworld": "success rate", "dmcontrol": "normalized score"}

# ----------------------------------------------------------------------------------------------------
# Statistics: IQM with stratified bootstrap confidence intervals (Agarwal et al. 2021, the paper's choice)


def _trimmed_rows(x: np.ndarray) -> np.ndarray:
    """The IQM of each row of x (k, n): sort, drop int(n / 4) values at each end (scipy's trim_mean), mean."""
    n = x.shape[-1]
    cut = int(0.25 * n)
    return np.sort(x, axis=-1)[..., cut:n - cut].mean(-1)


def iqm(scores) -> float:
    """Interquartile mean of all scores (any shape, e.g. tasks x seeds): scipy.stats.trim_mean(x, 0.25)."""
    x = np.concatenate([np.ravel(v) for v in scores.values()]) if isinstance(scores, dict) else np.ravel(scores)
    return float(_trimmed_rows(np.asarray(x, float)[None])[0])


def _strata(scores_by_task) -> list[np.ndarray]:
    """dict task -> seeds, or a 2-D array tasks x seeds -> one array per task, NaNs (no score) dropped."""
    if not isinstance(scores_by_task, dict):
        scores_by_task = dict(enumerate(np.atleast_2d(np.asarray(scores_by_task, float))))
    rows = [np.ravel(np.asarray(r, float)) for r in scores_by_task.values()]
    return [r[~np.isnan(r)] for r in rows if (~np.isnan(r)).any()]


def bootstrap_iqms(scores_by_task, resamples: int = 50_000, seed: int = 0) -> np.ndarray:
    """The IQM of `resamples` stratified resamples: every task keeps its own number of seeds, drawn with
    replacement from its own seeds only (tasks may have different numbers of seeds). Vectorised: one
    (chunk, n) index array per chunk of resamples; chunks bound memory to ~32 MB of indices."""
    strata = _strata(scores_by_task)
    values = np.concatenate(strata)
    sizes = np.array([len(s) for s in strata])
    start = np.repeat(np.cumsum(sizes) - sizes, sizes)  # slot j draws from its task's block [start, start + size)
    size = np.repeat(sizes, sizes)
    rng, n = np.random.default_rng(seed), len(values)
    out, chunk = np.empty(resamples), max(1, (1 << 22) // n)
    for i in range(0, resamples, chunk):
        m = min(chunk, resamples - i)
        out[i:i + m] = _trimmed_rows(values[start + rng.integers(0, size, size=(m, n))])
    return out


def stratified_bootstrap_ci(scores_by_task, resamples: int = 50_000, alpha: float = 0.05, seed: int = 0):
    """(low, high): the percentile interval of the stratified bootstrap IQMs, 95% for alpha 0.05."""
    return tuple(float(q) for q in np.percentile(bootstrap_iqms(scores_by_task, resamples, seed),
                                                 [100 * alpha / 2, 100 * (1 - alpha / 2)]))


def aggregate(by_task: dict, resamples: int):
    """(IQM, low, high) over tasks x seeds, or None without scores. With one seed per task a stratified
    bootstrap has nothing to resample (its interval is the point), so then the tasks are resampled."""
    strata = _strata(by_task)
    if not strata:
        return None
    point = iqm(np.concatenate(strata))
    groups = strata if any(len(s) > 1 for s in strata) else [np.concatenate(strata)]
    return (point, *stratified_bootstrap_ci(groups, resamples))


# ----------------------------------------------------------------------------------------------------
# Reading the runs

def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):  # missing, or half-written by a killed process
        return None


def read_metrics(path: Path) -> list[dict]:
    """metrics.jsonl as a list of records; a torn last line (a killed run) is skipped."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except ValueError:
            pass
    return records


def task_score(r: dict):
    """The paper's per-task measure: success rate on Meta-World, normalized score on DMControl (None: none)."""
    return r.get("success_rate", r.get("normalized_score"))


def nan(x) -> float:
    return float("nan") if x is None else float(x)


def suite_of(task: str) -> str:
    return next(s for s in ("cw10", "dmc6", "mt40", "dmc10") if task in collect.SUITES[s])


def seeds_text(by_task: dict) -> str:
    n = sorted({len(v) for v in by_task.values()})
    return str(n[0]) if len(n) == 1 else f"{n[0]}-{n[-1]}"


def label_of(method: str, variant: tuple) -> str:
    show = lambda k, v: (Path(v).parent.name or v) if k == "pretrained" else v  # a checkpoint by its run folder
    return method + (" [" + ", ".join(f"{k}={show(k, v)}" for k, v in variant) + "]" if variant else "")


def find_runs(root: Path, notes: list) -> dict:
    """Every run under root: {'pretrain': [...], 'single': [...], 'continual': [...]} of plain dicts."""
    runs = {"pretrain": [], "single": [], "continual": []}
    for cfg_path in sorted(root.rglob("config.json")):
        cfg = read_json(cfg_path) or {}
        if cfg.get("train", {}).get("model_size") in M.SIZES:  # finetune/continual sub-runs say 'custom'
            run = cfg_path.parent
            runs["pretrain"].append(dict(name=str(run.relative_to(root)), cfg=cfg, eval=read_json(run / "eval.json"),
                                         metrics=read_metrics(run / "metrics.jsonl")))
    for path in sorted(root.rglob("eval.json")):
        ev = read_json(path)
        if not ev or "method" not in ev:
            continue
        run = path.parent
        ckpt = run / "finetuned.pt"  # the only record of the FinetuneConfig (lora_rank, ...) and of the base
        state = torch.load(ckpt, map_location="cpu", mmap=True, weights_only=True) if ckpt.exists() else {}
        config = dict(state.get("finetune", {}))
        if state.get("pretrained", {}).get("path"):
            config["pretrained"] = os.path.normpath(state["pretrained"]["path"])
        seed = ((read_json(run / "config.json") or {}).get("train", {})).get("seed", config.get("seed", 0))
        curve = [(r["step"], r["tasks"]) for r in read_metrics(run / "metrics.jsonl") if "tasks" in r]
        for task, r in ev.get("tasks", {}).items():
            runs["single"].append(dict(method=ev["method"], task=task, suite=suite_of(task), seed=seed, config=config,
                                       score=nan(task_score(r)), ret=r["return"], fraction=ev.get("trainable_fraction"),
                                       curve=[(s, nan(task_score(t[task]))) for s, t in curve if task in t], path=run))
    for path in sorted(root.rglob("results.json")):
        res = read_json(path)
        if not res or "matrix" not in res:
            continue
        tasks = res["tasks"]
        config = dict(res.get("config", {}))
        if res.get("pretrained"):
            config["pretrained"] = os.path.normpath(res["pretrained"])
        final = np.array(res["matrix"], dtype=float)[-1]  # None (no normalized score) becomes NaN
        # the same matrix in returns, from each task's done.json: forgetting that success rates of 0 cannot show
        done = [read_json(path.parent / f"{i + 1:02d}-{t}" / "done.json") or {} for i, t in enumerate(tasks)]
        ret_forgetting = (float(continual.forgetting([[d["eval"]["tasks"][t]["return"] for t in tasks]
                                                      for d in done]).mean())
                          if all("eval" in d for d in done) else None)
        suite = next((s for s, ts in collect.SUITES.items() if ts == tasks), path.parent.parent.name)  # or --tasks
        runs["continual"].append(dict(
            method=res["method"], suite=suite,
            seed=config.get("seed", 0), config=config, tasks=tasks, final=dict(zip(tasks, final)),
            forgetting={t: nan(res["forgetting"][t]) for t in tasks}, ret=res.get("mean_return"),
            fraction=res.get("trainable_fraction"), before=res.get("pretrain_before"), after=res.get("pretrain_after"),
            ret_forgetting=ret_forgetting,
            path=path.parent))
    for done in sorted(root.rglob("done.json")):  # continual.py writes one per finished task
        run = done.parent.parent
        if not (run / "results.json").exists() and done.parent.name.startswith("01-"):
            n = len(list(run.glob("*/done.json")))
            notes.append(f"incomplete: {run}: {n} task(s) done, no results.json yet (continual.py resumes it)")
    for stage in ("single", "continual"):  # label each run by the ablation settings it changed
        bases = Counter(r["config"]["pretrained"] for r in runs[stage] if "pretrained" in r["config"])
        defaults = {**DEFAULTS, "pretrained": bases.most_common(1)[0][0] if bases else None}
        seen = {}
        for r in runs[stage]:
            r["settings"] = {k: r["config"].get(k, defaults.get(k)) for k in ABLATIONS}  # absent: the default
            r["variant"] = tuple((k, v) for k, v in r["settings"].items() if v != defaults.get(k))
            r["label"] = label_of(r["method"], r["variant"])
            key = (r["label"], r.get("task", r["suite"]), r["seed"])
            if key in seen:
                notes.append(f"duplicate: {r['path']} repeats {seen[key]} ({' '.join(map(str, key))}); left out")
                r["duplicate"] = True
            seen.setdefault(key, r["path"])
        runs[stage] = [r for r in runs[stage] if not r.get("duplicate")]
    return runs


# ----------------------------------------------------------------------------------------------------
# Tables: Markdown for reading, CSV for tools; an (IQM, low, high) cell is 'x [low, high]' / three columns

def fmt(x) -> str:
    if isinstance(x, tuple):
        return f"{fmt(x[0])} [{fmt(x[1])}, {fmt(x[2])}]"
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return "-"
    if isinstance(x, float):
        return f"{x:.1f}" if abs(x) >= 100 else f"{x:.2g}" if 0 < abs(x) < 0.01 else f"{x:.2f}"
    return str(x)


def write_table(out: Path, name: str, columns: list[str], rows: list[list], note: str, written: list) -> None:
    out.mkdir(parents=True, exist_ok=True)
    md = [note, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    md += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    (out / f"{name}.md").write_text("\n".join(md) + "\n")
    ci = [any(isinstance(row[j], tuple) for row in rows) for j in range(len(columns))]
    cell = lambda v, is_ci: (list(v) if v is not None else [""] * 3) if is_ci else ["" if v is None else v]
    with open(out / f"{name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([h for c, is_ci in zip(columns, ci) for h in ([c, c + " low", c + " high"] if is_ci else [c])])
        w.writerows([x for v, is_ci in zip(row, ci) for x in cell(v, is_ci)] for row in rows)
    written.append(out / f"{name}.md")


def ci_note(resamples: int) -> str:
    return (f"IQM over tasks x seeds, [95% CI] of a stratified bootstrap ({resamples} resamples: seeds within "
            "each task); with one seed per task the tasks are resampled instead.")


def paper_order(label: str):
    method = label.split(" [")[0]
    order = list(PAPER_SINGLE) + [m for m in PAPER_CONTINUAL if m not in PAPER_SINGLE]
    return (order.index(method) if method in order else len(order), label)


def grouped(records: list, *keys) -> dict:
    out = defaultdict(list)
    for r in records:
        out[tuple(r[k] for k in keys)].append(r)
    return dict(sorted(out.items(), key=lambda kv: (kv[0][:-1], paper_order(kv[0][-1]))))


def by_task(records: list, field="score") -> dict:
    out = defaultdict(list)
    for r in records:
        out[r["task"]].append(r[field])
    return dict(out)


# ----------------------------------------------------------------------------------------------------
# Figures

def save(fig, out: Path, name: str, written: list) -> None:
    out.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=120)
    plt.close(fig)
    written.append(out / f"{name}.png")


def bars(ax, labels, stats, paper=None, xlabel="", ours="ours (IQM, 95% CI)"):
    """Horizontal bars of IQMs with CI whiskers; the paper's value as a black diamond where it has one."""
    y = np.arange(len(labels))
    mid = np.array([s[0] for s in stats])
    err = np.array([[s[0] - s[1] for s in stats], [s[2] - s[0] for s in stats]])
    ax.barh(y, mid, xerr=err, capsize=3, color="tab:blue", alpha=0.8, label=ours)
    if paper and any(p is not None for p in paper):
        py = [(i, p) for i, p in enumerate(paper) if p is not None]
        ax.scatter([p for _, p in py], [i for i, _ in py], marker="D", color="black", zorder=3, label="paper")
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.legend(fontsize=7, loc="best", framealpha=0.7)


def curve_stats(curves: list, resamples: int):
    """curves: (task, [(step, score), ...]) per run -> steps and (IQM, low, high) over runs at each step."""
    steps = sorted({s for _, c in curves for s, _ in c})
    stats = []
    for step in steps:
        at = defaultdict(list)
        for task, c in curves:
            at[task] += [v for s, v in c if s == step]
        stats.append(aggregate(at, resamples))
    keep = [i for i, s in enumerate(stats) if s is not None]
    return [steps[i] for i in keep], np.array([stats[i] for i in keep]).reshape(-1, 3)


# ----------------------------------------------------------------------------------------------------
# Each stage's tables and figures

def report_pretrain(runs, out, resamples, written, notes):
    if not runs:
        notes.append("missing: no pre-training runs (pretrain.py's config.json) under --runs")
        return
    agg_rows, task_rows = [], []
    for run in runs:
        tasks = (run["eval"] or {}).get("tasks", {})
        if not tasks:
            notes.append(f"missing: {run['name']}: no evaluation (eval.json) yet")
            continue
        cells = []
        for domain, key in (("metaworld", "metaworld_success_rate"), ("dmcontrol", "dmcontrol_normalized_score")):
            scores = {t: [nan(task_score(r))] for t, r in tasks.items() if collect.domain_of(t) == domain}
            cells += [len(scores), aggregate(scores, resamples), PAPER_PRETRAIN[key]]
        agg_rows.append([run["name"], run["cfg"]["train"]["model_size"], *cells,
                         float(np.mean([r["return"] for r in tasks.values()])), PAPER_PRETRAIN["mean_return"],
                         run["eval"].get("step")])
        task_rows += [[run["name"], t, collect.domain_of(t), nan(task_score(r)), nan(r.get("success_rate_any")),
                       r["return"]] for t, r in tasks.items()]
    if agg_rows:
        write_table(out, "pretrain", ["run", "model", "MT tasks", "success rate IQM [95% CI]", "paper (40M, MT40)",
                                      "DMC tasks", "normalized score IQM [95% CI]", "paper (40M, DMC10)",
                                      "mean reward", "paper (40M)", "step"], agg_rows,
                    "Pre-training: the MDDT on its own tasks (section 3.1). " + ci_note(resamples), written)
        write_table(out, "pretrain_per_task", ["run", "task", "domain", "score", "success at any step", "return"],
                    task_rows, "Pre-training, per task: success rate at the last step (Meta-World) or normalized "
                    "score (DMControl).", written)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for run in runs:
        loss = [(r["step"], r["loss"]) for r in run["metrics"] if "loss" in r]
        if loss:
            axes[0].plot(*zip(*loss), label=run["name"])
        for key, ls in (("metaworld_success_rate", "-"), ("dmcontrol_normalized_score", "--")):
            ev = [(r["step"], r["eval"][key]) for r in run["metrics"] if key in r.get("eval", {})]
            if ev:
                axes[1].plot(*zip(*ev), ls, marker="o", label=f"{run['name']} {MEASURE[key.split('_')[0]]}")
    if not axes[0].lines and not axes[1].lines:
        plt.close(fig)
        notes.append("missing: pre-training curves: no records in metrics.jsonl")
        return
    axes[0].set(xlabel="update", ylabel="action loss", title="pre-training loss")
    axes[1].set(xlabel="update", ylabel="score", title="pre-training tasks, online (- MT, -- DMC)")
    for ax in axes:
        if ax.lines:
            ax.legend(fontsize=7)
    save(fig, out, "pretrain_curves", written)


def report_single(recs, out, resamples, written, notes):
    if not recs:
        notes.append("missing: no single-task runs (finetune.py's eval.json with a method) under --runs")
        return
    rows, summary = [], {}
    for (suite, label), rs in grouped(recs, "suite", "label").items():
        method, scores = rs[0]["method"], by_task(rs)
        stat = aggregate(scores, resamples)
        if stat is None:
            continue
        paper = PAPER_SINGLE.get(method) if not rs[0]["variant"] and suite in PAPER_SUITES else None
        i = PAPER_SUITES.index(suite) * 2 if paper else 0
        fraction = np.mean([r["fraction"] for r in rs if r["fraction"] is not None] or [np.nan])
        summary[suite, label] = dict(stat=stat, fraction=float(fraction), method=method, default=not rs[0]["variant"])
        rows.append([suite, label, len(scores), seeds_text(scores), stat, paper[i] if paper else None,
                     float(np.mean([r["ret"] for r in rs])), paper[i + 1] if paper else None, float(fraction),
                     PAPER_FRACTION.get(method) if not rs[0]["variant"] else None])
    write_table(out, "single_task", ["suite", "method", "tasks", "seeds", "score IQM [95% CI]", "paper", "mean reward",
                                     "paper reward", "trainable fraction", "paper fraction"], rows,
                "Single-task fine-tuning (section 3.2): success rate on CW10/MT, normalized score on DMC. "
                + ci_note(resamples), written)
    write_table(out, "single_task_per_task",
                ["suite", "method", "task", "seed", "score", "return", "trainable fraction", "run"],
                [[r["suite"], r["label"], r["task"], r["seed"], r["score"], r["ret"], r["fraction"], str(r["path"])]
                 for r in sorted(recs, key=lambda r: (r["suite"], paper_order(r["label"]), r["task"], r["seed"]))],
                "Single-task fine-tuning, per task and seed.", written)
    for suite in PAPER_SUITES:  # what is missing for the paper's comparison, one line per suite
        have = {m: len({r["task"] for r in recs if r["suite"] == suite and r["method"] == m and not r["variant"]})
                for m in PAPER_SINGLE}
        absent = [m for m, n in have.items() if n == 0]
        n_tasks = len(collect.SUITES[suite])
        partial = [f"{m} {n}/{n_tasks}" for m, n in have.items() if 0 < n < n_tasks]
        if absent:
            notes.append(f"missing: single-task {suite}: no runs of {', '.join(absent)}")
        if partial:
            notes.append(f"missing: single-task {suite}: only some tasks for {', '.join(partial)}")
    suites = sorted({s for s, _ in summary}, key=lambda s: (s not in PAPER_SUITES, s))
    for suite in suites:
        items = [(l, v) for (s, l), v in summary.items() if s == suite and v["default"]]
        if items:
            fig, ax = plt.subplots(figsize=(6, 0.35 * len(items) + 1.2))
            i = PAPER_SUITES.index(suite) * 2 if suite in PAPER_SUITES else None
            bars(ax, [l for l, _ in items], [v["stat"] for _, v in items],
                 [PAPER_SINGLE.get(v["method"], (None,) * 4)[i] if i is not None else None for _, v in items],
                 f"{suite.upper()} {MEASURE[collect.domain_of(collect.SUITES[suite][0])]}")
            ax.set_title(f"Single-task fine-tuning on {suite.upper()}")
            save(fig, out, f"single_task_{suite}", written)
    fig, axes = plt.subplots(1, len(suites), figsize=(5.5 * len(suites), 4), squeeze=False)
    for ax, suite in zip(axes[0], suites):  # Figure 'params vs score' (section 3.2) and the LoRA-rank appendix
        for label, v in ((l, v) for (s, l), v in summary.items()
                         if s == suite and v["fraction"] > 0 and not v["method"].startswith("ft-mt")):
            s = v["stat"]
            ax.errorbar(v["fraction"], s[0], yerr=[[s[0] - s[1]], [s[2] - s[0]]], fmt="o", capsize=3,
                        color="tab:blue" if v["default"] else "tab:orange")
            ax.annotate(label, (v["fraction"], s[0]), fontsize=7, xytext=(4, 4), textcoords="offset points")
        if suite in PAPER_SUITES:
            pts = {m: (f, PAPER_SINGLE[m][PAPER_SUITES.index(suite) * 2]) for m, f in PAPER_FRACTION.items()}
            ax.scatter(*zip(*pts.values()), marker="D", facecolors="none", edgecolors="gray", label="paper")
            for m, xy in pts.items():
                ax.annotate(m, xy, fontsize=7, color="gray", xytext=(4, -10), textcoords="offset points")
            ax.legend(fontsize=7)
        ax.set(xscale="log", xlabel="fraction of parameters trained (log)", title=suite.upper(),
               ylabel=MEASURE[collect.domain_of(collect.SUITES[suite][0])])
    save(fig, out, "score_vs_params", written)
    for suite in suites:  # learning curves from the evaluations in metrics.jsonl
        fig, ax = plt.subplots(figsize=(6, 4))
        for (s, label), rs in grouped(recs, "suite", "label").items():
            if s != suite or rs[0]["variant"]:
                continue
            steps, st = curve_stats([(r["task"], r["curve"]) for r in rs], resamples)
            if steps:
                ax.plot(steps, st[:, 0], marker="o", label=label)
                ax.fill_between(steps, st[:, 1], st[:, 2], alpha=0.2)
        if ax.lines:
            ax.set(xlabel="update", ylabel="score (IQM)", title=f"Single-task fine-tuning on {suite.upper()}")
            ax.legend(fontsize=7)
            save(fig, out, f"learning_curves_{suite}", written)
        else:
            plt.close(fig)
            notes.append(f"missing: learning curves {suite}: no evaluations in metrics.jsonl")


def report_continual(recs, out, resamples, written, notes):
    if not recs:
        notes.append("missing: no continual runs (continual.py's results.json) under --runs")
        return
    rows, task_rows, figs = [], [], defaultdict(list)
    mean_of = lambda rs, side, key: float(np.mean([r[side][key] for r in rs if r[side] and key in r[side]] or [np.nan]))
    for (suite, label), rs in grouped(recs, "suite", "label").items():
        method = rs[0]["method"]
        final, forget = defaultdict(list), defaultdict(list)
        for r in rs:
            for t in r["tasks"]:
                final[t].append(r["final"][t])
                forget[t].append(r["forgetting"][t])
        paper = PAPER_CONTINUAL.get(method) if not rs[0]["variant"] and suite in PAPER_SUITES else None
        i = PAPER_SUITES.index(suite) * 3 if paper else 0
        stat, fstat = aggregate(final, resamples), aggregate(forget, resamples)
        rows.append([suite, label, len(final), seeds_text(final), stat, paper[i] if paper else None,
                     float(np.mean([r["ret"] for r in rs if r["ret"] is not None] or [np.nan])),
                     paper[i + 1] if paper else None, fstat, paper[i + 2] if paper else None,
                     float(np.mean([r["ret_forgetting"] for r in rs if r["ret_forgetting"] is not None] or [np.nan])),
                     float(np.mean([r["fraction"] for r in rs if r["fraction"] is not None] or [np.nan])),
                     *[mean_of(rs, side, key) for key in ("metaworld_success_rate", "dmcontrol_normalized_score",
                                                          "mean_return") for side in ("before", "after")]])
        task_rows += [[suite, label, r["seed"], t, r["final"][t], r["forgetting"][t]] for r in rs for t in r["tasks"]]
        if not rs[0]["variant"] and stat is not None:
            figs[suite].append((label, stat, fstat, paper and paper[i], paper and paper[i + 2], rows[-1][6],
                                paper and paper[i + 1], rows[-1][10]))
    write_table(out, "continual", ["suite", "method", "tasks", "seeds", "final score IQM [95% CI]", "paper",
                                   "mean reward", "paper reward", "forgetting IQM [95% CI]", "paper forgetting",
                                   "reward forgetting", "trainable fraction", "pre-training MT before", "after",
                                   "pre-training DMC before", "after", "pre-training reward before", "after"], rows,
                "Continual fine-tuning (section 3.3): score on every task after the last one, forgetting (right after "
                "its own training minus at the end), mean reward at the end, the same forgetting in returns (mean "
                "over tasks), pre-training tasks before/after (--eval-pretrain). " + ci_note(resamples), written)
    write_table(out, "continual_per_task", ["suite", "method", "seed", "task", "final score", "forgetting"], task_rows,
                "Continual fine-tuning, per task and seed.", written)
    for suite in PAPER_SUITES:
        absent = [m for m in PAPER_CONTINUAL if not any(r["suite"] == suite and r["method"] == m and not r["variant"]
                                                        for r in recs)]
        if absent:
            notes.append(f"missing: continual {suite}: no runs of {', '.join(absent)}")
    for suite, items in figs.items():  # scores as the paper reports them, and the same in returns
        fig, axes = plt.subplots(1, 4, figsize=(20, 0.35 * len(items) + 1.4))
        bars(axes[0], [x[0] for x in items], [x[1] for x in items], [x[3] for x in items], "final score")
        fitems = [x for x in items if x[2] is not None]
        bars(axes[1], [x[0] for x in fitems], [x[2] for x in fitems], [x[4] for x in fitems], "forgetting")
        bars(axes[2], [x[0] for x in items], [(x[5],) * 3 for x in items], [x[6] for x in items], "mean reward at the end",
             "ours (mean)")
        bars(axes[3], [x[0] for x in items], [(x[7],) * 3 for x in items], None, "reward forgetting", "ours (mean)")
        fig.suptitle(f"Continual fine-tuning on {suite.upper()}")
        save(fig, out, f"continual_{suite}", written)
    kept = [r for r in recs if r["before"] and r["after"]]  # variants too: L2M's retention run has identity keys
    if not kept:
        notes.append("missing: pre-training retention: no pretrain_before/after (continual.py --eval-pretrain)")
        return
    keys = [k for k in ("metaworld_success_rate", "dmcontrol_normalized_score", "mean_return")
            if any(k in r["before"] for r in kept)]
    fig, axes = plt.subplots(1, len(keys), figsize=(6 * len(keys), 4), squeeze=False)
    for ax, key in zip(axes[0], keys):  # Figure 'Performance on the pre-training tasks after fine-tuning'
        groups = grouped(kept, "suite", "label")
        names = [f"{l} ({s})" for s, l in groups]
        x = np.arange(len(names))
        ax.bar(x - 0.2, [mean_of(rs, "before", key) for rs in groups.values()], 0.4, label="before")
        ax.bar(x + 0.2, [mean_of(rs, "after", key) for rs in groups.values()], 0.4, label="after")
        ax.set_xticks(x, names, rotation=45, ha="right", fontsize=8)
        domain = {"metaworld": "MT", "dmcontrol": "DMC", "mean": "all"}[key.split("_")[0]]
        ax.set(ylabel=MEASURE.get(key.split("_")[0], "mean reward"), title=f"pre-training tasks ({domain})")
        ax.legend(fontsize=7)
    save(fig, out, "pretrain_retention", written)


def report_ablations(runs, out, resamples, written, notes):
    """One plot per (stage, suite, method, field) whose runs differ in that field alone (one factor at a time)."""
    rows = []
    for stage, recs in (("single", runs["single"]), ("continual", runs["continual"])):
        for (suite, method), rs in grouped(recs, "suite", "method").items():
            for field in ABLATIONS:
                arms = defaultdict(list)
                for r in rs:
                    if not r["variant"] or (len(r["variant"]) == 1 and r["variant"][0][0] == field):
                        arms[r["settings"][field]].append(r)
                if len(arms) < 2:  # the defaults alone, or this field never changed
                    continue
                values = sorted(arms, key=lambda v: (v is not None, str(v) if isinstance(v, str) else v or 0))
                stats = []
                for v in values:
                    scores = by_task(arms[v]) if stage == "single" else {
                        t: [r["final"][t] for r in arms[v]] for t in arms[v][0]["tasks"]}
                    stats.append(aggregate(scores, resamples))
                    fraction = np.mean([r["fraction"] for r in arms[v] if r["fraction"] is not None] or [np.nan])
                    rows.append([stage, suite, method, field, str(v), len(scores), seeds_text(scores), stats[-1],
                                 float(fraction)])
                keep = [(str(v), s) for v, s in zip(values, stats) if s is not None]
                fig, ax = plt.subplots(figsize=(6, 0.35 * len(keep) + 1.2))
                bars(ax, [f"{field}={v}" for v, _ in keep], [s for _, s in keep], xlabel="score")
                ax.set_title(f"{method} on {suite.upper()} ({stage}): {field}")
                save(fig, out, f"ablation_{stage}_{suite}_{method}_{field}", written)
    if rows:
        write_table(out, "ablations", ["stage", "suite", "method", "field", "value", "tasks", "seeds",
                                       "score IQM [95% CI]", "trainable fraction"], rows,
                    "Ablations: runs that differ from the defaults in one field. " + ci_note(resamples), written)
    else:
        notes.append(f"missing: no ablation runs (none differs from the defaults in one of {', '.join(ABLATIONS)})")


# ----------------------------------------------------------------------------------------------------
# t-SNE task separation of the pre-trained model (appendix 'Task Separation Analysis')

TOKEN_SLOTS = {"state": [0], "RTG": [1], "action": list(range(2, 8)), "reward": [8]}  # in a 9-token timestep


@torch.no_grad()
def tsne_features(net, datasets: dict, layer: int, sequences: int, seed: int = 0) -> dict:
    """token type -> (features (tasks * sequences, d), task index per row): each sequence's hidden states at
    `layer` (0: embedding layer, k: block k) averaged over its state / RTG / action / reward / all tokens.
    Padded action dims are left out: their PAD tokens would separate tasks by action count alone."""
    rng, feats, labels = np.random.default_rng(seed), defaultdict(list), []
    net.eval()
    for i, ds in enumerate(datasets.values()):
        batch = pretrain.to_tensors(ds.sample(sequences, net.cfg.context, rng), "cpu")
        h = net(**batch, return_hidden=True)[1][layer]
        B, d = h.shape[0], h.shape[-1]
        h = h.view(B, -1, M.TOKENS_PER_STEP, d)  # (B, T, 9, d)
        real = torch.ones(B, M.TOKENS_PER_STEP)
        real[:, 2:8] = batch["act_mask"].float()
        for name, slots in {**TOKEN_SLOTS, "all": list(range(M.TOKENS_PER_STEP))}.items():
            w = real[:, slots][:, None, :, None]  # (B, 1, k, 1): every timestep of the sequence
            feats[name].append(((h[:, :, slots] * w).sum((1, 2)) / (w.sum((1, 2)) * h.shape[1])).numpy())
        labels.append(np.full(B, i))
    return {k: (np.concatenate(v), np.concatenate(labels)) for k, v in feats.items()}


def report_tsne(args, out, written, notes):
    from sklearn.manifold import TSNE
    if not Path(args.tsne_checkpoint).exists():
        raise collect.UserError(f"{args.tsne_checkpoint}: no such checkpoint (pretrain.py writes OUT/ckpt.pt)")
    ckpt = pretrain.read_checkpoint(args.tsne_checkpoint)
    net = M.MDDT(M.Config(**ckpt["config"]["model"]))
    net.load_state_dict(ckpt["model"])
    layer = 0 if args.tsne_layer == "embedding" else int(args.tsne_layer) if args.tsne_layer.isdigit() else -1
    if not 0 <= layer <= net.cfg.n_layer:
        raise collect.UserError(f"--tsne-layer {args.tsne_layer}: use 'embedding' or a block 1..{net.cfg.n_layer}")
    if args.tsne_tasks.isdigit():  # the first N pre-training tasks, the domains taking turns (the paper: 10)
        per_domain = [[t for t in ckpt["config"]["tasks"] if collect.domain_of(t) == d] for d in MEASURE]
        tasks = [t for turn in zip_longest(*per_domain) for t in turn if t][: int(args.tsne_tasks)]
    else:
        tasks = [collect.canonical_task(t) for t in args.tsne_tasks.split(",")]
    datasets = {}
    for t in tasks:
        folder = Path(args.data) / collect.domain_of(t) / t
        if (folder / "meta.json").exists():
            datasets[t] = collect.load_dataset(folder, verify=False)
        else:
            notes.append(f"missing: t-SNE: no dataset {folder}; {t} left out")
    if len(datasets) < 2:
        notes.append("missing: t-SNE needs datasets of at least two tasks")
        return
    feats = tsne_features(net, datasets, layer, args.tsne_sequences, args.seed)
    fig, axes = plt.subplots(1, len(feats), figsize=(4 * len(feats) + 2, 4.2))
    colors = plt.get_cmap("tab20" if len(datasets) > 10 else "tab10")
    for ax, (name, (x, task_idx)) in zip(axes, feats.items()):
        # the paper: perplexity 30, cosine distance and 10K iterations; sklearn's default 1000 here (10x faster)
        xy = TSNE(n_components=2, perplexity=min(30.0, len(x) - 1.0), metric="cosine", init="pca",
                  random_state=args.seed).fit_transform(x)
        for i, t in enumerate(datasets):
            ax.scatter(*xy[task_idx == i].T, s=4, color=colors(i % colors.N), label=t)
        ax.set(title=f"{name} tokens", xticks=[], yticks=[])
    axes[-1].legend(fontsize=7, markerscale=3, loc="center left", bbox_to_anchor=(1.02, 0.5))
    where = "embedding layer" if layer == 0 else f"block {layer}"
    fig.suptitle(f"t-SNE of the pre-trained MDDT's hidden states ({where}), {args.tsne_sequences} sequences per task")
    save(fig, out, f"tsne_{'embedding' if layer == 0 else f'block{layer}'}", written)


# ----------------------------------------------------------------------------------------------------

def report_collection(data: Path, out: Path, written: list, notes: list) -> None:
    """The SAC experts' learning curves (appendix 'Dataset'): the evaluations collect.py stores in meta.json."""
    curves = {}
    for meta in sorted(data.glob("*/*/meta.json")):
        m = read_json(meta)
        if m and m.get("eval_curve"):
            curves[m["task"]] = m
    if not curves:
        notes.append(f"missing: SAC learning curves: no SAC datasets under {data}")
        return
    fig, axes = plt.subplots(1, len(curves), figsize=(4 * len(curves), 3), squeeze=False)
    rows = []
    for ax, (task, m) in zip(axes[0], curves.items()):
        c = m["eval_curve"]
        key = "success" if m["domain"] == "metaworld" else "return"
        ax.plot([p["step"] for p in c], [p[key] for p in c], marker="o")
        ax.set(title=task, xlabel="environment steps", ylabel="success rate" if key == "success" else "return")
        rows.append([task, m["steps"], m["sac"]["hidden"], float(c[-1][key]), float(max(p[key] for p in c)),
                     m["return_mean"], m.get("wall_s"), m.get("updates_per_s_incl_env")])
    save(fig, out, "sac_learning_curves", written)
    write_table(out, "sac_collection", ["task", "steps", "width", "final eval", "best eval", "dataset mean return",
                                        "wall s", "updates/s (with env)"], rows,
                "SAC data collection: deterministic evaluations during training (collect.py --policy sac).", written)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", default="runs", help="folder holding the runs of pretrain.py, finetune.py, continual.py")
    p.add_argument("--out", default="results", help="where the tables (.md, .csv) and figures (.png) go")
    p.add_argument("--resamples", type=int, default=50_000, help="bootstrap resamples per confidence interval")
    p.add_argument("--tsne-checkpoint", help="a pre-training ckpt.pt: also draw the t-SNE task separation")
    p.add_argument("--data", default="data", help="dataset root (collect.py --out) for the t-SNE sequences")
    p.add_argument("--tsne-tasks", default="10", help="N: the first N pre-training tasks, domains alternating; "
                   "or comma-separated task names")
    p.add_argument("--tsne-layer", default="embedding", help="'embedding' or a block number 1..n_layer")
    p.add_argument("--tsne-sequences", type=int, default=256, help="sequences of `context` timesteps per task")
    p.add_argument("--seed", type=int, default=0, help="seeds the t-SNE sequences and projection")
    args = p.parse_args(argv)
    root, out = Path(args.runs), Path(args.out)
    if args.resamples < 1 or args.tsne_sequences < 1:
        raise collect.UserError("--resamples and --tsne-sequences must be at least 1")
    if not root.is_dir():
        raise collect.UserError(f"{root}: no such folder; pass the --out folders of the stages as --runs")
    written, notes = [], []
    runs = find_runs(root, notes)
    if Path(args.data).is_dir():
        report_collection(Path(args.data), out, written, notes)
    if not any(runs.values()) and not args.tsne_checkpoint and not written:
        print(f"{root}: no runs found (no pretrain.py config.json, finetune.py eval.json or continual.py "
              "results.json): nothing to analyze")
        return
    report_pretrain(runs["pretrain"], out, args.resamples, written, notes)
    report_single(runs["single"], out, args.resamples, written, notes)
    report_continual(runs["continual"], out, args.resamples, written, notes)
    report_ablations(runs, out, args.resamples, written, notes)
    if args.tsne_checkpoint:
        report_tsne(args, out, written, notes)
    else:
        notes.append("missing: t-SNE: pass --tsne-checkpoint runs/pretrain/<run>/ckpt.pt --data DATA to draw it")
    for note in notes:
        print(note)
    tables = [str(w) for w in written if w.suffix == ".md"]
    figures = [str(w) for w in written if w.suffix == ".png"]
    print(f"tables ({len(tables)}, each also as .csv): {', '.join(tables) or 'none'}")
    print(f"figures ({len(figures)}): {', '.join(figures) or 'none'}")


if __name__ == "__main__":
    collect.run_main(main)
