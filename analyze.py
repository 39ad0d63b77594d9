"""Stage 5 of the L2M pipeline: the paper's tables and figures from the runs of stages 2-4.

    python analyze.py --runs runs/small --out results/small
    python analyze.py --runs runs/small --out results/small --resamples 5000   # coarser intervals
    python analyze.py --runs runs/small --out results/small --data data/small \\
        --tsne-checkpoint runs/small/pretrain/ckpt.pt

A pure reader of run folders. Every run under --runs is found by its `config.json`, whose "stage"
says which script wrote it (pretrain, finetune, continual), not by where it lies: seeds and
ablations live in folders of their own choosing. Only JSON is read (config.json, results.json,
done.json, metrics.jsonl, which holds every evaluation); only the t-SNE loads a checkpoint, and
`--drift RUN` a run's state.pt files (how far the optimizer moved each L2M modulator after its
task). An unfinished run or a missing part is reported one line each and left out; a
corrupt JSON file stops the analysis with one line naming it.

Writes into --out, as Markdown and CSV: `pretrain`, `pretrain_per_task`, `single_task`,
`single_task_per_task`, `continual`, `continual_per_task`, `ablations`, `sac_collection` (--data);
as PNG: `pretrain_curves`, `single_task_<suite>`, `score_vs_params`, `learning_curves_<suite>`,
`continual_<suite>`, `pretrain_retention`, `ablation_<stage>_<suite>_<method>_<field>`,
`sac_learning_curves`, `tsne_<layer>`, and beside the t-SNE the table `query_separation`; each
only when its runs exist. `analyze.json` records the arguments and the files written, so that the
committed tables can be made again exactly.

Aggregates follow the paper (section 3, after Agarwal et al. 2021): the interquartile mean (IQM)
over tasks x seeds with a 95% stratified bootstrap confidence interval (50K resamples). The paper's
appendix tables print means, so beside each of the paper's numbers stands our mean, not our IQM.
`iqm`, `bootstrap_iqms` and `stratified_bootstrap_ci` are plain functions to import.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
from collections import Counter, defaultdict
from contextlib import contextmanager
from itertools import zip_longest
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np
import torch

import collect
import continual
import finetune
import model as M
import plumbing
import pretrain

# --------------------------------------------------------------------------------------------------
# The paper's numbers. Its appendix tables 'Aggregate scores for all single-task fine-tuning
# experiments', 'Continual RL experiments' (a: CW10, b: DMC6) and 'Pre-training scores' print
# 'mean ± std': the format whose statistic the SAC table's caption names ('Mean and standard
# deviation are shown'), under columns headed 'Mean Reward', and the text quotes them as averages
# (L2M's 'average success rate of 65%'). Only the figures show IQMs. Every number here is a mean.

PAPER_SINGLE = {  # suite: method: success rate (CW10) or normalized score (DMC6), reward
    "cw10": {
        "ft": dict(score=0.83, reward=1449.15),
        "ft-last+head": dict(score=0.70, reward=1232.9),
        "ft-head": dict(score=0.03, reward=127.23),
        "adapters": dict(score=0.76, reward=1330.29),
        "lora": dict(score=0.75, reward=1319.89),
        "ia3": dict(score=0.64, reward=1131.7),
        "p-tuning-v2": dict(score=0.31, reward=556.97),
        "prefix-tuning": dict(score=0.12, reward=282.6),
        "prompt-tuning": dict(score=0.09, reward=178.25),
        "ft-mt-scratch": dict(score=0.85, reward=1476.61),
        "ft-mt-pretrained": dict(score=0.92, reward=1491.76),
    },
    "dmc6": {
        "ft": dict(score=1.14, reward=832.46),
        "ft-last+head": dict(score=0.69, reward=547.76),
        "ft-head": dict(score=0.08, reward=81.23),
        "adapters": dict(score=0.85, reward=662.63),
        "lora": dict(score=0.79, reward=616.8),
        "ia3": dict(score=0.23, reward=195.95),
        "p-tuning-v2": dict(score=0.11, reward=102.33),
        "prefix-tuning": dict(score=0.12, reward=112.24),
        "prompt-tuning": dict(score=0.07, reward=76.27),
        "ft-mt-scratch": dict(score=0.92, reward=648.49),
        "ft-mt-pretrained": dict(score=1.04, reward=764.38),
    },
}
PAPER_CONTINUAL = {  # suite: method: score on every task at the end, reward, forgetting
    "cw10": {
        "ft": dict(score=0.09, reward=234.57, forgetting=0.75),
        "ft-last+head": dict(score=0.12, reward=266.59, forgetting=0.65),
        "ft-head": dict(score=0.07, reward=95.34, forgetting=0.08),
        "l2m-oracle": dict(score=0.77, reward=1294.72, forgetting=0.05),
        "l2m": dict(score=0.65, reward=1136.17, forgetting=0.07),
        "l2p-pv2": dict(score=0.40, reward=707.84, forgetting=0.03),
        "l2p-pret": dict(score=0.34, reward=606.33, forgetting=0.01),
        "l2p-pt": dict(score=0.23, reward=390.28, forgetting=0.11),
        "ewc": dict(score=0.17, reward=257.48, forgetting=0.78),
        "l2": dict(score=0.10, reward=237.07, forgetting=0.00),
    },
    "dmc6": {
        "ft": dict(score=0.27, reward=225.81, forgetting=0.83),
        "ft-last+head": dict(score=0.25, reward=204.49, forgetting=0.51),
        "ft-head": dict(score=0.06, reward=58.84, forgetting=-0.02),
        "l2m-oracle": dict(score=0.70, reward=549.29, forgetting=-0.02),
        "l2m": dict(score=0.56, reward=401.65, forgetting=0.11),
        "l2p-pv2": dict(score=0.32, reward=271.39, forgetting=0.02),
        "l2p-pret": dict(score=0.20, reward=182.33, forgetting=-0.03),
        "l2p-pt": dict(score=0.18, reward=158.09, forgetting=-0.06),
        "ewc": dict(score=0.30, reward=244.7, forgetting=0.49),
        "l2": dict(score=0.20, reward=192.8, forgetting=-0.01),
    },
}
# The 40M model: MT40 success and DMC10 score are the means over 3 environment seeds of appendix
# 'Pre-training' (its table says 0.84 for DMC10), the mean reward over both domains is its table's.
PAPER_PRETRAIN = dict(metaworld_success_rate=0.60, dmcontrol_normalized_score=0.94,
                      mean_return=983.92)
PAPER_FRACTION = dict(ft=1.0, adapters=0.021, lora=0.01, ia3=0.0021)  # section 3.2
PAPER_FRACTION["prompt-tuning"] = 0.0021
PAPER_SUITES = ("cw10", "dmc6")  # the fine-tuning suites, the columns of the paper's tables
METHOD_ORDER = [*PAPER_SINGLE["cw10"], *(m for m in PAPER_CONTINUAL["cw10"] if m not in
                                         PAPER_SINGLE["cw10"])]  # the tables' rows

# Settings that ablations change (section 3.4; appendices 'What rank is required in LoRA?', 'What
# matrices should be modulated using LoRA?', 'Query Representation Ablations', 'Alternative
# Modulators', 'EWC Hyper-Parameter Search'; steps: the updates per task). A run is labelled
# with those its config.json lists as "changed", e.g. 'lora [lora_rank=4]'; 'pretrained' when its
# base model is not the one most runs of its stage used (the cross-domain ablation, appendix
# 'Cross-domain FT'); 'data' on a task whose dataset is not the one most runs of that task
# trained on.
ABLATIONS = ("steps", "lr", "lr_scale", "lr_schedule", "lora_rank", "lora_targets",
             "adapter_reduction", "prompt_length", "modulator", "pool_size", "query_token",
             "query_layer", "query_history", "query_timestep", "ewc_lambda", "identity_keys",
             "history_drop", "dropout", "reset_optimizer", "state_stats", "key_loss", "query_clip",
             "pretrained", "data")
MEASURE = {"metaworld": "success rate", "dmcontrol": "normalized score"}
SHORT = {"metaworld": "MT", "dmcontrol": "DMC", "mean": "reward"}
AGGREGATES = ("metaworld_success_rate", "dmcontrol_normalized_score", "mean_return")  # evaluate()'s

# --------------------------------------------------------------------------------------------------
# Statistics: IQM with stratified bootstrap confidence intervals (Agarwal et al. 2021, the paper's)


class CI(NamedTuple):
    """An IQM and its 95% confidence interval: the table cell 'iqm [low, high]', 3 CSV columns."""
    iqm: float
    low: float
    high: float


def _trimmed_rows(x: np.ndarray) -> np.ndarray:
    """The IQM of each row of x (k, n): sort, drop int(n / 4) values at each end, mean (scipy's
    trim_mean)."""
    n = x.shape[-1]
    cut = int(0.25 * n)
    return np.sort(x, axis=-1)[..., cut:n - cut].mean(-1)


def iqm(scores) -> float:
    """Interquartile mean of all scores (any shape, e.g. tasks x seeds, or a dict of them):
    scipy.stats.trim_mean(x, 0.25)."""
    if isinstance(scores, dict):
        scores = np.concatenate([np.ravel(v) for v in scores.values()])
    return float(_trimmed_rows(np.asarray(scores, float).reshape(1, -1))[0])


def _strata(scores_by_task) -> list[np.ndarray]:
    """dict task -> seeds, or a 2-D array tasks x seeds -> one array per task, NaNs (no score) left
    out."""
    if not isinstance(scores_by_task, dict):
        scores_by_task = dict(enumerate(np.atleast_2d(np.asarray(scores_by_task, float))))
    rows = [np.ravel(np.asarray(r, float)) for r in scores_by_task.values()]
    return [r[~np.isnan(r)] for r in rows if (~np.isnan(r)).any()]


def bootstrap_iqms(scores_by_task, resamples: int = 50_000, seed: int = 0) -> np.ndarray:
    """The IQM of `resamples` stratified resamples: every task keeps its own number of seeds,
    drawn with replacement from its own seeds only (tasks may have different numbers of seeds).
    Vectorised: one (chunk, n) index array per chunk of resamples, ~32 MB of indices at most."""
    strata = _strata(scores_by_task)
    values = np.concatenate(strata)
    sizes = np.array([len(s) for s in strata])
    start = np.repeat(np.cumsum(sizes) - sizes, sizes)  # slot j draws from its task's block
    size = np.repeat(sizes, sizes)
    rng = np.random.default_rng(seed)
    n = len(values)
    out = np.empty(resamples)
    chunk = max(1, (1 << 22) // n)
    for i in range(0, resamples, chunk):
        m = min(chunk, resamples - i)
        out[i:i + m] = _trimmed_rows(values[start + rng.integers(0, size, size=(m, n))])
    return out


def stratified_bootstrap_ci(scores_by_task, resamples: int = 50_000, alpha: float = 0.05,
                            seed: int = 0) -> tuple[float, float]:
    """(low, high): the percentile interval of the stratified bootstrap IQMs, 95% for alpha 0.05."""
    stats = bootstrap_iqms(scores_by_task, resamples, seed)
    low, high = np.percentile(stats, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return float(low), float(high)


def aggregate(by_task: dict, resamples: int) -> CI | None:
    """The IQM over tasks x seeds and its interval, or None without scores. A task of one seed
    leaves a stratified bootstrap nothing to resample there (it would take that score as exact),
    so unless every task has two seeds or more, all scores are resampled as one stratum."""
    strata = _strata(by_task)
    if not strata:
        return None
    groups = (dict(enumerate(strata)) if all(len(s) > 1 for s in strata)
              else {"all": np.concatenate(strata)})
    return CI(iqm(np.concatenate(strata)), *stratified_bootstrap_ci(groups, resamples))


def pooled_mean(by_task: dict) -> float:
    """The plain mean over tasks x seeds (NaN: no scores), the statistic of the paper's tables."""
    strata = _strata(by_task)
    return float(np.concatenate(strata).mean()) if strata else float("nan")


