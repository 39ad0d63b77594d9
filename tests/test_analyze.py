"""analyze.py: the statistics against scipy and by their defining properties, the whole report on a small
runs folder in the exact formats the stages write, and the t-SNE on a tiny real model and real datasets."""
import csv
import json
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

ROOT = Path(__file__).resolve().parents[1]

# ---- statistics ----------------------------------------------------------------------------------------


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
        scores = rng.beta(2, 3, size=(10, seeds)) + np.arange(10)[:, None] * 0.05  # tasks differ a little
        low, high = analyze.stratified_bootstrap_ci(scores, resamples=2000)
        assert low <= analyze.iqm(scores) <= high
        widths.append(high - low)
    assert widths[1] < widths[0] / 2


def test_resampling_stays_within_each_task():
    # three tasks of four seeds in disjoint ranges: a stratified resample always holds four values of each,
    # so its IQM (the 6 middle of 12) is 1 value of task a, all 4 of b, 1 of c: between 10 and 11
    rng = np.random.default_rng(1)
    scores = {"a": rng.random(4), "b": 10 + rng.random(4), "c": 20 + rng.random(4)}
    stats = analyze.bootstrap_iqms(scores, resamples=3000)
    assert stats.min() >= 10 and stats.max() <= 11
    pooled = analyze.bootstrap_iqms({"all": np.concatenate(list(scores.values()))}, resamples=3000)
    assert pooled.min() < 10 or pooled.max() > 11  # one stratum mixes the tasks: the bound breaks
    # one seed per task: nothing to resample, the interval is the point
    one = {"a": [0.2], "b": [0.9], "c": [0.4], "d": [0.7]}
    assert analyze.stratified_bootstrap_ci(one, resamples=500) == pytest.approx((analyze.iqm(list(one.values())),) * 2)
    # a 2-D array is tasks x seeds; ragged dicts and NaNs (no score) are fine; chunks change nothing
    grid = rng.random((5, 3))
    assert np.array_equal(analyze.bootstrap_iqms(grid, 100), analyze.bootstrap_iqms(dict(enumerate(grid)), 100))
    ragged = {"a": [0.1, 0.5, np.nan], "b": [0.3]}
    assert np.all((analyze.bootstrap_iqms(ragged, 200) >= 0.1) & (analyze.bootstrap_iqms(ragged, 200) <= 0.5))


# ---- the report on a fake-but-schema-correct runs folder -------------------------------------------------

CW = collect.SUITES["cw10"][:3]
DMC = collect.SUITES["dmc6"][:2]


def per_task(task, rng):
    r = {"return": float(rng.uniform(0, 1000)), "return_std": 1.0, "episodes": 3, "target_return": 1000.0}
    r["success_rate" if collect.domain_of(task) == "metaworld" else "normalized_score"] = float(rng.random())
    return r


def write_eval(run: Path, tasks, rng, extra=None, steps=(50, 100)):
    """eval.json and metrics.jsonl as pretrain.train writes them (finetune.py adds method and fractions)."""
    run.mkdir(parents=True)
    lines = [{"step": s, "loss": 1.0 / s, "lr": 1e-4} for s in range(10, steps[-1] + 1, 10)]
    for s in steps:
        ev = {"tasks": {t: per_task(t, rng) for t in tasks}}
        mw = [r["success_rate"] for r in ev["tasks"].values() if "success_rate" in r]
        ev["aggregate"] = {"mean_return": float(np.mean([r["return"] for r in ev["tasks"].values()]))}
        if mw:
            ev["aggregate"]["metaworld_success_rate"] = float(np.mean(mw))
        lines.append({"step": s, "eval": ev["aggregate"], "tasks": ev["tasks"]})
    (run / "metrics.jsonl").write_text("".join(json.dumps(l) + "\n" for l in lines) + '{"step": 1')  # torn last line
    (run / "eval.json").write_text(json.dumps({**ev, "step": steps[-1], **(extra or {})}))


def finetune_run(root, method, task, rng, seed=0, **config):
    run = root / method / task
    fraction = {"ft": 1.0, "lora": 0.01}.get(method, 0.002)
    write_eval(run, [task], rng, {"method": method, "trainable_params": 10, "trainable_fraction": fraction})
    (run / "config.json").write_text(json.dumps({"train": {"seed": seed, "model_size": "custom"}, "tasks": [task]}))
    ft = {"lora_rank": 8, "lora_targets": "q,v,fc", "prompt_length": 25, "adapter_reduction": 16, "seed": seed,
          **config}
    torch.save({"method": method, "finetune": ft, "pretrained": {"path": "runs/pretrain/tiny/ckpt.pt", "sha256": "x"},
                "trainable": {"w": torch.zeros(2)}}, run / "finetuned.pt")


