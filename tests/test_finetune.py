"""finetune.py: what each method freezes and trains, its checkpoint, and its bad-input messages.
Real (tiny) datasets from collect.py and a real (tiny) pre-training run; no mocks."""
import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import collect
import finetune
import model as M
import plumbing
import pretrain

ROOT = Path(__file__).resolve().parents[1]


def cli(script, *args, timeout=300):
    return subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="session")
def base(tmp_path_factory):
    """A tiny dataset and a tiny pre-trained checkpoint."""
    root = tmp_path_factory.mktemp("ft")
    data = root / "data"
    for task, eps in (("reach-v3", 2), ("hammer-v3", 2), ("pendulum-swingup", 1)):
        d, info = (collect.collect_scripted(task, eps, 0, 0.5, 0.0) if task.endswith("-v3")
                   else collect.collect_random(task, eps, 0))
        d.pop("success_rate", None)
        collect.write_dataset(data, task, d, info)
    r = cli("pretrain.py", "--preset", "tiny", "--tasks", "reach,pendulum-swingup", "--steps", "10",
            "--eval-episodes", "0", "--data", str(data), "--out", str(root / "pt"))
    assert r.returncode == 0, r.stderr
    return data, root / "pt" / "ckpt.pt"


def tensors(net):
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


@pytest.mark.parametrize("method", finetune.SINGLE)
def test_frozen_stay_bitwise_trainable_change(base, tmp_path, method):
    data, ckpt = base
    before = tensors(pretrain.load_pretrained(ckpt))
    cfg = finetune.FinetuneConfig(steps=3, batch_size=8, eval_every=0, eval_episodes=0, bf16=False,
                                  lr=1e-2)
    out = tmp_path / method
    ev = finetune.run(method, ["hammer-v3"], cfg, str(ckpt), str(data), out)
    net = finetune.load_finetuned(out / "finetuned.pt")
    after = tensors(net)
    trained = set(torch.load(out / "finetuned.pt", weights_only=True)["trainable"])
    for k, v in before.items():  # the pre-trained model's own tensors
        if k in trained:
            assert not torch.equal(v, after[k]), f"{method}: trainable {k} did not change"
        else:
            assert torch.equal(v, after[k]), f"{method}: frozen {k} changed"
    new = [k for k in after if k not in before]  # the method's own parameters
    assert all(k.startswith("peft.") for k in new)
    if method in ("ft", "ft-head", "ft-last+head"):
        assert not new
    else:
        assert new and trained == {k for k in new if k in trained} and trained
        assert any(not torch.equal(after[k], torch.zeros_like(after[k])) for k in trained)
    expected = {"ft": lambda k: True, "ft-head": lambda k: k.startswith("head."),
                "ft-last+head": lambda k: k.startswith(("head.", "ln_f.",
                                                        f"blocks.{net.cfg.n_layer - 1}."))}
    # e.g. the state scale: data statistics, never trained
    buffers = {k for k, _ in net.named_buffers()}
    if method in expected:
        assert trained == {k for k in before if expected[method](k) and k not in buffers}
    t, total = ev["trainable_params"], sum(v.numel() for k, v in after.items() if k not in buffers)
    assert (t == sum(after[k].numel() for k in trained)
            and ev["trainable_fraction"] == pytest.approx(t / total))


def test_dropouts_are_the_bases_unless_given(base, tmp_path):
    """Fine-tuning inherits the base's dropout and history dropout (the tiny base: 0.2, 0.5);
    --dropout and --history-drop replace them for the run. The run's learning rate (the method's
    default x --lr-scale) is in its config.json."""
    data, ckpt = base
    inherited = pretrain.load_pretrained(ckpt).cfg
    for given in ({}, dict(dropout=0.0, history_drop=0.0)):
        cfg = finetune.FinetuneConfig(steps=2, batch_size=8, eval_every=0, eval_episodes=0,
                                      bf16=False, lr_scale=3.0, **given)
        out = tmp_path / str(len(given))
        finetune.run("lora", ["hammer-v3"], cfg, str(ckpt), str(data), out)
        record = json.loads((out / "config.json").read_text())
        assert record["model"]["dropout"] == given.get("dropout", inherited.dropout)
        assert record["model"]["history_drop"] == given.get("history_drop",
                                                            inherited.history_drop)
        assert record["train"]["lr"] == pytest.approx(3e-4)   # 1e-4 (appendix) x 3
        net = finetune.load_finetuned(out / "finetuned.pt")   # evaluates with the base's config
        assert net.cfg.dropout == inherited.dropout