def mean_or_nan(values) -> float:
    known = [v for v in values if v is not None]
    return float(np.mean(known)) if known else float("nan")


def or_nan(x) -> float:
    return float("nan") if x is None else float(x)


# --------------------------------------------------------------------------------------------------
# The runs, one record each


@dataclasses.dataclass
class PretrainRun:
    name: str       # its folder, relative to --runs
    model_size: str
    seed: int
    step: int | None  # of the latest evaluation
    tasks: dict     # task -> the latest evaluation's results ({}: none yet)
    metrics: list   # metrics.jsonl's records


@dataclasses.dataclass
class TaskRun:
    """One task of a finetune.py run (the multi-task baselines train several in one run)."""
    method: str
    label: str      # the method and its changed ablation settings, e.g. 'lora [lora_rank=4]'
    changed: tuple  # the ABLATIONS fields in the label; (): the defaults, the paper's settings
    settings: dict  # ABLATIONS field -> this run's value
    suite: str
    seed: int
    task: str
    score: float    # success rate or normalized score, NaN where undefined
    score_any: float  # Meta-World: success at any step of the episode (NaN: DMControl)
    ret: float      # mean return
    fraction: float | None  # trainable fraction of the parameters
    curve: list     # (update, score) of each evaluation in metrics.jsonl
    episodes: int   # the evaluation's episodes
    acting: str     # the dtype it acted in ('-': not recorded, acted before fp32 was fixed)
    path: str       # relative to --runs

    @property
    def scores(self) -> dict:
        return {self.task: self.score}


@dataclasses.dataclass
class SequenceRun:
    """One continual.py run over a sequence of tasks."""
    method: str
    label: str
    changed: tuple
    settings: dict
    suite: str      # the sequence: a suite's name, or its tasks
    seed: int
    tasks: list
    scores: dict    # task -> its score at the end (the matrix's last row)
    learned: dict   # task -> its score right after its own training (the matrix's diagonal)
    forgetting: dict  # task -> learned minus at the end
    keys: dict      # task -> {"trained", "learned", "acting"}: a pool's selected keys and their
    # shares while training on the task, acting right after it, and acting at the end
    ret: float | None  # mean return at the end
    ret_forgetting: float | None  # the mean forgetting in returns, from each task's evaluation
    fraction: float | None
    before: dict | None  # the pre-training tasks' aggregates before and after (--eval-pretrain)
    after: dict | None
    episodes: int   # the evaluations' episodes per task
    path: str


@dataclasses.dataclass
class Group:
    """The runs of one label on one suite and the statistics their table row and figures share."""
    suite: str
    label: str
    runs: list
    scores: dict    # task -> the score of each seed
    score: CI | None  # IQM [95% CI] over tasks x seeds, the statistic of the paper's figures
    mean: float     # the mean over tasks x seeds, the statistic of the paper's tables
    reward: float   # mean return
    fraction: float
    paper: dict     # the paper's means for this method on this suite ({}: nothing to compare)
    forgetting: CI | None  # continual runs: the same two statistics of forgetting (None, NaN: none)
    forgetting_mean: float
    reward_forgetting: float  # continual runs: the mean forgetting in returns (NaN: none)

    @property
    def method(self) -> str:
        return self.runs[0].method

    @property
    def default(self) -> bool:
        return not self.runs[0].changed


# --------------------------------------------------------------------------------------------------
# Reading the runs


def curve(metrics: list, task: str) -> list:
    """(update, score) of every evaluation of `task` in metrics.jsonl."""
    evals = [r for r in metrics if task in r.get("tasks", {})]
    return [(r["step"], or_nan(pretrain.task_score(task, r["tasks"][task]))) for r in evals]


def suite_of(task: str) -> str:
    return next(s for s in ("cw10", "dmc6", "mt40", "dmc10") if task in collect.SUITES[s])


def sequence_of(tasks: list) -> str:
    """A continual run's sequence: its suite's name, else its tasks (no paper number then)."""
    return next((s for s, ts in collect.SUITES.items() if ts == tasks), ",".join(tasks))


def base_label(base: dict) -> str:
    """A pre-trained model by its run folder ('pretrain' for runs/small/pretrain/ckpt.pt)."""
    if base["path"]:
        return Path(base["path"]).parent.name or base["path"]
    return base["sha256"][:12] if base["sha256"] else "none"


def label_of(cfg: dict, usual: dict, tasks: list) -> dict:
    """A run's label on `tasks`, its changed ablation fields and its value of every ABLATIONS field.
    usual: the base most runs of its stage started from ("pretrained") and each task's dataset
    most runs of either stage trained on ("data"); a run on another is labelled so."""
    settings = {k: {**finetune.SETTINGS_ADDED, **cfg["settings"]}.get(k) for k in ABLATIONS}
    settings["pretrained"] = base_label(cfg["pretrained"])
    changed = [k for k in ABLATIONS if k in cfg["changed"]]
    sha = cfg["pretrained"]["sha256"]
    if sha and sha != usual["pretrained"]:  # no base (ft-mt-scratch) is its method, not an ablation
        changed.append("pretrained")
    data = cfg.get("data", {})
    if any(data.get(t) != usual["data"].get(t) for t in tasks):  # e.g. collected on another CPU
        settings["data"] = "other"
        changed.append("data")
    label = ", ".join(f"{k}={settings[k]}" for k in changed)
    label = f"{cfg['method']} [{label}]" if changed else cfg["method"]
    return dict(method=cfg["method"], label=label, changed=tuple(changed), settings=settings,
                seed=cfg["settings"]["seed"])


