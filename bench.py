"""Throughput figures, each reported as a ratio measured in this one run (DESIGN section 11).

    python bench.py            # a readable report
    python bench.py --json     # the same figures as one JSON object
    python bench.py --only data,sac

Sections: `env` (our environment code and scripted collection vs raw simulator stepping), `data`
(sampling context windows from a 10M-transition memory-mapped dataset), `sac` (SAC updates/s at the
paper's network widths).
"""
import argparse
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
    """Environment steps/s: the bare simulator, our unified-state wrapper, and scripted collection."""
    from dm_control import suite
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    raw = ALL_V3_ENVIRONMENTS["push-v3"]()
    raw._partially_observable, raw._freeze_rand_vec, raw._set_task_called = False, False, True
    raw.max_path_length = 200
    ours = collect.make_env("push-v3")
    dmc, ours_dmc = suite.load("walker", "walk"), collect.make_env("walker-walk")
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
    """A synthetic 10M-transition Meta-World dataset written straight to disk (never all in memory)."""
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
    (path / "meta.json").write_text(json.dumps({"task": spec.name, "collector": "bench", "return_max": 1.0}))
    return path


def bench_data(n=10_000_000, batch=1024, context=5):
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        t0 = time.perf_counter()
        path = make_big_dataset(Path(tmp), n)
        write_s = time.perf_counter() - t0
        ds = collect.load_dataset(path, verify=False)
        rng = np.random.default_rng(0)
        per_s = timed(lambda: ds.sample(batch, context, rng))
        return {"transitions": n, "batch": batch, "context": context, "write_s": write_s,
                "sample_ms": 1000 / per_s, "windows_per_s": per_s * batch}


def sac_updates_per_s(hidden: int, batch: int = 256, n: int = 200, compile: bool = False, bf16: bool = True,
              threads: int = 1, obs_dim: int = 39, act_dim: int = 4, warmup: int = 10) -> float:
    """SAC updates per second on random data (Meta-World sizes); compile and warm-up not timed."""
    cfg = collect.SACConfig(hidden=hidden, batch_size=batch, compile=compile, bf16=bf16, threads=threads)
    agent = collect.SAC(obs_dim, act_dim, cfg, seed=0)
    g = torch.Generator().manual_seed(0)
    batches = [(torch.randn(batch, obs_dim, generator=g), torch.rand(batch, act_dim, generator=g) * 2 - 1,
                torch.randn(batch, generator=g), torch.randn(batch, obs_dim, generator=g),
                (torch.rand(batch, generator=g) < 0.01).float()) for _ in range(4)]
    for i in range(warmup):
        out = agent.update(*batches[i % 4])
    out["critic_loss"].item()
    t0 = time.perf_counter()
    for i in range(n):
        out = agent.update(*batches[i % 4])
    out["critic_loss"].item()
    return n / (time.perf_counter() - t0)


def bench_sac():
    """SAC updates/s at batch 256 for the paper's Meta-World (256 wide) and DMControl (1024 wide) networks:
    a plain eager fp32 update vs compiled, and compiled with bf16 hidden layers (collect.py's default)."""
    out = {}
    for hidden in (256, 1024):
        n = 200 if hidden == 256 else 40
        for name, kw in (("eager_fp32", dict(compile=False, bf16=False)), ("compiled_fp32", dict(compile=True, bf16=False)),
                         ("compiled_bf16", dict(compile=True, bf16=True))):
            out[f"{hidden}_{name}_updates_per_s"] = sac_updates_per_s(hidden, n=n, **kw)
        out[f"{hidden}_speedup_compiled_bf16_vs_eager_fp32"] = (out[f"{hidden}_compiled_bf16_updates_per_s"]
                                                               / out[f"{hidden}_eager_fp32_updates_per_s"])
    return out


SECTIONS = {"env": bench_env, "data": bench_data, "sac": bench_sac}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated sections of {', '.join(SECTIONS)}")
    args = p.parse_args()
    names = [s.strip() for s in args.only.split(",") if s.strip()]
    bad = [s for s in names if s not in SECTIONS]
    if bad:
        raise collect.UserError(f"unknown section(s) {', '.join(bad)}; choose from {', '.join(SECTIONS)}")
    result = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                          "python": platform.python_version()}}
    for name in names:
        print(f"running {name} ...", file=sys.stderr, flush=True)
        result[name] = SECTIONS[name]()
        if not args.json:
            for k, v in result[name].items():
                print(f"{name:>5} {k:<45} {v:>14,.3f}" if isinstance(v, float) else f"{name:>5} {k:<45} {v:>14}")
    if args.json:
        print(json.dumps(result, indent=1))


if __name__ == "__main__":
    collect.run_main(main)
