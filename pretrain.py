"""Stage 2 of the L2M pipeline: pre-train the Multi-Domain Decision Transformer, evaluate it.

The MDDT (paper section 2.3) learns from the offline datasets of many tasks at once, with the
settings of appendix 'Pre-training'; evaluation rolls out every task in its real environment.

    python pretrain.py --preset small              # MT40+DMC10: data/small -> runs/small/pretrain
    python pretrain.py --suite mt40 --out runs/small/pretrain-mt40  # cross-domain ablation's base
    python pretrain.py --suite mt40 --action-head mse --out runs/small/pretrain-mt40-dt  # the DT
    torchrun --standalone --nproc_per_node 4 pretrain.py --preset paper

Writes into --out: `config.json` (stage, run and loop settings, model, tasks), `metrics.jsonl` (one
JSON object per logged step and per evaluation: per task and aggregated) and `ckpt.pt` (model,
optimizer, step, RNG states, config; read it with `torch.load(path, weights_only=True)`).
`--resume` continues a killed run exactly; SIGTERM (what schedulers send before preempting)
writes a checkpoint first. Every later stage trains with `train`, evaluates with `evaluate` and
starts from `load_pretrained`.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import random
import signal
import sys
import time
from contextlib import nullcontext, redirect_stdout
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

import collect
import model as M
import plumbing
from plumbing import flag


@dataclass
class PretrainConfig:
    """What pre-training runs on and what it builds: data, run folder, model.
    Defaults: the paper's."""
    suite: str | None = flag("mt40+dmc10", "tasks to train on: a suite, or several joined with '+'")
    tasks: str | None = flag(None, "comma-separated task names instead of --suite")
    data: str | None = flag(None, "dataset root written by collect.py (default: data/<preset>, "
                            "where missing tasks are collected first)")
    out: str | None = flag(None, "run folder: config.json, metrics.jsonl, ckpt.pt "
                                 "(default: runs/<preset>/pretrain)")
    model_size: str = flag("40M", f"one of {', '.join(M.SIZES)}, or LxW (layers x width, e.g. "
                                  "4x256); the paper uses 40M")
    action_head: str = flag("ce", "'ce': tokenized actions (MDDT); 'mse': one continuous action "
                                  "token (the single-domain DT of the appendix)")
    dropout: float = flag(0.2, "dropout in the trunk and on the embeddings", low=0.0)
    history_drop: float = flag(0.0, "training: each past timestep hides its action and reward "
                                    "tokens from later ones with this chance (0: the paper; not in "
                                    "the paper: stops copying)", low=0.0)
    state_norm: bool = flag(False, "standardise each state dim by the training data's mean and std "
                                   "(not in the paper: small models learn to read the state much "
                                   "faster)")
    context: int = flag(5, "timesteps per sequence (9 tokens each: 45 tokens)", low=1)
    # ablations: probes beside the paper's method, off at every preset
    embed_ln: bool = flag(True, "LayerNorm over the embedded tokens (the authors' HF Decision "
                                "Transformer)", ablation=True)


@dataclass
class TrainConfig:
    """The training loop's settings, shared by every stage
    (appendix 'Pre-training' for the defaults)."""
    steps: int = flag(1_000_000, "optimizer updates", low=1)
    batch_size: int = flag(1024, "sequences per update, over all processes and accumulation steps",
                           low=1)
    grad_accum: int = flag(1, "split each process's share of the batch into this many "
                              "micro-batches", low=1)
    lr: float = flag(1e-4, "peak learning rate (AdamW)", low=0.0)
    min_lr: float = flag(1e-6, "the cosine decay ends here", low=0.0)
    warmup_steps: int = flag(4000, "linear warm-up from 0 to --lr", low=0)
    weight_decay: float = flag(0.01, "AdamW's decoupled weight decay "
                                     "(the trunk's matmul weights only)", low=0.0)
    # The paper keeps "default values for remaining parameters": PyTorch's AdamW betas.
    beta1: float = flag(0.9, "AdamW beta1", low=0.0)
    beta2: float = flag(0.999, "AdamW beta2", low=0.0)
    grad_clip: float = flag(0.25, "clip the global gradient norm to this", low=0.0)
    bf16: bool = flag(True, "bf16 autocast in training where the hardware has it (CUDA with bf16; "
                            "CPUs with AMX or AVX512-BF16); evaluation acts in fp32")
    compile: bool = flag(False, "torch.compile the forward and loss (bench.py --only train "
                                "measures it: on a CPU it does not pay); methods' hooks always "
                                "run eager")
    eval_every: int = flag(50_000, "evaluate online every N updates (0: only at the end)", low=0)
    eval_episodes: int = flag(10, "episodes per task and evaluation (0: no evaluation)", low=0)
    log_every: int = flag(100, "write the mean loss to metrics.jsonl every N updates", low=1)
    ckpt_every: int = flag(10_000, "write ckpt.pt every N updates "
                                   "(also at every evaluation and the end)", low=1)
    seed: int = flag(0, "seeds the model, the data sampling and the evaluation episodes", low=0)
    threads: int = flag(0, "CPU threads per process (0: PyTorch's default); "
                           "exact --resume needs the same", low=0)