def read_pretrain(run: Path, cfg: dict, name: str) -> PretrainRun:
    ev = pretrain.last_evaluation(run) or {}
    settings = {**cfg["train"], **cfg.get("run", {})}  # the loop's settings and the run's (model)
    return PretrainRun(name=name, model_size=settings["model_size"], seed=settings["seed"],
                       step=ev.get("step"), tasks=ev.get("tasks", {}),
                       metrics=plumbing.read_jsonl(run / "metrics.jsonl"))


def read_finetune(run: Path, cfg: dict, res: dict, usual: dict, name: str) -> list[TaskRun]:
    metrics, ev = plumbing.read_jsonl(run / "metrics.jsonl"), pretrain.last_evaluation(run)
    return [TaskRun(**label_of(cfg, usual, [t]), suite=suite_of(t), task=t,
                    score=or_nan(pretrain.task_score(t, r)),
                    score_any=or_nan(r.get("success_rate_any")),
                    ret=r["return"], fraction=res.get("trainable_fraction"),
                    curve=curve(metrics, t), episodes=r["episodes"],
                    acting=DTYPE_NAME.get(ev["acting_dtype"], "-"), path=name)
            for t, r in ev["tasks"].items()]


DTYPE_NAME = {"float32": "fp32", "bfloat16": "bf16"}


def read_continual(run: Path, cfg: dict, res: dict, usual: dict, name: str) -> list[SequenceRun]:
    tasks = res["tasks"]
    labels = label_of(cfg, usual, tasks)
    evals = continual.sequence_evaluations(run, tasks)
    matrix, returns = continual.performance_matrix(evals, tasks)   # and in returns: what 0s hide
    ret_forgetting = float((np.diag(returns) - returns[-1]).mean())  # Wolczyk et al. 2021
    # a pool's keys per task, and those it acted with right after its training (its evaluation's)
    pool = res.get("keys", {})
    keys = {t: {**pool[t], "learned": ev["tasks"][t].get("keys", {})}
            for t, ev in zip(tasks, evals) if t in pool}
    return [SequenceRun(**labels, suite=sequence_of(tasks), tasks=tasks,
                        scores=dict(zip(tasks, map(or_nan, matrix[-1]))),
                        learned=dict(zip(tasks, map(or_nan, np.diag(matrix)))),
                        forgetting=dict(zip(tasks, map(or_nan, np.diag(matrix) - matrix[-1]))),
                        keys=keys,
                        ret=res.get("mean_return"), ret_forgetting=ret_forgetting,
                        fraction=res.get("trainable_fraction"),
                        before=retention(run.parent / "pretrain_before.json"),
                        after=retention(run / "pretrain_after.json"),
                        episodes=evals[-1]["tasks"][tasks[0]]["episodes"], path=name)]


def key_columns(keys: dict) -> dict:
    """A pool's keys of one task (SequenceRun.keys[task]) -> the per-task table's key columns."""
    trained = keys.get("trained") or {}   # none for L2M-oracle, which routes by the task's name

    def own(acting):   # the share of acting steps on keys the task trained
        share = continual.own_keys(trained, acting)
        return float("nan") if share is None else share

    return {"keys training": pretrain.top_keys(trained),
            "keys acting, learned": pretrain.top_keys(keys.get("learned")),
            "keys acting, end": pretrain.top_keys(keys.get("acting")),
            "on its keys, learned": own(keys.get("learned")),
            "on its keys, end": own(keys.get("acting"))}


def retention(path: Path) -> dict | None:
    """The pre-training tasks' aggregates of --eval-pretrain, recomputed from the per-task results
    (DMControl by the paper's constants)."""
    return pretrain.aggregate_scores(plumbing.read_json(path)["tasks"]) if path.exists() else None


@contextmanager
def missing_fields_named(run: Path):
    """A field missing from a run's JSON: one line naming the run, not a traceback."""
    try:
        yield
    except KeyError as e:
        raise plumbing.UserError(f"{run}: its JSON has no {e}; written by another version of the "
                                 "stages? run it again") from None


def find_runs(root: Path, notes: list) -> dict:
    """Every run under root by its config.json's "stage": {'pretrain': [PretrainRun], 'single':
    [TaskRun], 'continual': [SequenceRun]}. Unfinished, unknown and repeated runs become notes."""
    found = defaultdict(list)
    for path in sorted(root.rglob("config.json")):
        cfg = plumbing.read_json(path)
        stage = cfg.get("stage") if isinstance(cfg, dict) else None
        if stage in ("pretrain", "finetune", "continual"):
            found[stage].append((path.parent, cfg, path.parent.relative_to(root).as_posix()))
        else:
            notes.append(f"skipped: {path}: no \"stage\" of pretrain, finetune or continual")
    runs = {"pretrain": [], "single": [], "continual": []}
    for run, cfg, name in found["pretrain"]:
        with missing_fields_named(run):
            runs["pretrain"].append(read_pretrain(run, cfg, name))
    hashes = defaultdict(Counter)  # task -> its datasets' hashes over every run of either stage
    for _, cfg, _ in found["finetune"] + found["continual"]:
        for t, h in cfg.get("data", {}).items():
            hashes[t][h] += 1
    data = {t: c.most_common(1)[0][0] for t, c in hashes.items()}
    for stage, kind, read in (("finetune", "single", read_finetune),
                              ("continual", "continual", read_continual)):
        bases = Counter(cfg.get("pretrained", {}).get("sha256") for _, cfg, _ in found[stage])
        bases.pop(None, None)
        usual = dict(pretrained=bases.most_common(1)[0][0] if bases else None, data=data)
        for run, cfg, name in found[stage]:
            with missing_fields_named(run):
                if (run / "results.json").exists():
                    res = plumbing.read_json(run / "results.json")
                    runs[kind] += read(run, cfg, res, usual, name)
                elif stage == "finetune":
                    tasks = ", ".join(cfg["tasks"])
                    notes.append(f"incomplete: {run}: {cfg['method']} on {tasks}, no results.json "
                                 "yet (run its command again to finish it)")
                else:
                    n = sum((continual.task_folder(run, i, t) / "done.json").exists()
                            for i, t in enumerate(cfg["tasks"]))
                    notes.append(f"incomplete: {run}: {cfg['method']}, {n} of {len(cfg['tasks'])} "
                                 "tasks done, no results.json yet (continual.py resumes it)")
    for kind in ("single", "continual"):  # one result per label, task (or sequence) and seed
        seen = {}
        kept = []
        for r in runs[kind]:
            key = (r.label, r.task if kind == "single" else r.suite, r.seed)
            if key in seen:
                notes.append(f"duplicate: {r.path} repeats {seen[key]} "
                             f"({' '.join(map(str, key))}); left out")
            else:
                seen[key] = r.path
                kept.append(r)
        runs[kind] = kept
    return runs


# --------------------------------------------------------------------------------------------------
# Tables: Markdown for reading, CSV for tools. Rows are dicts: column -> value; a CI is the cell
# 'iqm [low, high]' in Markdown and three columns in CSV.

def fmt(x) -> str:
    if isinstance(x, CI):
        return f"{fmt(x.iqm)} [{fmt(x.low)}, {fmt(x.high)}]"
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return "-"
    if isinstance(x, float) and abs(x) >= 100:
        return f"{x:.1f}"
    if isinstance(x, float) and 0 < abs(x) < 0.01:
        return f"{x:.2g}"
    if isinstance(x, float):
        return f"{x:.2f}"
    return str(x)


