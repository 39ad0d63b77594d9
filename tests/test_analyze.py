"""analyze.py: the statistics against scipy and by their defining properties; the report on runs
folders whose JSON the tests write in the stages' run-folder format (analyze.py only reads JSON);
the committed tables remade exactly; the t-SNE on a tiny real model and real datasets; and one
end-to-end test through the real stages."""
import csv
import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import torch

import analyze
import collect
import model as M
import plumbing

ROOT = Path(__file__).resolve().parents[1]

# ---- statistics ----------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 10, 13, 30, 101])
def test_iqm_is_scipy_trim_mean(n):
    x = np.random.default_rng(n).normal(size=n)
    assert analyze.iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25), abs=1e-12)
    grid = np.random.default_rng(n).random((3, n))  # tasks x seeds: the IQM of all of them
    assert analyze.iqm(grid) == pytest.approx(scipy.stats.trim_mean(grid.ravel(), 0.25), abs=1e-12)
    assert analyze.iqm({"a": grid[0], "b": grid[1:]}) == pytest.approx(analyze.iqm(grid), abs=1e-12)


def test_interval_contains_point_and_narrows_with_more_seeds():
    rng = np.random.default_rng(0)
    widths = []
    for seeds in (3, 30):
        scores = rng.beta(2, 3, size=(10, seeds)) + np.arange(10)[:, None] * 0.05  # tasks differ
        low, high = analyze.stratified_bootstrap_ci(scores, resamples=2000)
        assert low <= analyze.iqm(scores) <= high
        widths.append(high - low)
    assert widths[1] < widths[0] / 2


def test_resampling_stays_within_each_task():
    # three tasks of four seeds in disjoint ranges: a stratified resample always holds four values
    # of each, so its IQM (the 6 middle of 12) is 1 value of a, all 4 of b, 1 of c: within [10, 11]
    rng = np.random.default_rng(1)
    scores = {"a": rng.random(4), "b": 10 + rng.random(4), "c": 20 + rng.random(4)}
    stats = analyze.bootstrap_iqms(scores, resamples=3000)
    assert stats.min() >= 10 and stats.max() <= 11
    pooled = analyze.bootstrap_iqms({"all": np.concatenate(list(scores.values()))}, resamples=3000)
    assert pooled.min() < 10 or pooled.max() > 11  # one stratum mixes the tasks: the bound breaks
    # one seed per task: nothing to resample, the interval is the point
    one = {"a": [0.2], "b": [0.9], "c": [0.4], "d": [0.7]}
    point = analyze.iqm(list(one.values()))
    assert analyze.stratified_bootstrap_ci(one, resamples=500) == pytest.approx((point, point))
    # a 2-D array is tasks x seeds; ragged dicts and NaNs (no score) are fine; chunks change nothing
    grid = rng.random((5, 3))
    assert np.array_equal(analyze.bootstrap_iqms(grid, 100),
                          analyze.bootstrap_iqms(dict(enumerate(grid)), 100))
    ragged = analyze.bootstrap_iqms({"a": [0.1, 0.5, np.nan], "b": [0.3]}, 200)
    assert np.all((ragged >= 0.1) & (ragged <= 0.5))
    # a table row where some tasks have more seeds than others (a study under way): one stratum,
    # as wide as the same scores of one seed each would give
    ragged = {"a": [0.1, 0.5], "b": [0.3], "c": [0.9]}
    ci = analyze.aggregate(ragged, 200)
    assert ci.low <= analyze.iqm([0.1, 0.5, 0.3, 0.9]) <= ci.high
    assert ci == analyze.aggregate({i: [x] for i, x in enumerate([0.1, 0.5, 0.3, 0.9])}, 200)


# ---- run folders in the stages' format, written as JSON ------------------------------------------

CW = collect.SUITES["cw10"][:3]
DMC = collect.SUITES["dmc6"][:2]
BASE = {"path": "runs/tiny/pretrain/ckpt.pt", "sha256": "a" * 64}
FT_SETTINGS = dict(steps=100, batch_size=32, lr=None, lr_scale=1.0, eval_every=0, eval_episodes=1,
                   lora_rank=8, lora_targets="q,v,fc", prompt_length=25, prompt_dropout=0.2,
                   adapter_reduction=16, bf16=True, seed=0)
CL_SETTINGS = dict(steps=60, batch_size=32, lr=None, lr_scale=1.0, eval_every=0, eval_episodes=1,
                   pool_size=None, lora_rank=8, query_token="state", query_layer="embedding",
                   query_history=5, query_timestep=True, modulator="lora", ewc_lambda=1e4,
                   fisher_batches=4, identity_keys=0, identity_steps=20, bf16=True, seed=0)


