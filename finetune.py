"""Stage 3 of the L2M pipeline: adapt the pre-trained MDDT to one new task at a time.

Paper section 3.2 and appendices 'Methods' and 'Single-Task Fine-Tuning'.

    python finetune.py --method lora --tasks hammer               # the preset small's base and data
    python finetune.py --method all --suite cw10                  # every method on every CW10 task
    python finetune.py --method ft-mt-pretrained --suite cw10+dmc6  # one model on all tasks at once
    python finetune.py --method lora --count-params --preset paper  # trainable parameters only

Methods: full fine-tuning (`ft`), the action head only (`ft-head`), the last block and the head
(`ft-last+head`), and the parameter-efficient ones of model.py (`adapters`, `lora`, `ia3`,
`prompt-tuning`, `prefix-tuning`, `p-tuning-v2`) that keep the pre-trained model frozen; plus the
multi-task baselines `ft-mt-scratch` and `ft-mt-pretrained`. Each run writes into
OUT/<method>/<task>/: `config.json` (what the run computes from: method, tasks, settings, the base's
sha256, the datasets' hashes), `metrics.jsonl` (losses and evaluations), `finetuned.pt` (only what
trained, and the base it needs), and last `results.json` (`trainable_params`,
`trainable_fraction`), which marks the run finished. A finished run is reused only by the same
command; one with other settings in the same folder is refused, naming the flag that differs.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

import collect
import model as M
import plumbing
import pretrain
from plumbing import flag

SINGLE = ["ft", "ft-head", "ft-last+head", "adapters", "lora", "ia3", "prompt-tuning",
          "prefix-tuning", "p-tuning-v2"]
MULTI = ["ft-mt-scratch", "ft-mt-pretrained"]
PROMPT_METHODS = {"prompt-tuning", "prefix-tuning", "p-tuning-v2"}
# the multi-task baselines train 1M updates on the 16 tasks of CW10 + DMC6 (appendix 'Single-Task
# Fine-Tuning'): 62.5K per task, 5/8 of a single-task run's 100K. Any --steps keeps that ratio, and
# --eval-every too: such a run, 10 single-task runs long, evaluates as often as one (the paper does
# not say; every 10K updates would be 100 evaluations of all 16 tasks)
MT_STEPS_PER_TASK = 0.625


@dataclass
class AdaptConfig:
    """The settings every run that adapts the pre-trained model shares (finetune.py and
    continual.py); defaults: the paper's (appendix 'Single-Task Fine-Tuning', 'Continual
    Fine-Tuning'). PRESETS and flags override them."""
    steps: int = flag(100_000, "updates per task (multi-task baselines: 0.625 of it per task)",
                      low=1)
    batch_size: int = flag(256, "sequences per update (the paper's continual batch size; its "
                                "single-task one is not stated)", low=1)
    lr: float | None = flag(None, "learning rate (default: the appendix's for the method, see "
                                  "default_lr; times --lr-scale)", low=0.0)
    lr_scale: float = flag(1.0, "multiplies the default learning rates (not in the paper: the "
                                "small preset's few updates need a larger step)", low=0.0)
    lr_schedule: str = flag("constant", "'constant': the authors' (no warm-up, no decay); "
                                        "'cosine': decays to 0 over each task's updates (not in "
                                        "the paper: a short run ends on a settled iterate; "
                                        "the small presets)")
    eval_every: int = flag(10_000, "evaluate online every N updates (0: only at the end of each "
                                   "task; multi-task baselines: 0.625 x tasks times N)", low=0)
    eval_episodes: int = flag(10, "episodes per task and evaluation", low=1)
    lora_rank: int = flag(8, "LoRA rank r (eq. 1), single-task or in L2M's pool", low=1)
    dropout: float | None = flag(None, "dropout in the trunk while adapting (default: the base's; "
                                       "small 0, paper 0.2)", low=0.0)
    history_drop: float | None = flag(None, "history dropout while adapting (default: the base's; "
                                            "small 0.5, paper 0)", low=0.0)
    bf16: bool = flag(True, "bf16 autocast in training where the hardware has it natively; "
                            "evaluation acts in fp32")
    seed: int = flag(0, "seeds the method's initial parameters, the data sampling and evaluation",
                     low=0)
    state_stats: str = flag("base", "'base': states standardised by the pre-training data's "
                                    "statistics, as the base model learned them; 'task': by the "
                                    "task's own data; 'widen': the base's, each dim's scale "
                                    "widened to the task's spread about the base's mean where "
                                    "that is larger (a new task can sit far outside the base's "
                                    "scale). Continual: L2M's keys, each by its task's "
                                    "(model.ModulationPool)", ablation=True)


