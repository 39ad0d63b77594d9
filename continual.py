"""Stage 4 of the L2M pipeline: continual fine-tuning, tasks one after another (paper sections 2.2 and 3.3,
appendix 'Continual Fine-Tuning').

    python continual.py --method l2m --suite dmc6
    python continual.py --method l2m --suite cw10 --preset small --eval-pretrain --identity-keys 100
    python continual.py --method ewc --suite cw10 --ewc-lambda 1e3

Methods: `l2m` (Learning-to-Modulate: a pool of keys with LoRA modulators, selected per sample by the
similarity of a state query, eqs. 2-4), `l2m-oracle` (one modulator per task, chosen by the task index),
the L2P prompt pools `l2p-pt`, `l2p-pret`, `l2p-pv2`, and full-model baselines `ft`, `ft-head`,
`ft-last+head`, `ewc`, `l2`. After each task every task of the sequence is evaluated; `results.json`
holds the performance matrix (row i: after task i; column j: task j), the final average, and per-task
forgetting (right after its own training minus at the end, as Wolczyk et al. 2021). `--eval-pretrain`
also scores the pre-training tasks before and after; with `--identity-keys 100` L2M adds 100 keys that
mean 'no modulation', trained on the pre-training data first (task-agnostic retention, section 3.3).
Killed runs resume: finished tasks are kept, the current one continues from its checkpoint.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

import collect
import finetune
import model as M
import pretrain

METHODS = ["l2m", "l2m-oracle", "l2p-pt", "l2p-pret", "l2p-pv2", "ewc", "l2", "ft", "ft-head", "ft-last+head"]
QUERY_LAYERS = ("embedding", "first", "middle", "last")


@dataclass
class ContinualConfig:
    """The paper's settings (appendix 'Continual Fine-Tuning'); PRESETS and flags override them."""
    steps: int = 100_000          # updates per task
    batch_size: int = 256
    lr: float | None = None       # None: l2m 5e-5 on CW10 / 1e-4 on DMC6, L2P 1e-3, the rest 1e-4; x lr_scale
    lr_scale: float = 1.0         # multiplies those defaults; preset small: 10, for its few updates
    eval_every: int = 50_000      # every task of the sequence, every 50K updates
    eval_episodes: int = 10
    pool_size: int | None = None  # None: 30 for L2M, 100 for L2P
    lora_rank: int = 8
    query_token: str = "state"    # state, action, reward, rtg, state+action, state+rtg
    query_layer: str = "embedding"  # embedding, first, middle, last (block)
    query_history: int = 5        # timesteps of the context the query averages over
    modulator: str = "lora"       # L2M modulators: lora or ia3
    ewc_lambda: float = 1e4       # the penalty's weight for ewc and l2
    fisher_batches: int = 50      # minibatches whose squared gradients estimate EWC's Fisher
    identity_keys: int = 0        # L2M: extra keys meaning 'no modulation', trained on the pre-training
                                  # data first (the paper's task-agnostic retention: 100)
    identity_steps: int | None = None  # updates training them on the pre-training data (None: steps)
    bf16: bool = True
    seed: int = 0


PRESETS = {
    "tiny": dict(steps=60, batch_size=32, eval_every=0, eval_episodes=1, fisher_batches=4, identity_steps=20),
    # ~7 min per method on CW10 on one CPU core (~5 updates/s at batch 32; each of the ten evaluations of the
    # whole sequence ~15 s): 0.02% of the paper's samples per task, so 10x the paper's learning rates
    "small": dict(steps=150, batch_size=32, eval_every=0, eval_episodes=3, fisher_batches=10, identity_steps=150,
                  lr_scale=10.0),
    "paper": dict(),
}


def default_lr(method: str, tasks: list[str]) -> float:
    if method in ("l2m", "l2m-oracle"):  # appendix: 5e-5 on CW10, 1e-4 on DMC6
        return 5e-5 if all(collect.domain_of(t) == "metaworld" for t in tasks) else 1e-4
    return 1e-3 if method.startswith("l2p") else 1e-4