def result(task, score, ret=500.0):
    """One task's evaluation as the stages write it (on DMControl the return that scores `score`
    by the paper's constants: analyze recomputes the score from it)."""
    if collect.domain_of(task) == "metaworld":
        return {"return": ret, "return_std": 1.0, "episodes": 3, "target_return": 1000.0,
                "success_rate": score, "success_rate_any": 1.0}
    random, data_mean = collect.DMC_RANDOM_AND_DATA_MEAN[task]
    ret = random + score * (data_mean - random)
    return {"return": ret, "return_std": 1.0, "episodes": 3, "target_return": 1000.0,
            "normalized_score": score, "normalized_score_own_data": score / 2}


def evaluation(scores: dict) -> dict:
    tasks = {t: result(t, s, 1000.0 * s) for t, s in scores.items()}
    return {"aggregate": {"mean_return": float(np.mean([r["return"] for r in tasks.values()]))},
            "tasks": tasks}


def write_metrics(run: Path, evals: dict, torn=True) -> None:
    """metrics.jsonl: loss lines and evaluation lines, with a torn last line (a killed run)."""
    lines = [{"step": s, "loss": 1.0 / s, "lr": 1e-4} for s in range(10, 101, 10)]
    lines += [{"step": s, "eval": ev["aggregate"], "tasks": ev["tasks"]} for s, ev in evals.items()]
    (run / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines)
                                       + ('{"step": 1' if torn else ""))


def pretrain_run(run: Path, scores: dict, seed=0) -> None:
    run.mkdir(parents=True)
    cfg = {"stage": "pretrain", "train": {"seed": seed, "steps": 100, "model_size": "tiny",
                                          "suite": None}, "model": {}, "tasks": list(scores),
           "world_size": 1, "bf16": False}
    (run / "config.json").write_text(json.dumps(cfg))
    ev = evaluation(scores)
    ev["aggregate"]["metaworld_success_rate"] = 0.5
    write_metrics(run, {50: ev, 100: ev})


def finetune_run(run: Path, method: str, scores: dict, seed=0, base=BASE, finished=True,
                 data=None, **changed) -> None:
    """A finetune.py run folder: config.json, metrics.jsonl and (finished) results.json. data:
    task -> its dataset's hash, where not the usual "h0"."""
    run.mkdir(parents=True)
    cfg = {"stage": "finetune", "method": method, "tasks": list(scores),
           "settings": {**FT_SETTINGS, "seed": seed, **changed}, "changed": changed,
           "pretrained": base, "data": {t: "h0" for t in scores} | (data or {}), "model": {}}
    (run / "config.json").write_text(json.dumps(cfg))
    ev = evaluation(scores)
    write_metrics(run, {50: evaluation({t: s / 2 for t, s in scores.items()}), 100: ev})
    if finished:
        fraction = {"ft": 1.0, "lora": 0.01}.get(method, 0.002)
        res = {"method": method, "step": 100, "trainable_params": 10,
               "trainable_fraction": fraction, "wall_s": 1.0}
        (run / "results.json").write_text(json.dumps(res))


def continual_run(run: Path, method: str, tasks: list, matrix, seed=0, retention=False,
                  returns=None, finished=True, keys=None, **changed) -> None:
    """A continual.py run folder: config.json, NN-<task>/done.json per finished task (returns: their
    evaluations' returns, row i after task i) and (finished) results.json."""
    run.mkdir(parents=True)
    cfg = {"stage": "continual", "method": method, "tasks": tasks,
           "settings": {**CL_SETTINGS, "seed": seed, **changed}, "changed": changed,
           "pretrained": BASE, "data": {t: "h0" for t in tasks}, "eval_pretrain": retention,
           "model": {}}
    (run / "config.json").write_text(json.dumps(cfg))
    matrix = np.asarray(matrix, float)
    returns = 1000 * matrix if returns is None else np.asarray(returns, float)
    done = len(tasks) if finished else 1
    for i, t in enumerate(tasks[:done]):
        sub = run / f"{i + 1:02d}-{t}"
        sub.mkdir()
        ev = {"aggregate": {"mean_return": float(returns[i].mean())},
              "tasks": {u: result(u, matrix[i, j], returns[i, j]) for j, u in enumerate(tasks)}}
        if t in (keys or {}):   # the keys task t acted with right after its training
            ev["tasks"][t]["keys"] = keys[t].get("learned", {})
        (sub / "done.json").write_text(json.dumps({"task": t}))
        write_metrics(sub, {i + 1: ev})
    if not finished:
        return
    forgetting = np.diag(matrix) - matrix[-1]
    res = {"method": method, "tasks": tasks, "matrix": matrix.tolist(),
           "final": float(matrix[-1].mean()), "forgetting": dict(zip(tasks, forgetting.tolist())),
           "mean_forgetting": float(forgetting.mean()), "mean_return": float(returns[-1].mean()),
           "trainable_params": 10, "trainable_fraction": 0.01, "wall_s": 1.0,
           **({"keys": {t: {k: v for k, v in shares.items() if k != "learned"}
                        for t, shares in keys.items()}} if keys else {})}
    if retention:   # the pre-training tasks scored before (beside the runs) and after
        for path, success, score in ((run.parent / "pretrain_before.json", 0.6, 0.9),
                                     (run / "pretrain_after.json", 0.3, 0.5)):
            tasks_ev = {"reach-v3": result("reach-v3", success), DMC[0]: result(DMC[0], score)}
            tasks_ev["reach-v3"]["success_rate_any"] = 1.0
            path.write_text(json.dumps({"aggregate": {}, "tasks": tasks_ev}))
    (run / "results.json").write_text(json.dumps(res))