def test_count_params_and_paper_fractions():
    cfg = finetune.FinetuneConfig()
    lora = finetune.count_params("lora", cfg, "40M")
    d, L, r = 768, 6, 8
    assert lora["trainable_params"] == L * r * ((d + d) * 2 + (4 * d + 4 * d))  # q, v, the MLP's 4d
    ft = finetune.count_params("ft", cfg, "40M")
    assert ft["trainable_fraction"] == 1.0
    r = cli("finetune.py", "--method", "prompt-tuning", "--count-params", "--preset", "paper")
    row = json.loads(r.stdout)
    assert row["trainable_params"] == 25 * 768 and r.returncode == 0


def test_bad_input_one_line(base, tmp_path, fails_in_one_line):
    """Every bad input: exit code 2, one line on stderr, no traceback, nothing written."""
    data, ckpt = base
    ok = ["--method", "lora", "--tasks", "hammer", "--pretrained", str(ckpt), "--data", str(data)]
    # a full fine-tuning run: its ckpt.pt and its finetuned.pt are no bases
    full = tmp_path / "full"
    finetune.run("ft", ["hammer-v3"],
                 finetune.FinetuneConfig(steps=2, batch_size=8, eval_episodes=0, bf16=False),
                 str(ckpt), str(data), full)
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    small = M.MDDT(M.config_for("tiny", act_dim=4))  # an action space of 4 dims cannot take 6
    ck = torch.load(ckpt, weights_only=True)
    ck["model"], ck["config"]["model"] = small.state_dict(), {**ck["config"]["model"], "act_dim": 4}
    torch.save(ck, tmp_path / "mw_only.pt")
    collect.write_dataset(data, "walker-walk", *collect.collect_random("walker-walk", 1, 0))
    (tmp_path / "torn.pt").write_bytes(ckpt.read_bytes()[:1000])
    cases = [
        (["--method", "loraa", "--tasks", "hammer", "--pretrained", str(ckpt)],
         "valid methods: ft, ft-head"),
        ([*ok[:4], "--pretrained", str(tmp_path / "nope.pt")], "no pre-trained checkpoint"),
        ([*ok, "--pretrained", str(tmp_path / "torn.pt")], "unreadable checkpoint"),
        ([*ok, "--pretrained", str(full / "ckpt.pt")],
         "a finetune checkpoint, not a pre-trained MDDT"),
        ([*ok, "--pretrained", str(full / "finetuned.pt")], "not a checkpoint of pretrain.py"),
        (["--method", "lora", "--tasks", "cheetah-run", "--pretrained", str(ckpt),
          "--data", str(data)], "no dataset for 1 of 1 tasks"),
        (["--method", "lora", "--tasks", "walker-walk",
          "--pretrained", str(tmp_path / "mw_only.pt"), "--data", str(data)],
         "walker-walk lies outside the pre-trained model's spaces"),
        ([*ok, "--steps", "-4"], "--steps must be at least 1, got -4"),
        ([*ok, "--steps", "0"], "--steps must be at least 1, got 0"),
        ([*ok, "--batch-size", "0"], "--batch-size must be at least 1, got 0"),
        ([*ok, "--batch-size", "-3"], "--batch-size must be at least 1"),
        ([*ok, "--eval-episodes", "0"], "--eval-episodes must be at least 1"),
        ([*ok, "--eval-every", "-1"], "--eval-every must be at least 0"),
        ([*ok, "--lora-rank", "0"], "--lora-rank must be at least 1"),
        ([*ok, "--lr=-1e-3"], "--lr must be at least 0.0"),
        ([*ok, "--lora-targets", "q,zz"], "unknown LoRA targets"),
        (["--method", "lora", "--tasks", ",", "--pretrained", str(ckpt)], "task"),
        ([*ok, "--out", str(a_file)], "is a file, not a folder"),
        ([*ok, "--out", str(a_file / "sub")], "is a file, not a folder"),
    ]
    for i, (args, msg) in enumerate(cases):
        out = [] if "--out" in args else ["--out", str(tmp_path / "runs")]
        fails_in_one_line("finetune.py", [*args, "--preset", "tiny", *out], msg, process=i == 0)
    assert not (tmp_path / "runs").exists()