def markdown(rows: list[dict]) -> list[str]:
    """The lines of a Markdown table, one row a dict (its keys: the columns)."""
    columns = list(rows[0])
    return (["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
            + ["| " + " | ".join(fmt(row[c]) for c in columns) + " |" for row in rows])


def write_table(out: Path, name: str, rows: list[dict], note: str, written: list) -> None:
    if not rows:
        return
    out.mkdir(parents=True, exist_ok=True)
    columns = list(rows[0])
    (out / f"{name}.md").write_text("\n".join([note, "", *markdown(rows)]) + "\n")
    is_ci = {c: any(isinstance(row[c], CI) for row in rows) for c in columns}
    header = [h for c in columns for h in ([c, f"{c} low", f"{c} high"] if is_ci[c] else [c])]
    with open(out / f"{name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in rows:
            cells = [(list(row[c]) if row[c] is not None else [""] * 3) if is_ci[c]
                     else ["" if row[c] is None else row[c]] for c in columns]
            w.writerow([x for cell in cells for x in cell])
    written += [out / f"{name}.md", out / f"{name}.csv"]


def ci_note(resamples: int) -> str:
    return (f"IQM over tasks x seeds, [95% CI] of a stratified bootstrap ({resamples} resamples: "
            "seeds within each task; unless every task has two seeds or more, all scores as "
            "one stratum). 'mean': the mean over tasks x seeds, the statistic of the paper's "
            "appendix tables, beside which 'paper mean' stands.")


def paper_order(label: str):
    method = label.split(" [")[0]
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), label)


def summarize(records: list, resamples: int, paper: dict) -> list[Group]:
    """One Group per (suite, label), suites in turn, methods in the paper's order."""
    by_label = defaultdict(list)
    for r in records:
        by_label[(r.suite, *paper_order(r.label))].append(r)
    groups = []
    for (suite, _, label), rs in sorted(by_label.items()):
        scores = by_task(rs, "scores")
        sequences = isinstance(rs[0], SequenceRun)
        forgetting = by_task(rs, "forgetting") if sequences else {}
        groups.append(Group(
            suite=suite, label=label, runs=rs, scores=scores, score=aggregate(scores, resamples),
            mean=pooled_mean(scores), reward=mean_or_nan(r.ret for r in rs),
            fraction=mean_or_nan(r.fraction for r in rs),
            paper={} if rs[0].changed else paper.get(suite, {}).get(rs[0].method, {}),
            forgetting=aggregate(forgetting, resamples), forgetting_mean=pooled_mean(forgetting),
            reward_forgetting=mean_or_nan(r.ret_forgetting for r in rs) if sequences else np.nan))
    return groups


def by_task(records: list, field: str) -> dict:
    """task -> the value of each run: field names a record's dict task -> value."""
    out = defaultdict(list)
    for r in records:
        for task, v in getattr(r, field).items():
            out[task].append(v)
    return dict(out)


def span_text(values) -> str:
    """'10', or '10-40' where the values differ."""
    n = sorted(set(values))
    return str(n[0]) if len(n) == 1 else f"{n[0]}-{n[-1]}"


def seeds_text(by_task: dict) -> str:
    return span_text(len(v) for v in by_task.values())


def episodes_text(runs: list) -> str:
    """The evaluation episodes behind each task's score of one seed."""
    return span_text(r.episodes for r in runs)


# --------------------------------------------------------------------------------------------------
# Figures

def save(fig, out: Path, name: str, written: list) -> None:
    out.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=120)
    plt.close(fig)
    written.append(out / f"{name}.png")


def bars(ax, labels, cis, means, paper, xlabel) -> None:
    """Horizontal bars: our IQMs with 95% CI whiskers (cis None: bars of our means); our mean as a
    circle beside the paper's mean, a diamond, so that each compares with its like."""
    y = np.arange(len(labels))
    if cis is None:
        ax.barh(y, means, color="tab:blue", alpha=0.8, label="ours: mean")
    else:
        mid = np.array([c.iqm for c in cis])
        err = np.array([[c.iqm - c.low for c in cis], [c.high - c.iqm for c in cis]])
        ax.barh(y, mid, xerr=err, capsize=3, color="tab:blue", alpha=0.8, label="ours: IQM, 95% CI")
        ax.scatter(means, y, marker="o", facecolors="none", edgecolors="tab:red", zorder=3,
                   label="ours: mean")
    known = [(i, p) for i, p in enumerate(paper or []) if p is not None]
    if known:
        ax.scatter([p for _, p in known], [i for i, _ in known], marker="D", color="black",
                   zorder=3, label="paper: mean")
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.legend(fontsize=7, loc="best", framealpha=0.7)


def curve_stats(curves: list, resamples: int):
    """curves: (task, [(update, score), ...]) per run -> the updates with scores, and the CI over
    runs at each."""
    steps, cis = [], []
    for step in sorted({s for _, c in curves for s, _ in c}):
        at = defaultdict(list)
        for task, c in curves:
            at[task] += [v for s, v in c if s == step]
        ci = aggregate(at, resamples)
        if ci is not None:
            steps.append(step)
            cis.append(ci)
    return steps, cis


def measure_of(suite: str) -> str:
    if suite not in collect.SUITES:  # a continual run's own sequence
        return "score"
    return MEASURE[collect.domain_of(collect.SUITES[suite][0])]


# --------------------------------------------------------------------------------------------------
# Each stage's tables and figures

def report_pretrain(runs: list, out: Path, resamples: int, written: list, notes: list) -> None:
    if not runs:
        notes.append("missing: no pre-training runs (config.json of stage pretrain) under --runs")
        return
    rows, task_rows = [], []
    for run in runs:
        if not run.tasks:
            notes.append(f"missing: {run.name}: no evaluation in its metrics.jsonl yet")
            continue
        row = {"run": run.name, "model": run.model_size, "seed": run.seed}
        for domain, key, suite in (("metaworld", "metaworld_success_rate", "MT40"),
                                   ("dmcontrol", "dmcontrol_normalized_score", "DMC10")):
            scores = {t: [or_nan(pretrain.task_score(t, r))] for t, r in run.tasks.items()
                      if collect.domain_of(t) == domain}
            row[f"{SHORT[domain]} tasks"] = len(scores)
            row[f"{MEASURE[domain]} IQM [95% CI]"] = aggregate(scores, resamples)
            row[f"{MEASURE[domain]} mean"] = pooled_mean(scores)
            row[f"paper mean (40M, {suite})"] = PAPER_PRETRAIN[key]
        own = {t: [or_nan(r.get("normalized_score_own_data"))] for t, r in run.tasks.items()
               if collect.domain_of(t) == "dmcontrol"}
        # beside the paper's constants: normalized by our own datasets' mean return, labelled
        row["normalized by own data IQM [95% CI]"] = aggregate(own, resamples)
        row["mean reward"] = float(np.mean([r["return"] for r in run.tasks.values()]))
        row["paper mean reward (40M)"] = PAPER_PRETRAIN["mean_return"]
        row["step"] = run.step
        rows.append(row)
        task_rows += [{"run": run.name, "task": t, "domain": collect.domain_of(t),
                       "score": or_nan(pretrain.task_score(t, r)),
                       "success at any step": or_nan(r.get("success_rate_any")),
                       "normalized by own data": or_nan(r.get("normalized_score_own_data")),
                       "return": r["return"]}
                      for t, r in run.tasks.items()]
    write_table(out, "pretrain", rows, "Pre-training: the MDDT on its own tasks (section 3.1). "
                + ci_note(resamples), written)
    write_table(out, "pretrain_per_task", task_rows, "Pre-training, per task: success rate at the "
                "last step (Meta-World) or normalized score (DMControl: by the paper's random and "
                "data-mean returns; beside it by our own dataset's mean return).", written)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for run in runs:
        loss = [(r["step"], r["loss"]) for r in run.metrics if "loss" in r]
        if loss:
            axes[0].plot(*zip(*loss), label=run.name)
        for key, ls in (("metaworld_success_rate", "-"), ("dmcontrol_normalized_score", "--")):
            ev = [(r["step"], r["eval"][key]) for r in run.metrics if key in r.get("eval", {})]
            if ev:
                label = f"{run.name} {MEASURE[key.split('_')[0]]} (mean)"
                axes[1].plot(*zip(*ev), ls, marker="o", label=label)
    if not axes[0].lines and not axes[1].lines:
        plt.close(fig)
        notes.append("missing: pre-training curves: no records in metrics.jsonl")
        return
    axes[0].set(xlabel="update", ylabel="action loss", title="pre-training loss")
    axes[1].set(xlabel="update", ylabel="score", title="pre-training tasks, online (- MT, -- DMC)")
    for ax in axes:
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}K")  # 300K updates: short ticks
        if ax.lines:
            ax.legend(fontsize=7)
    save(fig, out, "pretrain_curves", written)