def run_analyze(runs, out, *extra, resamples="200"):
    analyze.main(["--runs", str(runs), "--out", str(out), "--resamples", resamples, *extra])
    return {p.stem: list(csv.DictReader(open(p))) for p in Path(out).glob("*.csv")}


@pytest.fixture
def runs(tmp_path):
    """Every stage's runs in folders of their own choosing: two seeds, a LoRA-rank ablation, a
    multi-task baseline, continual runs with retention, L2M query-layer and -timestep ablations,
    an unfinished run of each stage and one repeated run."""
    rng = np.random.default_rng(0)
    root = tmp_path / "runs"
    pretrain_run(root / "pretrain" / "tiny", {CW[0]: 0.4, DMC[0]: 0.7})
    for seed in (0, 1):
        for method in ("ft", "lora"):
            for task in CW + DMC:
                finetune_run(root / f"finetune-s{seed}" / method / task, method,
                             {task: float(rng.random())}, seed)
    for rank in (2, 16):
        for task in CW:
            finetune_run(root / "ablation" / f"rank{rank}" / task, "lora",
                         {task: float(rng.random())}, lora_rank=rank)
    finetune_run(root / "finetune-s0" / "ft-mt-pretrained" / "cw10+dmc6", "ft-mt-pretrained",
                 {t: float(rng.random()) for t in CW + DMC})
    finetune_run(root / "finetune-s0" / "lora-unfinished", "lora", {CW[0]: 0.1}, finished=False)
    finetune_run(root / "repeat" / "ft" / CW[0], "ft", {CW[0]: 0.5})  # as finetune-s0/ft/<CW[0]>
    cw10 = collect.SUITES["cw10"]
    for seed in (0, 1):
        for method in ("l2m", "ft", "ewc"):
            continual_run(root / f"continual-s{seed}" / "cw10" / method, method, cw10,
                          rng.random((10, 10)), seed, retention=True)
    continual_run(root / "ablation" / "layer", "l2m", cw10, rng.random((10, 10)),
                  query_layer="first")
    continual_run(root / "continual-s0" / "dmc6" / "l2m", "l2m", collect.SUITES["dmc6"],
                  rng.random((6, 6)), finished=False)  # killed after its first task
    continual_run(root / "ablation" / "timestep", "l2m", cw10, rng.random((10, 10)),
                  query_timestep=False)
    return root


