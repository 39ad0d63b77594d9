"""Stage 3 of the L2M pipeline: adapt the pre-trained MDDT to one new task at a time (paper section 3.2,
appendices 'Methods' and 'Single-Task Fine-Tuning').

    python finetune.py --method lora --task hammer-v3 --pretrained runs/pretrain/small/ckpt.pt
    python finetune.py --method all --suite cw10 --preset small       # every method on every CW10 task
    python finetune.py --method ft-mt-pretrained --suite cw10+dmc6     # one model on all tasks at once
    python finetune.py --method lora --count-params --preset paper     # trainable parameters, no training

Methods: full fine-tuning (`ft`), the action head only (`ft-head`), the last block and the head
(`ft-last+head`), and the parameter-efficient ones of model.py (`adapters`, `lora`, `ia3`,
`prompt-tuning`, `prefix-tuning`, `p-tuning-v2`) that keep the pre-trained model frozen; plus the
multi-task baselines `ft-mt-scratch` and `ft-mt-pretrained`. Each run writes into OUT/<method>/<task>/
`metrics.jsonl`, `eval.json` (with `trainable_params` and `trainable_fraction`) and `finetuned.pt`, which
holds only what trained plus the pre-trained checkpoint's path and sha256 (`load_finetuned` refuses a
different base).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

import collect
import model as M
import pretrain

SINGLE = ["ft", "ft-head", "ft-last+head", "adapters", "lora", "ia3", "prompt-tuning", "prefix-tuning",
          "p-tuning-v2"]
MULTI = ["ft-mt-scratch", "ft-mt-pretrained"]
PROMPT_METHODS = {"prompt-tuning", "prefix-tuning", "p-tuning-v2"}
# the multi-task baselines train 1M updates on the 16 tasks of CW10 + DMC6 (appendix 'Single-Task
# Fine-Tuning'): 62.5K per task, 5/8 of a single-task run's 100K. Any --steps keeps that ratio.
MT_STEPS_PER_TASK = 0.625


@dataclass
class FinetuneConfig:
    """The paper's settings (appendix 'Single-Task Fine-Tuning'); PRESETS and flags override them."""
    steps: int = 100_000          # updates per task (multi-task baselines: MT_STEPS_PER_TASK of it per task)
    batch_size: int = 256         # the paper's continual batch size; its single-task one is not stated
    lr: float | None = None       # None: 1e-4, or 1e-3 for the prompt methods (appendix), times lr_scale
    lr_scale: float = 1.0         # multiplies those defaults; preset small: 10, for 0.5% of the updates
    eval_every: int = 10_000
    eval_episodes: int = 10
    lora_rank: int = 8
    lora_targets: str = "q,v,fc"  # query, value and the MLP (section 2.2)
    prompt_length: int = 25
    prompt_dropout: float = 0.2
    adapter_reduction: int = 16
    bf16: bool = True
    seed: int = 0


PRESETS = {
    "tiny": dict(steps=100, batch_size=32, eval_every=0, eval_episodes=1),
    # ~2 min per task and method on one CPU core (~5 updates/s at batch 32, the small model): 0.5% of the
    # paper's updates, so 10x its learning rates (at 1x, 500 updates leave LoRA's greedy actions unchanged)
    "small": dict(steps=500, batch_size=32, eval_every=250, eval_episodes=3, lr_scale=10.0),
    "paper": dict(),
}
MODEL_SIZE = {"tiny": "tiny", "small": "small", "paper": "40M"}   # for --count-params


def default_lr(method: str) -> float:
    return 1e-3 if method in PROMPT_METHODS or method.startswith("l2p") else 1e-4


def check_task_fits(model, task: str, what: str = "the pre-trained model") -> None:
    """A task fits when its state dims, action dims and episode length lie inside the model's spaces."""
    spec, cfg = collect.task_spec(task), model.cfg
    problems = []
    if max(spec.state_index) >= cfg.state_dim:
        problems.append(f"its state uses dims up to {max(spec.state_index) + 1}, the model has {cfg.state_dim}")
    if spec.act_dim > cfg.act_dim:
        problems.append(f"it has {spec.act_dim} action dims, the model {cfg.act_dim}")
    if spec.max_steps > cfg.max_timestep:
        problems.append(f"its episodes last {spec.max_steps} steps, the model embeds {cfg.max_timestep}")
    if problems:
        raise collect.UserError(f"{task} lies outside {what}'s spaces: {'; '.join(problems)}")


