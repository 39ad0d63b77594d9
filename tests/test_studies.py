"""results/runqueue.py and results/small/study.py: a study's runs as a queue that skips what is
done, commits each run as it ends, and refuses runs of another base."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "results"), str(ROOT / "results/small")]
import runqueue  # noqa: E402
import study  # noqa: E402

import plumbing  # noqa: E402


def git(repo, *args):
    return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True,
                          check=True).stdout


def test_the_queue_skips_done_runs_and_commits_each_finished_one(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    git(repo, "init", "-q")
    git(repo, "config", "user.email", "t@t")
    git(repo, "config", "user.name", "t")
    write = "import sys; open(sys.argv[1], 'w').write('x')"
    done = repo / "done.txt"
    done.write_text("before")
    jobs = [runqueue.Job("skipped", ["-c", "raise SystemExit(3)"], [done], [done]),
            runqueue.Job("a", ["-c", write, repo / "a.txt"], [repo / "a.txt"], [repo / "a.txt"]),
            runqueue.Job("fails", ["-c", "raise SystemExit(3)"], [repo / "b.txt"],
                         [repo / "b.txt"]),
            runqueue.Job("c", ["-c", write, repo / "c.txt"], [repo / "c.txt"], [repo / "c.txt"])]
    failed = runqueue.run(jobs, code=repo, parallel=2, logs=tmp_path / "logs", repo=repo)
    assert failed == 1 and (repo / "a.txt").exists() and (repo / "c.txt").exists()
    assert done.read_text() == "before"                       # the done run did not run again
    subjects = git(repo, "log", "--format=%s").split("\n")[:-1]
    assert sorted(m.split(":")[0] for m in subjects) == ["a", "c"]   # a commit a finished run
    assert git(repo, "ls-files").split() == ["a.txt", "c.txt"]       # holding just its outputs
    assert (tmp_path / "logs" / "fails.log").exists()
    # past its start window a queue starts nothing; a later call runs what is left
    late = runqueue.Job("d", ["-c", write, repo / "d.txt"], [repo / "d.txt"], [repo / "d.txt"])
    assert runqueue.run([late], code=repo, logs=tmp_path / "logs", repo=repo,
                        start_within_h=-1) == 0 and not late.finished()
    assert runqueue.run([late], code=repo, logs=tmp_path / "logs", repo=repo) == 0
    assert late.finished()


def test_the_study_holds_the_issue_set_and_refuses_another_base(tmp_path, monkeypatch):
    base = tmp_path / "base.pt"
    base.write_bytes(b"weights")
    monkeypatch.setattr(study, "RUNS", tmp_path / "runs")
    jobs = study.jobs(["headline"], base)
    names = [j.name for j in jobs]
    # 3 seeds x (5 continual methods x 2 suites + 5 single-task methods x 16 tasks)
    assert len(jobs) == len(set(names)) == 3 * (5 * 2 + 5 * 16)
    assert len({str(j.done[0]) for j in jobs}) == len(jobs)
    assert "continual l2m dmc6 s2" in names and "finetune prompt-tuning walker-walk s1" in names
    # seed 0 of the whole set comes first; a long continual run leads each stretch
    assert all(n.endswith("s0") for n in names[:90]) and names[0].startswith("continual")
    ft = next(j for j in jobs if j.name == "continual ft cw10 s0")
    assert "--eval-pretrain" in ft.args   # retention at seed 0
    others = study.jobs(["others", "ablations"], base)
    assert {"continual l2m+identity cw10 s0", "finetune ft-mt-scratch cw10+dmc6 s0",
            "ablation one-optimizer l2m dmc6 s0"} <= {j.name for j in others}
    ident = next(j for j in others if j.name == "continual l2m+identity cw10 s0")
    assert ident.args[ident.args.index("--method") + 1] == "l2m"
    assert ident.done[0] == tmp_path / "runs/continual/cw10/l2m+identity/results.json"
    study.refuse_other_bases(jobs, base)      # nothing ran yet: fine
    folder = jobs[0].outputs[0]
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"pretrained": {"sha256": "0" * 64}}))
    monkeypatch.setattr(study, "ROOT", tmp_path)
    with pytest.raises(plumbing.UserError, match="1 runs under runs started from another base"):
        study.refuse_other_bases(jobs, base)
    (folder / "config.json").write_text(json.dumps({"pretrained": {"sha256": plumbing.sha256(
        base)}}))
    study.refuse_other_bases(jobs, base)


def test_the_finished_base_ships_in_one_commit(tmp_path, monkeypatch):
    """results/base/run.py's ship: the base before and its studies move aside, the new weights
    and curves take results/small, both sha256s go in the README, resume.pt leaves the tree."""
    import importlib.util
    import torch
    spec = importlib.util.spec_from_file_location("base_run", ROOT / "results/base/run.py")
    run = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run)
    repo, old_sha = tmp_path / "repo", "ab" * 32
    small, base = repo / "results/small", repo / "results/base"
    (small / "runs/pretrain").mkdir(parents=True)
    base.mkdir()
    (repo / "README.md").write_text(f"| file | sha256 |\n| `results/small/model.pt` | `{old_sha}` "
                                    "| - |\n")
    for path, text in [(small / "study.py", "queue"), (small / "model.pt", "old weights"),
                       (small / "single_task.md", "old table"), (base / "resume.pt", "resume"),
                       (small / "runs/pretrain/metrics.jsonl", '{"step": 24000}\n'),
                       (base / "config.json", '{"train": {"steps": 10}}'),
                       (base / "metrics.jsonl", '{"step": 10, "eval": {}}\n')]:
        path.write_text(text)
    git(repo, "init", "-q")
    git(repo, "config", "user.email", "t@t")
    git(repo, "config", "user.name", "t")
    git(repo, "add", ".")
    git(repo, "commit", "-q", "-m", "before")
    monkeypatch.setattr(run, "ROOT", repo)
    monkeypatch.setattr(run, "HERE", base)
    weights = {"w": torch.ones(3)}
    torch.save({"model": weights, "config": {}, "step": 9}, base / "ckpt.pt")
    with pytest.raises(plumbing.UserError, match="at update 9 of 10"):
        run.ship()
    assert git(repo, "status", "--porcelain", "--untracked-files=no") == ""   # nothing moved
    torch.save({"model": weights, "config": {}, "step": 10}, base / "ckpt.pt")
    run.ship()
    assert git(repo, "status", "--porcelain", "--untracked-files=no") == ""   # one commit
    assert sorted(git(repo, "ls-files").split()) == [
        "README.md", "results/small-24k-base/model.pt", "results/small-24k-base/runs/pretrain/"
        "metrics.jsonl", "results/small-24k-base/single_task.md", "results/small/model.pt",
        "results/small/runs/pretrain/config.json", "results/small/runs/pretrain/metrics.jsonl",
        "results/small/study.py"]
    assert plumbing.read_checkpoint(small / "model.pt")["model"]["w"].dtype == torch.bfloat16
    readme = (repo / "README.md").read_text()
    assert f"| `results/small/model.pt` | `{plumbing.sha256(small / 'model.pt')}` | - |" in readme
    assert f"| `results/small-24k-base/model.pt` | `{old_sha}` | - |" in readme
    with pytest.raises(plumbing.UserError):   # once only
        run.ship()
