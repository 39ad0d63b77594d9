import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from model import (MDDT, SIZES, Config, MinMaxTokenizer, config_for, lora_hook,  # noqa: E402
                   n_params)

torch.set_num_threads(1)  # shared 2-core machine; tiny models do not need more


def batch(cfg, B=4, T=5, act_dims=(1, 2, 4, 6), seed=0):
    g = torch.Generator().manual_seed(seed)
    act_dims = torch.tensor([act_dims[i % len(act_dims)] for i in range(B)])
    return dict(
        states=torch.randn(B, T, cfg.state_dim, generator=g),
        actions=torch.rand(B, T, cfg.act_dim, generator=g) * 2 - 1,
        rewards=torch.rand(B, T, generator=g),
        rtg=torch.rand(B, T, generator=g) * 10,
        timesteps=torch.randint(0, cfg.max_timestep - T, (B, 1), generator=g) + torch.arange(T),
        act_mask=torch.arange(cfg.act_dim) < act_dims[:, None],
    )


def tiny(**kw):
    torch.manual_seed(0)
    return MDDT(config_for("tiny", **kw)).eval()


def test_tokenizer_round_trip():
    tok = MinMaxTokenizer(64)
    a = torch.cat([torch.linspace(-1, 1, 10001), torch.tensor([-1.0, 1.0])])
    bins = tok.encode(a)
    assert bins.min() == 0 and bins.max() == 63
    assert (tok.decode(bins) - a).abs().max() <= tok.width / 2 + 1e-6
    centres = tok.decode(torch.arange(64))
    assert torch.equal(tok.encode(centres), torch.arange(64))  # centres are stable
    assert torch.equal(tok.encode(torch.tensor([-5.0, 5.0])), torch.tensor([0, 63]))  # clipped


@pytest.mark.parametrize("head", ["ce", "mse"])
@pytest.mark.parametrize("field,t,idx", [("states", 2, (0, 2, 5)), ("rtg", 3, (0, 3)),
                                         ("actions", 1, (0, 1, 3)), ("rewards", 2, (0, 2))])
def test_causal(field, t, idx, head):
    """Changing token i never changes hidden states before i, in any layer, and changes token i."""
    model = tiny(action_head=head)
    cfg = model.cfg
    b = batch(cfg, act_dims=(6,))
    slot = {"states": cfg.slots["state"][0], "rtg": cfg.slots["rtg"][0],
            "actions": cfg.slots["action"][idx[-1] if head == "ce" else 0],  # 'mse': one token
            "rewards": cfg.slots["reward"][0]}[field]
    pos = cfg.tokens_per_step * t + slot
    _, h0 = model(**b, return_hidden=True)
    b[field] = b[field].clone()
    v = b[field][idx]
    b[field][idx] = (-0.9 if v > 0 else 0.9) if field == "actions" else v + 0.7  # another bin
    _, h1 = model(**b, return_hidden=True)
    for a, c in zip(h0, h1):
        assert torch.equal(a[0, :pos], c[0, :pos])
        assert not torch.allclose(a[0, pos], c[0, pos])
        assert torch.equal(a[1:], c[1:])  # samples are independent


@pytest.mark.parametrize("head", ["ce", "mse"])
@pytest.mark.parametrize("hook", [None, "prompt", "prefix"])
@pytest.mark.parametrize("T", [5, 2, 1])
def test_kv_cache_matches_full_recompute(head, hook, T):
    model = tiny(action_head=head)
    cfg, B = model.cfg, 8
    b = batch(cfg, B=B, T=T)
    hd = cfg.n_embd // cfg.n_head
    kw = {}
    if hook == "prompt":
        kw["prompt"] = torch.randn(B, 3, cfg.n_embd)
    if hook == "prefix":  # a prefix in the first layer only, as in prefix-tuning
        kv = (torch.randn(B, cfg.n_head, 4, hd), torch.randn(B, cfg.n_head, 4, hd))
        kw["prefix"] = [kv] + [None] * (cfg.n_layer - 1)
    a1, l1 = model.act(**b, **kw, return_logits=True)
    a2, l2 = model.act_reference(**b, **kw, return_logits=True)
    assert l1.shape[:2] == (B, 6)
    torch.testing.assert_close(l1, l2, atol=1e-5, rtol=1e-5)
    if head == "ce":
        assert torch.equal(a1, a2)  # same bins, so bit-identical actions
    else:
        torch.testing.assert_close(a1, a2, atol=1e-5, rtol=1e-5)
    assert (a1[~b["act_mask"]] == 0).all()  # padded dims are 0
    assert (a1.abs() <= 1).all()


def test_act_stops_at_largest_act_dim():
    model = tiny()
    b = batch(model.cfg, act_dims=(1, 2))
    a, logits = model.act(**b, return_logits=True)
    assert logits.shape[1] == 2 and (a[:, 2:] == 0).all()