def report_single(recs: list, out: Path, resamples: int, written: list, notes: list) -> None:
    if not recs:
        notes.append("missing: no single-task runs (results.json of stage finetune) under --runs")
        return
    groups = [g for g in summarize(recs, resamples, PAPER_SINGLE) if g.score is not None]
    rows = [{"suite": g.suite, "method": g.label, "tasks": len(g.scores),
             "seeds": seeds_text(g.scores), "episodes a task": episodes_text(g.runs),
             "score IQM [95% CI]": g.score, "score mean": g.mean,
             "any step mean": mean_or_nan(r.score_any for r in g.runs),
             "paper mean": g.paper.get("score"), "mean reward": g.reward,
             "paper mean reward": g.paper.get("reward"), "trainable fraction": g.fraction,
             "paper fraction": PAPER_FRACTION.get(g.method) if g.default else None}
            for g in groups]
    write_table(out, "single_task", rows, "Single-task fine-tuning (section 3.2): success rate on "
                "CW10/MT, normalized score on DMC. " + ci_note(resamples), written)
    ordered = sorted(recs, key=lambda r: (r.suite, paper_order(r.label), r.task, r.seed))
    task_rows = [{"suite": r.suite, "method": r.label, "task": r.task, "seed": r.seed,
                  "score": r.score, "any step": r.score_any, "return": r.ret,
                  "episodes": r.episodes, "acting": r.acting, "trainable fraction": r.fraction,
                  "run": r.path} for r in ordered]
    write_table(out, "single_task_per_task", task_rows,
                "Single-task fine-tuning, per task and seed: the score (Meta-World: success at "
                "the last step) and beside it success at any step, of the last evaluation's "
                "episodes, acted in `acting`.", written)
    for suite in PAPER_SUITES:  # what the paper's comparison still lacks, one line per suite
        tasks = {m: {r.task for r in recs if r.suite == suite and r.method == m and not r.changed}
                 for m in PAPER_SINGLE[suite]}
        absent = [m for m, ts in tasks.items() if not ts]
        n_tasks = len(collect.SUITES[suite])
        partial = [f"{m} {len(ts)}/{n_tasks}" for m, ts in tasks.items() if 0 < len(ts) < n_tasks]
        if absent:
            notes.append(f"missing: single-task {suite}: no runs of {', '.join(absent)} "
                         "with the defaults on the usual data")
        if partial:
            notes.append(f"missing: single-task {suite}: only some tasks for {', '.join(partial)}")
    suites = sorted({g.suite for g in groups}, key=lambda s: (s not in PAPER_SUITES, s))
    for suite in suites:
        shown = [g for g in groups if g.suite == suite and g.default]
        if shown:
            fig, ax = plt.subplots(figsize=(6, 0.35 * len(shown) + 1.2))
            bars(ax, [g.label for g in shown], [g.score for g in shown], [g.mean for g in shown],
                 [g.paper.get("score") for g in shown], f"{suite.upper()} {measure_of(suite)}")
            ax.set_title(f"Single-task fine-tuning on {suite.upper()}")
            save(fig, out, f"single_task_{suite}", written)
    # Figure 'Success rate vs. fraction of parameters trained' (section 3.2) and the LoRA-rank
    # appendix: the paper's points are its tables' means, so ours are means too
    fig, axes = plt.subplots(1, len(suites), figsize=(5.5 * len(suites), 4), squeeze=False)
    for ax, suite in zip(axes[0], suites):
        for g in groups:
            if g.suite == suite and g.fraction > 0 and not g.method.startswith("ft-mt"):
                ax.scatter(g.fraction, g.mean, color="tab:blue" if g.default else "tab:orange")
                ax.annotate(g.label, (g.fraction, g.mean), fontsize=7, xytext=(4, 4),
                            textcoords="offset points")
        if suite in PAPER_SUITES:
            points = {m: (f, PAPER_SINGLE[suite][m]["score"]) for m, f in PAPER_FRACTION.items()}
            ax.scatter(*zip(*points.values()), marker="D", facecolors="none", edgecolors="gray",
                       label="paper: mean")
            for m, xy in points.items():
                ax.annotate(m, xy, fontsize=7, color="gray", xytext=(4, -10),
                            textcoords="offset points")
            ax.legend(fontsize=7)
        ax.set(xscale="log", xlabel="fraction of parameters trained (log)", title=suite.upper(),
               ylabel=f"{measure_of(suite)} (mean over tasks x seeds)")
    save(fig, out, "score_vs_params", written)
    for suite in suites:  # learning curves from the evaluations in metrics.jsonl
        fig, ax = plt.subplots(figsize=(6, 4))
        for g in groups:
            if g.suite == suite and g.default:
                steps, cis = curve_stats([(r.task, r.curve) for r in g.runs], resamples)
                if steps:
                    ax.plot(steps, [c.iqm for c in cis], marker="o", label=g.label)
                    ax.fill_between(steps, [c.low for c in cis], [c.high for c in cis], alpha=0.2)
        if ax.lines:
            ax.set(xlabel="update", ylabel="score (IQM, 95% CI)",
                   title=f"Single-task fine-tuning on {suite.upper()}")
            ax.legend(fontsize=7)
            save(fig, out, f"learning_curves_{suite}", written)
        else:
            plt.close(fig)
            notes.append(f"missing: learning curves {suite}: no evaluations in metrics.jsonl")


def side_mean(runs: list, side: str, key: str) -> float:
    """The mean over runs of one pre-training aggregate before or after the sequence."""
    return mean_or_nan((getattr(r, side) or {}).get(key) for r in runs)


def report_continual(recs: list, out: Path, resamples: int, written: list, notes: list) -> None:
    if not recs:
        notes.append("missing: no continual runs (results.json of stage continual) under --runs")
        return
    groups = summarize(recs, resamples, PAPER_CONTINUAL)
    rows, task_rows = [], []
    for g in groups:
        row = {"suite": g.suite, "method": g.label, "tasks": len(g.scores),
               "seeds": seeds_text(g.scores), "episodes a task": episodes_text(g.runs),
               "final score IQM [95% CI]": g.score,
               "final score mean": g.mean, "paper mean": g.paper.get("score"),
               "learned mean": mean_or_nan([x for r in g.runs for x in r.learned.values()]),
               "mean reward": g.reward, "paper mean reward": g.paper.get("reward"),
               "forgetting IQM [95% CI]": g.forgetting, "forgetting mean": g.forgetting_mean,
               "paper mean forgetting": g.paper.get("forgetting"),
               "reward forgetting mean": g.reward_forgetting,
               "trainable fraction": g.fraction}
        for key in AGGREGATES:
            for side in ("before", "after"):
                column = f"pre-training {SHORT[key.split('_')[0]]} {side}"
                row[column] = side_mean(g.runs, side, key)
        rows.append(row)
        task_rows += [{"suite": g.suite, "method": g.label, "seed": r.seed, "task": t,
                       "learned": r.learned[t], "final score": r.scores[t],
                       "forgetting": r.forgetting[t],
                       **key_columns(r.keys.get(t, {}))} for r in g.runs for t in r.tasks]
    write_table(out, "continual", rows, "Continual fine-tuning (section 3.3): score on every task "
                "after the last one, what each task scored right after its own training (learned: "
                "the performance matrix's diagonal), forgetting (learned minus at the end), "
                "mean reward at the end, the same forgetting in returns, pre-training tasks "
                "before/after (--eval-pretrain). " + ci_note(resamples), written)
    write_table(out, "continual_per_task", task_rows, "Continual fine-tuning, per task and seed: "
                "learned (right after its own training), at the end, forgetting; for the pools, "
                "the keys the task selected while training on it, while acting right after it "
                "(learned) and at the end (key (share), the three most selected), and the share "
                "of its acting steps on keys it trained: acting selects by similarity alone, "
                "without eq. 3's count penalty.", written)
    for suite in PAPER_SUITES:
        have = {r.method for r in recs if r.suite == suite and not r.changed}
        absent = [m for m in PAPER_CONTINUAL[suite] if m not in have]
        if absent:
            notes.append(f"missing: continual {suite}: no runs of {', '.join(absent)} "
                         "with the defaults on the usual data")
    for suite in sorted({g.suite for g in groups}):
        shown = [g for g in groups if g.suite == suite and g.default and g.score is not None]
        if not shown:
            continue
        labels = [g.label for g in shown]
        fig, axes = plt.subplots(1, 4, figsize=(20, 0.35 * len(shown) + 1.4))
        bars(axes[0], labels, [g.score for g in shown], [g.mean for g in shown],
             [g.paper.get("score") for g in shown], f"final {measure_of(suite)}")
        known = [g for g in shown if g.forgetting is not None]
        bars(axes[1], [g.label for g in known], [g.forgetting for g in known],
             [g.forgetting_mean for g in known], [g.paper.get("forgetting") for g in known],
             "forgetting")
        bars(axes[2], labels, None, [g.reward for g in shown],
             [g.paper.get("reward") for g in shown], "mean reward at the end")
        bars(axes[3], labels, None, [g.reward_forgetting for g in shown], None, "reward forgetting")
        fig.suptitle(f"Continual fine-tuning on {suite.upper()}")
        save(fig, out, f"continual_{suite}", written)
    kept = [r for r in recs if r.before and r.after]  # variants too: L2M's retention run has
    # identity keys
    if not kept:
        notes.append("missing: pre-training retention: no pretrain_before/after (continual.py "
                     "--eval-pretrain)")
        return
    keys = [k for k in AGGREGATES if any(k in r.before for r in kept)]
    retained = summarize(kept, resamples, {})
    names = [f"{g.label} ({g.suite})" for g in retained]
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, len(keys), figsize=(6 * len(keys), 4), squeeze=False)
    for ax, key in zip(axes[0], keys):  # Figure 'Performance on the pre-training tasks after FT'
        ax.bar(x - 0.2, [side_mean(g.runs, "before", key) for g in retained], 0.4, label="before")
        ax.bar(x + 0.2, [side_mean(g.runs, "after", key) for g in retained], 0.4, label="after")
        ax.set_xticks(x, names, rotation=45, ha="right", fontsize=8)
        domain = key.split("_")[0]
        ax.set(ylabel=f"{MEASURE.get(domain, 'reward')} (mean)",
               title=f"pre-training tasks ({SHORT[domain]})")
        ax.legend(fontsize=7)
    save(fig, out, "pretrain_retention", written)