def test_report_on_a_runs_folder(runs, tmp_path, capsys):
    out = tmp_path / "results"
    tables = run_analyze(runs, out)
    printed = capsys.readouterr().out
    assert sorted(tables) == ["ablations", "continual", "continual_per_task", "pretrain",
                              "pretrain_per_task", "single_task", "single_task_per_task"]
    for name in tables:
        assert (out / f"{name}.md").exists()
    for name in ("pretrain_curves", "single_task_cw10", "single_task_dmc6", "score_vs_params",
                 "learning_curves_cw10", "learning_curves_dmc6", "continual_cw10",
                 "pretrain_retention", "ablation_single_cw10_lora_lora_rank",
                 "ablation_continual_cw10_l2m_query_layer"):
        assert (out / f"{name}.png").stat().st_size > 1000, name
    assert not list(out.glob("tsne_*.png"))
    single = (out / "single_task.md").read_text()
    assert "| cw10 | lora | 3 | 2 |" in single and "lora [lora_rank=2]" in single
    ft = next(r for r in tables["single_task"] if r["suite"] == "cw10" and r["method"] == "ft")
    col = "score IQM [95% CI]"
    assert float(ft[col + " low"]) <= float(ft[col]) <= float(ft[col + " high"])
    assert ft["paper mean"] == "0.83" and ft["paper fraction"] == "1.0"  # the paper's table: means
    rank2 = next(r for r in tables["single_task"] if r["method"] == "lora [lora_rank=2]")
    assert rank2["paper mean"] == "" and rank2["paper fraction"] == ""  # an ablation: no paper
    mt = next(r for r in tables["single_task"] if r["method"] == "ft-mt-pretrained")
    assert mt["tasks"] == "3" and mt["suite"] == "cw10"  # a multi-task run: one row per suite
    # the per-task table names each run by its folder under --runs (the tables do not depend on it)
    per_task = tables["single_task_per_task"]
    assert {r["run"] for r in per_task if r["method"] == "lora [lora_rank=16]"} == {
        f"ablation/rank16/{t}" for t in CW}
    continual = (out / "continual.md").read_text()
    assert "| cw10 | l2m | 10 | 2 |" in continual and "l2m [query_layer=first]" in continual
    assert "l2m [query_timestep=False]" in continual
    l2m = next(r for r in tables["continual"] if r["method"] == "l2m")
    assert l2m["paper mean"] == "0.65" and l2m["paper mean forgetting"] == "0.07"
    assert float(l2m["pre-training MT before"]) == 0.6
    assert float(l2m["pre-training MT after"]) == 0.3
    lines = printed.splitlines()
    expect = ["missing: single-task cw10: no runs of ft-last+head, ft-head, adapters",
              "missing: single-task dmc6: only some tasks for ft 2/6, lora 2/6",
              "missing: continual dmc6: no runs of ft,", "missing: t-SNE",
              "duplicate: repeat/ft/" + CW[0]]
    for start in expect:
        assert any(line.startswith(start) for line in lines), start
    assert any(line.startswith("incomplete: ") and "lora-unfinished" in line for line in lines)
    assert any(line.startswith("incomplete: ") and "dmc6/l2m" in line and "1 of 6" in line
               for line in lines)
    assert not any(line.startswith("skipped") for line in lines)
    assert lines[-2].startswith("tables (7") and lines[-1].startswith("figures (")
    record = json.loads((out / "analyze.json").read_text())
    assert record["args"]["resamples"] == 200 and "single_task.csv" in record["written"]


def test_table_numbers_by_hand(tmp_path):
    """Known scores, their IQM and mean worked out by hand, beside the paper's mean.
    LoRA on two CW10 tasks x four seeds: sorted 0, .2, .4, .5, .5, .6, .9, 1; the IQM drops two at
    each end: (.4 + .5 + .5 + .6) / 4 = 0.5; the mean is 4.1 / 8 = 0.5125.
    L2M on CW10, the last row 0, 0, 0, 0, 0, .5, .6, .7, .8, 1: the IQM drops int(10 / 4) = 2 at
    each end: (0 + 0 + 0 + .5 + .6 + .7) / 6 = 0.3; the mean 3.6 / 10 = 0.36."""
    root = tmp_path / "runs"
    seeds = {CW[0]: [0.0, 0.2, 0.4, 1.0], CW[1]: [0.5, 0.5, 0.6, 0.9]}
    for task, scores in seeds.items():
        for seed, score in enumerate(scores):
            finetune_run(root / "ft" / f"s{seed}" / task, "lora", {task: score}, seed)
    cw10 = collect.SUITES["cw10"]
    matrix = np.ones((10, 10))
    matrix[-1] = [0, 0, 0, 0, 0, 0.5, 0.6, 0.7, 0.8, 1.0]
    continual_run(root / "cl" / "l2m", "l2m", cw10, matrix,
                  keys={cw10[0]: {"trained": {"3": 0.9, "4": 0.1}, "learned": {"7": 0.6, "4": 0.4},
                                  "acting": {"3": 1.0}},
                        cw10[2]: {"trained": {"5": 1.0}, "learned": {"5": 1.0}, "acting": {}}})
    tables = run_analyze(root, tmp_path / "out", resamples="500")
    (lora,) = tables["single_task"]
    assert float(lora["score IQM [95% CI]"]) == pytest.approx(0.5)
    assert float(lora["score mean"]) == pytest.approx(0.5125)
    assert lora["paper mean"] == "0.75" and lora["seeds"] == "4"
    assert float(lora["score IQM [95% CI] low"]) <= 0.5 <= float(lora["score IQM [95% CI] high"])
    # 3 episodes a task and seed; success at any step (1 in every run here) beside the last step's
    assert "| cw10 | lora | 2 | 4 | 3 | 0.50 [" in (tmp_path / "out" / "single_task.md").read_text()
    assert float(lora["any step mean"]) == 1.0 and lora["episodes a task"] == "3"
    per_task = tables["single_task_per_task"][0]
    assert float(per_task["any step"]) == 1.0 and per_task["episodes"] == "3"
    assert per_task["acting"] == "-"   # these evaluations record no acting dtype
    (l2m,) = tables["continual"]
    assert float(l2m["final score IQM [95% CI]"]) == pytest.approx(0.3)
    assert float(l2m["final score mean"]) == pytest.approx(0.36)
    assert float(l2m["forgetting mean"]) == pytest.approx(1 - 0.36)  # the diagonal is all 1
    assert float(l2m["learned mean"]) == 1.0 and l2m["paper mean"] == "0.65"
    rows = {r["task"]: r for r in tables["continual_per_task"]}
    assert [float(rows[t]["learned"]) for t in cw10] == [1.0] * 10
    assert rows[cw10[0]]["keys training"] == "3 (0.90), 4 (0.10)"   # results.json's keys
    assert rows[cw10[0]]["keys acting, end"] == "3 (1.00)" and rows[cw10[1]]["keys training"] == ""
    assert rows[cw10[0]]["keys acting, learned"] == "7 (0.60), 4 (0.40)"   # its own evaluation's
    assert float(rows[cw10[0]]["on its keys, learned"]) == pytest.approx(0.4)   # key 4 of 3, 4
    assert float(rows[cw10[0]]["on its keys, end"]) == 1.0
    assert float(rows[cw10[2]]["on its keys, learned"]) == 1.0   # read from 03-<task>'s evaluation