def test_a_finished_run_is_reused_only_for_the_same_settings(base, tmp_path):
    """A finished run is returned as it is for the same settings and base; any other setting, base
    or dataset is refused in one line naming what differs (never silently reused)."""
    data, ckpt = base
    cfg = finetune.FinetuneConfig(steps=2, batch_size=8, eval_every=0, eval_episodes=1, bf16=False)
    out = tmp_path / "lora"
    first = finetune.run("lora", ["hammer-v3"], cfg, str(ckpt), str(data), out)
    stamp = (out / "finetuned.pt").stat().st_mtime_ns
    assert finetune.run("lora", ["hammer-v3"], cfg, str(ckpt), str(data), out) == first
    assert (out / "finetuned.pt").stat().st_mtime_ns == stamp  # not trained again
    other = tmp_path / "other.pt"
    ck = torch.load(ckpt, weights_only=True)
    ck["model"] = {k: v * 1.01 for k, v in ck["model"].items()}
    torch.save(ck, other)
    for method, c, base_ckpt, what in (
            ("lora", dataclasses.replace(cfg, lora_rank=4), ckpt, "--lora-rank 8 there, 4 here"),
            ("lora", dataclasses.replace(cfg, steps=3), ckpt, "--steps 2 there, 3 here"),
            ("lora", cfg, other, "--pretrained: another base checkpoint there"),
            ("ia3", cfg, ckpt, "method lora there, ia3 here")):
        with pytest.raises(plumbing.UserError, match=what):
            finetune.run(method, ["hammer-v3"], c, str(base_ckpt), str(data), out)
    assert (out / "finetuned.pt").stat().st_mtime_ns == stamp
    config = json.loads((out / "config.json").read_text())
    assert config["stage"] == "finetune" and config["settings"]["lora_rank"] == 8
    # a run written before --lr-schedule existed trained with a constant rate: reused as that
    del config["settings"]["lr_schedule"]
    (out / "config.json").write_text(json.dumps(config))
    assert finetune.run("lora", ["hammer-v3"], cfg, str(ckpt), str(data), out) == first
    with pytest.raises(plumbing.UserError, match="--lr-schedule constant there, cosine here"):
        finetune.run("lora", ["hammer-v3"], dataclasses.replace(cfg, lr_schedule="cosine"),
                     str(ckpt), str(data), out)


@pytest.mark.parametrize("method, stats", [("ft", "base"), ("ft", "task"), ("lora", "widen"),
                                           ("ft-mt-scratch", "base")])
def test_state_stats_base_task_or_widen(base, tmp_path, method, stats):
    """Fine-tuning standardises states by the base's statistics; --state-stats task (and the fresh
    model of ft-mt-scratch) by the fine-tuning data's; widen by the base's mean and, per dim, the
    larger of the base's std and the task's RMS deviation from that mean (dims the task does not
    move: the base's). finetuned.pt keeps the scale it trained with, so the loaded model acts on
    the same inputs."""
    data, ckpt = base
    pre = pretrain.load_pretrained(ckpt)
    tasks = ["hammer-v3", "reach-v3"] if method == "ft-mt-scratch" else ["hammer-v3"]
    cfg = finetune.FinetuneConfig(steps=2, batch_size=8, eval_every=0, eval_episodes=0,
                                  bf16=False, state_stats=stats)
    finetune.run(method, tasks, cfg, str(ckpt), str(data), tmp_path)
    net = finetune.load_finetuned(tmp_path / "finetuned.pt")
    own, own_std = map(torch.as_tensor, pretrain.state_stats(
        [collect.load_dataset(data / "metaworld" / t) for t in tasks]))
    expected = pre.state_mean if stats in ("base", "widen") and method != "ft-mt-scratch" else own
    assert torch.allclose(net.state_mean, expected.to(net.state_mean.dtype))
    assert not torch.allclose(pre.state_mean, own.to(pre.state_mean.dtype))
    if stats == "widen":
        spread = torch.sqrt(own_std ** 2 + (own - pre.state_mean) ** 2)
        moves = own_std > 1e-6
        assert torch.allclose(net.state_std[moves], torch.maximum(pre.state_std, spread)[moves])
        assert torch.equal(net.state_std[~moves], pre.state_std[~moves])
        assert (net.state_std > pre.state_std).any() and (net.state_std == pre.state_std).any()


def test_lr_schedule_constant_or_cosine(base, tmp_path):
    """The authors fine-tune at a constant rate; --lr-schedule cosine decays it to 0 over the run's
    updates (pretrain.lr_at with no warm-up), from the same first value."""
    data, ckpt = base
    logged = {}
    for schedule in finetune.LR_SCHEDULES:
        cfg = finetune.FinetuneConfig(steps=20, batch_size=8, eval_every=0, eval_episodes=0,
                                      bf16=False, lr=1e-3, lr_schedule=schedule)
        finetune.run("ft", ["hammer-v3"], cfg, str(ckpt), str(data), tmp_path / schedule)
        rows = plumbing.read_jsonl(tmp_path / schedule / "metrics.jsonl")
        logged[schedule] = [r["lr"] for r in rows if "lr" in r]
    assert logged["constant"] == pytest.approx([1e-3] * 20)
    cosine = logged["cosine"]
    assert len(cosine) == 20 and cosine[0] == pytest.approx(1e-3, rel=0.05)
    assert all(a > b for a, b in zip(cosine, cosine[1:])) and cosine[-1] < 2e-5