class Anchor(nn.Module):
    """EWC (Kirkpatrick et al. 2017) and L2: lambda / 2 * sum_i F_i (theta_i - theta*_i)^2 over the model's
    parameters, theta* the parameters after the previous task. EWC's F is the diagonal Fisher, estimated
    as the mean squared gradient on the previous task's data and summed over the tasks so far; L2 takes
    F = 1. Buffers, so checkpoints keep them."""

    def __init__(self, net: M.MDDT, lam: float, fisher: bool):
        super().__init__()
        self.lam, self.use_fisher, self.names = lam, fisher, [k for k, p in net.named_parameters() if p.requires_grad]
        for i, k in enumerate(self.names):
            p = net.get_parameter(k)
            self.register_buffer(f"anchor{i}", p.detach().clone())
            self.register_buffer(f"fisher{i}", torch.zeros_like(p))
        self.register_buffer("active", torch.zeros(()))  # 0 until the first task is consolidated

    def penalty(self, net: M.MDDT) -> torch.Tensor:
        total = 0.0
        for i, k in enumerate(self.names):
            total = total + (getattr(self, f"fisher{i}") * (net.get_parameter(k) - getattr(self, f"anchor{i}")) ** 2).sum()
        return self.active * self.lam / 2 * total

    def consolidate(self, net: M.MDDT, dataset, batches: int, batch_size: int, device, rng) -> None:
        """End of a task: add this task's Fisher, move the anchor to the current parameters."""
        if self.use_fisher:
            was_training = net.training
            net.eval()  # the Fisher of the deterministic model, without dropout
            fisher = [torch.zeros_like(net.get_parameter(k)) for k in self.names]
            for _ in range(batches):
                mb = pretrain.to_tensors(dataset.sample(batch_size, net.cfg.context, rng), device)
                net.zero_grad(set_to_none=True)
                net.loss(net(**mb), mb["actions"], mb["act_mask"]).backward()
                for f, k in zip(fisher, self.names):
                    f += net.get_parameter(k).grad.detach() ** 2 / batches
            net.zero_grad(set_to_none=True)
            net.train(was_training)
            for i, f in enumerate(fisher):
                getattr(self, f"fisher{i}").add_(f)
        else:
            for i in range(len(self.names)):
                getattr(self, f"fisher{i}").fill_(1.0)
        for i, k in enumerate(self.names):
            getattr(self, f"anchor{i}").copy_(net.get_parameter(k).detach())
        self.active.fill_(1.0)


def forgetting(matrix: np.ndarray) -> np.ndarray:
    """Per task j: its performance right after its own training (row j) minus at the end (last row)."""
    matrix = np.asarray(matrix, float)
    return np.diag(matrix) - matrix[-1]


def score(ev: dict, task: str) -> float:
    """The paper's per-task measure: success rate on Meta-World, normalized score on DMControl."""
    r = ev["tasks"][task]
    return r["success_rate"] if "success_rate" in r else r["normalized_score"]


