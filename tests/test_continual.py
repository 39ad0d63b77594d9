"""continual.py: frozen trunks, oracle routing, EWC's Fisher and penalty, forgetting,
the results file."""
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import analyze
import collect
import continual
import finetune
import plumbing
import pretrain

ROOT = Path(__file__).resolve().parents[1]
SEQ = ["reach-v3", "window-close-v3"]  # Meta-World: 200-step evaluations keep the tests fast


@pytest.fixture(scope="session")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("cl")
    data = root / "data"
    for task, eps in (("reach-v3", 2), ("window-close-v3", 2), ("push-v3", 2),
                      ("cartpole-balance", 1)):
        d, info = (collect.collect_scripted(task, eps, 0, 0.5, 0.0) if task.endswith("-v3")
                   else collect.collect_random(task, eps, 0))
        d.pop("success_rate", None)
        collect.write_dataset(data, task, d, info)
    r = subprocess.run([sys.executable, str(ROOT / "pretrain.py"), "--preset", "tiny", "--tasks",
                        "push,cartpole-balance", "--steps", "10", "--eval-episodes", "0",
                        "--data", str(data), "--out", str(root / "pt")],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    return data, root / "pt" / "ckpt.pt"


def tiny_cfg(**kw):
    return continual.ContinualConfig(**{**dict(steps=4, batch_size=8, eval_every=0, eval_episodes=1,
                                               fisher_batches=3, fisher_batch_size=8,
                                               identity_steps=3, bf16=False, lr=1e-2,
                                               pool_size=6), **kw})


def states(folder):
    return [torch.load(folder / f"{i + 1:02d}-{t}" / "state.pt", weights_only=True)
            for i, t in enumerate(SEQ)]


@pytest.mark.parametrize("method", ["l2m", "l2m-oracle", "l2p-pt", "l2p-pret", "l2p-pv2"])
def test_frozen_trunk_is_bitwise_unchanged(base, tmp_path, method):
    data, ckpt = base
    res = continual.run(method, SEQ, tiny_cfg(), str(ckpt), str(data), tmp_path)
    before = pretrain.load_pretrained(ckpt).state_dict()
    after = states(tmp_path)[-1]
    for k, v in before.items():
        assert torch.equal(v, after[k]), f"{method} changed the frozen {k}"
    pool = {k: v for k, v in after.items()
            if k.startswith("peft.") and "keys" not in k and v.is_floating_point()}
    assert pool and res["trainable_params"] > 0
    out = json.loads((tmp_path / "results.json").read_text())
    assert np.array(out["matrix"]).shape == (2, 2) and set(out["forgetting"]) == set(SEQ)


def test_one_optimizer_across_the_sequence(base, tmp_path):
    """As the authors (reset_optim_on_switch=False), one AdamW runs through the sequence: its
    moments carry over the switch, so L2M-oracle's modulator 0 still moves while task 2 trains
    modulator 1, and its step count runs on. --reset-optimizer: a new one per task, and
    modulator 0 stays exactly as task 1 left it. analyze.py --drift measures that move."""
    data, ckpt = base
    B = "peft.modulators.B.q"  # zero at the start (B = 0)
    for reset in (False, True):
        out = tmp_path / str(reset)
        continual.run("l2m-oracle", SEQ, tiny_cfg(reset_optimizer=reset), str(ckpt), str(data),
                      out)
        s1, s2 = states(out)
        # after task 1: only modulator 0 (routing follows the task index)
        assert s1[B][0].abs().sum() > 0 and torch.all(s1[B][1] == 0)
        assert s2[B][1].abs().sum() > 0                      # task 2 trains modulator 1
        assert torch.equal(s2[B][0], s1[B][0]) == reset     # the moments move modulator 0
        assert (out / "02-" f"{SEQ[1]}" / "optimizer.pt").exists() != reset
        drift = analyze.modulator_drift(out)
        assert [d["key"] for d in drift] == [0] and drift[0]["norm"] > 0
        assert (drift[0]["drift next"] == 0) == reset and drift[0]["drift end"] >= 0
    with pytest.raises(plumbing.UserError, match="state.pt of two finished tasks"):
        analyze.modulator_drift(tmp_path)
    opt = torch.load(tmp_path / "False" / f"02-{SEQ[1]}" / "optimizer.pt", weights_only=True)
    assert {float(v["step"]) for v in opt["state"].values()} == {8.0}   # 2 tasks x 4 steps


def test_l2m_counts_freeze_after_each_task_and_keys_are_logged(base, tmp_path, capsys):
    """Eq. 3's counts freeze after each task. The keys each task selected are logged: while
    training (done.json, from the counts) and acting (every evaluation), both in results.json and
    printed; and the learning rate the run trains with (the default x --lr-scale) is recorded."""
    data, ckpt = base
    cfg = tiny_cfg(lr=None, lr_scale=20.0)
    res = continual.run("l2m", SEQ, cfg, str(ckpt), str(data), tmp_path)
    s1, s2 = states(tmp_path)
    # one selection per sample and update
    assert s1["peft.counts"].sum() == cfg.steps * cfg.batch_size
    assert torch.equal(s1["peft.frozen"], s1["peft.counts"])
    assert s2["peft.counts"].sum() == 2 * cfg.steps * cfg.batch_size
    for i, (before, after) in enumerate(((torch.zeros(6), s1["peft.counts"]),
                                         (s1["peft.counts"], s2["peft.counts"]))):
        n = after - before   # task i's selections while training
        done = json.loads((tmp_path / f"{i + 1:02d}-{SEQ[i]}" / "done.json").read_text())
        assert done["keys_trained"] == {str(k): round(float(n[k] / n.sum()), 3)
                                        for k in n.argsort(descending=True, stable=True).tolist()
                                        if n[k] / n.sum() >= 0.005}
        assert res["keys"][SEQ[i]]["trained"] == done["keys_trained"]
        acting = res["keys"][SEQ[i]]["acting"]
        assert acting and sum(acting.values()) == pytest.approx(1, abs=0.01)
        assert set(map(int, acting)) <= set(range(6))
        # the routing: the share of task i's acting steps on its training keys, after each task
        for row in range(2):
            ev = json.loads((tmp_path / f"{row + 1:02d}-{SEQ[row]}" / "metrics.jsonl").read_text()
                            .splitlines()[-1])["tasks"][SEQ[i]]
            want = sum(v for k, v in ev["keys"].items() if k in done["keys_trained"])
            assert res["own_keys"][row][i] == (pytest.approx(want) if i <= row else None)
    err = capsys.readouterr().err
    assert f"keys of {SEQ[0]}: training " in err and "; acting " in err
    # analyze --routing replays each task's acting episodes: its share on own keys is the run's
    for i, row in enumerate(analyze.routing(tmp_path, data, n_windows=32)):
        trained = json.loads((tmp_path / f"{i + 1:02d}-{SEQ[i]}" / "done.json").read_text())
        assert row["top key"] == int(next(iter(trained["keys_trained"])))
        assert row["best other key"] not in map(int, trained["keys_trained"])
        assert row["acting on own keys"] == pytest.approx(res["own_keys"][i][i], abs=0.02)
        assert -1 <= row["cos to that"] <= 1 and 0 <= row["data on own keys"] <= 1
        # the same at an episode's start (NaN if no step or window of it were kept)
        assert 0 <= row["data, first step"] <= 1 and 0 <= row["acting, steps < 5"] <= 1
        # its routed replay scores as the run's evaluation did; forcing its key is another run
        assert row["score"] == pytest.approx(res["matrix"][i][i], abs=0.02)
        assert 0 <= row["score, top key forced"] <= 1
        assert 0 <= row["forced rollouts on own keys"] <= 1
    assert "of its steps on its keys" in err and "of its acting steps on its keys" in err
    # L2M on Meta-World: 5e-5 (appendix) x 20
    assert json.loads((tmp_path / "config.json").read_text())["lr"] == pytest.approx(1e-3)
    assert res["lr"] == pytest.approx(1e-3) and "lr 0.001 ->" in err


@pytest.mark.parametrize("method, how", [("l2m", "task"), ("l2m-oracle", "widen")])
def test_state_stats_give_each_tasks_keys_its_scale(base, tmp_path, method, how):
    """--state-stats task or widen: the keys each task trained (the oracle's key i) hold that
    task's state scale (finetune.task_state_scale) after the sequence; the keys no task took hold
    the last task's; methods without a key per task refuse it."""
    data, ckpt = base
    res = continual.run(method, SEQ, tiny_cfg(state_stats=how), str(ckpt), str(data), tmp_path)
    final = states(tmp_path)[-1]
    net = pretrain.load_pretrained(ckpt)
    scale = {t: [x.numpy() for x in finetune.task_state_scale(
        net, [pretrain.load_datasets([t], str(data))[t]], how)] for t in SEQ}
    assert not np.allclose(scale[SEQ[0]][1], scale[SEQ[1]][1])
    taken = set()
    for i, t in enumerate(SEQ):
        keys = [i] if method == "l2m-oracle" else [int(k) for k in res["keys"][t]["trained"]]
        keys = [k for k in keys if k not in taken]   # a later task may share a key
        assert keys
        taken |= set(keys)
        for k in keys:
            np.testing.assert_allclose(final["peft.state_mean"][k], scale[t][0], atol=1e-6)
            np.testing.assert_allclose(final["peft.state_std"][k],
                                       np.where(scale[t][1] > 1e-6, scale[t][1], 1), atol=1e-6)
    assert final["peft.has_stats"].all()
    for k in set(range(len(final["peft.has_stats"]))) - taken:   # l2m's untaken keys
        np.testing.assert_allclose(final["peft.state_mean"][k], scale[SEQ[-1]][0], atol=1e-6)
    with pytest.raises(plumbing.UserError, match="l2m or l2m-oracle"):
        continual.run("l2p-pt", SEQ, tiny_cfg(state_stats=how), str(ckpt), str(data),
                      tmp_path / "l2p")


def penalty(net):
    return float(net.anchor(net, None)[1]["loss"].detach())


def test_ewc_fisher_and_penalty(base):
    """The authors' EWC: the last task's Fisher and anchor, the Fisher the mean squared gradient
    (dropout on) of the training loss, which from the second task on holds the previous task's
    penalty; the penalty lambda * F * (theta - theta*)^2 without a 1/2."""
    data, ckpt = base
    net = pretrain.load_pretrained(ckpt)
    continual.prepare("ewc", net, tiny_cfg(), SEQ)
    assert net.cfg.dropout > 0 and penalty(net) == 0.0  # inactive before the first task
    ds = collect.load_dataset(data / "metaworld" / "reach-v3")
    i = net.anchor.names.index("head.weight")
    F = lambda: getattr(net.anchor, f"fisher{i}")
    anchor = lambda: getattr(net.anchor, f"anchor{i}")

    def fisher_of_head(seed, previous=None):  # the minibatches and dropout of consolidate(seed)
        rng, grads = np.random.default_rng(seed), []
        torch.manual_seed(seed)
        net.train()
        for _ in range(3):
            mb = pretrain.to_tensors(ds.sample(8, 5, rng), "cpu")
            net.zero_grad()
            loss = net.loss(net(**mb), mb["actions"], mb["act_mask"])
            if previous is not None:  # the head's part of the previous task's penalty
                f, a = previous
                loss = loss + net.anchor.lam * (f * (net.head.weight - a) ** 2).sum()
            loss.backward()
            grads.append(net.head.weight.grad.clone())
        return torch.stack(grads).pow(2).mean(0)
    expected = fisher_of_head(1)
    net.anchor.consolidate(net, ds, 3, 8, "cpu", seed=1)
    assert penalty(net) == 0.0  # zero at the anchor
    torch.testing.assert_close(F(), expected, rtol=1e-5, atol=1e-12)
    with torch.no_grad():
        net.head.weight.add_(0.1)
    assert penalty(net) == pytest.approx(float(net.anchor.lam * (expected * 0.1 ** 2).sum()),
                                         rel=1e-4)
    # a second task replaces the Fisher and the anchor: the penalty does not grow with the tasks;
    # its Fisher sees the first task's penalty (--no-fisher-penalty: the action loss alone)
    state = net.anchor.state_dict()
    plain = fisher_of_head(2)
    expected = fisher_of_head(2, previous=(F().clone(), anchor().clone()))
    assert not torch.allclose(expected, plain)
    net.anchor.consolidate(net, ds, 3, 8, "cpu", seed=2)
    torch.testing.assert_close(F(), expected, rtol=1e-5, atol=1e-12)
    assert penalty(net) == 0.0
    net.anchor.load_state_dict(state)
    net.anchor.consolidate(net, ds, 3, 8, "cpu", seed=2, with_penalty=False)
    torch.testing.assert_close(F(), plain, rtol=1e-5, atol=1e-12)
    net.eval()
    assert net.anchor(net, None) == ({}, {})  # acting: no penalty computed


def test_l2_penalty_is_plain_distance(base):
    data, ckpt = base
    net = pretrain.load_pretrained(ckpt)
    continual.prepare("l2", net, tiny_cfg(ewc_lambda=2.0), SEQ)
    net.anchor.consolidate(net, None, 0, 0, "cpu", seed=0)
    with torch.no_grad():
        net.head.bias.add_(1.0)
    assert penalty(net) == pytest.approx(2.0 * net.head.bias.numel())


def test_forgetting_on_a_hand_made_matrix():
    m = np.array([[0.9, 0.1, 0.0],
                  [0.5, 0.8, 0.2],
                  [0.3, 0.6, 0.7]])
    np.testing.assert_allclose(continual.forgetting(m), [0.9 - 0.3, 0.8 - 0.6, 0.0])


def test_cli_defaults_and_bad_input(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "continual.py"), "--method", "l2m",
                        "--suite", "dmc6", "--pretrained", str(tmp_path / "none.pt")],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "no pre-trained checkpoint" in r.stderr
    assert "python pretrain.py --preset small" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, str(ROOT / "continual.py"), "--method", "l2n"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "valid methods: l2m, l2m-oracle" in r.stderr
    # the probes beside the method stand apart in --help, after every method flag
    r = subprocess.run([sys.executable, str(ROOT / "continual.py"), "--help"],
                       capture_output=True, text=True, cwd=ROOT)
    method, ablations = r.stdout.split("\noptions:\n")[1].split("\nablations:\n")
    assert "--no-fisher-penalty" in ablations and "--no-query-timestep" in ablations
    assert "--fisher-penalty" not in method and "--pool-size" in method
    assert "--reset-optimizer" in method   # the small preset's: a setting, not a probe