def one_factor_arms(rs: list):
    """(field, rest, arms) for each ABLATIONS field: arms maps each value of `field` to the runs
    that change it alone (one factor at a time); rest is () on the usual data, ("data",) for the
    runs on other data, which are compared among themselves. Fields with one arm are left out."""
    for field in ABLATIONS:
        groups = defaultdict(lambda: defaultdict(list))
        for r in rs:
            rest = tuple(c for c in r.changed if c != field)
            if rest in ((), ("data",)):
                groups[rest][r.settings[field]].append(r)
        for rest, arms in sorted(groups.items()):
            if len(arms) > 1:  # not the defaults alone, nor a field never changed
                yield field, rest, arms


def report_ablations(runs: dict, out: Path, resamples: int, written: list, notes: list) -> None:
    """One plot per (stage, suite, method, field) whose runs differ in that field alone, its arms
    compared on the tasks that every arm has (a study part-way through has run some tasks of an
    arm); runs on other data apart, e.g. 'lora [data=other]' rank 1 against rank 8 on that data."""
    rows = []
    for stage in ("single", "continual"):
        by_method = defaultdict(list)
        for r in runs[stage]:
            by_method[r.suite, r.method].append(r)
        for (suite, method), rs in sorted(by_method.items()):
            for field, rest, arms in one_factor_arms(rs):
                name = f"{method} [data=other]" if rest else method
                values = sorted(arms, key=lambda v: (v is None, isinstance(v, str),
                                                     str(v) if isinstance(v, str) else v or 0))
                arm_scores = {v: by_task(arms[v], "scores") for v in values}
                common = set.intersection(*map(set, arm_scores.values()))
                left = sorted(set().union(*arm_scores.values()) - common)
                if left:
                    notes.append(f"ablation {stage} {suite} {name} {field}: {len(common)} tasks "
                                 f"every arm has, compared on those; left out: {', '.join(left)}")
                if not common:
                    continue
                arm_rows = []
                for v in values:
                    scores = {t: x for t, x in arm_scores[v].items() if t in common}
                    arm_rows.append({"stage": stage, "suite": suite, "method": name,
                                     "field": field, "value": "default" if v is None else str(v),
                                     "tasks": len(scores),
                                     "seeds": seeds_text(scores),
                                     "score IQM [95% CI]": aggregate(scores, resamples),
                                     "score mean": pooled_mean(scores),
                                     "trainable fraction": mean_or_nan(r.fraction
                                                                       for r in arms[v])})
                rows += arm_rows
                shown = [a for a in arm_rows if a["score IQM [95% CI]"] is not None]
                fig, ax = plt.subplots(figsize=(6, 0.35 * len(shown) + 1.2))
                bars(ax, [f"{field}={a['value']}" for a in shown],
                     [a["score IQM [95% CI]"] for a in shown], [a["score mean"] for a in shown],
                     None, "score")
                ax.set_title(f"{name} on {suite.upper()} ({stage}): {field}")
                tag = "_data-other" if rest else ""
                save(fig, out, f"ablation_{stage}_{suite}_{method}_{field}{tag}", written)
    if rows:
        write_table(out, "ablations", rows, "Ablations: runs that differ from the defaults in one "
                    "field. " + ci_note(resamples), written)
    else:
        notes.append("missing: no ablation runs (none changes one of "
                     f"{', '.join(ABLATIONS)})")


# --------------------------------------------------------------------------------------------------
# t-SNE task separation of the pre-trained model (appendix 'Task Separation Analysis')

def task_datasets(data: Path, tasks: list) -> dict:
    """task -> its dataset under the collect.py root `data`, for the tasks collected there."""
    folders = {t: data / collect.domain_of(t) / t for t in tasks}
    return {t: collect.load_dataset(f, verify=False) for t, f in folders.items()
            if (f / "meta.json").exists()}


def windows(ds, n: int, context: int, rng, first: int | None = None) -> dict:
    """n windows of a dataset as the model's keyword inputs (first: see Dataset.sample)."""
    batch = {k: torch.from_numpy(v) for k, v in ds.sample(n, context, rng, first).items()}
    batch["act_mask"] = torch.arange(collect.MAX_ACT_DIM) < batch.pop("act_dim")[:, None]
    return batch


@torch.no_grad()
def tsne_features(net, datasets: dict, layer: int, sequences: int, seed: int = 0) -> dict:
    """token type -> (features (tasks * sequences, d), task index per row): each sequence's hidden
    states at `layer` (0: the embedding layer, k: block k) averaged over its state / rtg / action /
    reward / all tokens. Padded action dims are left out: their PAD tokens would separate tasks by
    action count alone."""
    rng = np.random.default_rng(seed)
    feats = defaultdict(list)
    labels = []
    n = net.cfg.tokens_per_step
    slots = {**net.cfg.slots, "all": list(range(n))}
    net.eval()
    for i, ds in enumerate(datasets.values()):
        batch = windows(ds, sequences, net.cfg.context, rng)
        h = net(**batch, return_hidden=True)[1][layer]
        B, d = h.shape[0], h.shape[-1]
        h = h.view(B, -1, n, d)  # (B, T, tokens per timestep, d)
        real = torch.ones(B, n)
        if net.cfg.action_head == "ce":  # one token per action dim, padded ones included
            real[:, net.cfg.slots["action"]] = batch["act_mask"].float()
        for name, s in slots.items():
            w = real[:, s][:, None, :, None]  # (B, 1, k, 1): every timestep of the sequence
            mean = (h[:, :, s] * w).sum((1, 2)) / (w.sum((1, 2)) * h.shape[1])
            feats[name].append(mean.numpy())
        labels.append(np.full(B, i))
    return {k: (np.concatenate(v), np.concatenate(labels)) for k, v in feats.items()}


