"""Real-loop speed of pretrain.train from the checkout at argv[1] (this session vs. an older commit):
    git worktree add /tmp/old 3498a54
    python results/loop_before_after.py /tmp/old small-new 128 60 1 0.0   # repo shape batch steps threads dropout
    python results/loop_before_after.py . small-new 128 60 1 0.0
prints one JSON line: updates/s and tokens/s of the last logging window."""
import json, sys, tempfile, time
from pathlib import Path
repo, size, batch, steps, threads = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
sys.path.insert(0, repo)
import numpy as np, torch
import collect, pretrain, model as M
torch.manual_seed(0)
with tempfile.TemporaryDirectory() as tmp:
    rng, ds = np.random.default_rng(0), {}
    for task in ("push-v3", "walker-walk"):
        spec = collect.task_spec(task); n = 20_000
        ends = np.arange(spec.max_steps, n + 1, spec.max_steps)
        arrays = {"observations": rng.normal(size=(ends[-1], spec.obs_dim)).astype(np.float32),
                  "actions": rng.uniform(-1, 1, (ends[-1], spec.act_dim)).astype(np.float32),
                  "rewards": rng.uniform(0, 1, ends[-1]).astype(np.float32), "episode_ends": ends}
        ds[task] = collect.load_dataset(collect.write_dataset(Path(tmp), task, arrays, {"collector": "random"}))
    shape = {"tiny": dict(n_layer=2, n_head=2, n_embd=64), "small-old": dict(n_layer=4, n_head=4, n_embd=256),
             "small-new": dict(n_layer=2, n_head=4, n_embd=128)}[size]
    M.SIZES["bench"] = shape
    loop = dict(steps=steps, batch_size=batch, lr=1e-4, warmup_steps=10, eval_episodes=0,
                log_every=steps // 3, ckpt_every=10**9, threads=threads)
    drop = float(sys.argv[6]) if len(sys.argv) > 6 else 0.2
    net = M.MDDT(M.config_for("bench", dropout=drop))
    if hasattr(pretrain, "PretrainConfig"):  # the loop of every stage: train(model, method, datasets, cfg, out)
        pretrain.train(net, None, ds, pretrain.TrainConfig(**loop), tmp + "/run")
    else:  # checkouts before the split of run and loop settings
        pretrain.train(net, ds, pretrain.TrainConfig(**loop, model_size="bench", out=tmp + "/run", suite=None))
    last = [json.loads(l) for l in open(tmp + "/run/metrics.jsonl")][-1]
    print(json.dumps({"repo": repo, "size": size, "shape": shape, "batch": batch, "threads": threads, "dropout": drop,
                      "steps_per_s": last["steps_per_s"], "tokens_per_s": last["tokens_per_s"]}))
