"""Stage 4 of the L2M pipeline: continual fine-tuning, tasks one after another.

Paper sections 2.2 and 3.3 and appendix 'Continual Fine-Tuning'.

    python continual.py --method l2m --suite dmc6
    python continual.py --method l2m --suite cw10 --eval-pretrain --identity-keys 100
    python continual.py --method ewc --suite cw10 --ewc-lambda 1e3

Methods: `l2m` (Learning-to-Modulate: a pool of keys with LoRA modulators, selected per sample by
the similarity of a state query, eqs. 2-4), `l2m-oracle` (one modulator per task, chosen by the task
index), the L2P prompt pools `l2p-pt`, `l2p-pret`, `l2p-pv2`, and the full-model baselines `ft`,
`ft-head`, `ft-last+head`, `ewc`, `l2`. After each task every task of the sequence is evaluated;
`results.json` holds the performance matrix (row i: after task i; column j: task j), the final
average, and per-task forgetting (right after its own training minus at the end, as Wolczyk et al.
2021). `--eval-pretrain` also scores the pre-training tasks before and after; with
`--identity-keys 100` L2M adds 100 keys that mean 'no modulation', trained on the pre-training data
first (task-agnostic retention, section 3.3). Runs go to OUT/<suite or tasks>/<method>/, with a
`config.json` as finetune.py's: the same seed gives the same run bit for bit, a killed run resumes
exactly (finished tasks are kept, the current one continues from its checkpoint), and a finished
run is reused only by the same command.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn

import collect
import finetune
import model as M
import plumbing
import pretrain
from plumbing import flag

METHODS = ["l2m", "l2m-oracle", "l2p-pt", "l2p-pret", "l2p-pv2", "ewc", "l2", "ft", "ft-head",
           "ft-last+head"]
QUERY_LAYERS = ("embedding", "first", "middle", "last")


@dataclass
class ContinualConfig(finetune.AdaptConfig):
    """Continual fine-tuning's settings beside the shared ones (appendix 'Continual
    Fine-Tuning')."""
    eval_every: int = flag(50_000, "evaluate every task of the sequence every N updates (0: at the "
                                   "end of each task only)", low=0)
    pool_size: int | None = flag(None, "keys in the pool (default: 30 for L2M, 100 for L2P)", low=1)
    query_token: str = flag("state", "the tokens the query averages (eq. 2): state, action, "
                                     "reward, rtg, or several joined with '+'")
    query_layer: str = flag("embedding", "where the query is read: the embedding layer, or the "
                                         "output of the first, middle or last block")
    query_history: int = flag(5, "timesteps of the context the query averages over", low=1)
    modulator: str = flag("lora", "L2M's modulators: lora, or ia3 "
                                  "(appendix 'Alternative Modulators')")
    ewc_lambda: float = flag(1e4, "the penalty's weight for ewc and l2 "
                                  "(appendix 'EWC Hyper-Parameter Search')", low=0.0)
    fisher_batches: int = flag(10, "minibatches whose squared gradients estimate EWC's Fisher (the "
                                   "authors' 10)", low=1)
    fisher_batch_size: int = flag(256, "sequences per Fisher minibatch (the authors': the paper's "
                                       "batch, 256; the Fisher's scale, and so lambda's, depends "
                                       "on it)", low=1)
    identity_keys: int = flag(0, "L2M: extra keys meaning 'no modulation', trained on the "
                                 "pre-training data first "
                                 "(section 3.3's task-agnostic retention: 100)", low=0)
    identity_steps: int | None = flag(None, "updates training the identity keys (default: --steps)",
                                      low=1)
    reset_optimizer: bool = flag(False, "a new AdamW for every task (the authors keep one across "
                                        "the sequence, reset_optim_on_switch=False; small preset: "
                                        "on, since at its 20x rate over 2K updates a task the old "
                                        "moments go on moving the last task's modulators after "
                                        "the switch)")
    # ablations: probes beside the paper's method, off at every preset
    query_timestep: bool = flag(True, "the query's state tokens keep the timestep embedding (the "
                                      "authors'; --no-query-timestep: the states alone)",
                                ablation=True)
    fisher_penalty: bool = flag(True, "EWC's Fisher from the gradient of the loss with the "
                                      "previous task's penalty in it, as the authors' "
                                      "(--no-fisher-penalty: the action loss alone)", ablation=True)
    key_loss: str = flag("pull", "the pool's key term (eq. 4): pull, the paper's (the selected key "
                                 "toward the query), or contrast (a cross-entropy over all keys, so "
                                 "that acting picks the key training did)", ablation=True)
    query_clip: float | None = flag(None, "the query reads each standardised state dim clipped to "
                                          "[-C, C] (default: unclipped, the paper's), so a new "
                                          "task's dim far outside the base's scale does not "
                                          "decide it (a probe)", low=0.1, ablation=True)


