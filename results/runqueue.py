"""A study's runs as a queue: two at a time (one CPU thread each), each finished run's small
outputs committed at once, so that a study spans sessions and machines. A run whose `done` file is
in the tree is skipped; a killed one resumes (every stage resumes from its own checkpoints).

    jobs = [Job("ft cw10 s0", ["finetune.py", "--method", "ft", ...], done=[...], outputs=[...])]
    runqueue.run(jobs, code=ROOT, parallel=2)

Commits go through `flock /tmp/git.lock`, so that two queues (or a queue and the base's driver)
never commit at once.
"""
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def commit(message: str, paths: list, force: bool = False, repo: Path = ROOT) -> None:
    """git add (-f: also ignored files, e.g. a resume checkpoint) and commit just `paths`."""
    add = "git add -f" if force else "git add"
    subprocess.run(["flock", "/tmp/git.lock", "sh", "-c",
                    f'{add} "$@" && git commit -q -m "$0" -- "$@"', message, *map(str, paths)],
                   cwd=repo, check=False)


@dataclass
class Job:
    name: str
    args: list                      # a stage's script and its flags, run with this Python
    done: list                      # files whose presence means the run is finished
    outputs: list                   # folders / files to commit when it finishes

    def finished(self) -> bool:
        return all(Path(f).exists() for f in self.done)


def run(jobs: list, code: Path = ROOT, parallel: int = 2, logs: Path = Path("/tmp/queue"),
        repo: Path = ROOT, start_within_h: float = None) -> int:
    """Run the unfinished jobs (in `code`), `parallel` at a time, in order, committing each
    finished one's outputs to `repo`; start none after `start_within_h` hours (a session's end:
    the runs in flight finish, the rest wait for the next call); -> how many failed."""
    todo = [j for j in jobs if not j.finished()]
    print(f"{len(jobs) - len(todo)} of {len(jobs)} runs done; {len(todo)} to run, "
          f"{parallel} at a time (logs: {logs}/)", flush=True)
    logs.mkdir(parents=True, exist_ok=True)
    lock, state = threading.Lock(), {"ended": 0, "failed": 0, "busy_s": 0.0}
    start = time.time()

    def one(job: Job):
        t0 = time.time()
        if start_within_h is not None and t0 - start > start_within_h * 3600:
            return   # not counted as ended: what is left for the next call
        log = logs / (job.name.replace(" ", "_").replace("/", "-") + ".log")
        with open(log, "w") as f:
            rc = subprocess.call([sys.executable, *map(str, job.args)], cwd=code, stdout=f,
                                 stderr=subprocess.STDOUT,
                                 env={**os.environ, "OMP_NUM_THREADS": "1"})
        wall = time.time() - t0
        ok = rc == 0 and job.finished()
        if ok:
            shown = " ".join(map(str, job.args)).replace(f"{code}/", "").replace(f"{repo}/", "")
            commit(f"{job.name}: python {shown} (rc 0, {wall / 60:.0f} min wall, "
                   f"{parallel} runs at a time)", [p for p in job.outputs if Path(p).exists()],
                   repo=repo)
        with lock:
            state["ended"] += 1
            state["failed"] += not ok
            state["busy_s"] += wall
            n, left = state["ended"], len(todo) - state["ended"]
            eta = state["busy_s"] / n * left / parallel
            print(f"[{n}/{len(todo)}] {job.name}: {'done' if ok else f'FAILED rc {rc}, see {log}'}"
                  f" in {wall / 60:.1f} min; {(time.time() - start) / 3600:.1f} h so far, "
                  f"ETA {eta / 3600:.1f} h", flush=True)

    with ThreadPoolExecutor(parallel) as pool:
        list(pool.map(one, todo))
    if len(todo) > state["ended"]:
        print(f"{len(todo) - state['ended']} runs not started (--start-within-h): run it again",
              flush=True)
    return state["failed"]