# --preset P: pre-training's values (PretrainConfig and TrainConfig fields) for P
PRESETS = {
    # seconds on a laptop CPU: for tests and CI; learns little
    # (one thread: ops this small gain nothing from two, and on a busy machine OpenMP threads spin)
    "tiny": dict(model_size="tiny", steps=300, batch_size=64, lr=1e-3, warmup_steps=30,
                 eval_every=0, eval_episodes=1, log_every=10, ckpt_every=100, threads=1,
                 state_norm=True, history_drop=0.5),
    # about 10 hours on 2 CPU cores (torchrun --nproc_per_node 2): 4 x 128 learned most per
    # CPU-hour of the sizes results/sweep tried. Three departures from the paper that make a small
    # model learn far more per CPU-second (bench.py --only learn): standardised states, history
    # dropout 0.5, no dropout; and a 10x higher lr for 1M parameters
    "small": dict(model_size="4x128", steps=300_000, batch_size=128, lr=1e-3, warmup_steps=1000,
                  dropout=0.0, state_norm=True, history_drop=0.5, eval_every=50_000,
                  eval_episodes=10, log_every=100, ckpt_every=1000, threads=1),
    # the paper: 40M parameters, batch 1024, 1M updates (4 A100s for ~1.5 days)
    "paper": dict(),
}
# Fields a resumed run may change without changing what it computes (everything else must match).
OPERATIONAL = {"eval_every", "eval_episodes", "log_every", "ckpt_every", "grad_accum", "bf16",
               "threads", "compile"}
EVAL_SEED_OFFSET = 10_000  # evaluation episodes start from seeds the data collectors did not use


class Stopped(plumbing.UserError):
    """SIGTERM arrived; the checkpoint is written. Printed as one line like bad input."""


# --------------------------------------------------------------------------------------------------
# Data: even task sampling, one global batch per update

