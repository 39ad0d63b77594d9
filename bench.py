"""Throughput figures, each reported as a ratio measured in this one run, and the imitation check.

    python bench.py            # a readable report
    python bench.py --json     # the same figures as one JSON object
    python bench.py --only data,sac
    python bench.py --large    # also the paper's shapes (tens of minutes on a 2-core CPU)

Sections: `env` (our environment code and scripted collection vs raw simulator stepping),
`data` (sampling context windows from a 10M-transition memory-mapped dataset), `sac` (SAC
updates/s at the paper's network widths), `train` (MDDT training tokens/s and the fraction of this
machine's matmul peak), `decode` (batched KV-cached acting vs one environment at a time without a
cache), `eval` (end-to-end evaluation as a fraction of raw simulator speed), `l2m` (an L2M training
step and L2M decoding relative to single-task LoRA). Not in the default set: `sac_adam`
(collect.py's Adam against torch's inside the compiled SAC update; it compiles 8 updates) and
`learn` (it trains), which collects scripted data for Meta-World tasks, trains a single-task MDDT
with the small preset's recipe and reports closed-loop success:

    python bench.py --only learn --tasks reach-v3,push-v3 [--set steps=3000,history_drop=0]

Training speed figures headline the dtype training uses on this CPU (bf16 only where native);
evaluation acts in fp32 everywhere.
"""
import dataclasses
import functools
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import collect
import plumbing
import sac


def timed(fn, min_time=1.0):
    """Calls per second of fn(), repeated for at least min_time seconds after one warm-up call."""
    fn()
    n, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < min_time or n < 3:
        fn()
        n += 1
    return n / elapsed