PRESETS = {
    "tiny": dict(steps=60, batch_size=32, eval_every=0, eval_episodes=1, fisher_batches=4,
                 fisher_batch_size=32, identity_steps=20),
    # 0.5% of the paper's samples per task (2000 x 64 against 100K x 256, single-task FT's): 20x
    # its learning rates, a fresh optimizer for each task, and (as finetune.py's) the rate decayed
    # to 0 over each task: L2M learned cartpole-swingup to 1.10, at a constant rate to 0.21-0.26
    "small": dict(steps=2000, batch_size=64, eval_every=0, eval_episodes=10, fisher_batches=10,
                  identity_steps=1000, lr_scale=20.0, reset_optimizer=True, lr_schedule="cosine"),
    "paper": dict(),
}


class EWC(nn.Module):
    """EWC (Kirkpatrick et al. 2017) and L2 as a method: its aux loss is the penalty
    lambda * sum_i F_i (theta_i - theta*_i)^2 over the trainable parameters, theta* the parameters
    after the previous task. EWC's F is the diagonal Fisher of the previous task (the mean squared
    gradient on its data); L2 takes F = 1. As the authors' code (the paper is silent): only the last
    task's Fisher and anchor are kept, and lambda multiplies F without a 1/2. Buffers: checkpoints
    keep them."""

    def __init__(self, net: M.MDDT, lam: float, fisher: bool):
        super().__init__()
        self.lam, self.use_fisher = lam, fisher
        self.names = [k for k, p in net.named_parameters() if p.requires_grad]
        for i, k in enumerate(self.names):
            p = net.get_parameter(k)
            self.register_buffer(f"anchor{i}", p.detach().clone())
            self.register_buffer(f"fisher{i}", torch.zeros_like(p))
        self.register_buffer("active", torch.zeros(()))  # 0 until the first task is consolidated

    def forward(self, model, batch, task=None):
        """-> ({}, aux): no inputs for the model; aux['loss'] the penalty, while training."""
        if not self.training:
            return {}, {}
        penalty = sum((getattr(self, f"fisher{i}") * (model.get_parameter(k)
                       - getattr(self, f"anchor{i}")) ** 2).sum()
                      for i, k in enumerate(self.names))
        return {}, {"loss": self.active * self.lam * penalty}

    def consolidate(self, net: M.MDDT, dataset, batches: int, batch_size: int, device,
                    seed, with_penalty: bool = True) -> None:
        """End of a task: this task's Fisher replaces the last one, the anchor moves to the current
        parameters. The Fisher is the mean squared gradient of the training loss, as the authors'
        (with_penalty: the action loss plus this module's penalty of the previous task, zero
        after the first). `seed` fixes the Fisher's batches (and dropout), so a resumed run is
        exact."""
        if self.use_fisher:
            rng = np.random.default_rng(seed)
            torch.manual_seed(seed)
            net.train()  # as the authors: the Fisher of the training model, dropout on
            fisher = [torch.zeros_like(net.get_parameter(k)) for k in self.names]
            for _ in range(batches):
                mb = pretrain.to_tensors(dataset.sample(batch_size, net.cfg.context, rng), device)
                net.zero_grad(set_to_none=True)
                loss = net.loss(net(**mb), mb["actions"], mb["act_mask"])
                if with_penalty:   # the anchor and Fisher are still the previous task's here
                    loss = loss + self(net, mb)[1]["loss"]
                loss.backward()
                for f, k in zip(fisher, self.names):
                    f += net.get_parameter(k).grad.detach() ** 2 / batches
            net.zero_grad(set_to_none=True)
            for i, f in enumerate(fisher):
                getattr(self, f"fisher{i}").copy_(f)
        else:
            for i in range(len(self.names)):
                getattr(self, f"fisher{i}").fill_(1.0)
        for i, k in enumerate(self.names):
            getattr(self, f"anchor{i}").copy_(net.get_parameter(k).detach())
        self.active.fill_(1.0)