def batch_counts(datasets: list, batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """Windows per task for one batch, as the authors' sampler draws them: the batch split evenly
    over the domains (half Meta-World, half DMControl), each domain's share evenly over its tasks;
    remainders go to randomly chosen domains, then tasks."""
    def split(total, n):  # total into n near-equal parts, the extra ones at random places
        parts = np.full(n, total // n)
        parts[rng.choice(n, total % n, replace=False)] += 1
        return parts
    domains = sorted({d.spec.domain for d in datasets})
    counts = np.zeros(len(datasets), np.int64)
    for dom, share in zip(domains, split(batch_size, len(domains))):
        members = [i for i, d in enumerate(datasets) if d.spec.domain == dom]
        counts[members] = split(int(share), len(members))
    return counts


def sample_batch(datasets: list, batch_size: int, context: int, rng: np.random.Generator) -> dict:
    """A global batch of `batch_size` windows, `batch_counts` per task. Each task's windows come
    from `Dataset.sample` (index arithmetic on memory-mapped arrays, no loop per sample)."""
    counts = batch_counts(datasets, batch_size, rng)
    parts = [d.sample(int(c), context, rng) for d, c in zip(datasets, counts) if c > 0]
    batch = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    batch["task"] = np.repeat(np.arange(len(datasets)), counts)  # each window's index into datasets
    return batch


def to_tensors(batch: dict, device) -> dict:
    """numpy batch -> the keyword inputs of MDDT.forward
    (act_mask: True for the task's real action dims)."""
    t = {k: torch.from_numpy(batch[k]).to(device)
         for k in ("states", "actions", "rewards", "rtg", "timesteps")}
    act_dim = torch.from_numpy(batch["act_dim"]).to(device)
    t["act_mask"] = torch.arange(collect.MAX_ACT_DIM, device=device) < act_dim[:, None]
    return t


def load_datasets(tasks: list[str], data: str, preset: str | None = None):
    """Every task's dataset (task -> collect.Dataset). Missing tasks in the default folder
    data/<preset> are collected here first (collect.py's own progress and ETA; the scripted and
    shipped experts take about a minute a task); anywhere else, at --preset paper (SAC: hours a
    task) or under torchrun (every rank would collect), one UserError names the collect.py
    commands that make them (safe to rerun)."""
    folder = lambda t: Path(data) / collect.task_spec(t).domain / collect.task_spec(t).name
    missing = [t for t in tasks if not (folder(t) / "meta.json").exists()]
    load = lambda: {t: collect.load_dataset(folder(t)) for t in tasks}
    if not missing:
        return load()
    groups = {}   # a --suite for each whole suite that is missing (the largest first), else --tasks
    for name, members in sorted(collect.SUITES.items(), key=lambda kv: -len(kv[1])):
        covered = {t for g in groups.values() for t in g}
        if set(members) <= set(missing) - covered:
            groups[f"--suite {name}"] = members
    covered = {t for g in groups.values() for t in g}
    rest = [t for t in missing if t not in covered]
    if rest:
        groups[f"--tasks {','.join(rest)}"] = rest
    flags = f" --preset {preset}" if preset and preset != "small" else ""
    cmds = [f"python collect.py {sel}{flags} --out {data}" for sel in groups]
    names = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
    gap = f"{data}: no dataset for {len(missing)} of {len(tasks)} tasks ({names})"
    default = Path(data) == Path(f"data/{preset or 'small'}")
    if default and preset != "paper" and os.environ.get("WORLD_SIZE", "1") == "1":  # not torchrun's
        for cmd in cmds:
            print(f"{gap}; collecting them: {cmd}", file=sys.stderr, flush=True)
            with redirect_stdout(sys.stderr):   # stdout stays the stage's results
                collect.main(cmd.split()[2:])
        return load()
    cost = (" (the paper's SAC: hours per task)" if preset == "paper" else
            " (scripted and shipped experts: about a minute a task)")
    raise plumbing.UserError(f"{gap}; make them with {' and '.join(f'`{c}`' for c in cmds)}{cost}")


# --------------------------------------------------------------------------------------------------
# Online evaluation: every task x episode as one batch of environments, KV-cached decoding

@torch.no_grad()
def evaluate(model, tasks: list[str], targets: dict, episodes: int = 10, seed: int = 0,
             device="cpu", method=None, label: str = "eval") -> dict:
    """Roll out `episodes` episodes of every task, all environments stepped together
    (collect.VecEnv), and return per-task scores and their aggregates.

    targets: task -> its Dataset (conditions on `target_return`, the maximum return in the data;
    appendix 'Pre-training') or a number (a constant target return). The RTG starts at
    target / reward scale and falls by each scaled reward (section 2.3). The context is the last
    min(t + 1, context) timesteps: all environments are in lockstep, so they share one length and
    need no padding. Only environments still running are fed (Meta-World ends after 200 steps,
    DMControl after 1000). Acting is in fp32 whatever the training ran in: bf16 kernels differ
    between CPUs, and a flipped action bin changes an episode (the result records `acting_dtype`).
    method: a fine-tuning method of model.py, called `kwargs, aux = method(model, inputs, task)`
    with each environment's task index into `tasks` (L2M-oracle routes by it); its kwargs go to
    `model.act`.
    """
    was_training = model.training
    model.eval()
    device = torch.device(device)
    names = [t for t in tasks for _ in range(episodes)]
    task_index = torch.arange(len(tasks), device=device).repeat_interleave(episodes)
    vec = collect.VecEnv(names, seed)
    n, K, A = len(names), model.cfg.context, collect.MAX_ACT_DIM
    scale = np.array([s.reward_scale for s in vec.specs], np.float32)
    target = lambda t: (targets[t].target_return if isinstance(targets[t], collect.Dataset)
                        else float(targets[t]))
    rtg_now = np.array([target(t) for t in names], np.float32) / scale
    act_mask = (torch.arange(A, device=device)
                < torch.as_tensor(vec.act_dims, device=device)[:, None])
    # the last K timesteps of every environment; slot -1 is the current one
    hist = {"states": np.zeros((n, K, collect.STATE_DIM), np.float32),
            "actions": np.zeros((n, K, A), np.float32),
            "rewards": np.zeros((n, K), np.float32), "rtg": np.zeros((n, K), np.float32),
            "timesteps": np.zeros((n, K), np.int64)}
    # a pool (L2P, L2M): how often each task's environments select each key while acting
    n_keys = len(method.counts) if hasattr(method, "counts") else 0
    key_counts = torch.zeros(len(tasks) * n_keys, device=device)
    # how often a step's action (its task's dims) repeats the step before's exactly
    repeats, pad, actions = np.zeros(n), ~act_mask.cpu().numpy(), np.zeros((n, A), np.float32)
    obs, t = vec.reset(), 0
    progress = plumbing.Progress(max(s.max_steps for s in vec.specs), label, unit="env steps")
    while not vec.done.all():
        for h in hist.values():
            # slide the window one step (numpy copies overlapping slices safely)
            h[:, :-1] = h[:, 1:]
        hist["states"][:, -1], hist["rtg"][:, -1], hist["timesteps"][:, -1] = obs, rtg_now, t
        # not known yet; `act` ignores them
        hist["actions"][:, -1], hist["rewards"][:, -1] = 0.0, 0.0
        live, T = np.flatnonzero(~vec.done), min(t + 1, K)
        inputs = {k: torch.from_numpy(h[live, -T:]).to(device) for k, h in hist.items()}
        inputs["act_mask"] = act_mask[live]
        task_live = task_index[torch.from_numpy(live)]
        kw, aux = method(model, inputs, task_live) if method is not None else ({}, {})
        if n_keys and "idx" in aux:   # idx (live, top_k)
            flat = task_live[:, None] * n_keys + aux["idx"]
            key_counts += torch.bincount(flat.flatten(), minlength=len(key_counts))
        a = model.act(**inputs, **kw).float().cpu().numpy()
        if t > 0:
            repeats[live] += ((a == actions[live]) | pad[live]).all(1)
        actions = np.zeros((n, A), np.float32)
        actions[live] = a
        obs, reward, _ = vec.step(actions)
        hist["actions"][:, -1], hist["rewards"][:, -1] = actions, reward / scale
        rtg_now -= reward / scale
        t += 1
        progress.update(t)
    model.train(was_training)

    per_task = {}
    returns, success = (vec.returns.reshape(len(tasks), episodes),
                        vec.success.reshape(len(tasks), episodes))
    success_any = vec.success_any.reshape(len(tasks), episodes)
    repeats_of = repeats.reshape(len(tasks), episodes)
    lengths = vec.lengths.reshape(len(tasks), episodes)
    for i, task in enumerate(tasks):
        r = {"return": float(returns[i].mean()), "return_std": float(returns[i].std()),
             "episodes": episodes, "target_return": target(task),
             "action_repeat": float(repeats_of[i].sum() / (lengths[i] - 1).clip(1).sum())}
        if collect.domain_of(task) == "metaworld":
            r["success_rate"] = float(success[i].mean())  # the flag at the last step (the authors')
            r["success_rate_any"] = float(success_any[i].mean())
        else:
            r["normalized_score"] = collect.normalized_score(task, r["return"])  # paper constants
            if isinstance(targets[task], collect.Dataset) and targets[task].meta.get(
                    "collector") != "import":   # beside it: by our own dataset's mean return
                r["normalized_score_own_data"] = collect.own_data_score(
                    task, r["return"], targets[task].meta)
        if n_keys:   # the keys this task selected while acting, by share
            r["keys"] = key_shares(key_counts.view(len(tasks), n_keys)[i].cpu().numpy())
        per_task[task] = r
    return {"aggregate": aggregate_scores(per_task), "tasks": per_task,
            "acting_dtype": "float32"}


def task_score(task: str, result: dict) -> float:
    """The paper's per-task measure of one evaluated task: the success rate on Meta-World, the
    normalized score (paper constants) of its mean return on DMControl."""
    if collect.domain_of(task) == "metaworld":
        return result["success_rate"]
    return collect.normalized_score(task, result["return"])


def key_shares(counts) -> dict:
    """Selection counts per key (K,) -> {key index: its share}, largest first, shares >= 0.005
    (rounded to 3 digits): which keys of a pool a task used."""
    counts = np.asarray(counts, float)
    total = counts.sum()
    if total == 0:
        return {}
    order = np.argsort(-counts, kind="stable")
    return {str(k): round(float(counts[k] / total), 3) for k in order if counts[k] / total >= 0.005}


def top_keys(shares: dict | None, n: int = 3) -> str:
    """key_shares' {key: share} -> '3 (0.91), 7 (0.09)': the n most selected; '' for none."""
    return ", ".join(f"{k} ({v:.2f})" for k, v in list((shares or {}).items())[:n])


def aggregate_scores(per_task: dict) -> dict:
    """An evaluation's aggregates over its tasks (task -> result): the mean return (the paper's
    'Mean Reward'), and per domain the mean success rate (last step; any step beside it) or the mean
    normalized score."""
    mw = [r for t, r in per_task.items() if collect.domain_of(t) == "metaworld"]
    dmc = [task_score(t, r) for t, r in per_task.items() if collect.domain_of(t) == "dmcontrol"]
    agg = {"mean_return": float(np.mean([r["return"] for r in per_task.values()]))}
    if mw:
        agg["metaworld_success_rate"] = float(np.mean([r["success_rate"] for r in mw]))
        agg["metaworld_success_rate_any"] = float(np.mean([r["success_rate_any"] for r in mw]))
    if dmc:
        agg["dmcontrol_normalized_score"] = float(np.mean(dmc))
    return agg


def last_evaluation(run) -> dict | None:
    """A run folder's latest evaluation, {"step", "aggregate", "tasks", "acting_dtype"}, from its
    metrics.jsonl (the one place an evaluation is stored); None before the first."""
    evals = [r for r in plumbing.read_jsonl(Path(run) / "metrics.jsonl") if "eval" in r]
    if not evals:
        return None
    return {"step": evals[-1]["step"], "aggregate": evals[-1]["eval"], "tasks": evals[-1]["tasks"],
            "acting_dtype": evals[-1].get("acting_dtype")}   # None: acted before fp32 was fixed


def summary(ev: dict) -> str:
    return ", ".join(f"{k} {v:.3f}" for k, v in ev["aggregate"].items())


# --------------------------------------------------------------------------------------------------
# Training loop

def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to cfg.lr, then cosine decay to cfg.min_lr at cfg.steps (appendix
    'Pre-training'). A pure function of the step: the step is all the scheduler state a checkpoint
    needs."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * min(1.0, progress)))


def distributed() -> tuple[int, int, torch.device]:
    """(rank, world size, device). Initialises torch.distributed only under torchrun with
    WORLD_SIZE > 1: nccl on GPUs (one per process, LOCAL_RANK), gloo on CPUs."""
    world = int(os.environ.get("WORLD_SIZE", 1))
    if torch.cuda.is_available():
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        # rank 0 evaluates alone while the others wait in their next collective:
        # allow long evaluations
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo",
                                timeout=timedelta(hours=3))
    return (dist.get_rank() if world > 1 else 0), world, device


def _rng_state(device) -> tuple:
    return (torch.get_rng_state(),
            torch.cuda.get_rng_state(device) if device.type == "cuda" else None)


def save_checkpoint(path: Path, model, optimizer, step, data_rng, record, rank, world,
                    device) -> None:
    """All ranks call this (it gathers every rank's torch RNG, for dropout); rank 0 writes,
    atomically: a kill mid-write leaves the previous checkpoint. record: the run's config
    (loop, model, tasks)."""
    torch_rng = [None] * world
    if world > 1:
        dist.all_gather_object(torch_rng, _rng_state(device))
    else:
        torch_rng = [_rng_state(device)]
    if rank != 0:
        return
    ckpt = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
            "rng": {"data": data_rng.bit_generator.state, "torch": torch_rng,
                    "python": random.getstate()},
            "config": record}
    plumbing.atomic_write(path, lambda tmp: torch.save(ckpt, tmp))