def continual_run(root, suite, method, tasks, rng, seed=0, retention=False, **config):
    run = root / suite / method
    run.mkdir(parents=True)
    matrix = rng.random((len(tasks), len(tasks))).tolist()
    forgetting = dict(zip(tasks, (np.diag(matrix) - np.array(matrix[-1])).tolist()))
    cfg = {"steps": 60, "lora_rank": 8, "query_token": "state", "query_layer": "embedding", "query_history": 5,
           "modulator": "lora", "pool_size": None, "ewc_lambda": 1e4, "identity_keys": 0, "seed": seed, **config}
    res = {"method": method, "tasks": tasks, "config": cfg, "pretrained": "runs/pretrain/tiny/ckpt.pt",
           "matrix": matrix, "final": float(np.mean(matrix[-1])), "forgetting": forgetting, "mean_forgetting": 0.1,
           "mean_return": 500.0, "trainable_params": 10, "trainable_fraction": 0.01}
    if retention:
        res["pretrain_before"] = dict(mean_return=900.0, metaworld_success_rate=0.6, dmcontrol_normalized_score=0.9)
        res["pretrain_after"] = dict(mean_return=500.0, metaworld_success_rate=0.3, dmcontrol_normalized_score=0.5)
    (run / "results.json").write_text(json.dumps(res))
    (run / "01-x").mkdir()
    (run / "01-x" / "done.json").write_text("{}")


