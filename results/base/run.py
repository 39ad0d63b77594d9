"""The small base: `pretrain.py --preset small` (4 x 128, the size of results/sweep that learned
most per CPU-hour, 300K updates of 128) on both cores, its compact resume checkpoint committed
every few hours so that it continues on another machine.

    python results/base/run.py [--commit-every-h 2.5] [--eval-episodes 5]

Runs `torchrun --standalone --nproc_per_node 2 pretrain.py --preset small --out results/base
--resume`. Every --commit-every-h hours, and when the run ends or is stopped, ckpt.pt becomes
resume.pt (pretrain.compact_checkpoint: bf16, a few MB) and resume.pt, config.json and
metrics.jsonl are committed. On a fresh clone the same command continues from the committed
resume.pt. When the run is done it ships (`--ship` does only that):
  1) the studies of the base before (all of results/small but study.py) move to
     results/small-<its updates>k-base/, where git keeps them beside their model.pt;
  2) the final weights become results/small/model.pt (pretrain.export_weights: bf16), config.json
     and metrics.jsonl move to results/small/runs/pretrain/ (where analyze.py and table.py read
     them), and the README's "Shipped weights" table gets both sha256s;
  3) resume.pt leaves the tree; one commit holds it all. Then `python results/small/study.py`.
"""
import argparse
import re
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


def git(*args) -> None:
    subprocess.run(["flock", "/tmp/git.lock", "git", *args], cwd=ROOT, check=True)


def ship() -> None:
    """The finished run -> results/small (steps 1-3 of the docstring); every check before the
    first move, so that a refusal leaves the tree as it was."""
    small, ckpt = ROOT / "results/small", plumbing.read_checkpoint(HERE / "ckpt.pt")
    if not (HERE / "config.json").exists():
        raise plumbing.UserError(f"{HERE}: no run's config.json (shipped already? git log -- "
                                 "results/small/model.pt)")
    total = plumbing.read_json(HERE / "config.json")["train"]["steps"]
    if ckpt["step"] != total:
        raise plumbing.UserError(f"{HERE / 'ckpt.pt'} is at update {ckpt['step']:,} of {total:,}: "
                                 "run `python results/base/run.py` to finish it first")
    old_step = plumbing.read_jsonl(small / "runs/pretrain/metrics.jsonl")[-1]["step"]
    old = ROOT / f"results/small-{old_step // 1000}k-base"
    if old.exists():
        raise plumbing.UserError(f"{old} exists: ship once (git log -- {old.name})")
    readme = ROOT / "README.md"
    row = re.compile(r"^\| `results/small/model\.pt` \| `([0-9a-f]{64})` \|(.*)$", re.M)
    if not row.search(readme.read_text()):
        raise plumbing.UserError(f"{readme}: 'Shipped weights' has no row for "
                                 "results/small/model.pt")
    # 1) the base before, with its studies
    old.mkdir()
    git("mv", "-k", *[str(f) for f in sorted(small.iterdir()) if f.name != "study.py"], str(old))
    # 2) the new base's weights, its config and curves, both sha256s
    sha = pretrain.export_weights(HERE / "ckpt.pt", small / "model.pt")
    (small / "runs/pretrain").mkdir(parents=True)
    git("mv", str(HERE / "config.json"), str(HERE / "metrics.jsonl"), str(small / "runs/pretrain"))
    readme.write_text(row.sub(lambda m: f"| `results/small/model.pt` | `{sha}` |{m[2]}\n"
                                        f"| `{old.relative_to(ROOT)}/model.pt` | `{m[1]}` |{m[2]}",
                              readme.read_text(), count=1))
    # 3) the resume checkpoint leaves the tree (git history keeps every version)
    git("rm", "-q", "--cached", str(HERE / "resume.pt"))
    (HERE / "resume.pt").unlink()
    git("add", str(small), str(readme))
    git("commit", "-q", "-m", f"results/small: the base at {total:,} updates ships (model.pt "
        f"{sha[:12]}); the studies of the {old_step // 1000}K base move to {old.name}/")
    print(f"shipped results/small/model.pt, sha256 {sha}; the studies of the base before are in "
          f"{old.relative_to(ROOT)}/", flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--commit-every-h", type=float, default=2.5)
    p.add_argument("--code", default=str(ROOT), help="the checkout whose pretrain.py runs")
    p.add_argument("--data", default=str(ROOT / "data/small"))
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes a task at each "
                   "evaluation (an operational setting: a resumed run may change it)")
    p.add_argument("--ship", action="store_true", help="only ship the finished run")
    args = p.parse_args()
    if args.ship:
        return ship()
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
    if proc.returncode == 0:
        return ship()
    step = plumbing.read_checkpoint(HERE / "ckpt.pt")["step"]
    commit(f"results/base: resume checkpoint at step {step} (rc {proc.returncode})")


if __name__ == "__main__":
    plumbing.run_main(main)