PATHS = {"suite", "tasks", "data", "out"}  # where a run reads and writes, not what it computes


def check_compatible(saved: dict, record: dict, path) -> None:
    """A checkpoint continues only the run that wrote it: the same model, tasks and settings (its
    `record`, less OPERATIONAL loop fields and paths)."""
    diffs = []
    for part in ("stage", "method", "run", "model", "train"):
        old, new = saved.get(part), record.get(part)
        if isinstance(old, dict) and isinstance(new, dict):
            diffs += [f"{k.replace('_', '-')} {old[k]} in the checkpoint, {new.get(k)} now"
                      for k in old if k not in OPERATIONAL | PATHS and old[k] != new.get(k)]
        elif old is not None and old != new:
            diffs.append(f"{part} {old} in the checkpoint, {new} now")
    if saved["tasks"] != record["tasks"]:
        gone = [t for t in saved["tasks"] if t not in record["tasks"]]
        added = [t for t in record["tasks"] if t not in saved["tasks"]]
        diffs.append(f"tasks: the checkpoint has {', '.join(gone) or 'none'} that this run lacks "
                     f"and lacks {', '.join(added) or 'none'}"
                     if gone or added else "tasks in another order")
    if diffs:
        raise plumbing.UserError(f"{path} is from another run ({'; '.join(diffs)}); pass the same "
                                 "flags to continue it, or a new --out")