def task_folder(out: Path, i: int, task: str) -> Path:
    """Task i's run folder in a continual run: 01-<task>, 02-<task>, ..."""
    return Path(out) / f"{i + 1:02d}-{task}"


def sequence_evaluations(run, tasks: list[str]) -> list[dict]:
    """A continual run's evaluation after each task i (last_evaluation of run/NN-<task>/)."""
    return [pretrain.last_evaluation(task_folder(run, i, t)) for i, t in enumerate(tasks)]


def performance_matrix(evals: list[dict], tasks: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """A continual run's performance matrix from its sequence_evaluations (row i: every task scored
    after training on task i, the paper's metrics) and the same in returns."""
    return (np.array([[pretrain.task_score(t, ev["tasks"][t]) for t in tasks] for ev in evals]),
            np.array([[ev["tasks"][t]["return"] for t in tasks] for ev in evals]))


def own_keys(trained: dict | None, acting: dict | None) -> float | None:
    """A pool's routing: the share of a task's acting steps on the keys it selected while training
    (key -> share dicts, pretrain.key_shares); None without keys (L2M-oracle routes by task)."""
    if not (acting and trained):
        return None
    return sum(v for k, v in acting.items() if k in trained)


def own_keys_matrix(evals: list[dict], trained: list[dict], tasks: list[str]) -> list[list]:
    """own_keys after each task i (row) for every task j learned by then (column; None after)."""
    return [[own_keys(trained[j], ev["tasks"][t].get("keys")) if j <= i else None
             for j, t in enumerate(tasks)] for i, ev in enumerate(evals)]


def forgetting(matrix: np.ndarray) -> np.ndarray:
    """Per task j: its performance right after its own training (row j) minus at the end
    (last row)."""
    matrix = np.asarray(matrix, float)
    return np.diag(matrix) - matrix[-1]


def prepare(method: str, net: M.MDDT, cfg: ContinualConfig, tasks: list[str], identity: int = 0):
    """Freeze what the method keeps frozen and attach its module: a pool as `net.peft`, the EWC/L2
    anchor as `net.anchor`. Returns the method for train() (None for ft, ft-head, ft-last+head)."""
    if method in ("ft", "ft-head", "ft-last+head", "ewc", "l2"):
        finetune.freeze("ft" if method in ("ewc", "l2") else method, net)
        if method in ("ewc", "l2"):
            net.anchor = EWC(net, cfg.ewc_lambda, fisher=method == "ewc")
            return net.anchor
        return None
    if cfg.state_stats != "base" and not method.startswith("l2m"):
        raise plumbing.UserError(f"--state-stats {cfg.state_stats} needs a key per task to hold "
                                 "the scale: l2m or l2m-oracle")
    net.requires_grad_(False)
    layer = {"embedding": 0, "first": 1, "middle": max(1, net.cfg.n_layer // 2),
             "last": net.cfg.n_layer}
    query = dict(token=cfg.query_token, layer=layer[cfg.query_layer], history=cfg.query_history,
                 query_time=cfg.query_timestep, key_loss=cfg.key_loss, query_clip=cfg.query_clip)
    try:
        if method.startswith("l2p"):
            net.peft = M.METHODS[method](net.cfg, size=cfg.pool_size or 100, **query)
        else:
            oracle = method == "l2m-oracle"
            net.peft = M.ModulationPool(net.cfg, size=len(tasks) if oracle else cfg.pool_size or 30,
                                        kind=cfg.modulator, rank=cfg.lora_rank, oracle=oracle,
                                        n_identity=identity,
                                        task_stats=cfg.state_stats != "base", **query)
    except ValueError as e:
        raise plumbing.UserError(f"--query-token / --query-layer / --modulator / --key-loss: {e}")
    return net.peft


def set_task_stats(net, i: int, dataset, how: str) -> None:
    """--state-stats task or widen: the keys task i may take (the oracle's key i; L2M's keys no
    earlier task selected, eq. 3's penalty steers it there) standardise states by task i's scale
    (finetune.task_state_scale)."""
    pool = net.peft
    keys = (torch.tensor([i]) if pool.oracle else
            torch.nonzero((pool.frozen == 0) & ~pool.identity).flatten())
    pool.set_key_stats(keys, *finetune.task_state_scale(net, [dataset], how))


def identity_keys(method: str, cfg: ContinualConfig) -> int:
    """L2M's identity keys (section 3.3's task-agnostic retention): --identity-keys for l2m only."""
    return cfg.identity_keys if method == "l2m" else 0


def identity_keys_only(pool):
    """The pool as a method that selects among its identity keys only: training them on the
    pre-training data teaches them where its states lie (section 3.3)."""
    return lambda model, batch, task: pool(model, batch, task, among="identity")


def save_state(net, optimizer, sub: Path) -> None:
    """The state a task leaves to the next: the model with its pool or anchor (state.pt), and the
    sequence's optimizer (optimizer.pt)."""
    if optimizer is not None:
        plumbing.atomic_write(sub / "optimizer.pt",
                              lambda tmp: torch.save(optimizer.state_dict(), tmp))
    plumbing.atomic_write(sub / "state.pt", lambda tmp: torch.save(net.state_dict(), tmp))


def load_state(net, optimizer, sub: Path) -> None:
    files = ["state.pt"] + (["optimizer.pt"] if optimizer is not None else [])
    missing = [f for f in files if not (sub / f).exists()]
    if missing:
        raise plumbing.UserError(f"{sub}: done.json without {' and '.join(missing)} (a run copied "
                                 f"without its .pt files) cannot continue; remove {sub.parent} to "
                                 "rerun it")
    net.load_state_dict(torch.load(sub / "state.pt", weights_only=True))
    if optimizer is not None:
        optimizer.load_state_dict(torch.load(sub / "optimizer.pt", weights_only=True))


def resume_point(net, optimizer, out: Path, tasks: list[str]) -> int:
    """How many tasks a killed run has finished (done.json); the last one's state is loaded, so
    model, pool, anchor and optimizer continue from there."""
    done = 0
    while done < len(tasks) and (task_folder(out, done, tasks[done]) / "done.json").exists():
        done += 1
    if done:
        load_state(net, optimizer, task_folder(out, done - 1, tasks[done - 1]))
    return done


class Setup(NamedTuple):
    datasets: dict         # task -> its dataset, for every task of the sequence
    net: M.MDDT            # the base model, the method attached
    learner: object        # the method for pretrain.train (None for ft, ft-head, ft-last+head)
    lr: float              # the learning rate the run trains with
    pre_data: dict         # the pre-training tasks' datasets (--eval-pretrain, identity keys)
    device: str


def setup(method, tasks, cfg, pretrained, data, out, eval_pretrain, changed,
          preset) -> tuple[Setup, dict | None]:
    """The inputs (datasets, base model, pre-training data if needed), the run's identity (reuse a
    finished run of it, continue a killed one, refuse any other), the method attached; -> them and
    the results.json of the same finished run (else None)."""
    datasets = pretrain.load_datasets(tasks, data, preset=preset)
    net = pretrain.load_pretrained(pretrained, dropout=cfg.dropout, history_drop=cfg.history_drop)
    for t in tasks:
        finetune.check_task_fits(net, t)
    identity = identity_keys(method, cfg)
    pre_tasks = (plumbing.read_checkpoint(pretrained)["config"]["tasks"]
                 if eval_pretrain or identity else [])
    pre_data = pretrain.load_datasets(pre_tasks, data, preset=preset) if pre_tasks else {}
    lr = cfg.lr or finetune.default_lr(method, tasks) * cfg.lr_scale
    record = {"stage": "continual", "method": method, "tasks": tasks,
              "settings": dataclasses.asdict(cfg), "changed": changed or {},
              "pretrained": {"path": str(pretrained), "sha256": plumbing.sha256(pretrained)},
              "data": finetune.data_fingerprint({**datasets, **(pre_data if identity else {})})}
    device = "cuda" if torch.cuda.is_available() else "cpu"
    bf16 = cfg.bf16 and plumbing.bf16_available(torch.device(device))
    if finetune.check_run_folder(out, record):
        done = plumbing.read_json(out / "results.json")
        if not eval_pretrain or "pretrain_after" in done:
            print(f"{method}: complete in {out}, skipped", file=sys.stderr)
            return Setup(datasets, net, None, lr, pre_data, device), done
    torch.manual_seed(cfg.seed)   # the pool's keys and modulators: the same seed, the same run
    learner = prepare(method, net, cfg, tasks, identity)
    out.mkdir(parents=True, exist_ok=True)
    # "bf16": what the run trains in (the flag asks; without AMX a CPU runs fp32; it acts in
    # fp32); "lr": the learning rate it trains with (the method's default x --lr-scale, or --lr)
    plumbing.write_json(out / "config.json", {**record, "eval_pretrain": eval_pretrain,
                                              "bf16": bf16, "lr": lr,
                                              "model": dataclasses.asdict(net.cfg)})
    trainable, total = M.trainable_params(net)
    print(f"continual {method} on {len(tasks)} tasks: {trainable:,} of {total:,} parameters "
          f"train, lr {lr:g} -> {out}", file=sys.stderr)
    return Setup(datasets, net, learner, lr, pre_data, device), None


def evaluate_pretraining(s: Setup, cfg: ContinualConfig, method, label: str) -> dict:
    """The pre-training tasks scored by the model (with `method`'s modulation, if any)."""
    return pretrain.evaluate(s.net.to(s.device), list(s.pre_data), s.pre_data, cfg.eval_episodes,
                             cfg.seed + 20_000, s.device, method=method, label=label)


def pretrain_before(s: Setup, cfg: ContinualConfig, out: Path, pretrained: str) -> dict:
    """The base model on its own pre-training tasks: the same for every method, so it is scored
    once per checkpoint and setting, beside the methods' folders."""
    key = dict(pretrained_sha256=plumbing.sha256(pretrained), episodes=cfg.eval_episodes,
               seed=cfg.seed, acting_dtype="float32")
    path = out.parent / "pretrain_before.json"
    # another suite's folder beside this one may hold the same score (the same key)
    for other in [path, *sorted(out.parent.parent.glob("*/pretrain_before.json"))]:
        if other.exists() and (ev := plumbing.read_json(other)).get("key") == key:
            if other != path:
                plumbing.write_json(path, ev)
            return ev
    ev = dict(evaluate_pretraining(s, cfg, None, "pre-training tasks, before"), key=key)
    plumbing.write_json(path, ev)
    return ev


def train_identity_keys(s: Setup, cfg: ContinualConfig, sub: Path) -> None:
    """The identity keys learn where the pre-training states lie (only the key loss reaches
    them)."""
    if not (sub / "state.pt").exists():
        loop = finetune.loop_config(cfg, s.lr, cfg.identity_steps or cfg.steps, evaluate=False)
        pretrain.train(s.net, identity_keys_only(s.learner), s.pre_data, loop, sub,
                       resume=(sub / "ckpt.pt").exists())
        save_state(s.net, None, sub)
    s.net.load_state_dict(torch.load(sub / "state.pt", weights_only=True))


def end_task(learner, net, dataset, cfg: ContinualConfig, device, seed: int) -> dict:
    """What a method does when a task ends: the pools count their selections into eq. 3's penalty,
    EWC computes this task's Fisher and moves its anchor. -> {"keys_trained": key -> its share of
    this task's selections while training} for a pool, else {}."""
    keys = {}
    if hasattr(learner, "freeze_counts"):
        if getattr(learner, "keys", None) is not None:   # L2M-oracle has no keys to select
            n = (learner.counts - learner.frozen)[~learner.identity]   # this task's selections
            keys = {"keys_trained": pretrain.key_shares(n.cpu().numpy())}
        learner.freeze_counts()
    if isinstance(learner, EWC):
        learner.consolidate(net, dataset, cfg.fisher_batches, cfg.fisher_batch_size, device,
                            seed=seed, with_penalty=cfg.fisher_penalty)
    return keys


def sequence_results(method: str, s: Setup, cfg: ContinualConfig, out: Path, tasks: list[str],
                     eval_pretrain: bool) -> dict:
    """The paper's metrics of a finished sequence: the performance matrix, the final average,
    forgetting; a pool's keys per task; with eval_pretrain the pre-training tasks after."""
    evals = sequence_evaluations(out, tasks)
    m, last = performance_matrix(evals, tasks)[0], evals[-1]
    trainable, total = M.trainable_params(s.net)
    results = {"method": method, "tasks": tasks, "lr": s.lr, "matrix": m.tolist(),
               "final": float(m[-1].mean()), "forgetting": dict(zip(tasks, forgetting(m).tolist())),
               "mean_forgetting": float(forgetting(m).mean()),
               "mean_return": last["aggregate"]["mean_return"], "trainable_params": trainable,
               "trainable_fraction": trainable / total}
    # a pool's keys per task (key -> share): while training on it, and acting after the last task
    trained = [plumbing.read_json(task_folder(out, i, t) / "done.json").get("keys_trained", {})
               for i, t in enumerate(tasks)]
    keys = {t: {"trained": k, "acting": last["tasks"][t].get("keys", {})}
            for t, k in zip(tasks, trained)}
    if any(k["trained"] or k["acting"] for k in keys.values()):
        results["keys"] = keys
        results["own_keys"] = own_keys_matrix(evals, trained, tasks)   # row i: after task i
        for t, k in keys.items():
            share = own_keys(k["trained"], k["acting"])
            print(f"keys of {t}: training {pretrain.top_keys(k['trained']) or '-'}; acting "
                  f"{pretrain.top_keys(k['acting'])}"
                  + ("" if share is None else f"; {share:.2f} of its steps on its keys"),
                  file=sys.stderr)
    if eval_pretrain:   # L2M-oracle has no modulator for these tasks: the base model scores them
        ev = evaluate_pretraining(s, cfg, None if method == "l2m-oracle" else s.learner,
                                  "pre-training tasks, after")
        results["pretrain_after"] = ev["aggregate"]
        plumbing.write_json(out / "pretrain_after.json", ev)
    return results


def run(method: str, tasks: list[str], cfg: ContinualConfig, pretrained: str, data: str, out: Path,
        eval_pretrain: bool = False, changed: dict | None = None,
        preset: str | None = None) -> dict:
    """Learn `tasks` one after another with `method` in the run folder `out`; -> results.json's
    dict. A finished run of the same settings is returned as it is; a killed one resumes."""
    t0 = time.time()
    s, finished = setup(method, tasks, cfg, pretrained, data, out, eval_pretrain, changed, preset)
    if finished is not None:
        return finished
    before = pretrain_before(s, cfg, out, pretrained)["aggregate"] if eval_pretrain else None
    if identity_keys(method, cfg):   # trained first, on the pre-training data
        train_identity_keys(s, cfg, out / "00-identity-keys")
    # One AdamW for the whole sequence, as the authors' (reset_optim_on_switch=False): its moments
    # carry over each switch and keep moving the last task's parameters for a while.
    loop = finetune.loop_config(cfg, s.lr, cfg.steps)
    optimizer = None if cfg.reset_optimizer else s.net.to(s.device).configure_optimizer(
        loop.weight_decay, loop.lr, (loop.beta1, loop.beta2))
    done = resume_point(s.net, optimizer, out, tasks)
    t_seq, timed = time.time(), 0   # the ETA: tasks this process trained whole since t_seq
    # The continual loop (section 2.2)
    for i, task in enumerate(tasks):
        sub = task_folder(out, i, task)
        if i >= done:
            if cfg.state_stats != "base":
                set_task_stats(s.net, i, s.datasets[task], cfg.state_stats)
            # 1) train on task i; its final evaluation scores every task: row i of the matrix
            resumed = (sub / "ckpt.pt").exists()   # killed part-way through this task
            pretrain.train(s.net, s.learner, {task: s.datasets[task]}, loop, sub, eval_tasks=tasks,
                           eval_targets=s.datasets, resume=resumed, optimizer=optimizer)
            # 2) end the task (the pool's counts, EWC's Fisher) and keep what the next one starts
            #    from, with a marker holding the keys the task selected while training
            keys = end_task(s.learner, s.net, s.datasets[task], cfg, s.device, cfg.seed * 1000 + i)
            save_state(s.net, optimizer, sub)
            plumbing.write_json(sub / "done.json", {"task": task, **keys})
            if resumed:   # only its remainder ran here: time the sequence from its end
                t_seq = time.time()
            else:
                timed += 1
        # 3) row i of the performance matrix, and the time the rest of the sequence takes
        ev = pretrain.last_evaluation(sub)["tasks"]
        row = [pretrain.task_score(t, ev[t]) for t in tasks]
        trained_keys = plumbing.read_json(sub / "done.json").get("keys_trained")
        own = own_keys(trained_keys, ev[task].get("keys"))   # a pool's routing of task i
        left = len(tasks) - i - 1
        eta = (time.time() - t_seq) / timed * left if timed and left else None
        print(f"[{i + 1}/{len(tasks)}] after {task}: " + " ".join(f"{x:.2f}" for x in row)
              + (f"; {own:.2f} of its acting steps on its keys" if own is not None else "")
              + (f"; the sequence ends in ~{eta / 60:.0f} min" if eta is not None else ""),
              file=sys.stderr)
    results = sequence_results(method, s, cfg, out, tasks, eval_pretrain)
    results = {**results, **({"pretrain_before": before} if eval_pretrain else {}),
               "wall_s": round(time.time() - t0, 1)}
    plumbing.write_json(out / "results.json", results)
    return results


def main(argv=None):
    p = plumbing.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=plumbing.HelpFormatter)
    p.add_argument("--method", required=True, help=f"one of {', '.join(METHODS)}, or 'all'")
    p.add_argument("--suite", help="a task sequence: cw10 or dmc6 (their fixed orders), or joined "
                   "with '+' (default dmc6 when --tasks is not given)")
    p.add_argument("--tasks", help="comma-separated tasks in the order to learn them")
    finetune.add_stage_flags(p, PRESETS, "continual")  # runs go to OUT/<suite>/<method>/
    p.add_argument("--eval-pretrain", action="store_true",
                   help="also score the pre-training tasks before and after (retention)")
    plumbing.add_config_flags(p, ContinualConfig, PRESETS,
                              types={"lr": float, "pool_size": int, "identity_steps": int,
                                     "dropout": float, "history_drop": float,
                                     "query_clip": float},
                              choices={"query_layer": QUERY_LAYERS, "modulator": ("lora", "ia3"),
                                       "key_loss": ("pull", "contrast"),
                                       "lr_schedule": finetune.LR_SCHEDULES,
                                       "state_stats": finetune.STATE_STATS})
    args = p.parse_args(argv)
    methods = METHODS if args.method == "all" else [args.method]
    if any(m not in METHODS for m in methods):
        raise plumbing.UserError(f"unknown method {args.method!r}; valid methods: "
                                 f"{', '.join(METHODS)}, all")
    if not args.suite and not args.tasks:
        args.suite = "dmc6"
    tasks = collect.resolve_tasks(args.suite, args.tasks)
    cfg = plumbing.make_config(ContinualConfig, args, PRESETS[args.preset])
    if cfg.identity_keys and "l2m" not in methods:
        raise plumbing.UserError("--identity-keys are L2M's (section 3.3): "
                                 "use them with --method l2m")
    pretrained, data, root = finetune.stage_paths(args, "continual")
    changed = plumbing.changed_fields(cfg, PRESETS[args.preset])
    name = args.suite or "+".join(tasks)
    for m in methods:
        folder = m + ("+identity" if identity_keys(m, cfg) else "")
        res = run(m, tasks, cfg, pretrained, data, root / name / folder, args.eval_pretrain,
                  changed, args.preset)
        print(f"{m} on {name}: final {res['final']:.3f}, forgetting {res['mean_forgetting']:.3f}"
              + (f", pre-training {res['pretrain_before']} -> {res['pretrain_after']}"
                 if args.eval_pretrain else ""))


if __name__ == "__main__":
    plumbing.run_main(main)
