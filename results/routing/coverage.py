"""How well can keys separate a suite's tasks by the paper's query, and how well do L2M's keys?

    python results/routing/coverage.py --pretrained <ckpt> --suite dmc6 [--out coverage-dmc6.md]

The L2M query (eq. 2, KeyPool.query: the embedding layer's state tokens, mean over the context)
comes from the frozen base, so it does not change while L2M trains, and the keys' training (the
pull of eq. 4 with eq. 3's penalty, KeyPool.route) can be replayed on cached queries alone. On
held-out data windows of each task, this prints
  1) how separable the tasks' queries are: nearest task mean (one ideal key a task), k-means with
     c centres a task (c ideal keys a task; 30 keys over 6 tasks = 5), 1-NN over the training
     queries (a ceiling), each also on an episode's first step (one state in the query);
  2) the keys' training replayed: the preset's keys (U(-1, 1)), a fresh AdamW a task at the
     preset's learning rate, 2000 updates of 64 queries a task in the suite's order, then the share
     of each task's held-out queries whose most similar key (acting's rule) is one it trained: the
     best a run's acting could reach if rollouts stayed on the data's states.
One thread, 5 (DMC6) to 20 (CW10) minutes; needs the suite's datasets (collect.py).
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.cluster import KMeans

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
import analyze  # noqa: E402
import collect  # noqa: E402
import continual  # noqa: E402
import finetune  # noqa: E402
import model as M  # noqa: E402
import pretrain  # noqa: E402


@torch.no_grad()
def queries(net, pool, ds, n: int, context: int, rng, first=None) -> torch.Tensor:
    """(n, d) unit-norm L2M queries of n windows of a dataset, 2000 at a time."""
    out = [pool.query(net, analyze.windows(ds, min(2000, n - i), context, rng, first))
           for i in range(0, n, 2000)]
    return F.normalize(torch.cat(out).float(), dim=-1)


def nearest(q: torch.Tensor, centres: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
    """The task owning each query's most similar centre (cosine; all unit-norm)."""
    return owner[(q @ centres.T).argmax(1)]


def separability(train: list, test: list, first: list, seed: int) -> dict:
    """method -> (per-task accuracy on test, on first-step queries)."""
    def owner(sizes):
        return torch.cat([torch.full((s,), i) for i, s in enumerate(sizes)])

    def acc(pred):
        return [float((p == i).float().mean()) for i, p in enumerate(pred)]

    rows = {}
    for c in (1, 5, 20):
        centres = [F.normalize(torch.from_numpy(KMeans(c, n_init=3, random_state=seed).fit(
            q.numpy()).cluster_centers_).float(), dim=-1) if c > 1 else F.normalize(
            q.mean(0, keepdim=True), dim=-1) for q in train]
        who = owner([len(x) for x in centres])
        allc = torch.cat(centres)
        rows[f"{c} centre{'s' if c > 1 else ''} a task" + (" (task mean)" if c == 1 else
             " (k-means)")] = tuple(acc([nearest(q, allc, who) for q in qs])
                                    for qs in (test, first))
    memory, who = torch.cat(train), owner([len(q) for q in train])
    rows["1-NN over the training queries"] = tuple(acc([nearest(q, memory, who) for q in qs])
                                                   for qs in (test, first))
    return rows


def replay_keys(cfg, train: list, test: list, size: int, lr: float, steps: int, batch: int,
                seed: int) -> tuple[list, list]:
    """The keys' training replayed (KeyPool.route_query: eq. 3's penalty, counts, key loss) ->
    (per task: the share of its test queries acting routes to its trained keys, its keys)."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    pool = M.KeyPool(cfg, size)
    trained = []
    for q in train:
        pool.train()
        opt = torch.optim.AdamW([pool.keys], lr=lr, weight_decay=0.0)  # keys do not decay
        before = pool.counts.clone()
        for _ in range(steps):
            x = q[torch.randint(len(q), (batch,), generator=gen)]
            loss = pool.route_query(x)[1]["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
        trained.append(torch.nonzero(pool.counts > before).flatten())
        pool.freeze_counts()
    pool.eval()
    with torch.no_grad():
        own = [float(torch.isin(pool.pick(pool.similarity(x)), k).float().mean())
               for x, k in zip(test, trained)]
    return own, [len(k) for k in trained]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pretrained", required=True, help="the base (ckpt.pt, resume.pt or model.pt)")
    p.add_argument("--suite", default="dmc6")
    p.add_argument("--data", default=str(ROOT / "data/small"))
    p.add_argument("--train-windows", type=int, default=20_000, help="a task")
    p.add_argument("--test-windows", type=int, default=2_000, help="a task, from other draws")
    p.add_argument("--pool-sizes", default="30,60,120", help="the replay's pool sizes")
    p.add_argument("--seeds", type=int, default=3, help="the replay's seeds")
    p.add_argument("--query-token", default="state", help="the tokens the query averages "
                   "(continual.py --query-token; the paper's: state)")
    p.add_argument("--out", default=None, help="also write the tables to this .md")
    args = p.parse_args()
    torch.set_num_threads(1)
    tasks = collect.resolve_tasks(args.suite)
    data = analyze.task_datasets(Path(args.data), tasks)
    missing = [t for t in tasks if t not in data]
    if missing:
        sys.exit(f"no data for {', '.join(missing)} under {args.data}: run collect.py first")
    net = pretrain.load_pretrained(args.pretrained).eval()
    pool = M.KeyPool(net.cfg, 1, token=args.query_token)
    K, rng = net.cfg.context, np.random.default_rng(0)
    train = [queries(net, pool, data[t], args.train_windows, K, rng) for t in tasks]
    test = [queries(net, pool, data[t], args.test_windows, K, rng) for t in tasks]
    first = [queries(net, pool, data[t], 500, 1, rng, first=1) for t in tasks]

    def fmt(xs):
        return f"{np.mean(xs):.3f} (min {min(xs):.2f}) | " + " ".join(f"{x:.2f}" for x in xs)

    lines = [f"`{' '.join(sys.argv)}`", "", f"Tasks: {', '.join(tasks)}.", "",
             "## 1) Separability of held-out data queries by the task of the nearest centre", "",
             "| centres | data windows: mean (min) / per task | episode's first step / per task |",
             "|---|---|---|"]
    for name, (acc, acc1) in separability(train, test, first, 0).items():
        lines.append(f"| {name} | {fmt(acc)} | {fmt(acc1)} |")
    lr = finetune.default_lr("l2m", tasks) * continual.PRESETS["small"]["lr_scale"]
    steps, batch = continual.PRESETS["small"]["steps"], continual.PRESETS["small"]["batch_size"]
    lines += ["", f"## 2) The keys' training replayed ({steps} x {batch} a task, lr {lr:g}): "
              "held-out data routed to the task's own keys at the sequence's end", "",
              "| pool | seed | mean (min) / per task | keys a task |", "|---|---|---|---|"]
    for size in map(int, args.pool_sizes.split(",")):
        for seed in range(args.seeds):
            own, n = replay_keys(net.cfg, train, test, size, lr, steps, batch, seed)
            lines.append(f"| {size} | {seed} | {fmt(own)} | {' '.join(map(str, n))} |")
            print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
