"""The base's learning per CPU-hour: three sizes at batch 128 and the smallest at batch 512, each
arm trained for the same half CPU-hour and evaluated on all 50 pre-training tasks after each
quarter of it (3 episodes a task; the cosine schedule spans the whole half hour).

    python results/sweep/run.py [--code DIR] [--jobs 2]

One thread an arm, two arms side by side. Updates per arm = 1800 s x the arm's single-thread
updates/s on the sweep's CPU, measured alone for 150 (batch 128) or 50 (batch 512) updates
(`RATE` below). An arm whose final evaluation is in results/sweep/<arm>/metrics.jsonl is skipped;
a killed one resumes from its ckpt.pt; each finished arm's config.json and metrics.jsonl are
committed. `python results/sweep/tables.py` makes the table and figure.
"""
import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE.parent))
import runqueue  # noqa: E402  (results/runqueue.py)
BUDGET_S = 1800          # one arm's training: half a CPU-hour
# single-thread updates/s (bf16 autocast on AVX512-BF16, no AMX), measured alone
RATE = {("2x128", 128): 15.16, ("2x128", 512): 3.338, ("4x128", 128): 8.211,
        ("4x256", 128): 2.774}   # 4x128 and 4x256 at 512: 1.848 and 0.626
# batch 512 at the larger sizes was not run: at 2x128 it scored below 128 on MT40 at every quarter,
# and a 4x256 arm would get 1,120 updates in its half hour
ORDER = [("2x128", 128), ("4x128", 128), ("4x256", 128), ("2x128", 512)]


def steps_of(size, batch):
    return int(BUDGET_S * RATE[size, batch]) // 8 * 8   # divisible into eighths


def finished(out: Path, steps: int) -> bool:
    path = out / "metrics.jsonl"
    return path.exists() and any(
        '"eval"' in line and json.loads(line)["step"] == steps for line in path.open())


def run_arm(arm, code: Path, data: Path):
    size, batch = arm
    name, steps = f"{size}-b{batch}", steps_of(size, batch)
    out = HERE / name
    if finished(out, steps):
        print(f"{name}: done, skipped", flush=True)
        return
    cmd = [sys.executable, str(code / "pretrain.py"), "--preset", "small", "--model-size", size,
           "--batch-size", str(batch), "--steps", str(steps), "--warmup-steps", str(steps // 20),
           "--eval-every", str(steps // 4), "--eval-episodes", "3", "--ckpt-every", str(steps // 8),
           "--data", str(data), "--out", str(out), "--resume"]
    start = time.time()
    with open(f"/tmp/sweep-{name}.log", "w") as log:
        rc = subprocess.call(cmd, cwd=code, stdout=log, stderr=subprocess.STDOUT)
    wall = time.time() - start
    print(f"{name}: rc {rc}, {wall / 60:.1f} min", flush=True)
    if rc == 0:
        files = [str(out / "config.json"), str(out / "metrics.jsonl")]
        shown = " ".join(cmd[1:]).replace(f"{code}/", "").replace(f"{ROOT}/", "")
        msg = (f"results/sweep/{name}: python {shown} "
               f"(rc 0, {wall / 60:.0f} min wall beside another arm)")
        runqueue.commit(msg, files)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--code", default=str(ROOT), help="the checkout whose pretrain.py runs")
    p.add_argument("--data", default=str(ROOT / "data/small"))
    p.add_argument("--jobs", type=int, default=2)
    args = p.parse_args()
    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(lambda a: run_arm(a, Path(args.code), Path(args.data)), ORDER))