def sequences_per_micro_batch(cfg: TrainConfig, world: int) -> int:
    """The batch split over `world` processes and --grad-accum steps."""
    per_rank, rem = divmod(cfg.batch_size, world * cfg.grad_accum)
    if rem or per_rank == 0:
        raise plumbing.UserError(f"--batch-size {cfg.batch_size} must be a multiple of the "
                                 f"processes ({world}) times --grad-accum ({cfg.grad_accum})")
    return per_rank


def restore(ckpt_path: Path, record: dict, raw, optimizer, data_rng, rank, world, device) -> int:
    """Load a killed run's checkpoint into model, optimizer and RNGs (after checking that it is
    this run's); -> its step."""
    ckpt = plumbing.read_checkpoint(ckpt_path, device)
    check_compatible(ckpt["config"], record, ckpt_path)
    raw.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    data_rng.bit_generator.state = ckpt["rng"]["data"]
    random.setstate(ckpt["rng"]["python"])
    if len(ckpt["rng"]["torch"]) == world:   # a different process count: fresh dropout streams
        cpu_state, cuda_state = ckpt["rng"]["torch"][rank]
        torch.set_rng_state(cpu_state.cpu())
        if cuda_state is not None and device.type == "cuda":
            torch.cuda.set_rng_state(cuda_state.cpu(), device)
    return ckpt["step"]


def check_finite(loss: float, grad_norm: float, step: int) -> None:
    """A NaN or infinite loss stops the run before it touches the weights (FloatingPointError, as
    SAC's diverged action: plumbing.run_main prints either as one line)."""
    for what, x in (("loss", loss), ("gradient norm", grad_norm)):
        if not math.isfinite(x):
            raise FloatingPointError(f"{what} became {'NaN' if math.isnan(x) else x} at step "
                                     f"{step + 1}; lower --lr or check the data (the last "
                                     "checkpoint is untouched)")


class StopSignal:
    """SIGTERM (what schedulers send before preempting) while inside: `requested()` turns true, on
    every rank at the same update, so that they all write the checkpoint and stop together."""

    def __init__(self, world: int, device):
        self.world, self.device, self.flag = world, device, False

    def __enter__(self):
        self.previous = signal.signal(signal.SIGTERM, lambda *_: setattr(self, "flag", True))
        return self

    def __exit__(self, *exc):
        signal.signal(signal.SIGTERM, self.previous)

    def requested(self) -> bool:
        if self.world > 1:
            flag = torch.tensor([float(self.flag)], device=self.device)
            dist.all_reduce(flag)
            self.flag = bool(flag.item())
        return self.flag


def open_run(out: Path, record: dict, stage: bool, resume: bool, raw, optimizer, data_rng,
             rank: int, world: int, device, bf16: bool) -> int:
    """Start the run folder, or continue a killed run from out/ckpt.pt (model, optimizer, RNGs);
    -> the step to start from. metrics.jsonl keeps only what the checkpoint has seen; a stage's
    run (record given) also writes config.json."""
    ckpt_path, metrics_path, step = out / "ckpt.pt", out / "metrics.jsonl", 0
    if not ckpt_path.exists() and (out / "resume.pt").exists():   # compact_checkpoint's copy
        ckpt_path = out / "resume.pt"
    if ckpt_path.exists():
        if not resume:
            raise plumbing.UserError(f"{ckpt_path} exists; pass --resume to continue that run, "
                                     "or a new --out")
        step = restore(ckpt_path, record, raw, optimizer, data_rng, rank, world, device)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        kept = plumbing.read_jsonl(metrics_path, upto=step)
        plumbing.atomic_write(metrics_path, lambda tmp: Path(tmp).write_text(
            "".join(json.dumps(r) + "\n" for r in kept)))
        if stage:
            plumbing.write_json(out / "config.json", {**record, "world_size": world, "bf16": bf16})
    return step