def best_of(fns: dict, rounds=3, min_time=0.5):
    """Interleaved rounds, best rate of each: robust to other work on the machine, and every
    variant sees the same conditions, so their ratios hold."""
    best = {k: 0.0 for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            best[k] = max(best[k], timed(fn, min_time))
    return best


def bench_env():
    """Environment steps/s: the bare simulator, our unified-state wrapper, and scripted
    collection."""
    # the same simulator, configured alike, without our wrapper
    raw = collect.make_env("push-v3").env
    ours = collect.make_env("push-v3")
    dmc, ours_dmc = collect.make_env("walker-walk").env, collect.make_env("walker-walk")
    a4, a6 = np.zeros(4), np.zeros(6)
    # every variant runs whole episodes from a reset: the same work per call
    rates = best_of({
        "metaworld_raw": lambda: [raw.reset()] + [raw.step(a4) for _ in range(199)],
        "metaworld_ours": lambda: [ours.reset()] + [ours.step(a4) for _ in range(199)],
        "metaworld_scripted_collect": lambda: collect.collect_scripted("push-v3", 5, 0, 0.5, 0.5),
        "dmcontrol_raw": lambda: [dmc.reset()] + [dmc.step(a6) for _ in range(1000)],
        "dmcontrol_ours": lambda: [ours_dmc.reset()] + [ours_dmc.step(a6) for _ in range(1000)],
    })
    per_call = {"metaworld_raw": 200, "metaworld_ours": 200, "metaworld_scripted_collect": 1000,
                "dmcontrol_raw": 1000, "dmcontrol_ours": 1000}
    out = {f"{k}_steps_per_s": rates[k] * per_call[k] for k in rates}
    mw, dm = out["metaworld_raw_steps_per_s"], out["dmcontrol_raw_steps_per_s"]
    out["metaworld_ours_fraction_of_raw"] = out["metaworld_ours_steps_per_s"] / mw
    out["metaworld_scripted_fraction_of_raw"] = out["metaworld_scripted_collect_steps_per_s"] / mw
    out["dmcontrol_ours_fraction_of_raw"] = out["dmcontrol_ours_steps_per_s"] / dm
    return out


def make_big_dataset(folder: Path, n=10_000_000, task="push-v3"):
    """A synthetic 10M-transition Meta-World dataset written straight to disk (never all in
    memory)."""
    spec = collect.task_spec(task)
    path = folder / spec.domain / spec.name
    path.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    shapes = {"observations": (n, spec.obs_dim), "actions": (n, spec.act_dim), "rewards": (n,)}
    for name, shape in shapes.items():
        arr = np.lib.format.open_memmap(path / f"{name}.npy", "w+", np.float32, shape)
        for i in range(0, n, 1 << 20):
            block = arr[i: i + (1 << 20)]
            block[:] = rng.uniform(-1, 1, block.shape)
        arr.flush()
    np.save(path / "episode_ends.npy", np.arange(200, n + 1, 200, dtype=np.int64))
    (path / "meta.json").write_text(json.dumps({"task": spec.name, "collector": "bench",
                                                "return_max": 1.0}))
    return path


def bench_data(n=1_000_000, batch=1024, context=5):
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        t0 = time.perf_counter()
        path = make_big_dataset(Path(tmp), n)
        write_s = time.perf_counter() - t0
        ds = collect.load_dataset(path, verify=False)
        rng = np.random.default_rng(0)
        per_s = timed(lambda: ds.sample(batch, context, rng))
        return {"transitions": n, "batch": batch, "context": context, "write_s": write_s,
                "sample_ms": 1000 / per_s, "windows_per_s": per_s * batch}


def sac_batches(batch: int, obs_dim: int = 39, act_dim: int = 4, n: int = 4) -> list:
    """n random batches of SAC's inputs (Meta-World sizes)."""
    g = torch.Generator().manual_seed(0)
    return [(torch.randn(batch, obs_dim, generator=g),
             torch.rand(batch, act_dim, generator=g) * 2 - 1, torch.randn(batch, generator=g),
             torch.randn(batch, obs_dim, generator=g),
             (torch.rand(batch, generator=g) < 0.01).float()) for _ in range(n)]


def sac_updates_per_s(hidden: int, batch: int = 256, n: int = 200, compile: bool = False,
                      bf16: bool = True, threads: int = 1, obs_dim: int = 39, act_dim: int = 4,
                      warmup: int = 10) -> float:
    """SAC updates per second on random data (Meta-World sizes); compile and warm-up not timed."""
    cfg = sac.SACConfig(hidden=hidden, batch_size=batch, compile=compile, bf16=bf16,
                        threads=threads)
    agent = sac.SAC(obs_dim, act_dim, cfg, seed=0)
    batches = sac_batches(batch, obs_dim, act_dim)
    for i in range(warmup):
        out = agent.update(*batches[i % 4])
    out["critic_loss"].item()
    t0 = time.perf_counter()
    for i in range(n):
        out = agent.update(*batches[i % 4])
    out["critic_loss"].item()
    return n / (time.perf_counter() - t0)


def bench_sac(widths=(256,)):
    """SAC updates/s at batch 256 for the paper's Meta-World network (256 wide; --large also
    DMControl's 1024): a plain eager fp32 update vs compiled, and compiled with bf16 hidden layers
    where bf16 is native (collect.py's default)."""
    out = {}
    variants = (("eager_fp32", dict(compile=False, bf16=False)),
                ("compiled_fp32", dict(compile=True, bf16=False)),
                ("compiled_bf16", dict(compile=True, bf16=True)))[:1 + len(dtypes())]
    best = variants[-1][0]
    for hidden in widths:
        n = 200 if hidden == 256 else 40
        for name, kw in variants:
            out[f"{hidden}_{name}_updates_per_s"] = sac_updates_per_s(hidden, n=n, **kw)
        rate = {name: out[f"{hidden}_{name}_updates_per_s"] for name, _ in variants}
        out[f"{hidden}_speedup_{best}_vs_eager_fp32"] = rate[best] / rate["eager_fp32"]
    return out


class FunctionalAdam:
    """sac.Adam's interface on torch.optim.adam.adam, the function torch.optim.Adam.step runs
    (foreach ops; capturable: its step counts stay tensors, which is what lets inductor trace it).
    Called directly, it stays inside the update's single graph: Adam.step itself cannot."""

    def __init__(self, params: list, lr: float):
        self.params, self.lr = params, lr
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.steps = [torch.tensor(0.0) for _ in params]

    def step(self, grads: list) -> None:
        from torch.optim.adam import adam
        adam(self.params, [g.float() for g in grads], self.m, self.v, [], self.steps, foreach=True,
             capturable=True, amsgrad=False, beta1=0.9, beta2=0.999, lr=self.lr, weight_decay=0.0,
             eps=1e-8, maximize=False)


class OptimAdam:
    """sac.Adam's interface on torch.optim.Adam itself. Its step() always breaks the compiled
    graph (a torch._dynamo.graph_break() in its no_grad wrapper), and fused=True's kernel is never
    traced (torch.compiler.disable), so the update compiles as several graphs around it."""

    def __init__(self, params: list, lr: float, **kw):
        self.params, self.opt = params, torch.optim.Adam(params, lr, **kw)

    def step(self, grads: list) -> None:
        for p, g in zip(self.params, grads):
            p.grad = g.float()
        self.opt.step()


SAC_ADAMS = {  # name -> (make an optimizer from (params, lr), or None: sac.Adam; one graph?)
    "ours": (None, True),
    "torch_foreach": (FunctionalAdam, True),
    # (capturable: dynamo cannot trace the foreach step with its step counts as Python floats)
    "torch_optim_foreach": (lambda p, lr: OptimAdam(p, lr, foreach=True, capturable=True), False),
    "torch_optim_fused": (lambda p, lr: OptimAdam(p, lr, fused=True), False),
}


def sac_adam_agent(hidden: int, adam: str, batch: int = 256) -> sac.SAC:
    """collect.py's default update (compiled, bf16 hidden layers, one thread) with this Adam."""
    make, fullgraph = SAC_ADAMS[adam]
    cfg = sac.SACConfig(hidden=hidden, batch_size=batch, compile=False, threads=1)
    agent = sac.SAC(39, 4, cfg, seed=0)
    if make is not None:
        agent.critic_opt = make(list(agent.critic.values()), cfg.lr)
        agent.actor_opt = make([*agent.actor.values(), agent.log_alpha], cfg.lr)
    agent._step = torch.compile(agent._update, fullgraph=fullgraph, dynamic=False)
    return agent


def bench_sac_adam(widths=(256, 1024), batch=256, min_time=1.0):
    """collect.py's hand-written Adam (sac.Adam, `_foreach` ops) against torch's, each inside
    the compiled SAC update at Meta-World's (256) and DMControl's paper (1024) width: SAC updates/s,
    interleaved rounds (best of 3, compiling not timed), and each torch variant's rate over ours."""
    out = {"batch": batch}
    batches = sac_batches(batch)
    for hidden in widths:
        # each agent compiles SAC._update anew: stay under dynamo's recompile limit (8 per code
        # object), past which it would silently run the update eagerly
        torch._dynamo.reset()
        agents = {name: sac_adam_agent(hidden, name, batch) for name in SAC_ADAMS}

        def run(agent):
            for b in batches:
                agent.update(*b)
        rates = best_of({name: functools.partial(run, a) for name, a in agents.items()},
                        min_time=min_time)
        for name, rate in rates.items():
            out[f"{hidden}_{name}_updates_per_s"] = rate * len(batches)
        for name in SAC_ADAMS:
            if name != "ours":
                out[f"{hidden}_{name}_vs_ours"] = rates[name] / rates["ours"]
    out["threads"] = torch.get_num_threads()   # (SAC sets its cfg.threads, 1)
    return out


# ---- the MDDT: training throughput, action decoding, evaluation (model.py, pretrain.py) ----------

def mddt_inputs(B, T=5, act_dims=(4, 6, 1, 2, 6), seed=0):
    """Random MDDT inputs: B sequences of T timesteps, tasks with these action dims in turn."""
    g = torch.Generator().manual_seed(seed)
    dims = torch.tensor(act_dims)[torch.arange(B) % len(act_dims)]
    return {"states": torch.randn(B, T, 204, generator=g),
            "actions": torch.rand(B, T, 6, generator=g) * 2 - 1,
            "rewards": torch.rand(B, T, generator=g), "rtg": torch.rand(B, T, generator=g),
            "timesteps": torch.randint(0, 200, (B, T), generator=g).sort(1).values,
            "act_mask": torch.arange(6) < dims[:, None]}


def dtypes() -> tuple:
    """The dtypes worth timing here: fp32, and bf16 only where it is native (elsewhere it is
    emulated, slower than fp32, and no stage uses it)."""
    return ("fp32", "bf16") if plumbing.bf16_available(torch.device("cpu")) else ("fp32",)


def matmul_peak(dtype, n=2048):
    """This machine's matmul FLOP/s in `dtype`: the ceiling the training figures are a fraction
    of."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return 2 * n ** 3 * timed(lambda: a @ b, min_time=2.0)


def train_flops_per_token(cfg):
    """6 N per token for the matmuls (forward + backward; N = trunk and head weights) plus
    attention's QK^T and AV (12 L T d per token with T = 45 tokens), nanoGPT's estimate."""
    import model as M
    d, L, T = cfg.n_embd, cfg.n_layer, cfg.context * M.TOKENS_PER_STEP
    n_matmul = L * 12 * d * d + d * cfg.state_dim + d * cfg.n_bins
    return 6 * n_matmul + 12 * L * T * d


def bench_train(sizes=("small",), batch=32, loop=None):
    """Training tokens/s of the MDDT at each size in fp32 and under bf16 autocast, and the matmul
    FLOP/s that means (train_flops_per_token) as a fraction of this machine's measured peak in the
    same dtype."""
    import model as M
    kinds = {"fp32": torch.float32, "bf16": torch.bfloat16}
    out, peaks = [], {d: matmul_peak(kinds[d]) for d in dtypes()}
    for size in sizes:
        cfg = M.config_for(size)
        net = M.MDDT(cfg)
        opt = net.configure_optimizer()
        B, T = batch, cfg.context
        mb = mddt_inputs(B, T, act_dims=(6,))
        for dtype in dtypes():
            def step():
                with torch.autocast("cpu", torch.bfloat16, enabled=dtype == "bf16"):
                    pred = net(**mb)
                net.loss(pred.float(), mb["actions"], mb["act_mask"]).backward()
                opt.step()
                opt.zero_grad(set_to_none=True)
            tokens_per_s = timed(step, min_time=3.0) * B * T * M.TOKENS_PER_STEP
            out.append({"size": size, "n_layer": cfg.n_layer, "n_head": cfg.n_head,
                        "n_embd": cfg.n_embd, "batch": B,
                        "dtype": dtype, "tokens_per_s": tokens_per_s,
                        "peak_fraction": tokens_per_s * train_flops_per_token(cfg) / peaks[dtype]})
    return {"train": out, "matmul_peak_flops": peaks, **bench_train_loop(**(loop or {}))}


def synthetic_datasets(root: Path, tasks=("push-v3", "walker-walk"), n=20_000) -> dict:
    """Random-valued datasets in the real format (one per domain): what the training loop reads."""
    rng, out = np.random.default_rng(0), {}
    for task in tasks:
        spec = collect.task_spec(task)
        ends = np.arange(spec.max_steps, n + 1, spec.max_steps)
        arrays = {"observations": rng.normal(size=(ends[-1], spec.obs_dim)).astype(np.float32),
                  "actions": rng.uniform(-1, 1, (ends[-1], spec.act_dim)).astype(np.float32),
                  "rewards": rng.uniform(0, 1, ends[-1]).astype(np.float32), "episode_ends": ends}
        out[task] = collect.load_dataset(collect.write_dataset(root, task, arrays,
                                                               {"collector": "random"}))
    return out


def bench_train_loop(shapes=(("tiny", 64), ("small", 128)), steps=60, threads=(1,),
                     variants=("default",)):
    """Updates/s and tokens/s of the real loop, pretrain.train itself (sampling, forward, backward,
    clip, optimizer, logging), at the `tiny` and `small` presets' shapes and dropout, on two tasks
    of two domains, in the dtype training uses here. Variants: the default (eager, fused AdamW) and
    --compile; at 1 and 2 threads. Each is timed over its last steps (compiling excluded)."""
    import pretrain
    bf16 = plumbing.bf16_available(torch.device("cpu"))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        datasets = synthetic_datasets(Path(tmp) / "data")
        for size, batch in shapes:
            preset = pretrain.PRESETS[size]
            for n_threads in threads:
                for variant in variants:
                    out = Path(tmp) / f"{size}-{variant}-{n_threads}"
                    run = pretrain.PretrainConfig(model_size=size, suite=None,
                                                  dropout=preset.get("dropout", 0.2),
                                                  history_drop=preset.get("history_drop", 0.0))
                    loop = pretrain.TrainConfig(steps=steps, batch_size=batch, lr=1e-4,
                                                warmup_steps=10, eval_episodes=0,
                                                log_every=steps // 3, ckpt_every=10**9,
                                                threads=n_threads, bf16=bf16,
                                                compile=variant == "compiled")
                    net = pretrain.build_model(run, datasets)
                    pretrain.train(net, None, datasets, loop, out)
                    last = [json.loads(l)
                            for l in (out / "metrics.jsonl").read_text().splitlines()][-1]
                    rows.append({"size": size, "batch": batch, "threads": n_threads,
                                 "variant": variant, "dtype": used_dtype(),
                                 "steps_per_s": last["steps_per_s"],
                                 "tokens_per_s": last["tokens_per_s"]})
    torch.set_num_threads(1)
    return {"loop": rows}


def used_dtype() -> str:
    """What training runs in on this CPU: bf16 where it is native (AMX/AVX512-BF16), else fp32."""
    return "bf16" if plumbing.bf16_available(torch.device("cpu")) else "fp32"


def bench_decode(size="small", n_envs=50):
    """One environment step's actions for n_envs environments: batched KV-cached `act` against one
    environment at a time recomputing the whole context for every action dim (how the authors' code
    acts), in fp32 (what evaluate() acts in) and, where bf16 is native, under bf16 autocast."""
    import model as M
    net = M.MDDT(M.config_for(size)).eval()
    B, T = n_envs, 5
    x = mddt_inputs(B, T)
    one = [{k: v[i:i + 1] for k, v in x.items()} for i in range(B)]
    # same actions
    assert torch.equal(net.act(**x), torch.cat([net.act_reference(**o) for o in one]))
    out = {"size": size, "envs": B}
    for dtype in dtypes():
        with torch.autocast("cpu", torch.bfloat16, enabled=dtype == "bf16"):
            batched = timed(lambda: net.act(**x))
            single = timed(lambda: [net.act_reference(**o) for o in one], min_time=3.0)
        out |= {f"{dtype}_batched_cached_steps_per_s": batched,
                f"{dtype}_one_at_a_time_steps_per_s": single,
                f"{dtype}_speedup": batched / single}
    # the share of the work the cache can remove: rows through the trunk per environment step
    k = x["act_mask"].sum(1).float().mean().item()
    ctx = T * M.TOKENS_PER_STEP
    # full window per dim vs 38-token prefix + k-1 actions
    out["token_rows_ratio"] = k * ctx / (ctx - 7 + k - 1)
    out["speedup"] = out["fp32_speedup"]   # the headline: evaluation acts in fp32
    return out


def bench_eval(size="small", tasks=("reach-v3", "push-v3", "window-close-v3", "drawer-open-v3",
                                    "button-press-v3"),
               episodes=10):
    """End-to-end evaluation (pretrain.evaluate: environments + KV-cached decoding) in environment
    steps/s, as a fraction of stepping the same environments with random actions (the simulator's
    limit)."""
    import model as M
    import pretrain
    net = M.MDDT(M.config_for(size))
    names = [t for t in tasks for _ in range(episodes)]
    steps = len(names) * 200

    def raw():
        vec = collect.VecEnv(names, 0)
        vec.reset()
        while not vec.done.all():
            vec.step(np.random.uniform(-1, 1, (len(names), collect.MAX_ACT_DIM)))
    sim = steps * timed(raw, min_time=0.1)
    out = {"size": size, "envs": len(names), "sim_steps_per_s": sim}
    t0 = time.perf_counter()   # evaluation acts in fp32 on every machine
    pretrain.evaluate(net, list(tasks), {t: 1000.0 for t in tasks}, episodes, 0, label="bench eval")
    out["eval_steps_per_s"] = steps / (time.perf_counter() - t0)
    out["eval_sim_fraction"] = out["eval_steps_per_s"] / sim
    return out


def bench_l2m(size="small", batch=128, n_envs=50):
    """What the modulation pool costs (continual.py): an L2M training step (query, key selection, a
    different LoRA per sample) and L2M decoding, each relative to plain single-task LoRA
    (finetune.py) on the same model, batch and inputs. The ratio is the price of task-agnostic
    routing over knowing the task."""
    import continual
    import finetune
    import model as M
    nets = {}
    for name in ("lora", "l2m"):
        torch.manual_seed(0)
        net = M.MDDT(M.config_for(size))
        if name == "lora":  # the paper's default settings of each method
            method = finetune.prepare("lora", net, finetune.FinetuneConfig())
        else:
            method = continual.prepare("l2m", net, continual.ContinualConfig(), ["a"])
            for B in method.modulators.B.values():  # as if trained: every sample's LoRA differs
                B.data.normal_(0.0, 0.02)
        nets[name] = net, method, net.configure_optimizer(0.0, 1e-4)
    mb, x = mddt_inputs(batch), mddt_inputs(n_envs, seed=1)
    task = torch.zeros(batch, dtype=torch.long)
    bf16 = plumbing.bf16_available(torch.device("cpu"))

    def train_step(name):
        net, method, opt = nets[name]
        kw, aux = method(net, mb, task)
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            pred = net(**mb, **kw)
        (net.loss(pred.float(), mb["actions"], mb["act_mask"]) + aux.get("loss", 0)).backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    @torch.no_grad()
    def decode(name):
        net, method, _ = nets[name]
        net.eval()
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            net.act(**x, **method(net, x, task[:n_envs])[0])
        net.train()

    rates = best_of({"lora_train_steps_per_s": lambda: train_step("lora"),
                     "l2m_train_steps_per_s": lambda: train_step("l2m"),
                     "lora_decode_steps_per_s": lambda: decode("lora"),
                     "l2m_decode_steps_per_s": lambda: decode("l2m")}, min_time=2.0)
    nets["l2m"][0].peft.eval()
    picked = nets["l2m"][0].peft(nets["l2m"][0], x)[1]["idx"].unique().numel()
    return {"size": size, "batch": batch, "envs": n_envs, "dtype": used_dtype(), **rates,
            "l2m_keys_used_in_decode": picked,
            "l2m_train_step_cost_vs_lora":
                rates["lora_train_steps_per_s"] / rates["l2m_train_steps_per_s"],
            "l2m_decode_cost_vs_lora":
                rates["lora_decode_steps_per_s"] / rates["l2m_decode_steps_per_s"]}




def bench_experts(tasks=None, episodes=20, seed=30_000):
    """The data's ceiling: Meta-World's scripted experts without noise, plain (`--no-hold`) and
    holding success (collect.HoldingExpert), success at the last step (the paper's metric) and at
    any step, over `episodes` episodes from a seed no collector or evaluation uses."""
    rows = []
    for task in tasks or collect.SUITES["mt50"]:
        row = {"task": task}
        for hold in (False, True):
            data, _ = collect.collect_scripted(task, episodes, seed, 0.0, 0.0, hold=hold)
            name = "hold" if hold else "plain"
            row |= {f"{name}_last": data["success_rate"], f"{name}_any": data["success_rate_any"]}
        rows.append(row)
        print(f"experts {task}: plain {row['plain_last']:.2f} / {row['plain_any']:.2f}, holding "
              f"{row['hold_last']:.2f} / {row['hold_any']:.2f}", file=sys.stderr)
    cw10 = [r for r in rows if r["task"] in collect.SUITES["cw10"]]
    summary = {}
    for name in ("plain", "hold"):
        last = np.array([r[f"{name}_last"] for r in rows])
        summary |= {f"{name}_mean_last": float(last.mean()),
                    f"{name}_tasks_at_0.9": int((last >= 0.9).sum()),
                    f"{name}_cw10_mean_last": float(np.mean([r[f"{name}_last"] for r in cw10]))
                    if cw10 else None}
    return {"episodes": episodes, "seed": seed, "tasks": rows, **summary}


# The imitation check: scripted data -> a single-task MDDT -> closed-loop success. What `small` is
# built on.
# collect.py's defaults
LEARN_DATA = dict(episodes=100, noise_start=1.0, noise_end=0.0, noise_frac=0.25, hold=1.0)
# the recipe of the small preset (standardised states, history dropout 0.5, no dropout) on the tiny
# model
LEARN_TRAIN = dict(model_size="tiny", steps=6000, batch_size=64, lr=1e-3, warmup_steps=500,
                   dropout=0.0, state_norm=True, history_drop=0.5, threads=1, eval_episodes=0,
                   log_every=500, ckpt_every=10**9)


RUN_FIELDS = {"model_size", "action_head", "dropout", "embed_ln", "history_drop", "state_norm",
              "context"}


def bench_learn(tasks=("reach-v3", "button-press-v3", "drawer-open-v3", "window-open-v3",
                       "door-open-v3", "push-v3", "hammer-v3", "peg-unplug-side-v3"),
                episodes=20, overrides=None, data_root=None):
    """For each Meta-World task: collect scripted data (LEARN_DATA), train a single-task MDDT
    (LEARN_TRAIN with `overrides`, any TrainConfig field or a LEARN_DATA key), then evaluate
    `episodes` episodes from seeds the data never used. Reports success (last step, the authors';
    any step), return, updates and the CPU seconds of the whole task, data collection included."""
    import pretrain
    overrides = dict(overrides or {})
    data_cfg = {k: overrides.pop(k, v) for k, v in LEARN_DATA.items()}
    rows = []
    for task in tasks:
        task = collect.canonical_task(task)
        if collect.domain_of(task) != "metaworld":
            raise plumbing.UserError(f"bench learn uses Meta-World's scripted experts; "
                                     f"{task} is not Meta-World")
        with tempfile.TemporaryDirectory() as tmp:
            cpu0, wall0 = time.process_time(), time.perf_counter()
            root = Path(data_root or tmp)
            if not collect.is_complete(root, task):
                arrays, info = collect.collect_scripted(
                    task, data_cfg["episodes"], 0, data_cfg["noise_start"], data_cfg["noise_end"],
                    data_cfg["noise_frac"], hold=bool(data_cfg["hold"]))
                info |= {k: arrays.pop(k) for k in ("success_rate", "success_rate_any")}
                collect.write_dataset(root, task, arrays, info)
            spec = collect.task_spec(task)
            datasets = {task: collect.load_dataset(root / spec.domain / spec.name)}
            values = {**LEARN_TRAIN, **overrides}
            run = pretrain.PretrainConfig(**{k: v for k, v in values.items() if k in RUN_FIELDS})
            loop = pretrain.TrainConfig(**{k: v for k, v in values.items() if k not in RUN_FIELDS})
            net = pretrain.build_model(run, datasets, loop.seed)
            pretrain.train(net, None, datasets, loop, Path(tmp) / "run")
            ev = pretrain.evaluate(net, [task], datasets, episodes, pretrain.EVAL_SEED_OFFSET,
                                   label=task)["tasks"][task]
            rows.append({"task": task, "success": ev["success_rate"],
                         "success_any": ev["success_rate_any"], "return": ev["return"],
                         "data_return_mean": datasets[task].meta["return_mean"],
                         "data_success": datasets[task].meta.get("success_rate"),
                         "data_success_any": datasets[task].meta.get("success_rate_any"),
                         "updates": loop.steps, "cpu_s": time.process_time() - cpu0,
                         "wall_s": time.perf_counter() - wall0})
            print(f"learn {task}: success {ev['success_rate']:.2f} "
                  f"(any step {ev['success_rate_any']:.2f}) "
                  f"return {ev['return']:.0f} in {rows[-1]['cpu_s']:.0f} CPU s", file=sys.stderr)
    return {"data": data_cfg, "train": {**LEARN_TRAIN, **overrides}, "episodes": episodes,
            "tasks": rows, "mean_success": float(np.mean([r["success"] for r in rows]))}


def parse_overrides(text: str) -> dict:
    """'steps=500,lr=3e-4,state_norm=1' -> typed values (by TrainConfig's field types; data keys:
    numbers)."""
    import pretrain
    types = {f.name: type(f.default) for cls in (pretrain.PretrainConfig, pretrain.TrainConfig)
             for f in dataclasses.fields(cls) if f.default is not None}
    out = {}
    for item in filter(None, text.split(",")):
        k, _, v = item.partition("=")
        kind = types.get(k.strip(), float if k.strip() in LEARN_DATA else None)
        if kind is None or not v:
            raise plumbing.UserError(f"--set {item!r}: expected key=value with a TrainConfig "
                                     f"field or {', '.join(LEARN_DATA)}")
        try:
            out[k.strip()] = (v.strip().lower() in ("1", "true", "yes") if kind is bool
                              else kind(v.strip()))
        except ValueError:
            kinds = {int: "an integer", float: "a number"}
            raise plumbing.UserError(f"--set {item!r}: {k.strip()} needs {kinds.get(kind, kind)}")
    if "episodes" in out:
        out["episodes"] = int(out["episodes"])
    return out


SECTIONS = {"env": bench_env, "data": bench_data, "sac": bench_sac, "sac_adam": bench_sac_adam,
            "train": bench_train, "decode": bench_decode, "eval": bench_eval, "l2m": bench_l2m,
            "experts": bench_experts, "learn": bench_learn}
# a one-off optimizer comparison (8 compiles); the experts' ceiling and learn roll out and train
NOT_DEFAULT = ("sac_adam", "experts", "learn")
# --large: the paper's shapes and every variant (tens of minutes on a 2-core CPU)
LARGE = {"data": dict(n=10_000_000), "sac": dict(widths=(256, 1024)),
         "train": dict(sizes=("small", "40M"),
                       loop=dict(threads=(1, 2), variants=("default", "compiled")))}


def main():
    p = plumbing.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=plumbing.HelpFormatter)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--only", default=",".join(k for k in SECTIONS if k not in NOT_DEFAULT),
                   help=f"comma-separated sections of {', '.join(SECTIONS)}")
    p.add_argument("--tasks", help="learn, experts: comma-separated Meta-World tasks (default: "
                   "learn's eight of its docstring; experts: all 50)")
    p.add_argument("--set", help="learn: overrides, e.g. 'steps=500,lr=3e-4,state_norm=1' "
                   "(default: none)")
    p.add_argument("--data", help="learn: reuse (or write) the scripted datasets here (default: "
                   "a temporary folder)")
    p.add_argument("--large", action="store_true", help="also the paper's shapes: a 10M-transition "
                   "dataset, 1024-wide SAC, the 40M MDDT, 2 threads and torch.compile")
    args = p.parse_args()
    names = [s.strip() for s in args.only.split(",") if s.strip()]
    learn = dict(overrides=parse_overrides(args.set or ""), data_root=args.data)
    tasks = collect.resolve_tasks(tasks=args.tasks) if args.tasks else None
    if tasks:
        learn["tasks"] = tasks
    SECTIONS["learn"] = lambda: bench_learn(**learn)
    SECTIONS["experts"] = lambda: bench_experts(tasks)
    bad = [s for s in names if s not in SECTIONS]
    if bad:
        raise plumbing.UserError(f"unknown section(s) {', '.join(bad)}; choose from "
                                 f"{', '.join(SECTIONS)}")
    result = {"machine": {"cpu": platform.processor() or platform.machine(),
                          "cores": os.cpu_count(), "python": platform.python_version()}}
    for name in names:
        print(f"running {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        result[name] = SECTIONS[name](**(LARGE.get(name, {}) if args.large else {}))
        print(f"{name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        if not args.json:
            for k, v in result[name].items():
                value = f"{v:>14,.3f}" if isinstance(v, float) else v
                print(f"{name:>8} {k:<45} {value}")
    if args.json:
        print(json.dumps(result, indent=1))


if __name__ == "__main__":
    plumbing.run_main(main)