def prepare(method: str, net: M.MDDT, cfg: FinetuneConfig):
    """Freeze exactly what `method` leaves frozen; attach its new parameters as `net.peft` (so they train,
    checkpoint and move with the model). Returns the PEFT module or None."""
    if method in ("ft", *MULTI):
        net.requires_grad_(True)
        return None
    net.requires_grad_(False)
    if method == "ft-head":
        net.head.requires_grad_(True)
        return None
    if method == "ft-last+head":
        for m in (net.blocks[-1], net.ln_f, net.head):
            m.requires_grad_(True)
        return None
    options = {"lora": dict(rank=cfg.lora_rank, targets=tuple(cfg.lora_targets.split(","))),
               "adapters": dict(reduction=cfg.adapter_reduction)}.get(method, {})
    if method in PROMPT_METHODS:
        options = dict(length=cfg.prompt_length, dropout=cfg.prompt_dropout)
    try:
        net.peft = M.METHODS[method](net.cfg, **options)
    except ValueError as e:
        raise collect.UserError(str(e))
    return net.peft


def method_kwargs(net):
    """The forward/act inputs of the attached method: a function of the batch, or None."""
    peft = getattr(net, "peft", None)
    return None if peft is None else (lambda batch, task_index=None: peft(net, batch)[0])


def trainable_state(net) -> dict:
    return {k: v.detach().cpu() for k, v in net.named_parameters() if v.requires_grad}


def load_finetuned(path, pretrained=None, device="cpu") -> M.MDDT:
    """A fine-tuned model: the pre-trained checkpoint it names (or `pretrained`) plus what trained. Refuses
    a base whose sha256 differs from the one it was trained on."""
    ft = pretrain.read_checkpoint(path, device)
    base = pretrained or ft["pretrained"]["path"]
    if ft["pretrained"]["sha256"] is not None:  # None: ft-mt-scratch has no base
        if not Path(base).exists() or collect.sha256(base) != ft["pretrained"]["sha256"]:
            raise collect.UserError(f"{path} was fine-tuned from a checkpoint with sha256 "
                                    f"{ft['pretrained']['sha256'][:12]}..., not {base}; pass that checkpoint")
        net = pretrain.load_pretrained(base, device)
    else:
        net = M.MDDT(M.Config(**ft["model"])).to(device)
    prepare(ft["method"], net, FinetuneConfig(**ft["finetune"]))
    missing = set(trainable_state(net)) ^ set(ft["trainable"])
    if missing:
        raise collect.UserError(f"{path}: parameters {sorted(missing)[:3]} do not match method {ft['method']}")
    net.load_state_dict(ft["trainable"], strict=False)
    return net