@dataclass
class FinetuneConfig(AdaptConfig):
    """Single-task fine-tuning's settings beside the shared ones."""
    prompt_length: int = flag(25, "tokens of prompt- and prefix-tuning's prompt", low=1)
    prompt_dropout: float = flag(0.2, "dropout on the prompt and prefix tokens", low=0.0)
    adapter_reduction: int = flag(16, "adapters' bottleneck is d / this", low=1)
    # ablations: probes beside the paper's method, off at every preset
    lora_targets: str = flag("q,v,fc", "what LoRA modulates: q, k, v, proj, mlp_proj (those "
                                       "layers' weights), fc (the MLP's activation: mlp.fc's "
                                       "output, 4d -> 4d, as the authors), fc_weight (mlp.fc's "
                                       "weight, d -> 4d). Section 2.2: query, value and the MLP",
                             ablation=True)


PRESETS = {
    "tiny": dict(steps=100, batch_size=32, eval_every=0, eval_episodes=1),
    # 0.5% of the paper's samples per task (2000 x 64 against 100K x 256): 10x its learning rates,
    # decayed to 0 so that a short run ends on a settled iterate
    "small": dict(steps=2000, batch_size=64, eval_every=1000, eval_episodes=10, lr_scale=10.0,
                  lr_schedule="cosine"),
    "paper": dict(),
}


LR_SCHEDULES = ("constant", "cosine")
STATE_STATS = ("base", "task", "widen")


def task_state_scale(net: M.MDDT, datasets: list, how: str) -> tuple[torch.Tensor, torch.Tensor]:
    """--state-stats task or widen: (mean, std) (state_dim,) to standardise the states of
    `datasets` by. 'widen' keeps the base's mean and scale in every dim where the task's RMS
    deviation from that mean fits inside the base's std, so the base reads the task as it learned
    to, and widens the scale to that deviation where it does not (z's RMS then <= 1)."""
    mean, std = (torch.as_tensor(a).to(net.state_mean) for a in pretrain.state_stats(datasets))
    if how == "task":
        return mean, std
    spread = torch.sqrt(std ** 2 + (mean - net.state_mean) ** 2)
    return net.state_mean.clone(), torch.where(std > 1e-6, torch.maximum(net.state_std, spread),
                                               net.state_std)


# Settings added to the adapting stages (finetune.py, continual.py) after runs were committed, with
# the value every run made before them trained with: a config.json without one ran with this.
SETTINGS_ADDED = {"lr_schedule": "constant", "state_stats": "base"}


def default_lr(method: str, tasks: list[str] = ()) -> float:
    """The appendix's learning rates: L2M 5e-5 on CW10 and 1e-4 on DMC6; prompt methods and L2P
    1e-3; everything else 1e-4."""
    if method in ("l2m", "l2m-oracle"):
        return 5e-5 if tasks and all(collect.domain_of(t) == "metaworld" for t in tasks) else 1e-4
    return 1e-3 if method in PROMPT_METHODS or method.startswith("l2p") else 1e-4


