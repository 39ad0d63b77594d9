"""The small base: `pretrain.py --preset small` (4 x 128, the size of results/sweep that learned
most per CPU-hour, 300K updates of 128) on both cores, its compact resume checkpoint committed
every few hours so that it continues on another machine.

    python results/base/run.py [--commit-every-h 2.5] [--eval-episodes 5]

Runs `torchrun --standalone --nproc_per_node 2 pretrain.py --preset small --out results/base
--resume`. Every --commit-every-h hours, and when the run ends or is stopped, ckpt.pt becomes
resume.pt (pretrain.compact_checkpoint: bf16, a few MB) and resume.pt, config.json and
metrics.jsonl are committed. On a fresh clone the same command continues from the committed
resume.pt. When the run is done, its weights ship as results/small/model.pt
(pretrain.export_weights) and resume.pt leaves the tree.
"""
import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path[:0] = [str(ROOT), str(HERE.parent)]
import plumbing  # noqa: E402
import pretrain  # noqa: E402
import runqueue  # noqa: E402  (results/runqueue.py)


def commit(message: str) -> None:
    pretrain.compact_checkpoint(HERE / "ckpt.pt", HERE / "resume.pt")
    runqueue.commit(message, [HERE / f for f in ("resume.pt", "config.json", "metrics.jsonl")],
                    force=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--commit-every-h", type=float, default=2.5)
    p.add_argument("--code", default=str(ROOT), help="the checkout whose pretrain.py runs")
    p.add_argument("--data", default=str(ROOT / "data/small"))
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes a task at each "
                   "evaluation (an operational setting: a resumed run may change it)")
    args = p.parse_args()
    cmd = ["torchrun", "--standalone", "--nproc_per_node", "2", str(Path(args.code) /
           "pretrain.py"), "--preset", "small", "--eval-episodes", str(args.eval_episodes),
           "--data", args.data, "--out", str(HERE), "--resume"]
    print(" ".join(cmd), flush=True)
    with open("/tmp/base-run.log", "a") as log:
        proc = subprocess.Popen(cmd, cwd=args.code, stdout=log, stderr=subprocess.STDOUT)
        last = time.time()
        while proc.poll() is None:
            time.sleep(30)
            if time.time() - last > args.commit_every_h * 3600 and (HERE / "ckpt.pt").exists():
                step = plumbing.read_checkpoint(HERE / "ckpt.pt")["step"]
                commit(f"results/base: resume checkpoint at step {step} (bf16, running)")
                last = time.time()
    step = plumbing.read_checkpoint(HERE / "ckpt.pt")["step"]
    commit(f"results/base: resume checkpoint at step {step} (rc {proc.returncode})")


if __name__ == "__main__":
    main()