def run(method: str, tasks: list[str], cfg: FinetuneConfig, pretrained: str | None, data: str, out: Path,
        resume: bool = False) -> dict:
    """Fine-tune one model with `method` on `tasks` (one task; all of them for the multi-task baselines)."""
    datasets = pretrain.load_datasets(tasks, data)
    torch.manual_seed(cfg.seed)
    if method == "ft-mt-scratch":  # the pre-trained architecture, fresh weights
        base = pretrain.load_pretrained(pretrained) if pretrained else None
        net = M.MDDT(base.cfg if base is not None else M.config_for("small"))
        base_sha = None
    else:
        net = pretrain.load_pretrained(pretrained)
        base_sha = collect.sha256(pretrained)
    for t in tasks:
        check_task_fits(net, t)
    prepare(method, net, cfg)
    trainable, total = M.trainable_params(net)
    lr = cfg.lr or default_lr(method) * cfg.lr_scale
    steps = round(cfg.steps * MT_STEPS_PER_TASK * len(tasks)) if method in MULTI else cfg.steps
    tcfg = pretrain.TrainConfig(
        suite=None, tasks=",".join(tasks), data=data, out=str(out), steps=steps, batch_size=cfg.batch_size,
        lr=lr, min_lr=lr, warmup_steps=0,  # a constant learning rate: the appendix names no schedule
        eval_every=cfg.eval_every, eval_episodes=cfg.eval_episodes, log_every=max(1, min(100, steps // 20)),
        ckpt_every=max(1, min(10_000, steps)), bf16=cfg.bf16, seed=cfg.seed, dropout=net.cfg.dropout,
        model_size="custom")
    kw = method_kwargs(net)
    print(f"finetune {method} on {','.join(tasks)}: {trainable:,} of {total:,} parameters train "
          f"({trainable / total:.2%}), lr {lr:g} -> {out}", file=sys.stderr)
    ev = pretrain.train(net, datasets, tcfg, forward_kwargs=kw, act_kwargs=kw, resume=resume)
    ev = dict(ev or {}, method=method, trainable_params=trainable, trainable_fraction=trainable / total)
    pretrain._write_json(out / "eval.json", ev)
    state = {"method": method, "trainable": trainable_state(net), "model": dataclasses.asdict(net.cfg),
             "finetune": dataclasses.asdict(cfg), "tasks": tasks,
             "pretrained": {"path": str(pretrained), "sha256": base_sha}}
    tmp = out / ".finetuned.pt.tmp"
    torch.save(state, tmp)
    os.replace(tmp, out / "finetuned.pt")
    return ev


def count_params(method: str, cfg: FinetuneConfig, size: str) -> dict:
    with torch.device("meta"):
        net = M.MDDT(M.config_for(size))
        prepare(method, net, cfg)
        trainable, total = M.trainable_params(net)
    return {"method": method, "model_size": size, "trainable_params": trainable, "total_params": total,
            "trainable_fraction": trainable / total}


def add_stage_flags(p, presets: dict, stage: str) -> None:
    """The flags finetune.py and continual.py share: the checkpoint to start from, preset, data and output."""
    p.add_argument("--pretrained", help="pre-training checkpoint (default: runs/<preset>/pretrain/ckpt.pt)")
    p.add_argument("--preset", choices=list(presets), default="small")
    p.add_argument("--data", help="dataset root (default: data/<preset>)")
    p.add_argument("--out", help=f"run folder root (default: runs/<preset>/{stage})")


def stage_paths(args, stage: str) -> tuple[str, str, Path]:
    """(pretrained, data, out) with the preset's defaults; one line naming the command if the checkpoint is missing."""
    pretrained = args.pretrained or f"runs/{args.preset}/pretrain/ckpt.pt"
    shipped = pretrain.SHIPPED.get(args.preset)
    if not args.pretrained and not Path(pretrained).exists() and shipped and shipped.exists():
        pretrained = str(shipped)  # no pre-training of our own: the checkpoint that ships with the repository
    if not Path(pretrained).exists():
        raise collect.UserError(f"{pretrained}: no pre-trained checkpoint; make it with `bash reproduce.sh "
                                f"{args.preset}` (or `python pretrain.py --preset {args.preset} --out "
                                f"{Path(pretrained).parent}`)")
    return pretrained, args.data or f"data/{args.preset}", Path(args.out or f"runs/{args.preset}/{stage}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--method", required=True, help=f"one of {', '.join(SINGLE + MULTI)}, or 'all'")
    p.add_argument("--task", help="a task, e.g. hammer-v3, or several comma-separated, fine-tuned one by one")
    p.add_argument("--suite", help="every task of a suite in turn (cw10, dmc6, or joined with '+')")
    add_stage_flags(p, PRESETS, "finetune")  # runs go to OUT/<method>/<task>/
    p.add_argument("--resume", action="store_true", help="continue runs whose ckpt.pt exists")
    p.add_argument("--count-params", action="store_true", help="print trainable parameters as JSON and exit")
    pretrain.add_config_flags(p, FinetuneConfig, types={"lr": float})
    args = p.parse_args(argv)
    methods = SINGLE if args.method == "all" else [args.method]
    unknown = [m for m in methods if m not in SINGLE + MULTI]
    if unknown:
        raise collect.UserError(f"unknown method {unknown[0]!r}; valid methods: {', '.join(SINGLE + MULTI)}, all")
    cfg = FinetuneConfig(**pretrain.config_values(args, FinetuneConfig, PRESETS[args.preset]))
    if args.count_params:
        for m in methods:
            print(json.dumps(count_params(m, cfg, MODEL_SIZE[args.preset])))
        return
    tasks = collect.resolve_tasks(args.suite, args.task)
    pretrained, data, root = stage_paths(args, "finetune")
    for m in methods:
        groups = [tasks] if m in MULTI else [[t] for t in tasks]
        for group in groups:
            out = root / m / (group[0] if len(group) == 1 else args.suite or "tasks")
            if (out / "finetuned.pt").exists():
                print(f"{m} {group[0] if len(group) == 1 else args.suite}: complete, skipped", file=sys.stderr)
                continue
            ev = run(m, group, cfg, pretrained, data, out, resume=args.resume or (out / "ckpt.pt").exists())
            print(f"{m} {','.join(group)}: {pretrain.summary(ev)}")


if __name__ == "__main__":
    collect.run_main(main)