def loop_config(cfg, lr: float, steps: int, evaluate: bool = True) -> pretrain.TrainConfig:
    """The training loop of every fine-tuning run (finetune.py and continual.py): no warm-up and a
    constant learning rate, as the authors' (the appendix names no schedule), or with
    --lr-schedule cosine a decay to 0 over `steps`; cfg's batch, evaluation and seed."""
    return pretrain.TrainConfig(
        steps=steps, batch_size=cfg.batch_size, lr=lr, warmup_steps=0,
        min_lr=lr if cfg.lr_schedule == "constant" else 0.0,
        eval_every=cfg.eval_every, eval_episodes=cfg.eval_episodes if evaluate else 0,
        log_every=max(1, min(100, steps // 20)), ckpt_every=max(1, min(10_000, steps // 4)),
        bf16=cfg.bf16, seed=cfg.seed)


def data_fingerprint(datasets: dict) -> dict:
    """task -> a short hash of its dataset's arrays (their sha256s in meta.json): another dataset of
    the same task makes another run."""
    return {t: hashlib.sha256(json.dumps(d.meta["sha256"],
                                         sort_keys=True).encode()).hexdigest()[:16]
            for t, d in datasets.items()}


def check_run_folder(out: Path, record: dict) -> bool:
    """Whether `out` holds the finished run of `record`. A run folder is reused only for the same
    stage, method, tasks, settings, datasets and base checkpoint (sha256); any other is refused in
    one line naming what differs, never silently returned or overwritten."""
    if not (out / "config.json").exists():
        if (out / "ckpt.pt").exists():
            raise plumbing.UserError(f"{out} holds a run without config.json (an older version's): "
                                     "remove that folder, or pass another --out")
        return False
    old = plumbing.read_json(out / "config.json")
    diffs = [f"{k} {old.get(k)} there, {record[k]} here" for k in ("stage", "method", "tasks")
             if old.get(k) != record[k]]
    settings = {**SETTINGS_ADDED, **old.get("settings", {})}
    shown = lambda v: "default" if v is None else v
    diffs += [f"--{k.replace('_', '-')} {shown(settings.get(k))} there, {shown(v)} here"
              for k, v in record["settings"].items() if settings.get(k) != v]
    if old.get("pretrained", {}).get("sha256") != record["pretrained"]["sha256"]:
        diffs.append(f"--pretrained: another base checkpoint there "
                     f"({old.get('pretrained', {}).get('path')})")
    if old.get("data") != record["data"]:
        diffs.append("--data: other datasets there")
    if diffs:
        raise plumbing.UserError(f"{out} holds another run ({'; '.join(diffs)}); pass another "
                                 "--out to keep both, or remove that folder to replace it")
    return (out / "results.json").exists()


def check_task_fits(model, task: str, what: str = "the pre-trained model") -> None:
    """A task fits when its state dims, action dims and episode length lie inside the
    model's spaces."""
    spec, cfg = collect.task_spec(task), model.cfg
    problems = []
    if max(spec.state_index) >= cfg.state_dim:
        problems.append(f"its state uses dims up to {max(spec.state_index) + 1}, "
                        f"the model has {cfg.state_dim}")
    if spec.act_dim > cfg.act_dim:
        problems.append(f"it has {spec.act_dim} action dims, the model {cfg.act_dim}")
    if spec.max_steps > cfg.max_timestep:
        problems.append(f"its episodes last {spec.max_steps} steps, "
                        f"the model embeds {cfg.max_timestep}")
    if problems:
        raise plumbing.UserError(f"{task} lies outside {what}'s spaces: {'; '.join(problems)}")


def freeze(method: str, net: M.MDDT) -> None:
    """The full-model methods: train every parameter (ft and the multi-task baselines), only the
    action head (ft-head), or the last block and the head (ft-last+head)."""
    net.requires_grad_(method in ("ft", *MULTI))
    if method == "ft-head":
        net.head.requires_grad_(True)
    if method == "ft-last+head":
        for m in (net.blocks[-1], net.ln_f, net.head):
            m.requires_grad_(True)


def prepare(method: str, net: M.MDDT, cfg: FinetuneConfig):
    """Freeze exactly what `method` leaves frozen; attach its new parameters as `net.peft` (so they
    train, checkpoint and move with the model). Returns the method (model.py's
    `kwargs, aux = method(model, batch, task)`) or None for the full-model methods."""
    if method in ("ft", "ft-head", "ft-last+head", *MULTI):
        freeze(method, net)
        return None
    net.requires_grad_(False)
    options = {"lora": dict(rank=cfg.lora_rank, targets=tuple(cfg.lora_targets.split(","))),
               "adapters": dict(reduction=cfg.adapter_reduction)}.get(method, {})
    if method in PROMPT_METHODS:
        options = dict(length=cfg.prompt_length, dropout=cfg.prompt_dropout)
    try:
        net.peft = M.METHODS[method](net.cfg, **options)
    except ValueError as e:
        raise plumbing.UserError(str(e))
    return net.peft


def trainable_state(net) -> dict:
    return {k: v.detach().cpu() for k, v in net.named_parameters() if v.requires_grad}


def load_finetuned(path, pretrained=None, device="cpu") -> M.MDDT:
    """A fine-tuned model: the pre-trained checkpoint it names (or `pretrained`) plus what trained.
    Refuses a base whose sha256 differs from the one it was trained on."""
    ft = plumbing.read_checkpoint(path, device)
    if ft.get("stage") != "finetune":
        raise plumbing.UserError(f"{path}: not a finetuned.pt of finetune.py")
    base, sha = pretrained or ft["pretrained"]["path"], ft["pretrained"]["sha256"]
    if sha is not None:  # None: ft-mt-scratch has no base
        if not Path(base).exists() or plumbing.sha256(base) != sha:
            raise plumbing.UserError(f"{path} was fine-tuned from a checkpoint with sha256 "
                                     f"{sha[:12]}..., not {base}; pass that checkpoint")
        net = pretrain.load_pretrained(base, device)
    else:
        net = M.MDDT(M.Config(**ft["model"])).to(device)
    prepare(ft["method"], net, FinetuneConfig(**ft["settings"]))
    missing = set(trainable_state(net)) ^ set(ft["trainable"])
    if missing:
        raise plumbing.UserError(f"{path}: parameters {sorted(missing)[:3]} do not match method "
                                 f"{ft['method']}")
    net.load_state_dict(ft["trainable"], strict=False)
    if "state_norm" in ft:  # (older files: the base's scale, which they trained with)
        net.set_state_norm(*ft["state_norm"])
    return net


def base_model(method: str, pretrained: str, datasets: dict,
               cfg: FinetuneConfig) -> tuple[M.MDDT, str | None]:
    """(the model a run starts from, the sha256 of the weights it inherits). ft-mt-scratch: the
    pre-trained architecture with fresh weights, so no sha. If the base standardises states, the
    fresh model and --state-stats task take the scale from the fine-tuning data."""
    net = pretrain.load_pretrained(pretrained, dropout=cfg.dropout, history_drop=cfg.history_drop)
    standardises = not torch.all(net.state_std == 1)
    scratch = method == "ft-mt-scratch"
    net, sha = (M.MDDT(net.cfg), None) if scratch else (net, plumbing.sha256(pretrained))
    if standardises and sha is None:
        net.set_state_norm(*pretrain.state_stats(list(datasets.values())))
    elif cfg.state_stats != "base":
        net.set_state_norm(*task_state_scale(net, list(datasets.values()), cfg.state_stats))
    return net, sha


def run(method: str, tasks: list[str], cfg: FinetuneConfig, pretrained: str, data: str, out: Path,
        changed: dict | None = None, preset: str | None = None) -> dict:
    """Fine-tune one model with `method` on `tasks` (one task; all of them for the multi-task
    baselines) into the run folder `out`; a finished run of the same settings is returned as it is.
    changed: the settings given as flags (recorded for analyze.py's ablation labels)."""
    t0 = time.time()
    # 1) inputs: datasets, the base model, the method (seeded: its initial parameters)
    datasets = pretrain.load_datasets(tasks, data, preset=preset)
    torch.manual_seed(cfg.seed)
    net, base_sha = base_model(method, pretrained, datasets, cfg)
    for t in tasks:
        check_task_fits(net, t)
    peft = prepare(method, net, cfg)
    # 2) the run's identity: reuse a finished run of it, continue a killed one, refuse any other
    record = {"stage": "finetune", "method": method, "tasks": tasks,
              "settings": dataclasses.asdict(cfg), "changed": changed or {},
              "pretrained": {"path": str(pretrained), "sha256": base_sha},
              "data": data_fingerprint(datasets)}
    if check_run_folder(out, record):
        print(f"{method} {','.join(tasks)}: complete in {out}, skipped", file=sys.stderr)
        return plumbing.read_json(out / "results.json")
    # 3) train, then what finished: the trained parameters, results.json last
    # (it marks the run done)
    trainable, total = M.trainable_params(net)
    lr = cfg.lr or default_lr(method) * cfg.lr_scale
    scale = MT_STEPS_PER_TASK * len(tasks) if method in MULTI else 1  # multi-task: longer runs
    train_cfg = dataclasses.replace(loop_config(cfg, lr, round(cfg.steps * scale)),
                                    eval_every=round(cfg.eval_every * scale))
    print(f"finetune {method} on {','.join(tasks)}: {trainable:,} of {total:,} parameters train "
          f"({trainable / total:.2%}), lr {lr:g} -> {out}", file=sys.stderr)
    ev = pretrain.train(net, peft, datasets, train_cfg, out, record=record,
                        resume=(out / "ckpt.pt").exists())
    state = {"stage": "finetune", "method": method, "trainable": trainable_state(net),
             "state_norm": (net.state_mean.cpu(), net.state_std.cpu()),  # a buffer: not trained
             "model": dataclasses.asdict(net.cfg), "settings": record["settings"], "tasks": tasks,
             "pretrained": record["pretrained"]}
    plumbing.atomic_write(out / "finetuned.pt", lambda tmp: torch.save(state, tmp))
    # (the evaluation itself is in metrics.jsonl: pretrain.last_evaluation)
    results = dict(method=method, step=ev["step"] if ev else None, trainable_params=trainable,
                   trainable_fraction=trainable / total, wall_s=round(time.time() - t0, 1))
    plumbing.write_json(out / "results.json", results)
    return results


def count_params(method: str, cfg: FinetuneConfig, size: str) -> dict:
    with torch.device("meta"):
        net = M.MDDT(M.config_for(size))
        prepare(method, net, cfg)
        trainable, total = M.trainable_params(net)
    return {"method": method, "model_size": size, "trainable_params": trainable,
            "total_params": total, "trainable_fraction": trainable / total}


def add_stage_flags(p, presets: dict, stage: str) -> None:
    """The flags finetune.py and continual.py share: the checkpoint to start from,
    preset, data and output."""
    p.add_argument("--pretrained", help="the pre-trained checkpoint (default: runs/<preset>/"
                   "pretrain/ckpt.pt; for small, if absent, the one that ships: "
                   f"{pretrain.SHIPPED['small'].name})")
    plumbing.add_preset_flag(p, presets, "this stage's settings")
    p.add_argument("--data", help="dataset root written by collect.py (default: data/<preset>, "
                   "where missing tasks are collected first)")
    p.add_argument("--out", help=f"run folder root (default: runs/<preset>/{stage})")


def stage_paths(args, stage: str) -> tuple[str, str, Path]:
    """(pretrained, data, out) with the preset's defaults; one line naming the command if the
    checkpoint is missing, or if --out cannot be written."""
    pretrained = args.pretrained or f"runs/{args.preset}/pretrain/ckpt.pt"
    shipped = pretrain.SHIPPED.get(args.preset)
    if not args.pretrained and not Path(pretrained).exists() and shipped and shipped.exists():
        # no pre-training of our own: the checkpoint that ships with the repository
        pretrained = str(shipped)
    if not Path(pretrained).exists():
        raise plumbing.UserError(f"{pretrained}: no pre-trained checkpoint; make it with "
                                 f"`python pretrain.py --preset {args.preset}` (it collects, "
                                 "or at --preset paper names, the data it lacks), or pass "
                                 "--pretrained")
    out = Path(args.out or f"runs/{args.preset}/{stage}")
    plumbing.check_writable(out, [out])
    return pretrained, args.data or f"data/{args.preset}", out


def main(argv=None):
    p = plumbing.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=plumbing.HelpFormatter)
    p.add_argument("--method", required=True, help=f"one of {', '.join(SINGLE + MULTI)}, or 'all' "
                   "(the nine single-task methods)")
    p.add_argument("--tasks", "--task", help="comma-separated tasks, e.g. hammer-v3, fine-tuned "
                   "one by one (the multi-task baselines: all at once)")
    p.add_argument("--suite", help="every task of a suite in turn (cw10, dmc6, or joined with '+')")
    add_stage_flags(p, PRESETS, "finetune")  # runs go to OUT/<method>/<task>/
    p.add_argument("--count-params", action="store_true",
                   help="print trainable parameters as JSON and exit")
    plumbing.add_config_flags(p, FinetuneConfig, PRESETS,
                              types={"lr": float, "dropout": float, "history_drop": float},
                              choices={"lr_schedule": LR_SCHEDULES,
                                       "state_stats": STATE_STATS})
    args = p.parse_args(argv)
    methods = SINGLE if args.method == "all" else [args.method]
    unknown = [m for m in methods if m not in SINGLE + MULTI]
    if unknown:
        raise plumbing.UserError(f"unknown method {unknown[0]!r}; valid methods: "
                                 f"{', '.join(SINGLE + MULTI)}, all")
    cfg = plumbing.make_config(FinetuneConfig, args, PRESETS[args.preset])
    if args.count_params:
        for m in methods:
            size = pretrain.PRESETS[args.preset].get("model_size",
                                                     pretrain.PretrainConfig.model_size)
            print(json.dumps(count_params(m, cfg, size)))
        return
    tasks = collect.resolve_tasks(args.suite, args.tasks)
    pretrained, data, root = stage_paths(args, "finetune")
    changed = plumbing.changed_fields(cfg, PRESETS[args.preset])
    for m in methods:
        for group in ([tasks] if m in MULTI else [[t] for t in tasks]):
            name = group[0] if len(group) == 1 else args.suite or "+".join(group)
            run(m, group, cfg, pretrained, data, root / m / name, changed, args.preset)
            ev = pretrain.last_evaluation(root / m / name)
            print(f"{m} {name}: {pretrain.summary(ev) if ev else 'no evaluation'}")


if __name__ == "__main__":
    plumbing.run_main(main)
