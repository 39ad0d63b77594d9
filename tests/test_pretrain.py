"""Pre-training: the command line end to end, exact resume after a kill, data parallel = one
process, and bad input as one clear line. Real simulators and real (tiny) datasets made by
collect.py."""
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import collect
import plumbing
import pretrain

ROOT = Path(__file__).resolve().parents[1]
# two Meta-World tasks (4 act dims), one DMControl (2)
TASKS = "reach-v3,button-press-v3,point_mass-easy"
# a few fast updates: tiny model, small batch, every step logged, no evaluation unless a test asks
FAST = ["--tasks", TASKS, "--preset", "tiny", "--batch-size", "24", "--log-every", "1",
        "--eval-episodes", "0"]


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    for task in ("reach-v3", "button-press-v3"):
        arrays, info = collect.collect_scripted(task, 4, seed=0)
        info["success_rate"] = arrays.pop("success_rate")
        collect.write_dataset(root, task, arrays, info)
    arrays, info = collect.collect_random("point_mass-easy", 2, seed=0)
    collect.write_dataset(root, "point_mass-easy", arrays, info)
    return root


# One thread per process: a tiny model gains nothing from two, a shared 2-core machine makes two
# threads spin (10x slower), and the bitwise comparisons below should not depend on how a busy
# machine splits work.
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def cli(*args, timeout=120, launcher=()):
    cmd = [sys.executable, *launcher, str(ROOT / "pretrain.py"), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=ENV)


def losses(out) -> dict:
    lines = (Path(out) / "metrics.jsonl").read_text().splitlines()
    return {r["step"]: r["loss"] for r in map(json.loads, lines) if "loss" in r}


def sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def assert_one_line_error(r, *fragments):
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: "), r.stderr
    for f in fragments:
        assert f in last, last


def test_config_layers_and_even_batches(data):
    run, loop, _ = pretrain.parse_config(["--preset", "paper"])
    paper = (run.model_size, loop.batch_size, loop.steps, loop.lr, loop.warmup_steps,
             loop.grad_clip, run.dropout)
    assert paper == ("40M", 1024, 1_000_000, 1e-4, 4000, 0.25, 0.2)
    assert (run.data, run.out) == ("data/paper", "runs/paper/pretrain")
    run, loop, _ = pretrain.parse_config([])  # the default preset of every stage: small
    assert (run.model_size, run.data, run.out) == ("4x128", "data/small", "runs/small/pretrain")
    run, loop, _ = pretrain.parse_config(["--preset", "tiny", "--steps", "7", "--no-bf16",
                                          "--tasks", "reach"])
    assert ((run.model_size, loop.steps, loop.batch_size, loop.bf16, run.suite)
            == ("tiny", 7, 64, False, None))
    # warm-up is linear from ~0, the cosine ends at min_lr
    cfg = pretrain.TrainConfig(steps=100, warmup_steps=10, lr=1e-3, min_lr=1e-6)
    assert (pretrain.lr_at(0, cfg) == pytest.approx(1e-4)
            and pretrain.lr_at(9, cfg) == pytest.approx(1e-3))
    assert (pretrain.lr_at(100, cfg) == pytest.approx(1e-6)
            and pretrain.lr_at(55, cfg) == pytest.approx(5.005e-4))

    ds = pretrain.load_datasets(TASKS.split(","), data)
    b = pretrain.sample_batch(list(ds.values()), 64, 5, np.random.default_rng(0))
    # Meta-World 4 dims (2 tasks), point_mass 2
    dims, counts = np.unique(b["act_dim"], return_counts=True)
    assert dict(zip(dims, counts)) == {2: 32, 4: 32}  # half of the batch from each domain
    t = pretrain.to_tensors(b, "cpu")
    assert t["states"].shape == (64, 5, 204) and t["act_mask"].shape == (64, 6)
    assert (t["act_mask"].sum(1) == torch.from_numpy(b["act_dim"])).all()


def test_batch_counts_half_per_domain_even_within():
    """The authors' sampler: half of every batch from each domain, tasks even within a domain."""
    from types import SimpleNamespace as NS
    fake = [NS(spec=collect.task_spec(t)) for t in ("reach", "push", "hammer", "walker-walk")]
    rng = np.random.default_rng(0)
    for batch in (64, 65, 7):
        for _ in range(20):
            c = pretrain.batch_counts(fake, batch, rng)
            assert c.sum() == batch and abs(c[:3].sum() - c[3]) <= 1  # domains: half each (+-1)
            assert c[:3].max() - c[:3].min() <= 1                      # tasks: even within
    assert list(pretrain.batch_counts(fake[:3], 9, rng)) == [3, 3, 3]  # one domain: even over tasks