@pytest.mark.parametrize("head", ["ce", "mse"])
def test_padded_dims_carry_no_loss(head):
    model = tiny(action_head=head)
    b = batch(model.cfg)
    pred = model(**b).detach().requires_grad_()
    loss = model.loss(pred, b["actions"], b["act_mask"])
    loss.backward()
    pad = ~b["act_mask"][:, None, :].expand(-1, 5, -1)
    assert (pred.grad[pad] == 0).all() and (pred.grad[~pad] != 0).any()
    # other targets and logits in the padded dims leave the loss unchanged
    actions, pred2 = b["actions"].clone(), pred.detach().clone()
    actions[pad] = -actions[pad]
    pred2[pad] = torch.randn_like(pred2[pad]) * 10
    assert torch.equal(model.loss(pred2, actions, b["act_mask"]), loss.detach())
    # and padded action inputs (PAD tokens, 'mse': zeros) do not change the model's output either
    assert torch.equal(model(**{**b, "actions": actions}), pred.detach())


def test_mod_hook_is_per_sample_lora():
    """mod[name] = lora_hook(A, B) adds x A B for each sample: as changing that sample's weight."""
    model = tiny()
    b = batch(model.cfg, B=2)
    d, r = model.cfg.n_embd, 3
    A, Bm = torch.randn(2, d, r) * 0.1, torch.randn(2, r, d) * 0.1
    Bm[1] = 0  # sample 1 is not modulated
    out = model(**b, mod={"blocks.0.attn.q": lora_hook(A, Bm)})
    base = model(**b)
    with torch.no_grad():
        model.blocks[0].attn.q.weight += (A[0] @ Bm[0]).T
    ref = model(**b)
    torch.testing.assert_close(out[0], ref[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[1], base[1], atol=1e-6, rtol=1e-6)
    assert not torch.allclose(out[0], base[0])


def fit(model, steps):
    """(first loss, last loss tensor) of `steps` Adam updates on one fixed batch."""
    b = batch(model.cfg, B=8)
    opt = model.configure_optimizer(weight_decay=0.0, lr=3e-3)
    first = model.loss(model(**b), b["actions"], b["act_mask"]).item()
    for _ in range(steps):
        loss = model.loss(model(**b), b["actions"], b["act_mask"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return first, loss


def test_tiny_model_overfits():
    torch.manual_seed(0)
    model = MDDT(config_for("tiny", dropout=0.0))
    first, loss = fit(model, 150)
    assert first > 3.5 and loss.item() < first / 10, (first, loss.item())


def test_optimizer_groups():
    model = tiny()
    opt = model.configure_optimizer()
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == 0.01 and no_decay["weight_decay"] == 0.0
    ids = lambda g: {id(p) for p in g["params"]}
    linear = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.Linear)}
    assert ids(decay) == linear  # the weights of the embedding Linears, the blocks and the head
    assert id(model.time_emb.weight) in ids(no_decay) and id(model.state_emb.weight) in ids(decay)
    assert sum(p.numel() for g in opt.param_groups for p in g["params"]) == n_params(model)


def test_mse_head_has_one_action_token():
    """The single-domain DT (appendix): state, RTG, one action token, reward; the RTG token
    predicts the whole continuous action, so acting is one pass, no per-dim decoding."""
    model = tiny(action_head="mse")
    cfg, B, T, d = model.cfg, 4, 5, model.cfg.n_embd
    assert cfg.tokens_per_step == 4 and cfg.slots["action"] == [2] and cfg.slots["reward"] == [3]
    assert isinstance(model.act_emb, torch.nn.Linear) and model.act_emb.in_features == 6
    b = batch(cfg, B=B, T=T)
    pred, hidden = model(**b, return_hidden=True)
    assert pred.shape == (B, T, 6) and (pred.abs() <= 1).all()
    assert all(h.shape == (B, 4 * T, d) for h in hidden)
    assert model.loss(pred, b["actions"], b["act_mask"]).shape == ()
    a, out = model.act(**b, return_logits=True)
    assert a.shape == (B, 6) and out.shape == (B, 6)
    torch.testing.assert_close(out, pred[:, -1], atol=1e-5, rtol=1e-5)  # what training predicts
    assert torch.equal(a, out.masked_fill(~b["act_mask"], 0.0))
    assert model.history_mask(B, T, "cpu").shape == (B, 4 * T, 4 * T)
    hidden_slots = model.history_mask(B, T, "cpu").any(1).nonzero()[:, 1] % 4
    assert set(hidden_slots.tolist()) <= {2, 3}  # only actions and rewards are ever hidden
    drop = tiny(action_head="mse", history_drop=0.5).train()
    assert drop(**b).shape == (B, T, 6)


def test_mse_head_learns():
    torch.manual_seed(0)
    model = MDDT(config_for("tiny", action_head="mse", dropout=0.0))
    first, loss = fit(model, 30)
    assert loss.item() < first / 3, (first, loss.item())


@pytest.mark.parametrize("size,paper", [("40M", 40e6), ("58M", 58e6), ("102M", 102e6),
                                        ("200M", 200e6)])
def test_paper_sizes(size, paper):
    assert abs(n_params(config_for(size)) / paper - 1) < 0.15


def test_unknown_size_lists_valid_names():
    with pytest.raises(ValueError, match="tiny"):
        config_for("huge")
    for bad in ("4x100", "0x128", "4x"):   # LxW: widths in 32-dim heads, at least one layer
        with pytest.raises(ValueError, match="LxW"):
            config_for(bad)
    wide = config_for("4x256")
    assert (wide.n_layer, wide.n_head, wide.n_embd) == (4, 8, 256)
    assert config_for("2x128") == config_for("small")
    assert set(SIZES) >= {"tiny", "small", "40M", "58M", "102M", "200M"}
    assert n_params(Config()) == n_params(MDDT(Config()))