def test_pretrain_tables_give_both_dmc_normalizations(tmp_path):
    """DMControl by the paper's constants and, labelled beside it, by our own data (here half the
    paper's score, as result() writes it): per task, and the IQM over the four DMC tasks."""
    dmc = collect.SUITES["dmc10"][:4]
    scores = {CW[0]: 1.0, **dict(zip(dmc, [0.2, 0.4, 0.6, 0.8]))}
    pretrain_run(tmp_path / "runs" / "pretrain", scores)
    tables = run_analyze(tmp_path / "runs", tmp_path / "out", resamples="200")
    rows = {r["task"]: r for r in tables["pretrain_per_task"]}
    for t in dmc:
        assert float(rows[t]["score"]) == pytest.approx(scores[t])
        assert float(rows[t]["normalized by own data"]) == pytest.approx(scores[t] / 2)
    assert rows[CW[0]]["normalized by own data"] == "nan"   # Meta-World: success, not normalized
    (row,) = tables["pretrain"]
    # IQM of four scores: the middle two, (0.4 + 0.6) / 2 = 0.5, and half of it by own data
    assert float(row["normalized score IQM [95% CI]"]) == pytest.approx(0.5)
    assert float(row["normalized by own data IQM [95% CI]"]) == pytest.approx(0.25)


def test_ablation_arms_are_compared_on_the_tasks_every_arm_has(tmp_path, capsys):
    """An arm run on some tasks only (a study part-way through): each arm's row is over the tasks
    both have, here CW[0] and CW[1], and a note names what was left out. ft-mt-scratch on other
    data for CW[0] only shares no task with its default arm: no rows."""
    root = tmp_path / "runs"
    for task, score in zip(CW, (0.2, 0.4, 1.0)):
        finetune_run(root / "lora" / task, "lora", {task: score})
    for task, score in zip(CW[:2], (0.6, 0.8)):
        finetune_run(root / "rank1" / task, "lora", {task: score}, lora_rank=1)
    finetune_run(root / "mt", "ft-mt-scratch", {t: 0.5 for t in CW},
                 base={"path": None, "sha256": None}, data={CW[0]: "h1"})
    tables = run_analyze(root, tmp_path / "out", resamples="50")
    rows = {r["value"]: r for r in tables["ablations"]}
    assert sorted(rows) == ["1", "8"]
    assert rows["8"]["tasks"] == rows["1"]["tasks"] == "2"
    assert float(rows["8"]["score mean"]) == pytest.approx(0.3)  # (0.2 + 0.4) / 2, not 1.6 / 3
    assert float(rows["1"]["score mean"]) == pytest.approx(0.7)
    printed = capsys.readouterr().out
    assert f"ablation single cw10 lora lora_rank: 2 tasks every arm has, compared on those; " \
           f"left out: {CW[2]}" in printed


def test_ablation_arms_on_other_data_are_compared_among_themselves(tmp_path):
    """LoRA rank 8 and rank 1 on other data for CW[0] (a rerun on data collected in fp32) make
    their own rank ablation, 'lora [data=other]'; the usual-data rank 8 and its other-data rerun
    make the 'data' one; rank 1 on other data is in neither of the usual-data arms."""
    root = tmp_path / "runs"
    for task, score in zip(CW, (0.2, 0.4, 1.0)):
        finetune_run(root / "lora" / task, "lora", {task: score})
    for method in ("ft", "ia3"):  # the usual data stays the most used one
        finetune_run(root / method, method, {CW[0]: 0.5})
    other = {CW[0]: "h1"}
    finetune_run(root / "rerun" / CW[0], "lora", {CW[0]: 0.6}, data=other)
    finetune_run(root / "rank1" / CW[0], "lora", {CW[0]: 0.1}, data=other, lora_rank=1)
    tables = run_analyze(root, tmp_path / "out", resamples="50")
    rows = {(r["method"], r["field"], r["value"]): float(r["score mean"])
            for r in tables["ablations"]}
    assert rows == {("lora [data=other]", "lora_rank", "1"): 0.1,
                    ("lora [data=other]", "lora_rank", "8"): 0.6,
                    ("lora", "data", "other"): 0.6, ("lora", "data", "default"): 0.2}
    assert (tmp_path / "out" / "ablation_single_cw10_lora_lora_rank_data-other.png").exists()