def test_identity_keys_and_pretrain_retention(base, tmp_path):
    """--identity-keys: extra L2M keys trained on the pre-training data (only they train in that
    phase), then the sequence; --eval-pretrain scores the pre-training tasks before (once per
    checkpoint, shared by the methods of a suite) and after."""
    data, ckpt = base
    out = tmp_path / "l2m"
    res = continual.run("l2m", SEQ, tiny_cfg(identity_keys=2), str(ckpt), str(data), out,
                        eval_pretrain=True)
    ident = torch.load(out / "00-identity-keys" / "state.pt", weights_only=True)
    init = continual.M.ModulationPool(pretrain.load_pretrained(ckpt).cfg, size=6, n_identity=2)
    assert (ident["peft.keys"].shape == (8, init.keys.shape[1])
            and bool(ident["peft.identity"][-2:].all()))
    # no modulator trains while the identity keys do
    assert torch.all(ident["peft.modulators.B.q"] == 0)
    assert set(res["pretrain_before"]) == set(res["pretrain_after"]) >= {"mean_return"}
    again = continual.run("l2m", SEQ, tiny_cfg(identity_keys=2), str(ckpt), str(data), out,
                          eval_pretrain=True)
    assert again == res  # a finished run is kept, not redone
    before = tmp_path / "pretrain_before.json"
    stamp = before.stat().st_mtime_ns
    ft = continual.run("ft", SEQ, tiny_cfg(), str(ckpt), str(data), tmp_path / "ft",
                       eval_pretrain=True)
    assert (ft["pretrain_before"] == res["pretrain_before"]
            and before.stat().st_mtime_ns == stamp)  # reused