def test_state_stats_weight_tasks_as_batches_do():
    """Two Meta-World tasks and one DMControl task: the domains weigh 1/2 each, as in
    batch_counts."""
    class Fake:
        def __init__(self, task, value):
            self.spec = collect.task_spec(task)
            self.observations = np.full((10, self.spec.obs_dim), value, np.float32)

        def __len__(self):
            return 10
    mean, std = pretrain.state_stats([Fake("reach", 1.0), Fake("push", 3.0),
                                      Fake("walker-walk", 5.0)])
    assert mean[0] == pytest.approx(0.25 * 1 + 0.25 * 3 + 0.5 * 5)  # dim 0: all three tasks
    assert mean[100] == 0 and std[100] == 0                         # no task has dim 100
    dmc = collect.task_spec("walker-walk").index
    only_dmc = dmc[dmc >= 39][0]                                    # a walker dim Meta-World lacks
    assert mean[only_dmc] == pytest.approx(2.5) and std[only_dmc] == pytest.approx(2.5)


def test_compiled_step_equals_eager():
    """--compile changes how the step runs, not what it computes: loss and gradients within 1e-5
    (fp32)."""
    import model as M
    torch.manual_seed(0)
    net = M.MDDT(M.config_for("tiny", dropout=0.0))
    g = torch.Generator().manual_seed(1)
    mb = {"states": torch.randn(8, 5, 204, generator=g),
          "actions": torch.rand(8, 5, 6, generator=g) * 2 - 1,
          "rewards": torch.rand(8, 5, generator=g), "rtg": torch.rand(8, 5, generator=g),
          "timesteps": torch.arange(5).repeat(8, 1),
          "act_mask": torch.arange(6) < torch.tensor([4, 6] * 4)[:, None]}

    def step(mb):
        return net.loss(net(**mb), mb["actions"], mb["act_mask"])
    results = []
    for fn in (step, torch.compile(step, dynamic=False)):
        net.zero_grad()
        loss = fn(mb)
        loss.backward()
        results.append((loss.detach(), [p.grad.clone() for p in net.parameters()]))
    (l0, g0), (l1, g1) = results
    torch.testing.assert_close(l1, l0, rtol=0, atol=1e-5)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