def report_tsne(args, out: Path, written: list, notes: list) -> None:
    from sklearn.manifold import TSNE
    ckpt = plumbing.read_checkpoint(args.tsne_checkpoint)
    net = M.from_checkpoint(ckpt)
    layer = int(args.tsne_layer) if args.tsne_layer.isdigit() else -1
    if args.tsne_layer == "embedding":
        layer = 0
    if not 0 <= layer <= net.cfg.n_layer:
        raise plumbing.UserError(f"--tsne-layer {args.tsne_layer}: use 'embedding' or a block "
                                 f"1..{net.cfg.n_layer}")
    if args.tsne_tasks.isdigit():  # the first N pre-training tasks, domains in turn (paper: 10)
        pretrained = ckpt["config"]["tasks"]
        per_domain = [[t for t in pretrained if collect.domain_of(t) == d] for d in MEASURE]
        tasks = [t for turn in zip_longest(*per_domain) for t in turn if t][: int(args.tsne_tasks)]
    else:
        tasks = [collect.canonical_task(t) for t in args.tsne_tasks.split(",")]
    datasets = task_datasets(Path(args.data), tasks)
    notes += [f"missing: t-SNE: no dataset of {t} in {args.data}; left out"
              for t in tasks if t not in datasets]
    if len(datasets) < 2:
        notes.append("missing: t-SNE needs datasets of at least two tasks")
        return
    feats = tsne_features(net, datasets, layer, args.tsne_sequences, args.seed)
    fig, axes = plt.subplots(1, len(feats), figsize=(4 * len(feats) + 2, 4.2))
    colors = plt.get_cmap("tab20" if len(datasets) > 10 else "tab10")
    for ax, (name, (x, task_idx)) in zip(axes, feats.items()):
        # the paper: perplexity 30, cosine distance, 10K iterations; sklearn's default 1000 here
        xy = TSNE(n_components=2, perplexity=min(30.0, len(x) - 1.0), metric="cosine", init="pca",
                  random_state=args.seed).fit_transform(x)
        for i, t in enumerate(datasets):
            ax.scatter(*xy[task_idx == i].T, s=4, color=colors(i % colors.N), label=t)
        ax.set(title=f"{name} tokens", xticks=[], yticks=[])
    axes[-1].legend(fontsize=7, markerscale=3, loc="center left", bbox_to_anchor=(1.02, 0.5))
    where = "embedding layer" if layer == 0 else f"block {layer}"
    fig.suptitle(f"t-SNE of the pre-trained MDDT's hidden states ({where}), "
                 f"{args.tsne_sequences} sequences per task")
    save(fig, out, f"tsne_{'embedding' if layer == 0 else f'block{layer}'}", written)
    report_query_separation(net, Path(args.data), args.tsne_sequences, args.seed, out, written,
                            notes)


EARLY = 16  # an episode's first steps: DMControl's bodies start at rest, unlike most of their data


@torch.no_grad()
def query_separation(net, datasets: dict, layer: int, sequences: int, seed: int = 0) -> dict:
    """How well L2M's query (eq. 2: KeyPool.query, the state tokens at `layer`) tells the tasks
    apart, with one key per task placed ideally: at the mean direction of the task's queries over
    uniform windows, where eq. 4's key term pulls it. -> {"all": the share of uniform windows whose
    nearest key (cosine, as acting selects) is their own task's, "early": the same for windows
    starting in an episode's first EARLY steps, "early per task": task -> share}."""
    rng = np.random.default_rng(seed)
    pool = M.KeyPool(net.cfg, 1, layer=layer, keys=False)
    net.eval()
    unit = lambda q: torch.nn.functional.normalize(q, dim=-1)
    queries = {name: [unit(pool.query(net, windows(ds, sequences, net.cfg.context, rng, first)))
                      for ds in datasets.values()] for name, first in (("all", None),
                                                                       ("early", EARLY))}
    keys = unit(torch.stack([q.mean(0) for q in queries["all"]]))
    hits = {name: [float(((q @ keys.T).argmax(1) == i).float().mean()) for i, q in enumerate(qs)]
            for name, qs in queries.items()}
    return {"all": float(np.mean(hits["all"])), "early": float(np.mean(hits["early"])),
            "early per task": dict(zip(datasets, hits["early"]))}


def report_query_separation(net, data: Path, sequences: int, seed: int, out: Path,
                            written: list, notes: list) -> None:
    """Table query_separation: query_separation on CW10 and on DMC6 at every query layer."""
    rows = []
    for suite in ("cw10", "dmc6"):
        tasks = collect.resolve_tasks(suite)
        datasets = task_datasets(data, tasks)
        if len(datasets) < len(tasks):
            notes.append(f"missing: query separation: {suite} needs all its datasets in {data}")
            continue
        for layer in range(net.cfg.n_layer + 1):
            r = query_separation(net, datasets, layer, sequences, seed)
            rows.append({"suite": suite, "query layer": "embedding" if layer == 0 else
                         f"block {layer}", "all windows": r["all"],
                         f"first {EARLY} steps": r["early"],
                         "first steps, per task": ", ".join(
                             f"{t} {v:.2f}" for t, v in r["early per task"].items())})
    write_table(out, "query_separation", rows, "How well L2M's query tells the tasks apart: the "
                "share of windows whose nearest key by cosine is their own task's, one key per "
                "task at the mean direction of its queries (an ideal pool), by the pre-trained "
                f"model at each query layer; {sequences} windows per task, uniform or starting in "
                f"an episode's first {EARLY} steps.", written)


def modulator_drift(run: Path) -> list[dict]:
    """How far each task's modulator moved after its own task ended, in an L2M run (LoRA pool):
    ||dW_later - dW_own|| / ||dW_own||, dW = A B of the key the task trained most (L2M-oracle: the
    task's index), one norm over all targets and blocks, at the end of the next task and at the
    end of the sequence. Reads the run's state.pt files, which are not committed: a run of your
    own."""
    subs = sorted(p for p in run.glob("[0-9][0-9]-*") if (p / "state.pt").exists()
                  and (p / "done.json").exists() and not p.name.startswith("00-"))
    if len(subs) < 2:
        raise plumbing.UserError(f"{run}: needs the state.pt of two finished tasks (continual.py "
                                 "--method l2m or l2m-oracle, run here: checkpoints are not in "
                                 "git)")
    states = [torch.load(p / "state.pt", map_location="cpu", weights_only=True) for p in subs]
    if "peft.modulators.A.q" not in states[0]:
        raise plumbing.UserError(f"{run}: no LoRA modulation pool in its state.pt")
    targets = [k.rsplit(".", 1)[1] for k in states[0] if k.startswith("peft.modulators.A.")]

    def dW(sd, key):  # (n_layer, in, out) per target, flattened together
        return torch.cat([(sd[f"peft.modulators.A.{t}"][key] @ sd[f"peft.modulators.B.{t}"][key])
                          .flatten() for t in targets])
    rows = []
    for i, sub in enumerate(subs[:-1]):
        trained = plumbing.read_json(sub / "done.json").get("keys_trained")
        key = int(max(trained, key=trained.get)) if trained else i    # the oracle: no keys
        own = dW(states[i], key)
        rows.append({"task": sub.name, "key": key, "share": trained[str(key)] if trained else 1.0,
                     "norm": float(own.norm()),
                     "drift next": float((dW(states[i + 1], key) - own).norm() / own.norm()),
                     "drift end": float((dW(states[-1], key) - own).norm() / own.norm())})
    return rows


# --------------------------------------------------------------------------------------------------

def report_collection(data: Path, out: Path, written: list, notes: list) -> None:
    """The SAC experts' learning curves (appendix 'Dataset'): the evaluations collect.py stores in
    meta.json."""
    curves = {}
    for path in sorted(data.glob("*/*/meta.json")):
        meta = plumbing.read_json(path)
        if meta.get("eval_curve"):
            curves[meta["task"]] = meta
    if not curves:
        notes.append(f"missing: SAC learning curves: no SAC datasets under {data}")
        return
    fig, axes = plt.subplots(1, len(curves), figsize=(4 * len(curves), 3), squeeze=False)
    rows = []
    for ax, (task, m) in zip(axes[0], curves.items()):
        c = m["eval_curve"]
        key = "success" if m["domain"] == "metaworld" else "return"
        ax.plot([p["step"] for p in c], [p[key] for p in c], marker="o")
        ax.set(title=task, xlabel="environment steps",
               ylabel="success rate" if key == "success" else "return")
        rows.append({"task": task, "steps": m["steps"], "width": m["sac"]["hidden"],
                     "final eval": float(c[-1][key]), "best eval": float(max(p[key] for p in c)),
                     "dataset mean return": m["return_mean"], "wall s": m.get("wall_s"),
                     "updates/s (with env)": m.get("updates_per_s_incl_env")})
    save(fig, out, "sac_learning_curves", written)
    write_table(out, "sac_collection", rows, "SAC data collection: deterministic evaluations "
                "during training (collect.py --policy sac).", written)