def prepare(method: str, net: M.MDDT, cfg: ContinualConfig, tasks: list[str], identity: int = 0):
    """Freeze what the method keeps frozen and attach its parameters: a pool as `net.peft`, or the EWC/L2
    anchor as `net.anchor` (buffers only). Returns the callables train() takes: forward_kwargs,
    extra_loss and act_kwargs."""
    if method in ("ft", "ft-head", "ft-last+head", "ewc", "l2"):
        finetune.prepare("ft" if method in ("ewc", "l2") else method, net, finetune.FinetuneConfig())
        if method in ("ewc", "l2"):
            net.anchor = Anchor(net, cfg.ewc_lambda, fisher=method == "ewc")
            return None, (lambda raw, mb, pred: raw.anchor.penalty(raw)), None
        return None, None, None
    net.requires_grad_(False)
    layer = {"embedding": 0, "first": 1, "middle": max(1, net.cfg.n_layer // 2), "last": net.cfg.n_layer}
    query = dict(token=cfg.query_token, layer=layer[cfg.query_layer], history=cfg.query_history)
    if method.startswith("l2p"):
        net.peft = M.METHODS[method](net.cfg, size=cfg.pool_size or 100, **query)
    else:
        net.peft = M.ModulationPool(net.cfg, size=len(tasks) if method == "l2m-oracle" else cfg.pool_size or 30,
                                    kind=cfg.modulator, rank=cfg.lora_rank, oracle=method == "l2m-oracle",
                                    n_identity=identity, **query)
    pool, state = net.peft, {}

    def forward_kwargs(mb, among=None):
        task = torch.full((len(mb["states"]),), state["task"], device=mb["states"].device)
        kw, state["aux"] = (pool(net, mb, task) if among is None else pool(net, mb, task, among=among))
        if "idx" in state["aux"] and pool.training:
            pool.update_counts(state["aux"]["idx"])
        return kw

    def act_kwargs(inputs, task_index=None):
        return pool(net, inputs, task_index)[0]

    extra = lambda raw, mb, pred: state["aux"].get("loss", torch.zeros((), device=pred.device))
    forward_kwargs.state = state
    return forward_kwargs, extra, act_kwargs


def optimizer(net: M.MDDT, lr: float):
    """A fresh AdamW per task. Pools train without weight decay: the modulators and prompts of earlier tasks
    get zero gradients while unselected, and decoupled weight decay would still shrink them every step,
    forgetting by the optimizer rather than by the method."""
    return net.configure_optimizer(0.0 if getattr(net, "peft", None) is not None else 0.01, lr)


def train_config(cfg: ContinualConfig, lr: float, out: Path, steps: int, data: str, eval_tasks: int) -> pretrain.TrainConfig:
    return pretrain.TrainConfig(
        suite=None, tasks="-", data=data, out=str(out), steps=steps, batch_size=cfg.batch_size, lr=lr, min_lr=lr,
        warmup_steps=0, eval_every=cfg.eval_every, eval_episodes=cfg.eval_episodes if eval_tasks else 0,
        log_every=max(1, min(100, steps // 20)), ckpt_every=max(1, min(10_000, steps)), bf16=cfg.bf16,
        seed=cfg.seed, model_size="custom")


def run(method: str, tasks: list[str], cfg: ContinualConfig, pretrained: str, data: str, out: Path,
        eval_pretrain: bool = False) -> dict:
    t0 = time.time()
    if (out / "results.json").exists():  # finished before: keep it unless it lacks what is asked now
        done = json.loads((out / "results.json").read_text())
        if not eval_pretrain or "pretrain_after" in done:
            print(f"{method}: complete in {out}, skipped", file=sys.stderr)
            return done
    datasets = pretrain.load_datasets(tasks, data)
    net = pretrain.load_pretrained(pretrained)
    for t in tasks:
        finetune.check_task_fits(net, t)
    pre_tasks = pretrain.read_checkpoint(pretrained)["config"]["tasks"] if eval_pretrain else []
    pre_data = pretrain.load_datasets(pre_tasks, data) if pre_tasks else {}
    out.mkdir(parents=True, exist_ok=True)  # only once the inputs are known to be good
    results = {"method": method, "tasks": tasks, "config": dataclasses.asdict(cfg), "pretrained": pretrained}
    device = "cuda" if torch.cuda.is_available() else "cpu"
    bf16 = cfg.bf16 and pretrain.bf16_available(torch.device(device))
    if eval_pretrain:  # the base model on its own pre-training tasks, before any fine-tuning: the same for every
        # method, so it is scored once per checkpoint and setting, beside the methods' folders
        key = dict(pretrained_sha256=collect.sha256(pretrained), episodes=cfg.eval_episodes, seed=cfg.seed, bf16=bf16)
        path = out.parent / "pretrain_before.json"
        if not path.exists() or json.loads(path.read_text()).get("key") != key:
            ev = pretrain.evaluate(net.to(device), pre_tasks, pre_data, cfg.eval_episodes, cfg.seed + 20_000,
                                   device, bf16, label="pre-training tasks, before")
            pretrain._write_json(path, dict(ev, key=key))
        results["pretrain_before"] = json.loads(path.read_text())["aggregate"]
    identity = cfg.identity_keys if method == "l2m" else 0
    forward_kwargs, extra_loss, act_kwargs = prepare(method, net, cfg, tasks, identity)
    lr = cfg.lr or default_lr(method, tasks) * cfg.lr_scale
    trainable, total = M.trainable_params(net)
    print(f"continual {method} on {len(tasks)} tasks: {trainable:,} of {total:,} parameters train, lr {lr:g}",
          file=sys.stderr)
    if identity:  # task-agnostic retention: the identity keys learn where the pre-training states lie
        sub = out / "00-identity-keys"
        if not (sub / "state.pt").exists():
            forward_kwargs.state["task"] = 0
            pretrain.train(net, pre_data, train_config(cfg, lr, sub, cfg.identity_steps or cfg.steps, data, 0),
                           optimizer=optimizer(net, lr), forward_kwargs=lambda mb: forward_kwargs(mb, among="identity"), extra_loss=extra_loss,
                           resume=(sub / "ckpt.pt").exists())
            torch.save(net.state_dict(), sub / "state.pt")
        net.load_state_dict(torch.load(sub / "state.pt", weights_only=True))
    matrix, rng = [], np.random.default_rng(cfg.seed)
    for i, task in enumerate(tasks):
        sub = out / f"{i + 1:02d}-{task}"
        done = sub / "done.json"
        if not done.exists():
            if forward_kwargs is not None:
                forward_kwargs.state["task"] = i
            ev = pretrain.train(net, {task: datasets[task]}, train_config(cfg, lr, sub, cfg.steps, data, len(tasks)),
                                optimizer=optimizer(net, lr), forward_kwargs=forward_kwargs, extra_loss=extra_loss,
                                eval_tasks=tasks, eval_targets=datasets, act_kwargs=act_kwargs,
                                resume=(sub / "ckpt.pt").exists())
            # end of task i: freeze the pool's selection counts, consolidate EWC / L2
            if getattr(net, "peft", None) is not None and hasattr(net.peft, "freeze_counts"):
                net.peft.freeze_counts()
            if getattr(net, "anchor", None) is not None:
                net.anchor.consolidate(net, datasets[task], cfg.fisher_batches, cfg.batch_size, device, rng)
            torch.save(net.state_dict(), sub / "state.pt")
            pretrain._write_json(done, {"row": [score(ev, t) for t in tasks], "eval": ev})
        else:
            net.load_state_dict(torch.load(sub / "state.pt", weights_only=True))
        matrix.append(json.loads(done.read_text())["row"])
        print(f"after {task}: " + " ".join(f"{x:.2f}" for x in matrix[-1]), file=sys.stderr)
    m = np.array(matrix)
    last = json.loads((out / f"{len(tasks):02d}-{tasks[-1]}" / "done.json").read_text())["eval"]
    results.update(matrix=matrix, final=float(m[-1].mean()), forgetting=dict(zip(tasks, forgetting(m).tolist())),
                   mean_forgetting=float(forgetting(m).mean()), mean_return=last["aggregate"]["mean_return"],
                   trainable_params=trainable, trainable_fraction=trainable / total)
    if eval_pretrain:
        ev = pretrain.evaluate(net.to(device), pre_tasks, pre_data, cfg.eval_episodes, cfg.seed + 20_000, device,
                               bf16, act_kwargs=act_kwargs, label="pre-training tasks, after")
        results["pretrain_after"] = ev["aggregate"]
        pretrain._write_json(out / "pretrain_after.json", ev)
    results["wall_s"] = round(time.time() - t0, 1)
    pretrain._write_json(out / "results.json", results)
    return results


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--method", required=True, help=f"one of {', '.join(METHODS)}, or 'all'")
    p.add_argument("--suite", help="a task sequence: cw10 or dmc6 (their fixed orders), or joined with '+'")
    p.add_argument("--tasks", help="comma-separated tasks in the order to learn them")
    finetune.add_stage_flags(p, PRESETS, "continual")  # runs go to OUT/<suite>/<method>/
    p.add_argument("--eval-pretrain", action="store_true", help="also score the pre-training tasks before/after")
    pretrain.add_config_flags(p, ContinualConfig, types={"lr": float, "pool_size": int, "identity_steps": int},
                              choices={"query_layer": QUERY_LAYERS, "modulator": ("lora", "ia3")})
    args = p.parse_args(argv)
    methods = METHODS if args.method == "all" else [args.method]
    if any(m not in METHODS for m in methods):
        raise collect.UserError(f"unknown method {args.method!r}; valid methods: {', '.join(METHODS)}, all")
    if not args.suite and not args.tasks:
        args.suite = "dmc6"
    tasks = collect.resolve_tasks(args.suite, args.tasks)
    cfg = ContinualConfig(**pretrain.config_values(args, ContinualConfig, PRESETS[args.preset]))
    pretrained, data, out = finetune.stage_paths(args, "continual")
    name = args.suite or "tasks"
    for m in methods:
        folder = m + ("+identity" if m == "l2m" and cfg.identity_keys else "")
        res = run(m, tasks, cfg, pretrained, data, out / name / folder, args.eval_pretrain)
        print(f"{m} on {name}: final {res['final']:.3f}, forgetting {res['mean_forgetting']:.3f}"
              + (f", pre-training {res['pretrain_before']} -> {res['pretrain_after']}" if args.eval_pretrain else ""))


if __name__ == "__main__":
    collect.run_main(main)
