"""The studies of results/small: every fine-tuning and continual method, and the ablations, at the
`small` preset from the shipped base (results/small/model.pt), as a queue of runs
(results/runqueue.py: two at a time, one CPU thread each, each run's small outputs committed as it
finishes; a rerun skips what is committed, a killed run resumes).

    python results/small/study.py                      # every part, in the order below
    python results/small/study.py --part headline      # only the 3-seed headline set
    python results/small/study.py --list               # the runs and whether each is done
    python results/small/study.py --start-within-h 1.7 # a session: no run starts after 1.7 h

Parts, in order:
  headline   3 seeds: continual l2m, l2m-oracle, l2p-pv2, ewc, ft on CW10 and DMC6; single-task
             ft, lora, adapters, ia3, prompt-tuning on the 16 tasks
  others     seed 0: the other methods of both stages, the two multi-task baselines, and L2M with
             the paper's 100 identity keys; ft, ewc and that L2M also score the pre-training tasks
             before and after (retention)
  ablations  seed 0, one default changed each: L2M's query token, layer and history, its pool
             size and modulator on CW10; its optimizer (the paper's one across the sequence) and
             learning rate (the paper's constant one), the first block's query, the query
             without the timestep and a state scale per key (--state-stats widen) on CW10 and
             DMC6 too; LoRA's rank on the 16 tasks
Runs go to results/small/runs/{finetune,continual}[-s<seed>]/ and results/small/runs/ablations/.
`python analyze.py --runs results/small/runs --out results/small` remakes the tables and figures.
"""
import argparse
import sys
from itertools import zip_longest
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path[:0] = [str(HERE.parent), str(ROOT)]
import collect  # noqa: E402
import plumbing  # noqa: E402
import runqueue  # noqa: E402  (results/runqueue.py)

RUNS = HERE / "runs"
SUITES = {s: collect.resolve_tasks(s, None) for s in ("cw10", "dmc6")}
SEEDS = (0, 1, 2)
HEADLINE = dict(continual=["l2m", "l2m-oracle", "l2p-pv2", "ewc", "ft"],
                finetune=["ft", "lora", "adapters", "ia3", "prompt-tuning"])
OTHERS = dict(continual=["l2p-pt", "l2p-pret", "l2", "ft-head", "ft-last+head"],
              finetune=["ft-last+head", "prefix-tuning", "p-tuning-v2", "ft-head"])
# name -> continual.py flags for L2M on CW10 (section 3.4, appendices 'Query Representation
# Ablations' and 'Alternative Modulators', the pool size)
L2M_ABLATIONS = {
    "query-token-action": ["--query-token", "action"],
    "query-token-reward": ["--query-token", "reward"],
    "query-token-rtg": ["--query-token", "rtg"],
    "query-token-state+action": ["--query-token", "state+action"],
    "query-token-state+rtg": ["--query-token", "state+rtg"],
    "query-layer-first": ["--query-layer", "first"],
    "query-layer-middle": ["--query-layer", "middle"],
    "query-layer-last": ["--query-layer", "last"], "query-history-1": ["--query-history", "1"],
    "modulator-ia3": ["--modulator", "ia3"],
    "pool-size-10": ["--pool-size", "10"], "pool-size-60": ["--pool-size", "60"],
    # the paper's optimizer (one across the sequence; the small preset resets it at each task)
    "one-optimizer": ["--no-reset-optimizer"],
    # a probe: the query without the timestep embedding, which episode starts of all tasks share
    "no-query-timestep": ["--no-query-timestep"],
    # the paper's constant learning rate (the small preset decays it over each task)
    "lr-constant": ["--lr-schedule", "constant"],
    # each key standardises its modulator's states by its task's widened scale (not the paper's)
    "state-stats-widen": ["--state-stats", "widen"],
}
ON_DMC6_TOO = ("one-optimizer", "query-layer-first", "no-query-timestep", "lr-constant",
               "state-stats-widen")
LORA_RANKS = (1, 2, 4, 16, 32)   # appendix 'What rank is required in LoRA?' (8 is the default's)


def seeded(stage: str, seed: int) -> Path:
    return RUNS / (stage if seed == 0 else f"{stage}-s{seed}")


def finetune_jobs(method: str, seed: int, base: str, root: Path = None, flags=(), label=None):
    """One job a task (the multi-task baselines: one on all 16)."""
    root = root or seeded("finetune", seed)
    groups = ([SUITES["cw10"] + SUITES["dmc6"]] if method.startswith("ft-mt-")
              else [[t] for s in SUITES.values() for t in s])
    for tasks in groups:
        folder = root / method / ("cw10+dmc6" if len(tasks) > 1 else tasks[0])
        where = ["--suite", "cw10+dmc6"] if len(tasks) > 1 else ["--tasks", tasks[0]]
        yield runqueue.Job(
            f"{label or 'finetune'} {method} {folder.name} s{seed}",
            ["finetune.py", "--method", method, *where, "--seed", seed, "--out", root,
             "--pretrained", base, *flags],
            done=[folder / "results.json"], outputs=[folder])