def micro_batches(batch: dict, cfg: TrainConfig, rank: int, world: int):
    """This rank's grad_accum slices of the global batch (rank r takes the r-th block of them)."""
    per_rank = sequences_per_micro_batch(cfg, world)
    for a in range(cfg.grad_accum):
        i = rank * cfg.grad_accum + a
        yield {k: v[i * per_rank:(i + 1) * per_rank] for k, v in batch.items()}


def micro_batch_weights(part: dict, n_valid: float, context: int, cfg: TrainConfig,
                        world: int) -> tuple[float, float]:
    """The factors of one micro-batch's action loss and method loss in its rank's backward.
    The update's loss is the mean over the global batch's n_valid action tokens: sum over micro-
    batches of (n_mb / n_valid) * mean_mb; DDP averages gradients over ranks, hence * world. The
    method's loss is the mean over all grad_accum * world micro-batches: 1 / grad_accum per rank."""
    share = float(part["act_dim"].sum()) * context / n_valid
    return share * world, 1.0 / cfg.grad_accum


class Metrics:
    """metrics.jsonl and the progress line, on rank 0: the mean loss of every log_every updates
    with the learning rate, gradient norm and throughput; evaluations as they come."""

    def __init__(self, path: Path, cfg: TrainConfig, tokens_per_step: int, rank: int):
        self.path, self.cfg, self.tokens_per_step, self.rank = path, cfg, tokens_per_step, rank
        self.progress = (plumbing.Progress(cfg.steps, f"train {path.parent.name}")
                         if rank == 0 else None)
        self.loss, self.steps, self.t = 0.0, 0, time.time()

    def write(self, entry: dict) -> None:
        if self.rank == 0:
            with open(self.path, "a") as f:
                f.write(json.dumps(entry) + "\n")

    def restart_clock(self) -> None:   # evaluations do not count as training time
        self.t = time.time()

    def update(self, step: int, loss: float, lr: float, grad_norm: float, aux: float | None):
        self.loss, self.steps = self.loss + loss, self.steps + 1
        if step % self.cfg.log_every == 0 or step == self.cfg.steps:
            dt = time.time() - self.t
            entry = {"step": step, "loss": self.loss / self.steps, "lr": lr,
                     "grad_norm": grad_norm,
                     "tokens_per_s": round(self.tokens_per_step * self.steps / dt),
                     "steps_per_s": round(self.steps / dt, 3)}
            self.write(entry if aux is None else {**entry, "aux_loss": aux})
            self.loss, self.steps, self.t = 0.0, 0, time.time()
        if self.progress:
            self.progress.update(step, f"loss {loss:.4f} lr {lr:.2e}")