def test_partial_corrupt_and_empty_folders(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    analyze.main(["--runs", str(empty), "--out", str(tmp_path / "r0")])
    assert "nothing to analyze" in capsys.readouterr().out and not (tmp_path / "r0").exists()
    only = tmp_path / "only"  # one continual run, no retention, nothing else
    continual_run(only / "l2m", "l2m", collect.SUITES["dmc6"], np.eye(6))
    run_analyze(only, tmp_path / "r1", resamples="50")
    printed = capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "r1").iterdir()) == [
        "analyze.json", "continual.csv", "continual.md", "continual_dmc6.png",
        "continual_per_task.csv", "continual_per_task.md"]
    for line in ("missing: no pre-training runs", "missing: no single-task runs",
                 "missing: pre-training retention", "missing: no ablation runs"):
        assert any(x.startswith(line) for x in printed.splitlines()), line
    with pytest.raises(plumbing.UserError, match="no such folder"):
        analyze.main(["--runs", str(tmp_path / "nope")])
    with pytest.raises(plumbing.UserError, match="needs --data"):
        analyze.main(["--runs", str(empty), "--tsne-checkpoint", "x.pt"])
    script = [sys.executable, str(ROOT / "analyze.py"), "--runs"]
    r = subprocess.run(script + [str(empty), "--out", str(tmp_path / "r2")], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)  # the script itself: exit 0, one line
    assert r.returncode == 0 and "nothing to analyze" in r.stdout, r.stderr
    assert not (tmp_path / "r2").exists()
    # a torn results.json is a corrupt file, never 'no runs': one line naming it, exit 2
    torn = tmp_path / "torn"
    finetune_run(torn / "lora", "lora", {CW[0]: 0.5})
    (torn / "lora" / "results.json").write_text('{"method": "lo')
    r = subprocess.run(script + [str(torn), "--out", str(tmp_path / "r3")], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert str(torn / "lora" / "results.json") in r.stderr and "corrupt" in r.stderr
    # metrics.jsonl: a torn last line is a killed run's (skipped); a bad line before it is corrupt
    shutil.rmtree(torn / "lora")
    finetune_run(torn / "ft", "ft", {CW[0]: 0.5})
    lines = (torn / "ft" / "metrics.jsonl").read_text().splitlines()
    (torn / "ft" / "metrics.jsonl").write_text("\n".join(["{oops"] + lines))
    with pytest.raises(plumbing.UserError, match="metrics.jsonl: corrupt JSON on line 1"):
        analyze.main(["--runs", str(torn), "--out", str(tmp_path / "r4")])


def test_reward_forgetting_from_each_tasks_done_file(tmp_path):
    """The continual table also gives forgetting in returns, from the NN-task evaluations:
    returns [[10, 0], [4, 8]] forget 10 - 4 = 6 and 8 - 8 = 0, mean 3."""
    tasks = ["hammer-v3", "push-wall-v3"]
    continual_run(tmp_path / "runs" / "ft", "ft", tasks, np.zeros((2, 2)),
                  returns=[[10.0, 0.0], [4.0, 8.0]])
    (row,) = run_analyze(tmp_path / "runs", tmp_path / "out", resamples="50")["continual"]
    assert float(row["reward forgetting mean"]) == pytest.approx(3.0)
    assert row["suite"] == "hammer-v3,push-wall-v3" and row["paper mean"] == ""  # not CW10


def test_ablation_labels_come_from_changed_fields_and_the_base(tmp_path):
    """A run is labelled by its config.json "changed" ablation fields, by its base model when
    that is not the one most runs of its stage used, and on each task whose dataset is not the one
    most runs of that task used; settings outside ABLATIONS (eval_episodes) and no base at all
    (ft-mt-scratch) label nothing. A run that differs only in --lr-scale is its own arm, not a
    duplicate of the default's."""
    root = tmp_path / "runs"
    other = {"path": "runs/tiny/pretrain-mt40/ckpt.pt", "sha256": "b" * 64}
    for i, task in enumerate(CW):
        finetune_run(root / "a" / task, "lora", {task: 0.5}, eval_episodes=7)
        finetune_run(root / "b" / task, "lora", {task: 0.5}, base=other)
        finetune_run(root / "c" / task, "lora", {task: 0.5}, lora_rank=4, lora_targets="q,v")
        finetune_run(root / "e" / task, "lora", {task: 0.5}, steps=7)
        finetune_run(root / "f" / task, "lora", {task: 0.5}, lr_scale=30.0)  # not a duplicate
    finetune_run(root / "d", "ft-mt-scratch", {t: 0.5 for t in CW},
                 base={"path": None, "sha256": None}, data={CW[0]: "h1"})
    tables = run_analyze(root, tmp_path / "out", resamples="50")
    assert [r["method"] for r in tables["single_task"]] == [
        "lora", "lora [lora_rank=4, lora_targets=q,v]", "lora [lr_scale=30.0]",
        "lora [pretrained=pretrain-mt40]", "lora [steps=7]", "ft-mt-scratch",
        "ft-mt-scratch [data=other]"]
    labels = {(r["method"], r["task"]) for r in tables["single_task_per_task"]}
    assert {t for m, t in labels if m == "ft-mt-scratch [data=other]"} == {CW[0]}
    rows = tables["ablations"]  # one factor at a time: the two-field run is in no ablation
    assert {(r["field"], r["value"]) for r in rows} == {("pretrained", "pretrain"),
                                                        ("pretrained", "pretrain-mt40"),
                                                        ("steps", "100"), ("steps", "7"),
                                                        ("lr_scale", "1.0"), ("lr_scale", "30.0")}


# ---- the committed tables are exactly what analyze.py makes from the committed runs ------------

def table_names(folder: Path) -> set:
    return {p.name for p in folder.iterdir() if p.suffix in (".md", ".csv")}


def assert_remade(preset: Path, tmp: Path) -> None:
    """analyze.py on preset/runs, with the resamples its analyze.json records, writes every .md and
    .csv table in preset/ byte for byte (those from --data excepted: datasets are not committed)."""
    assert (preset / "analyze.json").exists(), f"{preset}: no analyze.json; run analyze.py again"
    record = json.loads((preset / "analyze.json").read_text())
    analyze.main(["--runs", str(preset / "runs"), "--out", str(tmp),
                  "--resamples", str(record["args"]["resamples"])])
    committed = table_names(preset) - set(record["from_data"])
    assert committed == table_names(tmp), f"{preset}: tables differ from what analyze.py makes"
    for name in sorted(committed):
        same = (preset / name).read_bytes() == (tmp / name).read_bytes()
        assert same, f"{preset / name} is stale"


def test_committed_tables_are_what_analyze_makes(runs, tmp_path):
    """Every results/<preset>/ with a runs/ folder: its tables are what analyze.py makes from those
    runs. Then the same check on a preset folder made here (none may be committed yet), where a
    table changed by hand is caught."""
    for preset in sorted(p.parent for p in (ROOT / "results").glob("*/runs") if p.is_dir()):
        assert_remade(preset, tmp_path / "remade" / preset.name)
    preset = tmp_path / "results" / "fixture"
    shutil.copytree(runs, preset / "runs")
    analyze.main(["--runs", str(preset / "runs"), "--out", str(preset), "--resamples", "300"])
    assert_remade(preset, tmp_path / "again")
    with open(preset / "single_task.md", "a") as f:
        f.write("\n")
    with pytest.raises(AssertionError, match="single_task.md is stale"):
        assert_remade(preset, tmp_path / "third")


# ---- the script's surface ------------------------------------------------------------------------

def test_help_shows_every_flag_with_its_default():
    r = subprocess.run([sys.executable, str(ROOT / "analyze.py"), "--help"], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    flags = {w.strip("[],") for w in r.stdout.split() if w.startswith("[--")}
    assert r.returncode == 0 and len(flags) == 11, r.stdout
    assert " ".join(r.stdout.split()).count("(default: ") == len(flags)


# ---- t-SNE on a tiny real model and real datasets ------------------------------------------------

def tsne_inputs(tmp_path):
    """Random-action datasets of three tasks and a tiny untrained model's checkpoint."""
    data, tasks = tmp_path / "data", ["reach-v3", "hammer-v3", "point_mass-easy"]
    for task in tasks:
        arrays, info = collect.collect_random(task, 1, seed=0)
        collect.write_dataset(data, task, arrays, info)
    torch.manual_seed(0)
    net = M.MDDT(M.config_for("tiny"))
    ckpt = tmp_path / "ckpt.pt"  # the keys of pretrain.py's checkpoint that a reader needs
    torch.save({"model": net.state_dict(),
                "config": {"model": dataclasses.asdict(net.cfg), "tasks": tasks}}, ckpt)
    return data, tasks, net, ckpt


def test_tsne_writes_the_figure(tmp_path):
    data, tasks, net, ckpt = tsne_inputs(tmp_path)
    empty = tmp_path / "runs"
    empty.mkdir()
    out = tmp_path / "results"
    args = ["--runs", str(empty), "--out", str(out), "--tsne-checkpoint", str(ckpt), "--data",
            str(data), "--tsne-sequences", "32", "--tsne-tasks", "3"]
    analyze.main(args + ["--tsne-layer", "2"])
    assert (out / "tsne_block2.png").stat().st_size > 5000
    datasets = {t: collect.load_dataset(data / collect.domain_of(t) / t) for t in tasks}
    feats = analyze.tsne_features(net, datasets, 0, 32)
    assert set(feats) == {"state", "rtg", "action", "reward", "all"}
    x, labels = feats["state"]
    assert x.shape == (96, net.cfg.n_embd) and np.bincount(labels).tolist() == [32, 32, 32]
    for bad in ("7", "first"):
        with pytest.raises(plumbing.UserError, match="tsne-layer"):
            analyze.main(args + ["--tsne-layer", bad])


def test_query_separation_tells_domains_apart(tmp_path):
    """Meta-World and DMControl states fill different dims of the unified layout: even an untrained
    model's query tells reach from point_mass nearly always; a task's copy cannot be told from it
    (half the windows go to the wrong one of the two)."""
    data, tasks, net, _ = tsne_inputs(tmp_path)
    datasets = {t: collect.load_dataset(data / collect.domain_of(t) / t) for t in tasks}
    r = analyze.query_separation(net, {t: datasets[t] for t in ("reach-v3", "point_mass-easy")},
                                 0, 256)
    assert r["all"] > 0.9 and r["early"] > 0.9 and list(r["early per task"]) == tasks[::2]
    r = analyze.query_separation(net, {"a": datasets["reach-v3"], "b": datasets["reach-v3"]},
                                 1, 256)
    assert 0.4 < r["all"] < 0.6


def test_what_came_from_datasets_stays_on_record_without_them(runs, tmp_path):
    """A clone has the runs but not the datasets: analyze.py there keeps the earlier record of the
    files made from datasets (the t-SNE here) while they are in --out, and drops one removed."""
    data, _, _, ckpt = tsne_inputs(tmp_path)
    out = tmp_path / "results"
    plain = ["--runs", str(runs), "--out", str(out), "--resamples", "50"]
    record = lambda: json.loads((out / "analyze.json").read_text())
    analyze.main(plain + ["--tsne-checkpoint", str(ckpt), "--data", str(data),
                          "--tsne-sequences", "32", "--tsne-tasks", "3"])
    assert record()["from_data"] == ["tsne_embedding.png"]
    analyze.main(plain)
    assert record()["from_data"] == ["tsne_embedding.png"]
    assert "tsne_embedding.png" not in record()["written"]
    (out / "tsne_embedding.png").unlink()
    analyze.main(plain)
    assert record()["from_data"] == []


# ---- END-TO-END: the real stages, then analyze.py ------------------------------------------------

def test_end_to_end_with_the_real_stages(tmp_path):
    """The only test here that runs pretrain.py, finetune.py and continual.py (tiny, a few updates):
    analyze.py finds each run by its config.json and reports it."""
    data = tmp_path / "data"
    for task in ("reach-v3", "hammer-v3", "push-wall-v3", "pendulum-swingup"):
        arrays, info = collect.collect_random(task, 1, seed=0)
        collect.write_dataset(data, task, arrays, info)
    runs = tmp_path / "runs"
    common = ["--preset", "tiny", "--data", str(data), "--steps", "4", "--eval-episodes", "1"]
    base = ["--pretrained", str(runs / "pretrain" / "ckpt.pt")]
    stages = [["pretrain.py", "--tasks", "reach,pendulum-swingup", "--out", str(runs / "pretrain")],
              ["finetune.py", "--method", "lora", "--task", "hammer", "--out",
               str(runs / "finetune"), *base],
              ["continual.py", "--method", "ft", "--tasks", "hammer,push-wall", "--out",
               str(runs / "continual"), *base]]
    for script, *args in stages:
        r = subprocess.run([sys.executable, str(ROOT / script), *args, *common],
                           capture_output=True, text=True, timeout=600, cwd=ROOT)
        assert r.returncode == 0, f"{script}: {r.stderr}"
    r = subprocess.run([sys.executable, str(ROOT / "analyze.py"), "--runs", str(runs), "--out",
                        str(tmp_path / "out"), "--resamples", "100"], capture_output=True,
                       text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert not any(line.startswith(("skipped", "incomplete")) for line in r.stdout.splitlines())
    tables = {p.stem: list(csv.DictReader(open(p))) for p in (tmp_path / "out").glob("*.csv")}
    # --steps 4 differs from the tiny preset's: an ablation field, so it labels the runs
    assert [row["method"] for row in tables["single_task"]] == ["lora [steps=4]"]
    assert [row["method"] for row in tables["continual"]] == ["ft [steps=4]"]
    assert [row["run"] for row in tables["pretrain"]] == ["pretrain"]