def test_tiny_preset_end_to_end(data, tmp_path):
    t0 = time.time()
    r = cli("--tasks", TASKS, "--preset", "tiny", "--steps", "40", "--data", data,
            "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    assert time.time() - t0 < 120
    records = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    train = [x for x in records if "loss" in x]
    assert [x["step"] for x in train] == [10, 20, 30, 40]
    assert all({"lr", "tokens_per_s", "grad_norm"} <= x.keys() for x in train)
    # starts near uniform over 64 bins, learns
    assert train[-1]["loss"] < train[0]["loss"] < np.log(64) + 0.1
    ev = pretrain.last_evaluation(tmp_path)
    assert ev["step"] == 40 and set(ev["tasks"]) == set(TASKS.split(","))
    assert ("success_rate" in ev["tasks"]["reach-v3"]
            and "normalized_score" in ev["tasks"]["point_mass-easy"])
    assert ({"metaworld_success_rate", "dmcontrol_normalized_score", "mean_return"}
            <= ev["aggregate"].keys())
    assert ev["tasks"]["point_mass-easy"]["target_return"] == pytest.approx(
        json.loads((data / "dmcontrol/point_mass-easy/meta.json").read_text())["return_max"])
    assert [x for x in records if "eval" in x][0]["step"] == 40
    ckpt = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    assert ckpt["step"] == 40 and ckpt["config"]["run"]["model_size"] == "tiny"
    assert json.loads((tmp_path / "config.json").read_text())["stage"] == "pretrain"
    assert {"data", "torch", "python"} <= ckpt["rng"].keys() and "optimizer" in ckpt
    model = pretrain.load_pretrained(tmp_path / "ckpt.pt")  # what the fine-tuning stage starts from
    assert model.cfg.n_embd == 64
    assert "final: " in r.stdout
    # the reported evaluation acted in fp32 (whatever the training ran in on this CPU), so the
    # checkpoint evaluated again scores exactly what was reported
    assert ev["acting_dtype"] == "float32"
    datasets = pretrain.load_datasets(list(ev["tasks"]), str(data))
    again = pretrain.evaluate(model, list(ev["tasks"]), datasets, 1, pretrain.EVAL_SEED_OFFSET)
    assert again["acting_dtype"] == "float32" and again["tasks"] == ev["tasks"]


def start_and_signal(args, out: Path, sig, extra=()) -> tuple[str, int]:
    """Start `pretrain.py args --out out` and send `sig` as soon as it has written a new
    checkpoint; -> its stderr and return code."""
    def ckpt_mtime():
        return (out / "ckpt.pt").stat().st_mtime_ns if (out / "ckpt.pt").exists() else None
    old = ckpt_mtime()
    cmd = [sys.executable, str(ROOT / "pretrain.py"), *map(str, args), "--out", str(out), *extra]
    p = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 90
    while time.time() < deadline and p.poll() is None and ckpt_mtime() == old:
        time.sleep(0.01)
    assert p.poll() is None, "the run finished before it could be interrupted"
    p.send_signal(sig)
    return p.communicate(timeout=60)[1], p.returncode


def test_resume_after_kill_matches_uninterrupted(data, tmp_path):
    """SIGKILL after the first checkpoint, resume, SIGTERM (which checkpoints), resume to the end:
    the same losses as one uninterrupted run, step for step (dropout on: the RNGs are restored)."""
    args = [*FAST, "--steps", "60", "--ckpt-every", "10", "--data", data]
    ref = cli(*args, "--out", tmp_path / "ref")
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "killed"
    _, rc = start_and_signal(args, out, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    killed_at = torch.load(out / "ckpt.pt", weights_only=True)["step"]
    err, rc = start_and_signal(args, out, signal.SIGTERM, ["--resume"])
    assert (rc != 0 and "Traceback" not in err
            and "stopped by SIGTERM" in err.strip().splitlines()[-1]), err
    step = torch.load(out / "ckpt.pt", weights_only=True)["step"]
    # SIGTERM checkpointed the step it stopped at
    assert step > killed_at and max(losses(out)) == step
    r = cli(*args, "--out", out, "--resume")
    assert r.returncode == 0, r.stderr
    a, b = losses(tmp_path / "ref"), losses(out)
    assert list(a) == list(b) == list(range(1, 61))
    np.testing.assert_allclose(list(b.values()), list(a.values()), rtol=0, atol=1e-6)


def test_a_compact_checkpoint_continues_the_run(data, tmp_path):
    """resume.pt (compact_checkpoint: bf16 weights and AdamW moments, for git) continues a run
    whose ckpt.pt is gone, from its step, to losses close to the uninterrupted run's."""
    args = [*FAST, "--steps", "40", "--ckpt-every", "10", "--data", data]
    assert cli(*args, "--out", tmp_path / "ref").returncode == 0
    out = tmp_path / "moved"
    start_and_signal(args, out, signal.SIGTERM)   # checkpoints the step it stops at
    step = torch.load(out / "ckpt.pt", weights_only=True)["step"]
    assert 10 <= step < 40
    pretrain.compact_checkpoint(out / "ckpt.pt", out / "resume.pt")
    assert (out / "resume.pt").stat().st_size < 0.6 * (out / "ckpt.pt").stat().st_size
    (out / "ckpt.pt").unlink()   # another machine: only the committed files
    r = cli(*args, "--out", out, "--resume")
    assert r.returncode == 0, r.stderr
    a, b = losses(tmp_path / "ref"), losses(out)
    assert list(b) == list(a) == list(range(1, 41))
    np.testing.assert_allclose([b[s] for s in range(step + 1, 41)],
                               [a[s] for s in range(step + 1, 41)], rtol=0.05)
    assert any(b[s] != a[s] for s in range(step + 1, 41))   # bf16 rounded it: not exact


def test_two_processes_match_one(data, tmp_path):
    """torchrun with 2 gloo processes x 2 accumulation steps = 1 process, the same global batch."""
    args = [*FAST, "--steps", "6", "--dropout", "0", "--history-drop", "0", "--no-bf16",
            "--data", data]
    one = cli(*args, "--out", tmp_path / "one")
    assert one.returncode == 0, one.stderr
    two = cli(*args, "--out", tmp_path / "two", "--grad-accum", "2", "--eval-episodes", "1",
              launcher=["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"])
    assert two.returncode == 0, two.stderr
    assert json.loads((tmp_path / "two/config.json").read_text())["world_size"] == 2
    a, b = losses(tmp_path / "one"), losses(tmp_path / "two")
    assert list(a) == list(b) == list(range(1, 7))
    np.testing.assert_allclose(list(b.values()), list(a.values()), rtol=0, atol=1e-5)
    assert pretrain.last_evaluation(tmp_path / "two")["step"] == 6  # rank 0 evaluated


def test_default_data_folder_collects_missing_tasks(tmp_path, monkeypatch, capsys):
    """A stage run on the default folder data/<preset> collects what it lacks (a new user's first
    command needs no other); any other folder still names the command and writes nothing."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(collect.EPISODES, "metaworld", 2)   # 400 transitions: seconds, not minutes
    with pytest.raises(plumbing.UserError, match="no dataset for 1 of 1 tasks"):
        pretrain.load_datasets(["reach-v3"], "elsewhere", "tiny")
    assert not (tmp_path / "elsewhere").exists()
    datasets = pretrain.load_datasets(["reach-v3"], "data/tiny", "tiny")
    err = capsys.readouterr().err
    assert "collecting them: python collect.py --tasks reach-v3 --preset tiny --out data/tiny" \
        in err
    assert "ETA" in err and len(datasets["reach-v3"]) == 400
    assert len(pretrain.load_datasets(["reach-v3"], "data/tiny", "tiny")["reach-v3"]) == 400
    assert "collecting" not in capsys.readouterr().err   # the second time: loaded, not collected


def test_bad_input_is_one_line_and_keeps_checkpoints(data, tmp_path):
    out = tmp_path / "run"
    assert cli(*FAST, "--steps", "3", "--data", data, "--out", out).returncode == 0
    before = sha(out / "ckpt.pt")

    r = cli(*FAST, "--steps", "3", "--data", data, "--out", out, "--resume",
            "--model-size", "small")
    assert_one_line_error(r, "from another run", "n-embd")
    # no --resume: never overwrite a run
    r = cli(*FAST, "--steps", "3", "--data", data, "--out", out)
    assert_one_line_error(r, "--resume")
    assert sha(out / "ckpt.pt") == before

    r = cli(*FAST, "--tasks", TASKS + ",cartpole-balance,hammer", "--data", data,
            "--out", tmp_path / "x")
    assert_one_line_error(r, "no dataset for 2 of 5 tasks (cartpole-balance, hammer-v3)",
                          "`python collect.py --tasks cartpole-balance,hammer-v3 --preset tiny "
                          f"--out {data}`")
    assert not (tmp_path / "x").exists()

    nan = tmp_path / "nan"
    r = cli(*FAST, "--steps", "20", "--lr", "1e30", "--ckpt-every", "1", "--data", data,
            "--out", nan)
    assert_one_line_error(r, "became", "lower --lr or check the data")
    bad_step = int(r.stderr.split(" at step ")[1].split(";")[0])
    ckpt = torch.load(nan / "ckpt.pt", weights_only=True)  # the last good checkpoint, readable
    assert (ckpt["step"] == bad_step - 1
            and all(torch.isfinite(v).all() for v in ckpt["model"].values()))


def test_bad_input_table(data, tmp_path, fails_in_one_line):
    """Every bad input: exit code 2, one line on stderr, no traceback, nothing written."""
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    ok = [*FAST, "--data", data]
    cases = [
        ([*ok, "--steps", 0], "--steps must be at least 1, got 0"),
        ([*ok, "--batch-size", -2], "--batch-size must be at least 1"),
        ([*ok, "--batch-size", 7, "--grad-accum", 2], "must be a multiple of the processes (1)"),
        ([*ok, "--ckpt-every", 0], "--ckpt-every must be at least 1"),
        ([*ok, "--log-every", 0], "--log-every must be at least 1"),
        ([*ok, "--eval-every=-5"], "--eval-every must be at least 0"),
        ([*ok, "--context", 0], "--context must be at least 1"),
        ([*ok, "--dropout=-0.1"], "--dropout must be at least 0.0"),
        ([*ok, "--model-size", "1B"], "unknown model size '1B'; choose one of tiny"),
        ([*ok, "--steps", "ten"], "argument --steps: invalid int value"),
        ([*ok, "--no-such-flag"], "unrecognized arguments: --no-such-flag"),
        ([*ok, "--tasks", "reach,nope"], "unknown task 'nope'"),
        ([*ok, "--tasks", "reach,reach"], "names reach-v3 more than once"),
        ([*ok, "--out", a_file], "is a file, not a folder"),
        ([*ok, "--out", a_file / "run"], "is a file, not a folder"),
    ]
    for i, (args, msg) in enumerate(cases):
        out = [] if "--out" in args else ["--out", tmp_path / "run"]
        fails_in_one_line("pretrain.py", [*args, *out], msg, process=i == 0)
    assert not (tmp_path / "run").exists()