def train(model, method, datasets: dict, cfg: TrainConfig, out, *, record: dict | None = None,
          eval_tasks=None, eval_targets=None, resume: bool = False, optimizer=None):
    """Train `model` on `datasets` (task -> collect.Dataset) for cfg.steps updates, writing
    metrics.jsonl (losses and evaluations) and ckpt.pt into the run folder `out`; -> the final
    evaluation, {"step", "aggregate", "tasks"} (None without one). Every stage trains here:
    freeze parameters first (the optimizer gets the trainable ones); method: None (the plain MDDT)
    or a method of model.py, `kwargs, aux = method(model, batch, task)` on every micro-batch (kwargs
    go to the MDDT, aux["loss"] is added; task: each sample's index into eval_tasks); record: what
    config.json and the checkpoint record beside the loop; eval_tasks / eval_targets: what
    `evaluate` runs (default: the training tasks); optimizer: an AdamW to continue (continual.py
    keeps one across its sequence). Any process count and --grad-accum make the same update."""
    # 1) processes, device, optimizer, RNGs; a killed run resumes
    rank, world, device = distributed()
    out, tasks = Path(out), list(datasets)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    bf16 = cfg.bf16 and plumbing.bf16_available(device)
    raw = model.to(device)   # the MDDT itself; `model` may become its DDP wrapper
    optimizer = optimizer or raw.configure_optimizer(cfg.weight_decay, cfg.lr,
                                                     (cfg.beta1, cfg.beta2))
    data_rng = np.random.default_rng(cfg.seed)   # the same on every rank: the same global batch
    torch.manual_seed(cfg.seed + rank)           # dropout: each rank its own masks
    eval_tasks, eval_targets = eval_tasks or tasks, eval_targets or datasets
    task_ids = torch.tensor([eval_tasks.index(t) if t in eval_tasks else i
                             for i, t in enumerate(tasks)])
    stage, record = record is not None, {**(record or {}), "train": dataclasses.asdict(cfg),
                                         "model": dataclasses.asdict(raw.cfg), "tasks": tasks}
    step = open_run(out, record, stage, resume, raw, optimizer, data_rng, rank, world, device, bf16)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            model, [device] if device.type == "cuda" else None)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    context = raw.cfg.context
    metrics = Metrics(out / "metrics.jsonl", cfg, cfg.batch_size * context *
                      raw.cfg.tokens_per_step, rank)

    def action_loss(mb, kw):   # CE over action tokens (MSE for the DT) on one micro-batch
        with torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            pred = model(**mb, **kw)
        return raw.loss(pred.float(), mb["actions"], mb["act_mask"])
    if cfg.compile and method is None:   # the methods' hooks change per batch: eager
        action_loss = torch.compile(action_loss, dynamic=False)

    def run_eval():
        if rank != 0 or cfg.eval_episodes == 0:
            return None
        ev = evaluate(raw, eval_tasks, eval_targets, cfg.eval_episodes,
                      cfg.seed + EVAL_SEED_OFFSET, device, method, label=f"eval @ {step}")
        metrics.write({"step": step, "eval": ev["aggregate"], "tasks": ev["tasks"],
                       "acting_dtype": ev["acting_dtype"]})
        print(f"eval @ {step}: {summary(ev)}", file=sys.stderr)
        return {**ev, "step": step}

    model.train()
    with StopSignal(world, device) as stop:
        while step < cfg.steps:
            # 2) this update's learning rate (appendix 'Pre-training': warm-up, cosine), a batch
            lr = lr_at(step, cfg)
            for g in optimizer.param_groups:
                g["lr"] = lr
            batch = sample_batch([datasets[t] for t in tasks], cfg.batch_size, context, data_rng)
            n_valid = float((batch["act_dim"] * context).sum())   # action tokens with a loss
            stats = torch.zeros(2, device=device)                 # action loss, method's loss
            # 3) forward and backward, micro-batch by micro-batch
            for a, part in enumerate(micro_batches(batch, cfg, rank, world)):
                mb = to_tensors(part, device)
                kw, aux = method(raw, mb, task_ids[part["task"]].to(device)) if method else ({}, {})
                w_action, w_aux = micro_batch_weights(part, n_valid, context, cfg, world)
                syncs = a == cfg.grad_accum - 1   # DDP syncs gradients on a rank's last backward
                with (model.no_sync() if world > 1 and not syncs else nullcontext()):
                    loss = action_loss(mb, kw)
                    aux_loss = aux.get("loss", torch.zeros((), device=device))
                    (loss * w_action + aux_loss * w_aux).backward()
                stats += torch.stack([loss.detach() * w_action, aux_loss.detach() * w_aux]) / world
            if world > 1:
                dist.all_reduce(stats)
            # 4) clip, refuse a non-finite loss before it touches the weights, update
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
            loss_value = float(stats.sum())
            check_finite(loss_value, grad_norm, step)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            step += 1
            # 5) log, evaluate, checkpoint (evaluation first: checkpoint k means evaluation k done)
            metrics.update(step, loss_value, lr, grad_norm,
                           None if method is None else float(stats[1]))
            evaluate_now = cfg.eval_every > 0 and step % cfg.eval_every == 0 and step < cfg.steps
            if evaluate_now:
                run_eval()
                metrics.restart_clock()
            stopping = stop.requested()
            if step % cfg.ckpt_every == 0 or evaluate_now or stopping or step == cfg.steps:
                save_checkpoint(out / "ckpt.pt", raw, optimizer, step, data_rng, record, rank,
                                world, device)
            if stopping:
                raise Stopped(f"stopped by SIGTERM at step {step}; {out / 'ckpt.pt'} is written, "
                              "continue with --resume")
    # 6) the final evaluation, unless the last one is of this step (a resumed, finished run)
    last = last_evaluation(out) if rank == 0 else None
    return last if last is not None and last["step"] == step else run_eval()