@torch.no_grad()
def routing(run: Path, data: Path, n_windows: int = 512, seed: int = 0) -> list[dict]:
    """Why an L2M run acts with keys other than those a task trained (KeyPool.select: training
    divides the similarity by the earlier tasks' counts, acting takes the most similar key of
    all). At the end of each task i (its state.pt): the cosine between task i's mean query on its
    data and its top training key, and the best other key; the share of data windows and of
    acting steps whose most similar key is one it trained (acting: task i's episodes of the run's
    own evaluation after task i, the same seeds), also at an episode's start alone; how far the
    acting queries lie from the data's; and the task's score as routed and with its top training
    key forced at every step, beside the share of the forced rollouts' queries that would route to
    its keys: whether a policy leaves its data's states because it routes elsewhere, or routes
    elsewhere because it left them.
    Reads the run's state.pt files, which are not committed: a run of your own, with its
    datasets under `data`."""
    cfg = plumbing.read_json(run / "config.json")
    tasks, settings = cfg["tasks"], continual.ContinualConfig(**cfg["settings"])
    net = pretrain.load_pretrained(cfg["pretrained"]["path"])
    pool = continual.prepare(cfg["method"], net, settings, tasks,
                             continual.identity_keys(cfg["method"], settings))
    datasets, rng = task_datasets(data, tasks), np.random.default_rng(seed)
    if getattr(pool, "keys", None) is None or len(datasets) < len(tasks):
        raise plumbing.UserError(f"{run}: needs an L2M run (keys) and its datasets under {data}")
    unit = lambda x: torch.nn.functional.normalize(x.float(), dim=-1)
    rows = []
    for i, task in enumerate(tasks):
        sub = continual.task_folder(run, i, task)
        net.load_state_dict(torch.load(sub / "state.pt", weights_only=True))
        net.eval()
        trained = [int(k) for k in plumbing.read_json(sub / "done.json")["keys_trained"]]
        keys = unit(pool.keys)
        q_data = unit(pool.query(net, windows(datasets[task], n_windows, net.cfg.context, rng)))
        acting, forced_acting, steps = [], [], []   # the queries of task i's rollouts, their t

        def record(model, batch, task_index):
            acting.append(unit(pool.query(model, batch)))
            steps.append(batch["timesteps"][:, -1])
            return pool(model, batch, task_index)

        def forced(model, batch, task_index):
            """Its top training key's modulator at every step, whatever the query selects."""
            forced_acting.append(unit(pool.query(model, batch)))
            j = torch.full((len(task_index),), trained[0])
            return dict(mod=pool.modulators.mod(j)), dict(idx=j[:, None])
        # VecEnv seeds environment j with seed + j: task i's come after i tasks' episodes
        first = settings.seed + pretrain.EVAL_SEED_OFFSET + i * settings.eval_episodes
        score = {name: pretrain.task_score(task, pretrain.evaluate(
            net, [task], datasets, settings.eval_episodes, first, method=m,
            label=f"routing {task} ({name})")["tasks"][task]) for name, m in
            (("routed", record), ("forced", forced))}
        q_act, t_act = torch.cat(acting), torch.cat(steps)
        # an episode's first step: the query sees one state, and the wrong modulator from there on
        # can lead the rollout away from the data
        q_start = unit(pool.query(net, windows(datasets[task], n_windows, 1, rng, first=1)))
        mean = unit(q_data.mean(0))
        sims = keys @ mean
        others = [k for k in range(len(keys)) if k not in trained]
        best = max(others, key=lambda k: float(sims[k]))
        # the keys acting selects (KeyPool.select out of training: similarity alone)
        own = lambda q: float(torch.isin(pool.select(q), torch.tensor(trained)).float().mean())
        rows.append({"task": task, "top key": trained[0], "cos to it": float(sims[trained[0]]),
                     "best other key": best, "cos to that": float(sims[best]),
                     "data on own keys": own(q_data), "acting on own keys": own(q_act),
                     "data, first step": own(q_start), "acting, steps < 5": own(q_act[t_act < 5]),
                     "cos acting mean, data mean": float(unit(q_act.mean(0)) @ mean),
                     "score": score["routed"], "score, top key forced": score["forced"],
                     "forced rollouts on own keys": own(torch.cat(forced_acting))})
    return rows


def main(argv=None):
    p = plumbing.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--runs", default="runs",
                   help="folder holding the runs of pretrain.py, finetune.py and continual.py")
    p.add_argument("--out", default="results", help="where the tables (.md, .csv) and figures go")
    p.add_argument("--resamples", type=int, default=50_000,
                   help="bootstrap resamples per confidence interval (the paper: 50K)")
    p.add_argument("--data", default=None, help="dataset root (collect.py --out): the SAC learning "
                   "curves, and the sequences of the t-SNE")
    p.add_argument("--tsne-checkpoint", default=None,
                   help="a pre-training ckpt.pt or model.pt: also draw the t-SNE and the table "
                   "query_separation (needs --data)")
    p.add_argument("--tsne-tasks", default="10", help="N: the first N pre-training tasks, domains "
                   "taking turns; or comma-separated task names")
    p.add_argument("--tsne-layer", default="embedding", help="'embedding' or a block 1..n_layer")
    p.add_argument("--tsne-sequences", type=int, default=256,
                   help="sequences of `context` timesteps per task")
    p.add_argument("--seed", type=int, default=0, help="seeds the t-SNE's sequences and projection")
    p.add_argument("--drift", nargs="+", default=None, metavar="RUN",
                   help="only print how far each task's modulator moved after its task, for these "
                   "continual L2M run folders (their state.pt files)")
    p.add_argument("--routing", nargs="+", default=None, metavar="RUN",
                   help="only print, for these continual L2M run folders (their state.pt files; "
                   "needs --data), why acting selects other keys than training (see `routing`)")
    args = p.parse_args(argv)
    if args.routing:
        if not args.data:
            raise plumbing.UserError("--routing needs --data, the run's datasets")
        for run in map(Path, args.routing):
            rows = routing(run, Path(args.data), seed=args.seed)
            print(f"{run}\n" + "\n".join(markdown(rows)))
        return
    if args.drift:
        for run in map(Path, args.drift):
            rows = [{"task": r["task"], "key (share)": f"{r['key']} ({r['share']:.2f})",
                     "norm of A B": r["norm"], "drift, next task": r["drift next"],
                     "drift, end": r["drift end"]} for r in modulator_drift(run)]
            print(f"{run}\n" + "\n".join(markdown(rows)))
        return
    root = Path(args.runs)
    out = Path(args.out)
    if args.resamples < 1 or args.tsne_sequences < 1:
        raise plumbing.UserError("--resamples and --tsne-sequences must be at least 1")
    if not root.is_dir():
        raise plumbing.UserError(f"{root}: no such folder; pass the --out folders of the stages as "
                                 "--runs")
    if args.tsne_checkpoint and not args.data:
        raise plumbing.UserError("--tsne-checkpoint needs --data, the datasets of its sequences")
    plumbing.check_writable(out, [out])
    written, notes = [], []
    runs = find_runs(root, notes)
    if args.data:
        report_collection(Path(args.data), out, written, notes)
    from_data = [w.name for w in written]  # remade only with the datasets, which are not committed
    if not any(runs.values()) and not args.tsne_checkpoint and not written:
        notes.append(f"{root}: no runs found (no config.json with a \"stage\"): nothing to analyze")
        print("\n".join(notes))
        return
    report_pretrain(runs["pretrain"], out, args.resamples, written, notes)
    report_single(runs["single"], out, args.resamples, written, notes)
    report_continual(runs["continual"], out, args.resamples, written, notes)
    report_ablations(runs, out, args.resamples, written, notes)
    if args.tsne_checkpoint:
        n = len(written)
        report_tsne(args, out, written, notes)
        from_data += [w.name for w in written[n:]]
    else:
        notes.append("missing: t-SNE: pass --tsne-checkpoint runs/<preset>/pretrain/ckpt.pt "
                     "--data DATA to draw it")
    # the record. What an earlier run made from datasets that this run lacks stays on record (its
    # files stay too): a clone without the datasets can then remake every other table of `out`
    out.mkdir(parents=True, exist_ok=True)
    old = plumbing.read_json(out / "analyze.json") if (out / "analyze.json").exists() else {}
    made = [w.name for w in written]
    kept = [n for n in old.get("from_data", []) if n not in made and (out / n).exists()]
    if kept:
        notes.append("kept: made from datasets by an earlier run, not remade here: "
                     + ", ".join(kept))
    record = {"args": vars(args), "written": made, "from_data": from_data + kept}
    plumbing.write_json(out / "analyze.json", record)
    for note in notes:
        print(note)
    tables = [str(w) for w in written if w.suffix == ".md"]
    figures = [str(w) for w in written if w.suffix == ".png"]
    print(f"tables ({len(tables)}, each also as .csv): {', '.join(tables) or 'none'}")
    print(f"figures ({len(figures)}): {', '.join(figures) or 'none'}")


if __name__ == "__main__":
    plumbing.run_main(main)