@pytest.fixture
def runs(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "runs"
    pt = root / "pretrain" / "tiny"
    write_eval(pt, CW[:1] + DMC[:1], rng)  # pretraining tasks are other ones in reality; the schema is what counts
    (pt / "config.json").write_text(json.dumps({"train": {"model_size": "tiny", "seed": 0}, "tasks": CW[:1] + DMC[:1]}))
    for seed, ft_root in ((0, root / "finetune"), (1, root / "finetune-seed1")):
        for method in ("ft", "lora"):
            for task in CW + DMC:
                finetune_run(ft_root, method, task, rng, seed)
    for rank in (2, 16):  # a LoRA rank ablation in its own folder
        for task in CW:
            finetune_run(root / f"ablation-rank{rank}", "lora", task, rng, lora_rank=rank)
    write_eval(root / "finetune" / "ft-mt-pretrained" / "cw10+dmc6", CW + DMC, rng,
               {"method": "ft-mt-pretrained", "trainable_params": 10, "trainable_fraction": 1.0})
    for seed in (0, 1):
        for method in ("l2m", "ft", "ewc"):
            continual_run(root / f"continual-s{seed}", "cw10", method, collect.SUITES["cw10"], rng, seed, True)
    continual_run(root / "ablation-layer", "cw10", "l2m", collect.SUITES["cw10"], rng, query_layer="first")
    (root / "continual-s0" / "dmc6" / "l2m" / "01-ball_in_cup-catch").mkdir(parents=True)  # killed mid-sequence
    (root / "continual-s0" / "dmc6" / "l2m" / "01-ball_in_cup-catch" / "done.json").write_text("{}")
    return root


def test_report_on_a_runs_folder(runs, tmp_path, capsys):
    out = tmp_path / "results"
    analyze.main(["--runs", str(runs), "--out", str(out), "--resamples", "200"])
    printed = capsys.readouterr().out
    for name in ("pretrain", "pretrain_per_task", "single_task", "single_task_per_task", "continual",
                 "continual_per_task", "ablations"):
        assert (out / f"{name}.md").exists() and (out / f"{name}.csv").exists(), name
    for name in ("pretrain_curves", "single_task_cw10", "single_task_dmc6", "score_vs_params", "learning_curves_cw10",
                 "learning_curves_dmc6", "continual_cw10", "pretrain_retention",
                 "ablation_single_cw10_lora_lora_rank", "ablation_continual_cw10_l2m_query_layer"):
        assert (out / f"{name}.png").stat().st_size > 1000, name
    assert not list(out.glob("tsne_*.png"))
    single = (out / "single_task.md").read_text()
    # our IQM and CI beside the paper's number; the rank variants are rows of their own
    assert "| cw10 | lora | 3 | 2 |" in single and "| 0.75 |" in single and "lora [lora_rank=2]" in single
    rows = list(csv.DictReader(open(out / "single_task.csv")))
    ft = next(r for r in rows if r["suite"] == "cw10" and r["method"] == "ft")
    col = "score IQM [95% CI]"
    assert float(ft[col + " low"]) <= float(ft[col]) <= float(ft[col + " high"])
    assert ft["paper"] == "0.83" and ft["paper fraction"] == "1.0"
    assert "| cw10 | l2m | 10 | 2 |" in (out / "continual.md").read_text()
    assert "l2m [query_layer=first]" in (out / "continual.md").read_text()
    # what is missing, one line each
    lines = printed.splitlines()
    assert any(l.startswith("missing: single-task cw10: no runs of ft-last+head, ft-head, adapters") for l in lines)
    assert any(l.startswith("missing: single-task dmc6: only some tasks for ft 2/6, lora 2/6") for l in lines)
    assert any(l.startswith("missing: continual dmc6: no runs of ft,") for l in lines)
    assert any(l.startswith("incomplete: ") and "dmc6/l2m" in l for l in lines)
    assert any(l.startswith("missing: t-SNE") for l in lines)
    assert lines[-2].startswith("tables (7") and lines[-1].startswith("figures (")


def test_partial_and_empty_folders(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    analyze.main(["--runs", str(empty), "--out", str(tmp_path / "r0")])
    assert "nothing to analyze" in capsys.readouterr().out and not (tmp_path / "r0").exists()
    rng = np.random.default_rng(0)
    continual_run(tmp_path / "only", "dmc6", "l2m", collect.SUITES["dmc6"], rng)  # no retention, nothing else
    analyze.main(["--runs", str(tmp_path / "only"), "--out", str(tmp_path / "r1"), "--resamples", "50"])
    printed = capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "r1").iterdir()) == [
        "continual.csv", "continual.md", "continual_dmc6.png", "continual_per_task.csv", "continual_per_task.md"]
    for line in ("missing: no pre-training runs", "missing: no single-task runs", "missing: pre-training retention",
                 "missing: no ablation runs"):
        assert any(l.startswith(line) for l in printed.splitlines()), line
    with pytest.raises(collect.UserError, match="no such folder"):
        analyze.main(["--runs", str(tmp_path / "nope")])
    r = subprocess.run([sys.executable, str(ROOT / "analyze.py"), "--runs", str(empty), "--out", str(tmp_path / "r2")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)  # the script itself: exit 0, one line
    assert r.returncode == 0 and "nothing to analyze" in r.stdout and not (tmp_path / "r2").exists(), r.stderr


def test_reward_forgetting_from_each_tasks_done_file(tmp_path):
    """The continual table also gives forgetting in returns, from the NN-task/done.json rows continual.py writes:
    returns [[10, 0], [4, 8]] forget 10 - 4 = 6 and 8 - 8 = 0, mean 3."""
    tasks = ["hammer-v3", "push-wall-v3"]
    continual_run(tmp_path / "runs", "cw10", "ft", tasks, np.random.default_rng(0))
    run = tmp_path / "runs" / "cw10" / "ft"
    for i, row in enumerate([[10.0, 0.0], [4.0, 8.0]]):
        (run / f"{i + 1:02d}-{tasks[i]}").mkdir(exist_ok=True)
        ev = {"tasks": {t: {"return": r, "success_rate": 0.0} for t, r in zip(tasks, row)}}
        (run / f"{i + 1:02d}-{tasks[i]}" / "done.json").write_text(json.dumps({"row": [0.0, 0.0], "eval": ev}))
    analyze.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--resamples", "50"])
    rows = list(csv.DictReader(open(tmp_path / "out" / "continual.csv")))
    assert float(rows[0]["reward forgetting"]) == pytest.approx(3.0)


# ---- t-SNE on a tiny real model and real datasets ---------------------------------------------------------

def test_tsne_writes_the_figure(tmp_path, capsys):
    data, tasks = tmp_path / "data", ["reach-v3", "hammer-v3", "point_mass-easy"]
    for task in tasks:
        arrays, info = collect.collect_random(task, 1, seed=0)
        collect.write_dataset(data, task, arrays, info)
    torch.manual_seed(0)
    net = M.MDDT(M.config_for("tiny"))
    ckpt = tmp_path / "ckpt.pt"  # the keys of pretrain.py's checkpoint that a reader needs
    torch.save({"model": net.state_dict(), "config": {"model": net.cfg.__dict__, "tasks": tasks}}, ckpt)
    empty = tmp_path / "runs"
    empty.mkdir()
    out = tmp_path / "results"
    args = ["--runs", str(empty), "--out", str(out), "--tsne-checkpoint", str(ckpt), "--data", str(data),
            "--tsne-sequences", "32", "--tsne-tasks", "3"]
    analyze.main(args + ["--tsne-layer", "2"])
    assert (out / "tsne_block2.png").stat().st_size > 5000
    feats = analyze.tsne_features(net, {t: collect.load_dataset(data / collect.domain_of(t) / t) for t in tasks}, 0, 32)
    assert set(feats) == {"state", "RTG", "action", "reward", "all"}
    x, labels = feats["state"]
    assert x.shape == (96, net.cfg.n_embd) and np.bincount(labels).tolist() == [32, 32, 32]
    for bad in ("7", "first"):
        with pytest.raises(collect.UserError, match="tsne-layer"):
            analyze.main(args + ["--tsne-layer", bad])