def state_stats(datasets: list) -> tuple[np.ndarray, np.ndarray]:
    """Per-dim mean and std of the unified state, each task weighted by its expected share of a
    batch (`batch_counts`: half per domain, even over a domain's tasks); dims a task lacks count as
    its zeros, as the model sees them."""
    n_dom = len({d.spec.domain for d in datasets})
    per_dom = {dom: sum(d.spec.domain == dom for d in datasets)
               for dom in {d.spec.domain for d in datasets}}
    mean, sq = np.zeros(collect.STATE_DIM), np.zeros(collect.STATE_DIM)
    for d in datasets:
        w = 1.0 / (n_dom * per_dom[d.spec.domain])
        # a strided sample suffices
        x = np.asarray(d.observations[:: max(1, len(d) // 100_000)], np.float64)
        mean[d.spec.index] += w * x.mean(0)
        sq[d.spec.index] += w * (x ** 2).mean(0)
    return mean.astype(np.float32), np.sqrt(np.maximum(sq - mean ** 2, 0)).astype(np.float32)


def build_model(run: PretrainConfig, datasets: dict, seed: int = 0) -> M.MDDT:
    """A fresh MDDT of run.model_size, seeded by `seed` (the same initial weights on every rank);
    with run.state_norm its state scale comes from the training data."""
    torch.manual_seed(seed)
    net = M.MDDT(M.config_for(run.model_size, dropout=run.dropout, context=run.context,
                              action_head=run.action_head, embed_ln=run.embed_ln,
                              history_drop=run.history_drop))
    if run.state_norm:
        net.set_state_norm(*state_stats(list(datasets.values())))
    return net


def load_pretrained(path, device="cpu", dropout=None, history_drop=None) -> M.MDDT:
    """The model of a pre-training checkpoint (ckpt.pt, or the weights-only export of
    `export_weights`). dropout, history_drop: train with these instead of the base's (None: the
    base's)."""
    ckpt = plumbing.read_checkpoint(path, device)
    config = ckpt.get("config") if isinstance(ckpt.get("config"), dict) else {}
    stage = config.get("stage", "pretrain") if "model" in config and "model" in ckpt else None
    if stage != "pretrain":
        what = f"a {stage} checkpoint" if stage else "not a checkpoint of pretrain.py"
        raise plumbing.UserError(f"{path}: {what}, not a pre-trained MDDT; pass "
                                 "runs/<preset>/pretrain/ckpt.pt or an export of it")
    overrides = {k: v for k, v in dict(dropout=dropout, history_drop=history_drop).items()
                 if v is not None}
    return M.from_checkpoint(ckpt, **overrides).to(device)


# The small pre-trained MDDT ships in the repository (weights only, bf16):
# the base of the small studies.
SHIPPED = {"small": Path(__file__).resolve().parent / "results/small/model.pt"}


KEEP_FP32 = ("state_mean", "state_std")   # the state scale: bf16's 3 digits would shift positions


def to_bf16(state: dict) -> dict:
    return {k: v.bfloat16() if v.is_floating_point() and not k.endswith(KEEP_FP32) else v
            for k, v in state.items()}


def export_weights(ckpt_path, out_path) -> str:
    """ckpt.pt -> weights in bf16 and the config, without optimizer or RNG state (a few MB);
    -> its sha256."""
    ckpt = plumbing.read_checkpoint(ckpt_path)
    small = {"model": to_bf16(ckpt["model"]), "config": ckpt["config"], "step": ckpt["step"]}
    plumbing.atomic_write(out_path, lambda tmp: torch.save(small, tmp))
    return hashlib.sha256(Path(out_path).read_bytes()).hexdigest()


def compact_checkpoint(ckpt_path, out_path) -> None:
    """ckpt.pt -> resume.pt: the same with the weights and AdamW's moments in bf16, a third of the
    size: small enough for git, so that a long run continues on another machine (`--resume` reads
    it where ckpt.pt is missing; the optimizer casts the moments back to fp32)."""
    ckpt = plumbing.read_checkpoint(ckpt_path)
    opt = ckpt["optimizer"]
    state = {i: {k: v.bfloat16() if k != "step" and v.is_floating_point() else v
                 for k, v in s.items()} for i, s in opt["state"].items()}
    small = {**ckpt, "model": to_bf16(ckpt["model"]), "optimizer": {**opt, "state": state}}
    plumbing.atomic_write(out_path, lambda tmp: torch.save(small, tmp))


# --------------------------------------------------------------------------------------------------

def model_size(text: str) -> str:
    """--model-size's type: a named size or LxW (argparse prints the ValueError's message)."""
    try:
        M.size_of(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def parse_config(argv=None) -> tuple[PretrainConfig, TrainConfig, argparse.Namespace]:
    """dataclass defaults < --preset < flags.
    Every PretrainConfig and TrainConfig field is a --flag."""
    p = plumbing.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=plumbing.HelpFormatter)
    plumbing.add_preset_flag(p, PRESETS, "tiny: seconds, for tests; small: ~10 h on 2 CPU cores; "
                             "paper: the paper's settings (the dataclass defaults)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/ckpt.pt if it exists")
    plumbing.add_config_flags(p, PretrainConfig, PRESETS, types={"model_size": model_size},
                              choices={"action_head": ["ce", "mse"]})
    plumbing.add_config_flags(p, TrainConfig, PRESETS)
    args = p.parse_args(argv)
    preset = PRESETS[args.preset]
    run = plumbing.make_config(PretrainConfig, args, preset)
    loop = plumbing.make_config(TrainConfig, args, preset)
    run.data = run.data or f"data/{args.preset}"
    run.out = run.out or f"runs/{args.preset}/pretrain"
    if args.tasks and args.suite is None:  # --tasks replaces the default suite
        run.suite = None
    return run, loop, args


def main(argv=None):
    run, loop, args = parse_config(argv)
    tasks = collect.resolve_tasks(run.suite, run.tasks)
    rank = int(os.environ.get("RANK", 0))
    sequences_per_micro_batch(loop, int(os.environ.get("WORLD_SIZE", 1)))
    if rank == 0:
        plumbing.check_writable(Path(run.out), [Path(run.out)])
    datasets = load_datasets(tasks, run.data, args.preset)
    net = build_model(run, datasets, loop.seed)
    if rank == 0:
        print(f"pretrain: {M.n_params(net) / 1e6:.2f}M parameters, {len(tasks)} tasks, "
              f"{sum(len(d) for d in datasets.values()):,} transitions -> {run.out}",
              file=sys.stderr)
    record = {"stage": "pretrain", "run": dataclasses.asdict(run)}
    ev = train(net, None, datasets, loop, run.out, record=record, resume=args.resume)
    if ev is not None and rank == 0:
        print(f"final: {summary(ev)} -> {Path(run.out) / 'metrics.jsonl'}")
    if dist.is_initialized():
        dist.barrier()  # the other ranks wait for rank 0's final evaluation
        dist.destroy_process_group()


if __name__ == "__main__":
    plumbing.run_main(main)