def test_finetuned_checkpoint_refuses_another_base(base, tmp_path):
    data, ckpt = base
    cfg = finetune.FinetuneConfig(steps=2, batch_size=8, eval_every=0, eval_episodes=0, bf16=False)
    finetune.run("lora", ["hammer-v3"], cfg, str(ckpt), str(data), tmp_path / "lora")
    other = tmp_path / "other.pt"
    ck = torch.load(ckpt, weights_only=True)
    ck["model"] = {k: v + 1 for k, v in ck["model"].items()}
    torch.save(ck, other)
    with pytest.raises(plumbing.UserError, match="fine-tuned from a checkpoint with sha256"):
        finetune.load_finetuned(tmp_path / "lora" / "finetuned.pt", pretrained=other)
    finetune.load_finetuned(tmp_path / "lora" / "finetuned.pt")  # its own base loads


@pytest.mark.parametrize("method", finetune.MULTI)
def test_multi_task_baselines_train_on_all_tasks(base, tmp_path, method):
    """One model on every task at once, for 5/8 of the single-task updates per task (the paper's 1M
    updates on 16 tasks vs 100K per task), evaluated as often as a single-task run; ft-mt-scratch
    starts from fresh weights, ft-mt-pretrained from the checkpoint."""
    data, ckpt = base
    cfg = finetune.FinetuneConfig(steps=8, batch_size=8, eval_every=4, eval_episodes=1, bf16=False)
    res = finetune.run(method, ["hammer-v3", "pendulum-swingup"], cfg, str(ckpt), str(data),
                       tmp_path)
    ev = pretrain.last_evaluation(tmp_path)
    assert set(ev["tasks"]) == {"hammer-v3", "pendulum-swingup"}
    assert res["trainable_fraction"] == 1.0
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert max(m["step"] for m in lines) == 10  # round(8 * 0.625 * 2)
    assert [m["step"] for m in lines if "eval" in m] == [5, 10]  # 8 / 4 = 2 evaluations, one task
    state = torch.load(tmp_path / "finetuned.pt", weights_only=True)
    assert (state["pretrained"]["sha256"] is None) == (method == "ft-mt-scratch")
    net = finetune.load_finetuned(tmp_path / "finetuned.pt")
    pre = pretrain.load_pretrained(ckpt).state_dict()
    moved = {k: (net.state_dict()[k] - v).abs().max().item()
             for k, v in pre.items() if v.is_floating_point()}
    assert max(moved.values()) > 0  # every weight trains
    # fresh weights: far from the pre-trained ones, not a few updates away
    if method == "ft-mt-scratch":
        assert moved["blocks.0.attn.q.weight"] > 0.05


def test_shipped_weights_are_the_default_base(base, tmp_path, monkeypatch):
    """export_weights: bf16 weights + config, a fraction of ckpt.pt, loading as the same model up to
    bf16 rounding (the state scale exactly); with no runs/<preset>/pretrain/ckpt.pt,
    finetune/continual start from the shipped file."""
    _, ckpt = base
    shipped = tmp_path / "model.pt"
    digest = pretrain.export_weights(ckpt, shipped)
    assert len(digest) == 64 and shipped.stat().st_size < ckpt.stat().st_size / 2
    a, b = (pretrain.load_pretrained(ckpt).state_dict(),
            pretrain.load_pretrained(shipped).state_dict())
    for k in a:
        assert b[k].dtype == a[k].dtype
        tol = 0 if k in ("state_mean", "state_std") else 1e-2 * float(a[k].abs().max()) + 1e-6
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=tol)
    monkeypatch.setitem(pretrain.SHIPPED, "small", shipped)
    args = argparse.Namespace(pretrained=None, preset="small", data=None,
                              out=str(tmp_path / "runs"))
    monkeypatch.chdir(tmp_path)  # no runs/small/pretrain/ckpt.pt here
    assert finetune.stage_paths(args, "finetune")[0] == str(shipped)
    args.preset = "tiny"  # nothing ships for tiny: the one-line message that names the command
    with pytest.raises(plumbing.UserError, match="no pre-trained checkpoint"):
        finetune.stage_paths(args, "finetune")