def test_missing_data_stops_before_writing_anything(base, tmp_path):
    data, ckpt = base
    with pytest.raises(continual.collect.UserError, match="no dataset for 1 of 2 tasks"):
        continual.run("l2m", [SEQ[0], "walker-walk"], tiny_cfg(), str(ckpt), str(data),
                      tmp_path / "run")
    assert not (tmp_path / "run").exists()


def cli(*args, **kw):
    return subprocess.run([sys.executable, str(ROOT / "continual.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, **kw)


def cli_args(base, out, method, *extra):
    data, ckpt = base
    return ["--method", method, "--tasks", ",".join(SEQ), "--preset", "tiny", "--pretrained", ckpt,
            "--data", data, "--out", out, "--steps", 40, "--batch-size", 8, "--eval-episodes", 1,
            "--no-bf16", "--pool-size", 6, "--lr", 1e-2, *extra]


def results(root, method):
    res = json.loads((root / "+".join(SEQ) / method / "results.json").read_text())
    res.pop("wall_s")
    return res


@pytest.mark.parametrize("method", ["l2m", "ewc"])
def test_seeded_runs_are_identical_and_kill_resumes_exactly(base, tmp_path, method):
    """One seed, one run, bit for bit: two runs write identical results and states; a run killed
    (SIGKILL) during task 2, with a torn last line in its metrics.jsonl, resumes to the same
    results."""
    for name in ("a", "b"):
        r = cli(*cli_args(base, tmp_path / name, method), timeout=300)
        assert r.returncode == 0, r.stderr
    assert results(tmp_path / "a", method) == results(tmp_path / "b", method)
    sa, sb = (torch.load(tmp_path / n / "+".join(SEQ) / method / f"02-{SEQ[1]}" / "state.pt",
                         weights_only=True) for n in "ab")
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    # kill during task 2: as soon as its first checkpoint (step 10 of 40) exists
    run = tmp_path / "killed" / "+".join(SEQ) / method
    p = subprocess.Popen([sys.executable, str(ROOT / "continual.py"),
                          *map(str, cli_args(base, tmp_path / "killed", method))], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = run / f"02-{SEQ[1]}" / "ckpt.pt"
    deadline = time.time() + 240
    while time.time() < deadline and p.poll() is None and not ckpt.exists():
        time.sleep(0.01)
    assert p.poll() is None, "the run ended before task 2 checkpointed"
    p.kill()
    p.wait()
    assert not (run / f"02-{SEQ[1]}" / "done.json").exists()
    with open(run / f"02-{SEQ[1]}" / "metrics.jsonl", "a") as f:
        f.write('{"step": 11, "lo')  # what a kill during a write leaves
    r = cli(*cli_args(base, tmp_path / "killed", method), timeout=300)
    assert r.returncode == 0, r.stderr
    assert results(tmp_path / "killed", method) == results(tmp_path / "a", method)


def test_a_finished_run_is_reused_only_for_the_same_settings(base, tmp_path):
    """The default folder names the task list; a changed setting is refused naming its flag; the
    same command again returns the finished run without training."""
    r = cli(*cli_args(base, tmp_path, "ft"), timeout=300)
    assert r.returncode == 0, r.stderr
    done = tmp_path / "+".join(SEQ) / "ft" / "results.json"
    stamp = done.stat().st_mtime_ns
    # the folder says what the run computed in: the --bf16 flag asks, the hardware decides
    config = plumbing.read_json(done.parent / "config.json")
    assert config["bf16"] is (config["settings"]["bf16"]
                              and plumbing.bf16_available(torch.device("cpu")))
    r = cli(*cli_args(base, tmp_path, "ft"), timeout=300)
    assert r.returncode == 0 and "complete" in r.stderr and done.stat().st_mtime_ns == stamp
    for extra, flag in ((["--steps", 41], "--steps 40 there, 41 here"),
                        (["--seed", 1], "--seed 0 there"),
                        (["--lr", 3e-3], "--lr 0.01 there, 0.003 here")):
        r = cli(*cli_args(base, tmp_path, "ft"), *extra, timeout=300)
        assert r.returncode == 2 and flag in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    assert done.stat().st_mtime_ns == stamp


def test_atomic_write_keeps_the_old_file_when_a_write_dies(tmp_path):
    path = tmp_path / "state.pt"
    plumbing.atomic_write(path, lambda tmp: torch.save({"a": torch.ones(2)}, tmp))

    def dies(tmp):
        Path(tmp).write_bytes(b"half a checkp")
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        plumbing.atomic_write(path, dies)
    assert torch.equal(torch.load(path, weights_only=True)["a"], torch.ones(2))
    assert [p.name for p in tmp_path.iterdir()] == ["state.pt"]  # no temporary file left behind


def test_bad_input_table(base, tmp_path, fails_in_one_line):
    """Every bad input: exit code 2, one line on stderr, no traceback, nothing written."""
    data, ckpt = base
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    ok = ["--method", "l2m", "--tasks", ",".join(SEQ), "--pretrained", ckpt, "--data", data,
          "--preset", "tiny"]
    cases = [
        (["--method", "l2n"], "valid methods: l2m, l2m-oracle"),
        ([*ok, "--steps", 0], "--steps must be at least 1, got 0"),
        ([*ok, "--batch-size", -1], "--batch-size must be at least 1"),
        ([*ok, "--eval-episodes", 0], "--eval-episodes must be at least 1"),
        ([*ok, "--pool-size", 0], "--pool-size must be at least 1"),
        ([*ok, "--pool-size", "x"], "argument --pool-size: invalid int value"),
        ([*ok, "--query-token", "statez"], "query token must join"),
        ([*ok, "--query-layer", "top"], "argument --query-layer: invalid choice"),
        ([*ok, "--query-history", 0], "--query-history must be at least 1"),
        ([*ok, "--fisher-batches", 0], "--fisher-batches must be at least 1"),
        ([*ok, "--ewc-lambda=-1"], "--ewc-lambda must be at least 0.0"),
        ([*ok, "--lr=-1e-3"], "--lr must be at least 0.0"),
        ([*ok, "--method", "ft", "--identity-keys", 5], "--identity-keys are L2M's"),
        ([*ok, "--suite", "cw11"], "give exactly one of --suite and --tasks"),
        ([*ok[:2], "--suite", "cw11", *ok[4:]], "unknown suite 'cw11'"),
        ([*ok, "--tasks", ","], "task"),
        ([*ok, "--tasks", "reach,walker-walk"], "no dataset for 1 of 2 tasks"),
        ([*ok, "--pretrained", tmp_path / "none.pt"], "no pre-trained checkpoint"),
        ([*ok, "--out", a_file], "is a file, not a folder"),
        ([*ok, "--preset", "huge"], "argument --preset: invalid choice"),
    ]
    for i, (args, msg) in enumerate(cases):
        out = [] if "--out" in args else ["--out", tmp_path / "runs"]
        fails_in_one_line("continual.py", [*args, *out], msg, process=i == 0)
    assert not (tmp_path / "runs").exists()


def test_oracle_scores_pretraining_tasks_without_a_modulator(base, tmp_path):
    """L2M-oracle's pool has one modulator per task of the sequence; the pre-training tasks have
    none, so --eval-pretrain scores them with the unmodulated model (no IndexError)."""
    data, ckpt = base
    res = continual.run("l2m-oracle", SEQ, tiny_cfg(), str(ckpt), str(data), tmp_path / "o",
                        eval_pretrain=True)
    assert res["pretrain_after"] == res["pretrain_before"]  # the frozen base, unmodulated: the same
