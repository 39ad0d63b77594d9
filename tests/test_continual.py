"""continual.py: frozen trunks, oracle routing, EWC's Fisher and penalty, forgetting, the results file."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import collect
import continual
import pretrain

ROOT = Path(__file__).resolve().parents[1]
SEQ = ["reach-v3", "window-close-v3"]  # Meta-World: 200-step evaluations keep the tests fast


@pytest.fixture(scope="session")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("cl")
    data = root / "data"
    for task, eps in (("reach-v3", 2), ("window-close-v3", 2), ("push-v3", 2), ("cartpole-balance", 1)):
        d, info = (collect.collect_scripted(task, eps, 0, 0.5, 0.0) if task.endswith("-v3")
                   else collect.collect_random(task, eps, 0))
        d.pop("success_rate", None)
        collect.write_dataset(data, task, d, info)
    r = subprocess.run([sys.executable, str(ROOT / "pretrain.py"), "--preset", "tiny", "--tasks",
                        "push,cartpole-balance", "--steps", "10", "--eval-episodes", "0", "--data", str(data),
                        "--out", str(root / "pt")], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    return data, root / "pt" / "ckpt.pt"


def tiny_cfg(**kw):
    return continual.ContinualConfig(**{**dict(steps=4, batch_size=8, eval_every=0, eval_episodes=1,
                                                fisher_batches=3, identity_steps=3, bf16=False, lr=1e-2,
                                                pool_size=6), **kw})


def states(folder):
    return [torch.load(folder / f"{i + 1:02d}-{t}" / "state.pt", weights_only=True) for i, t in enumerate(SEQ)]


@pytest.mark.parametrize("method", ["l2m", "l2m-oracle", "l2p-pt", "l2p-pret", "l2p-pv2"])
def test_frozen_trunk_is_bitwise_unchanged(base, tmp_path, method):
    data, ckpt = base
    res = continual.run(method, SEQ, tiny_cfg(), str(ckpt), str(data), tmp_path)
    before = pretrain.load_pretrained(ckpt).state_dict()
    after = states(tmp_path)[-1]
    for k, v in before.items():
        assert torch.equal(v, after[k]), f"{method} changed the frozen {k}"
    pool = {k: v for k, v in after.items() if k.startswith("peft.") and "keys" not in k and v.is_floating_point()}
    assert pool and res["trainable_params"] > 0
    out = json.loads((tmp_path / "results.json").read_text())
    assert np.array(out["matrix"]).shape == (2, 2) and set(out["forgetting"]) == set(SEQ)
    if method == "l2m-oracle":  # task i trains modulator i only: routing follows the task index
        s1, s2 = states(tmp_path)
        B = "peft.modulators.B.q"  # zero at the start (B = 0)
        assert s1[B][0].abs().sum() > 0 and torch.all(s1[B][1] == 0)   # after task 1: only modulator 0
        assert torch.equal(s2[B][0], s1[B][0]) and s2[B][1].abs().sum() > 0  # task 2: modulator 1, 0 kept


def test_l2m_counts_freeze_after_each_task(base, tmp_path):
    data, ckpt = base
    continual.run("l2m", SEQ, tiny_cfg(), str(ckpt), str(data), tmp_path)
    s1, s2 = states(tmp_path)
    cfg = tiny_cfg()
    assert s1["peft.counts"].sum() == cfg.steps * cfg.batch_size  # one selection per sample and update
    assert torch.equal(s1["peft.frozen"], s1["peft.counts"])
    assert s2["peft.counts"].sum() == 2 * cfg.steps * cfg.batch_size


def test_ewc_fisher_and_penalty(base):
    data, ckpt = base
    net = pretrain.load_pretrained(ckpt)
    continual.prepare("ewc", net, tiny_cfg(), SEQ)
    assert float(net.anchor.penalty(net).detach()) == 0.0  # inactive before the first task
    ds = collect.load_dataset(data / "metaworld" / "reach-v3")
    net.anchor.consolidate(net, ds, 3, 8, "cpu", np.random.default_rng(1))
    assert float(net.anchor.penalty(net).detach()) == 0.0  # zero at the anchor
    # the Fisher is the mean squared gradient over the same minibatches
    rng, grads = np.random.default_rng(1), []
    net.eval()
    for _ in range(3):
        mb = pretrain.to_tensors(ds.sample(8, 5, rng), "cpu")
        net.zero_grad()
        net.loss(net(**mb), mb["actions"], mb["act_mask"]).backward()
        grads.append(net.head.weight.grad.clone())
    i = net.anchor.names.index("head.weight")
    expected = torch.stack(grads).pow(2).mean(0)
    torch.testing.assert_close(getattr(net.anchor, f"fisher{i}"), expected, rtol=1e-5, atol=1e-12)
    with torch.no_grad():
        net.head.weight.add_(0.1)
    manual = 0.5 * net.anchor.lam * (expected * 0.1 ** 2).sum()
    assert float(net.anchor.penalty(net).detach()) == pytest.approx(float(manual), rel=1e-4)


def test_l2_penalty_is_plain_distance(base):
    data, ckpt = base
    net = pretrain.load_pretrained(ckpt)
    continual.prepare("l2", net, tiny_cfg(ewc_lambda=2.0), SEQ)
    net.anchor.consolidate(net, None, 0, 0, "cpu", None)
    with torch.no_grad():
        net.head.bias.add_(1.0)
    assert float(net.anchor.penalty(net).detach()) == pytest.approx(0.5 * 2.0 * net.head.bias.numel())


def test_forgetting_on_a_hand_made_matrix():
    m = np.array([[0.9, 0.1, 0.0],
                  [0.5, 0.8, 0.2],
                  [0.3, 0.6, 0.7]])
    np.testing.assert_allclose(continual.forgetting(m), [0.9 - 0.3, 0.8 - 0.6, 0.0])


def test_cli_defaults_and_bad_input(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "continual.py"), "--method", "l2m", "--suite", "dmc6",
                        "--pretrained", str(tmp_path / "none.pt")], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "no pre-trained checkpoint" in r.stderr and "reproduce.sh" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, str(ROOT / "continual.py"), "--method", "l2n"], capture_output=True,
                       text=True, cwd=ROOT)
    assert r.returncode == 2 and "valid methods: l2m, l2m-oracle" in r.stderr


def test_identity_keys_and_pretrain_retention(base, tmp_path):
    """--identity-keys: extra L2M keys trained on the pre-training data (only they train in that phase),
    then the sequence; --eval-pretrain scores the pre-training tasks before (once per checkpoint, shared by
    the methods of a suite) and after."""
    data, ckpt = base
    out = tmp_path / "l2m"
    res = continual.run("l2m", SEQ, tiny_cfg(identity_keys=2), str(ckpt), str(data), out, eval_pretrain=True)
    ident = torch.load(out / "00-identity-keys" / "state.pt", weights_only=True)
    init = continual.M.ModulationPool(pretrain.load_pretrained(ckpt).cfg, size=6, n_identity=2)
    assert ident["peft.keys"].shape == (8, init.keys.shape[1]) and bool(ident["peft.identity"][-2:].all())
    assert torch.all(ident["peft.modulators.B.q"] == 0)  # no modulator trains while the identity keys do
    assert set(res["pretrain_before"]) == set(res["pretrain_after"]) >= {"mean_return"}
    again = continual.run("l2m", SEQ, tiny_cfg(identity_keys=2), str(ckpt), str(data), out, eval_pretrain=True)
    assert again == res  # a finished run is kept, not redone
    before = tmp_path / "pretrain_before.json"
    stamp = before.stat().st_mtime_ns
    ft = continual.run("ft", SEQ, tiny_cfg(), str(ckpt), str(data), tmp_path / "ft", eval_pretrain=True)
    assert ft["pretrain_before"] == res["pretrain_before"] and before.stat().st_mtime_ns == stamp  # reused


def test_missing_data_stops_before_writing_anything(base, tmp_path):
    data, ckpt = base
    with pytest.raises(continual.collect.UserError, match="no dataset for 1 of 2 tasks"):
        continual.run("l2m", [SEQ[0], "walker-walk"], tiny_cfg(), str(ckpt), str(data), tmp_path / "run")
    assert not (tmp_path / "run").exists()