def continual_job(method: str, suite: str, seed: int, base: str, root: Path = None, flags=(),
                  label=None):
    """method 'l2m+identity': L2M with the paper's 100 identity keys (section 3.3)."""
    root = root or seeded("continual", seed)
    folder, before = root / suite / method, root / suite / "pretrain_before.json"
    if method == "l2m+identity":
        method, flags = "l2m", [*flags, "--identity-keys", "100", "--eval-pretrain"]
    elif method in ("ft", "ewc") and seed == 0 and root == seeded("continual", 0):
        flags = [*flags, "--eval-pretrain"]    # retention (seed 0: ~an hour of evaluation)
    return runqueue.Job(
        f"{label or 'continual'} {folder.name} {suite} s{seed}",
        ["continual.py", "--method", method, "--suite", suite, "--seed", seed, "--out", root,
         "--pretrained", base, *flags],
        done=[folder / "results.json"], outputs=[folder, before])


def jobs(parts: list, base: str) -> list:
    """The queue: within a part, the long continual runs interleaved with the short single-task
    ones, so that two workers stay busy; seed 0 of everything first."""
    out = []
    for part in parts:
        if part == "headline":
            for seed in SEEDS:
                cont = [continual_job(m, suite, seed, base) for suite in SUITES
                        for m in HEADLINE["continual"]]
                fine = [j for m in HEADLINE["finetune"] for j in finetune_jobs(m, seed, base)]
                out += interleave(cont, fine)
        elif part == "others":
            cont = [continual_job(m, suite, 0, base) for suite in SUITES
                    for m in ["l2m+identity", *OTHERS["continual"]]]
            fine = [j for m in OTHERS["finetune"] + ["ft-mt-pretrained", "ft-mt-scratch"]
                    for j in finetune_jobs(m, 0, base)]
            out += interleave(cont, fine)
        elif part == "ablations":
            root = RUNS / "ablations"
            cont = [continual_job("l2m", suite, 0, base, root / name, flags, f"ablation {name}")
                    for name, flags in L2M_ABLATIONS.items()
                    for suite in ("cw10", "dmc6")[:2 if name in ON_DMC6_TOO else 1]]
            fine = [j for r in LORA_RANKS for j in finetune_jobs(
                "lora", 0, base, root / f"lora-rank-{r}", ["--lora-rank", r], f"ablation rank {r}")]
            out += interleave(cont, fine)
    return out


def interleave(long: list, short: list) -> list:
    """One long run, then as many short ones as fill the other worker meanwhile, and so on."""
    per = max(1, len(short) // max(1, len(long)))
    chunks = [short[i:i + per] for i in range(0, len(short), per)]
    return [j for a, b in zip_longest(long, chunks) for j in ([a] if a else []) + (b or [])]


def refuse_other_bases(queue: list, base: Path) -> None:
    """A finished run of another base would count as done: name them and stop."""
    sha, stale = plumbing.sha256(base), []
    for j in queue:
        config = j.outputs[0] / "config.json"
        ran_from = plumbing.read_json(config)["pretrained"]["sha256"] if config.exists() else sha
        if ran_from not in (sha, None):   # None: ft-mt-scratch starts from no base
            stale.append(config.relative_to(ROOT))
    if stale:
        raise plumbing.UserError(
            f"{len(stale)} runs under {RUNS.relative_to(ROOT)} started from another base than "
            f"{base} (e.g. {stale[0]}): move them first, e.g. git mv {RUNS.relative_to(ROOT)} "
            "results/small-<old base>/runs")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--part", nargs="+", choices=("headline", "others", "ablations"),
                   default=["headline", "others", "ablations"], help="which parts, in order")
    p.add_argument("--pretrained", default="results/small/model.pt", help="the base")
    p.add_argument("--data", default=str(ROOT / "data/small"),
                   help="the datasets (collect.py's root)")
    p.add_argument("--parallel", type=int, default=2, help="runs at a time (one thread each)")
    p.add_argument("--code", default=str(ROOT),
                   help="the checkout whose scripts run (a copy, to edit main meanwhile)")
    p.add_argument("--start-within-h", type=float, default=None, help="start no run after this "
                   "many hours (before a session ends; a later call goes on from there)")
    p.add_argument("--list", action="store_true", help="print the runs and exit")
    args = p.parse_args()
    base = Path(args.pretrained).resolve()   # the runs start in --code: absolute paths
    queue = jobs(args.part, base)
    for j in queue:
        j.args += ["--data", Path(args.data).resolve()]
    refuse_other_bases(queue, base)
    if args.list:
        for j in queue:
            print(f"{'done' if j.finished() else 'todo'}  {j.name}")
        return
    failed = runqueue.run(queue, Path(args.code), args.parallel, start_within_h=args.start_within_h)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    plumbing.run_main(main)
