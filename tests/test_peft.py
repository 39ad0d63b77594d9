"""Fine-tuning methods and pools of model.py: identity at init, parameter counts, initialisation,
KV cache, batching, routing (count penalty, oracle, identity keys), the query, and that only the
method's parameters train, without weight decay."""
import copy
import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from model import (IA3, MDDT, METHODS, Adapters, LoRA, ModulationPool, PromptPool,  # noqa: E402
                   PrefixTuning, PromptTuning, PTuningV2, config_for, n_params, trainable_params)
from test_model import batch, tiny  # noqa: E402

torch.set_num_threads(1)

# every method at a tiny size; the pools smaller than the paper's so tests stay fast
MAKE = {
    "lora": lambda c: LoRA(c),
    "lora-all": lambda c: LoRA(c, rank=2, targets=("q", "k", "v", "proj", "fc", "mlp_proj")),
    "ia3": lambda c: IA3(c),
    "adapters": lambda c: Adapters(c),
    "prompt-tuning": lambda c: PromptTuning(c),
    "prefix-tuning": lambda c: PrefixTuning(c),
    "p-tuning-v2": lambda c: PTuningV2(c),
    "l2p-pt": lambda c: METHODS["l2p-pt"](c, size=10),
    "l2p-pret": lambda c: METHODS["l2p-pret"](c, size=10),
    "l2p-pv2": lambda c: METHODS["l2p-pv2"](c, size=10),
    "l2m": lambda c: ModulationPool(c, size=6),
    "l2m-ia3": lambda c: ModulationPool(c, size=6, kind="ia3"),
    "l2m-block-query": lambda c: ModulationPool(c, size=6, token="state+rtg", layer=1, history=2),
    "l2m-identity": lambda c: ModulationPool(c, size=6, n_identity=3),
    "l2m-oracle": lambda c: METHODS["l2m-oracle"](c, n_tasks=3),
}
TASK = torch.tensor([0, 1, 2, 1, 0, 2, 1, 0])  # for the oracle


def make(name, seed=0):
    model = tiny()
    torch.manual_seed(seed)
    return model, MAKE[name](model.cfg).eval()


def perturb(method):
    """Random parameters, so modulators are active (B = 0 or ones at init would hide bugs)."""
    with torch.no_grad():
        for p in method.parameters():
            p.add_(torch.randn_like(p) * 0.3)


def call(method, model, b):
    return method(model, b, task=TASK[:len(b["states"])])


@pytest.mark.parametrize("name", ["lora", "lora-all", "ia3", "adapters", "l2m", "l2m-ia3",
                                  "l2m-identity", "l2m-oracle"])
def test_identity_at_init(name):
    model, method = make(name)
    b = batch(model.cfg)
    kw, _ = call(method, model, b)
    assert torch.equal(model(**b, **kw), model(**b))


def lora_count(cfg, rank, targets):
    d = cfg.n_embd
    io = {"q": (d, d), "k": (d, d), "v": (d, d), "proj": (d, d), "fc": (4 * d, 4 * d),
          "fc_weight": (d, 4 * d), "mlp_proj": (4 * d, d)}
    return cfg.n_layer * sum(rank * sum(io[t]) for t in targets)


def formula(name, cfg):
    """Closed-form parameter counts, independent of the code's layout."""
    d, L = cfg.n_embd, cfg.n_layer
    m = d // 16
    prompt = {"pt": 5 * d, "pret": 2 * 5 * d, "pv2": 2 * 5 * d * L}
    return {
        "lora": lora_count(cfg, 8, ("q", "v", "fc")),
        "lora-all": lora_count(cfg, 2, ("q", "k", "v", "proj", "fc", "mlp_proj")),
        "ia3": L * (d + d + 4 * d) + 4 * d,  # and one vector per token type on the embeddings
        "adapters": L * 2 * (d * m + m + m * d + d),
        "prompt-tuning": 25 * d, "prefix-tuning": 2 * 25 * d, "p-tuning-v2": 2 * 25 * d * L,
        **{f"l2p-{k}": 10 * d + 10 * v for k, v in prompt.items()},
        "l2m": 6 * d + 6 * lora_count(cfg, 8, ("q", "v", "fc")),
        "l2m-ia3": 6 * d + 6 * L * 6 * d,
        "l2m-block-query": 6 * d + 6 * lora_count(cfg, 8, ("q", "v", "fc")),
        "l2m-identity": 9 * d + 6 * lora_count(cfg, 8, ("q", "v", "fc")),
        "l2m-oracle": 3 * lora_count(cfg, 8, ("q", "v", "fc")),
    }[name]


@pytest.mark.parametrize("name", list(MAKE))
def test_param_counts_match_formula(name):
    model, method = make(name)
    model.requires_grad_(False)
    trainable, total = trainable_params(model, method)
    assert trainable == formula(name, model.cfg)
    assert total == n_params(model) + trainable


def test_40M_fractions():
    """Single-task methods at the paper's 40M size (no memory: meta device). Paper (section 3.2):
    adapters 2.1%, LoRA 1%, (IA)3 0.21%, prompt-tuning 0.21%."""
    cfg = config_for("40M")
    with torch.device("meta"):
        model = MDDT(cfg).requires_grad_(False)
        methods = {"lora": LoRA(cfg), "ia3": IA3(cfg), "adapters": Adapters(cfg),
                   "prompt-tuning": PromptTuning(cfg), "prefix-tuning": PrefixTuning(cfg),
                   "p-tuning-v2": PTuningV2(cfg),
                   "l2p-pt": METHODS["l2p-pt"](cfg), "l2m": ModulationPool(cfg)}
    frac = {}
    for name, method in methods.items():
        trainable, total = trainable_params(model, method)
        frac[name] = 100 * trainable / total
        print(f"{name:14s} {trainable:>10,d} params  {frac[name]:.3f}% of {total:,d}")
    assert trainable_params(model, methods["lora"])[0] == lora_count(cfg, 8, ("q", "v", "fc"))
    assert abs(frac["adapters"] - 2.1) < 0.2
    assert 0.5 < frac["lora"] < 1.5
    assert frac["ia3"] < 0.21 and frac["prompt-tuning"] < 0.21


@pytest.mark.parametrize("name", list(MAKE))
def test_kv_cache_matches_full_recompute(name):
    model, method = make(name)
    perturb(method)
    b = batch(model.cfg, B=8)
    kw, _ = call(method, model, b)
    a1, l1 = model.act(**b, **kw, return_logits=True)
    a2, l2 = model.act_reference(**b, **kw, return_logits=True)
    torch.testing.assert_close(l1, l2, atol=1e-5, rtol=1e-5)
    assert torch.equal(a1, a2)
    assert not torch.allclose(l1, model.act(**b, return_logits=True)[1])  # the method acts


@pytest.mark.parametrize("kind", ["lora", "ia3"])
def test_l2m_mixed_batch_equals_each_sample_alone(kind):
    model = tiny()
    torch.manual_seed(1)
    pool = ModulationPool(model.cfg, size=6, kind=kind).eval()
    perturb(pool)
    b = batch(model.cfg, B=4)
    with torch.no_grad():
        pool.keys[[3, 1, 4, 0]] = pool.query(model, b)  # sample i's query is key (3, 1, 4, 0)[i]
    kw, aux = pool(model, b)
    assert aux["idx"][:, 0].tolist() == [3, 1, 4, 0]
    out = model(**b, **kw)
    for i in range(4):
        one = {k: v[i:i + 1] for k, v in b.items()}
        kw1, aux1 = pool(model, one)
        assert aux1["idx"].item() == aux["idx"][i].item()
        torch.testing.assert_close(out[i:i + 1], model(**one, **kw1), atol=1e-6, rtol=1e-6)


def test_count_penalty_changes_the_chosen_key():
    cfg = tiny().cfg
    pool = ModulationPool(cfg, size=3)
    e = torch.eye(cfg.n_embd)
    with torch.no_grad():  # cosine with q = e0: key 0 0.9, key 1 0.5, key 2 -1
        pool.keys[:] = torch.stack([0.9 * e[0] + 0.436 * e[1], 0.5 * e[0] + 0.866 * e[2], -e[0]])
    q = 3 * e[:1]
    assert pool.train().select(q).item() == 0  # no earlier task: similarity alone
    pool.update_counts(torch.tensor([[0]] * 10))
    assert pool.counts.tolist() == [10, 0, 0]
    assert pool.select(q).item() == 0  # counts apply from the next task on
    pool.freeze_counts()
    assert pool.select(q).item() == 1  # (1 + 0.9) / 2 / 11 < (1 + 0.5) / 2 / 1
    assert pool.eval().select(q).item() == 0  # acting ignores the counts


@pytest.mark.parametrize("key_loss", ["pull", "contrast"])
def test_contrast_key_loss_makes_acting_pick_the_trained_key(key_loss):
    """A new task's queries (e0 +- e3) spread about its key's place, and an earlier task's key
    (key 0, counted) lies on one of them. Training selects key 1 for both (eq. 3's penalty); the
    paper's pull brings key 1 to their mean, so acting, without the penalty, still gives e0 + e3
    to key 0. The contrastive key term also pushes key 0 away from it: acting then agrees."""
    cfg = tiny().cfg
    pool = ModulationPool(cfg, size=3, key_loss=key_loss)
    e = torch.eye(cfg.n_embd)
    q = torch.stack([e[0] + e[3], e[0] - e[3]])
    with torch.no_grad():
        pool.keys[:] = torch.stack([e[0] + e[3], e[0] + e[2], -e[0]])
    pool.frozen[0] = 10           # key 0: an earlier task's
    pool.query = lambda model, batch: q
    opt = torch.optim.Adam([pool.keys], lr=0.02)
    for _ in range(300):
        idx, aux = pool.train().route(None, None)
        assert idx[:, 0].tolist() == [1, 1]
        opt.zero_grad()
        aux["loss"].backward()
        opt.step()
    acting = pool.eval().select(q)[:, 0].tolist()
    assert acting == ([0, 1] if key_loss == "pull" else [1, 1])
    with pytest.raises(ValueError, match="one key a sample"):   # L2P's top 5
        PromptPool(cfg, key_loss=key_loss if key_loss == "contrast" else "push")


def test_oracle_routes_by_task_index():
    model = tiny()
    pool = METHODS["l2m-oracle"](model.cfg, n_tasks=3).eval()
    perturb(pool)
    b = {k: v[:1].expand(4, *v.shape[1:]) for k, v in batch(model.cfg).items()}  # 4 equal samples
    task = torch.tensor([2, 0, 1, 2])
    kw, aux = pool(model, b, task=task)
    assert aux["idx"][:, 0].tolist() == task.tolist()
    out = model(**b, **kw)
    assert torch.equal(out[0], out[3])
    assert not torch.allclose(out[0], out[1]) and not torch.allclose(out[1], out[2])
    alone = model(**{k: v[:1] for k, v in b.items()}, mod=pool.modulators.mod(torch.tensor([0])))
    torch.testing.assert_close(out[1:2], alone, atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="task"):
        pool(model, b)


def test_task_stats_standardise_each_key_by_its_own_scale():
    """task_stats: a sample routed to a key with a scale (set_key_stats) is standardised by it,
    one routed to a key without one, or to an identity key, by the base's; the query keeps the
    base's scale."""
    model = tiny()
    pool = ModulationPool(model.cfg, size=3, oracle=True, task_stats=True).eval()  # B = 0
    b = {k: v[:1].expand(3, *v.shape[1:]) for k, v in batch(model.cfg).items()}
    mean, std = torch.randn(model.cfg.state_dim), torch.rand(model.cfg.state_dim) + 0.5
    std[0] = 0.0   # a dim that never varies keeps scale 1
    pool.set_key_stats(torch.tensor([1]), mean, std)
    out = model(**b, **pool(model, b, task=torch.tensor([0, 1, 2]))[0])
    torch.testing.assert_close(out[[0, 2]], model(**b)[[0, 2]])   # no scale: the base's
    own = copy.deepcopy(model)
    own.set_state_norm(mean, std)
    assert own.state_std[0] == 1
    torch.testing.assert_close(out[1], own(**b)[1], atol=1e-6, rtol=1e-6)
    assert not torch.allclose(out[1], out[0])
    keyed = ModulationPool(model.cfg, size=3, n_identity=1, task_stats=True).eval()
    keyed.set_key_stats(torch.arange(3), mean, std)
    q = keyed.query(model, b)
    torch.testing.assert_close(q, ModulationPool(model.cfg, size=3).query(model, b))
    with torch.no_grad():
        keyed.keys[:3] = -q[0]   # every sample routes to the identity key
    out = model(**b, **keyed(model, b)[0])
    torch.testing.assert_close(out, model(**b))


def test_query_clip_bounds_the_states_the_query_reads():
    """query_clip C: the query reads the standardised states clipped to [-C, C], at the embedding
    and after a block; states within C give the paper's query, the model itself is unclipped."""
    model = tiny()
    b = batch(model.cfg)
    for layer in (0, 1):
        paper = ModulationPool(model.cfg, size=3, layer=layer).query(model, b)
        clip = ModulationPool(model.cfg, size=3, layer=layer, query_clip=6.0)
        torch.testing.assert_close(clip.query(model, b), paper)   # |z| < 6 everywhere
        far = {**b, "states": b["states"].clone()}
        far["states"][..., 0] = 50.0   # one dim far outside the base's scale
        clipped = {**b, "states": b["states"].clone()}
        clipped["states"][..., 0] = 6.0 * model.state_std[0] + model.state_mean[0]
        torch.testing.assert_close(clip.query(model, far), clip.query(model, clipped))
        assert not torch.allclose(clip.query(model, far), paper)
    assert not torch.allclose(model(**far), model(**clipped))


def test_identity_keys_leave_the_model_unmodulated():
    model = tiny()
    torch.manual_seed(2)
    pool = ModulationPool(model.cfg, size=4, n_identity=2)
    perturb(pool)
    b = batch(model.cfg, B=4)
    with torch.no_grad():
        pool.keys[[4, 1, 5, 2]] = pool.query(model, b)  # samples 0 and 2 match identity keys
    kw, aux = pool.eval()(model, b)  # acting: all keys compete
    assert aux["idx"][:, 0].tolist() == [4, 1, 5, 2]
    out, base = model(**b, **kw), model(**b)
    assert torch.equal(out[[0, 2]], base[[0, 2]]) and not torch.allclose(out[[1, 3]], base[[1, 3]])
    # training on new tasks: task keys only
    assert not pool.identity[pool.train()(model, b)[1]["idx"]].any()
    kw, aux = pool(model, b, among="identity")  # training the identity keys on pre-training data
    assert pool.identity[aux["idx"]].all() and torch.equal(model(**b, **kw), base)
    aux["loss"].backward()
    assert pool.keys.grad[4:].abs().sum() > 0 and pool.keys.grad[:4].abs().sum() == 0


def test_key_loss_trains_only_keys():
    """eq. 4: -lambda cos(stopgrad(q), k_j): the query (the frozen embedding) gets no gradient."""
    model = tiny()
    model.requires_grad_(True)
    for layer in (0, 1):
        pool = ModulationPool(model.cfg, size=5, layer=layer).train()
        perturb(pool)
        kw, aux = pool(model, batch(model.cfg))
        aux["loss"].backward()
        assert all(p.grad is None for p in model.parameters())
        assert all(p.grad is None for p in pool.modulators.parameters())
        g = pool.keys.grad.abs().sum(1)
        # only the selected keys
        assert set(g.nonzero()[:, 0].tolist()) == set(aux["idx"].flatten().tolist())


def test_query_options():
    model = tiny()
    b = batch(model.cfg)
    # the authors' query: the embedded states, timestep embedding included, after the embedding LN
    states = model.embed_ln(model.state_emb(b["states"]) + model.time_emb(b["timesteps"]))
    q = ModulationPool(model.cfg, size=2).query(model, b)
    torch.testing.assert_close(q, states.mean(1), atol=1e-6, rtol=1e-6)  # eq. 2: their mean
    q = ModulationPool(model.cfg, size=2, history=1).query(model, b)
    torch.testing.assert_close(q, states[:, -1], atol=1e-6, rtol=1e-6)
    _, hidden = model(**b, return_hidden=True)
    q = ModulationPool(model.cfg, size=2, layer=2, token="rtg").query(model, b)
    torch.testing.assert_close(q, hidden[2][:, 1::9].mean(1), atol=1e-6, rtol=1e-6)
    # action / reward queries never see the last step's action and reward: unknown while acting
    pool = ModulationPool(model.cfg, size=2, token="action+reward")
    b2 = {**b, "actions": b["actions"].clone(), "rewards": b["rewards"].clone()}
    b2["actions"][:, -1], b2["rewards"][:, -1] = 0.5, 3.0
    assert torch.equal(pool.query(model, b), pool.query(model, b2))
    assert pool.query(model, b).isfinite().all()
    assert pool.query(model, {k: v[:, :1] for k, v in b.items()}).eq(0).all()
    with pytest.raises(ValueError, match="state"):
        ModulationPool(model.cfg, token="image")


def test_query_time_option():
    """query_time=False: the embedded states without the timestep embedding; the default keeps
    it."""
    model = tiny()
    b = batch(model.cfg)
    with_t = ModulationPool(model.cfg, size=2).query(model, b)
    without = ModulationPool(model.cfg, size=2, query_time=False).query(model, b)
    states = model.embed_ln(model.state_emb(b["states"]))
    torch.testing.assert_close(without, states.mean(1), atol=1e-6, rtol=1e-6)
    assert not torch.allclose(with_t, without, atol=1e-3)
    late = {**b, "timesteps": b["timesteps"] + 3}  # the same states later in the episode
    assert not torch.allclose(with_t, ModulationPool(model.cfg, size=2).query(model, late))
    pool = METHODS["l2p-pt"](model.cfg, size=4, query_time=False)
    assert torch.equal(pool.query(model, late), pool.query(model, b))


def test_query_of_the_single_domain_dt():
    """4 tokens a timestep ('mse'): the query still pools exactly the state tokens."""
    model = tiny(action_head="mse")
    b = batch(model.cfg)
    states = model.embed_ln(model.state_emb(b["states"]) + model.time_emb(b["timesteps"]))
    q = ModulationPool(model.cfg, size=2).query(model, b)
    torch.testing.assert_close(q, states.mean(1), atol=1e-6, rtol=1e-6)
    _, hidden = model(**b, return_hidden=True)
    q = ModulationPool(model.cfg, size=2, layer=1, token="reward", history=2).query(model, b)
    torch.testing.assert_close(q, hidden[1][:, 3::4][:, -2], atol=1e-6, rtol=1e-6)  # not the last


def test_l2p_concatenates_top_k_prompts():
    model = tiny()
    cfg, hd = model.cfg, model.cfg.n_embd // model.cfg.n_head
    b = batch(cfg)
    kw, aux = METHODS["l2p-pt"](cfg, size=10).eval()(model, b)
    assert kw["prompt"].shape == (4, 25, cfg.n_embd) and aux["idx"].shape == (4, 5)
    kw, _ = METHODS["l2p-pv2"](cfg, size=10).eval()(model, b)
    assert len(kw["prefix"]) == cfg.n_layer and kw["prefix"][-1][0].shape == (4, cfg.n_head, 25, hd)
    pool = METHODS["l2p-pret"](cfg, size=10).eval()
    kw, aux = pool(model, b)
    assert kw["prefix"][1:] == [None] * (cfg.n_layer - 1)
    i, j = aux["idx"][0, 1].item(), 1  # sample 0's second prompt is tokens 5..9 of its prefix
    k = pool.prompts.p[i, 0, 0].view(5, cfg.n_head, hd).transpose(0, 1)
    assert torch.equal(kw["prefix"][0][0][0, :, 5 * j:5 * j + 5], k)


def test_prompt_dropout_only_on_prefixes():
    """Prompt tokens get the model's embedding dropout (0.2); prefixes their own, so neither is
    dropped twice."""
    model = tiny()
    b = batch(model.cfg)
    pt, pre = PromptTuning(model.cfg).train(), PrefixTuning(model.cfg).train()
    assert torch.equal(pt(model, b)[0]["prompt"][0], pt.p[0])
    assert (pre(model, b)[0]["prefix"][0][0] == 0).float().mean() > 0.1


@pytest.mark.parametrize("name", list(MAKE))
def test_only_the_method_trains(name):
    model, method = make(name)
    model.train().requires_grad_(False)
    method.train()
    base = copy.deepcopy(model.state_dict())
    before = {k: v.clone() for k, v in method.named_parameters()}
    opt = torch.optim.Adam(method.parameters(), lr=1e-2)
    b = batch(model.cfg, B=8)
    for _ in range(3):
        kw, aux = call(method, model, b)
        loss = model.loss(model(**b, **kw), b["actions"], b["act_mask"]) + aux.get("loss", 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    for k, v in model.state_dict().items():
        assert torch.equal(v, base[k]), k
    for k, v in method.named_parameters():
        assert not torch.equal(v, before[k]), k
    if isinstance(method, (ModulationPool, PromptPool)):  # the pools count their own selections
        expected = 0 if getattr(method, "oracle", False) else 3 * 8 * method.top_k
        assert method.counts.sum() == expected


def test_unknown_names_list_the_valid_ones():
    cfg = tiny().cfg
    with pytest.raises(ValueError, match="mlp_proj"):
        LoRA(cfg, targets=("q", "ffn"))
    with pytest.raises(ValueError, match="ia3"):
        ModulationPool(cfg, kind="adapter")
    with pytest.raises(ValueError, match="pv2"):
        PromptPool(cfg, kind="prefix")


def test_lora_hook_shapes():
    """LoRA's matrices are 2-D (in, r) for all samples or 3-D (Bsz, in, r) per sample: the same
    result."""
    model = tiny()
    lora = LoRA(model.cfg, rank=4)
    perturb(lora)
    b = batch(model.cfg)
    shared = model(**b, mod=lora.mod())
    per_sample = model(**b, mod=lora.mod(torch.zeros(4, dtype=torch.long)))
    torch.testing.assert_close(shared, per_sample, atol=1e-6, rtol=1e-6)
    with torch.no_grad():  # and both equal merging B A into the weight (eq. 1)
        for t, path in (("q", "attn.q"), ("v", "attn.v"), ("fc", "mlp.fc")):
            for i, block in enumerate(model.blocks):
                layer = block.get_submodule(path)
                M = lora.A[t][0, i] @ lora.B[t][0, i] * lora.scale
                if t == "fc":  # on the output: (x W^T + b)(1 + M) = x (W^T (1 + M)) + b (1 + M)
                    I = torch.eye(M.shape[0])
                    layer.weight.copy_((layer.weight.T @ (I + M)).T)
                    layer.bias.copy_(layer.bias @ (I + M))
                else:
                    layer.weight += M.T
    torch.testing.assert_close(shared, model(**b), atol=1e-5, rtol=1e-5)


def test_lora_on_the_mlp_activation_as_the_authors():
    """fc (the default) modulates mlp.fc's output, 4d -> 4d before the GELU (the authors' MLP);
    fc_weight is classic LoRA on mlp.fc's weight, d -> 4d; both at once are refused."""
    model = tiny()
    d = model.cfg.n_embd
    out, weight = LoRA(model.cfg, targets=("fc",)), LoRA(model.cfg, targets=("fc_weight",))
    assert out.A["fc"].shape[-2:] == (4 * d, 8) and out.B["fc"].shape[-1] == 4 * d
    assert weight.A["fc_weight"].shape[-2:] == (d, 8) and weight.B["fc_weight"].shape[-1] == 4 * d
    perturb(out)
    layer, x = model.blocks[0].mlp.fc, torch.randn(3, d)
    h = layer(x)
    A, B = out.A["fc"][0, 0], out.B["fc"][0, 0] * out.scale
    torch.testing.assert_close(layer(x, out.mod()), h + h @ A @ B)
    with pytest.raises(ValueError, match="both hook mlp.fc"):
        LoRA(model.cfg, targets=("fc", "fc_weight"))


def kaiming_bound(shape):
    """The authors' init, kaiming_uniform_(a=sqrt(5)) over a tensor of `shape`: its bound."""
    fan_in, _ = torch.nn.init._calculate_fan_in_and_fan_out(torch.empty(shape, device="meta"))
    return torch.nn.init.calculate_gain("leaky_relu", 5 ** 0.5) * (3 / fan_in) ** 0.5


def test_lora_init_matches_authors():
    """A at 40M: the authors' bound, which depends on how their A is flattened: single-task an
    Embedding (n_layer, 6 slots * r * d) (lora.py), the L2M pool one (30, n_layer, 6, d, r) tensor
    (l2m.py); 6 slots: q, v and the 4d-wide MLP. B zero, so nothing changes at the start."""
    cfg = config_for("40M")
    d, L, r = cfg.n_embd, cfg.n_layer, 8
    single, pool = LoRA(cfg), ModulationPool(cfg).modulators
    for lora, shape in ((single, (L, 6 * r * d)), (pool, (30, L, 6, d, r))):
        bound = kaiming_bound(shape)
        for A in lora.A.values():
            assert A.abs().max() <= bound and A.abs().max() > 0.99 * bound
            assert abs(A.std() / (bound / 3 ** 0.5) - 1) < 0.02  # uniform: std = bound / sqrt(3)
        assert all((B == 0).all() for B in lora.B.values())
    assert abs(kaiming_bound((L, 6 * r * d)) - 0.0052) < 1e-4
    assert abs(kaiming_bound((30, L, 6, d, r)) - 0.0021) < 1e-4


@pytest.mark.parametrize("name", ["lora", "ia3", "adapters", "prompt-tuning", "l2m", "l2m-ia3",
                                  "l2p-pt"])
def test_weight_decay_spares_the_method(name):
    """Attached as net.peft (as finetune.py and continual.py do), no parameter of the method is in
    a group with weight decay; the MDDT's Linear weights are, frozen or not."""
    net, method = make(name)
    net.peft = method
    for frozen in (False, True):
        net.requires_grad_(True)
        if frozen:
            net.requires_grad_(False)
            method.requires_grad_(True)
        groups = net.configure_optimizer(weight_decay=0.1).param_groups
        decayed = {id(p) for g in groups if g["weight_decay"] > 0 for p in g["params"]}
        assert not decayed & {id(p) for p in method.parameters()}
        assert (id(net.blocks[0].attn.q.weight) in decayed) != frozen
        trained = [p for g in groups for p in g["params"]]
        assert len(trained) == len({id(p) for p in trained})  # each parameter once
        assert sum(p.numel() for p in trained) == trainable_params(net)[0]


def test_ia3_scales_token_type_embeddings():
    """(IA)3's 4 embedding vectors scale each token type's embedding (timestep embedding included)
    before the embedding LayerNorm, all 6 action tokens by one vector; shared or per sample, in
    training and in the KV-cached act."""
    model = tiny()
    ia3 = IA3(model.cfg, n=2)
    perturb(ia3)
    b = batch(model.cfg)
    kw, _ = ia3(model, b)
    emb = model(**b, **kw, return_hidden=True)[1][0]  # (B, 9T, d): the embedding layer's output
    s, t = ia3.emb[0], model.time_emb(b["timesteps"])
    state = model.embed_ln((model.state_emb(b["states"]) + t) * s[0])
    reward = model.embed_ln((model.rew_emb(b["rewards"][..., None]) + t) * s[3])
    a = model.embed_actions(b["actions"], b["act_mask"][:, None].expand(-1, 5, -1))
    action = model.embed_ln((a + t[:, :, None]) * s[2])
    torch.testing.assert_close(emb[:, 0::9], state, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(emb[:, 8::9], reward, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(emb.view(4, 5, 9, -1)[:, :, 2:8], action, atol=1e-5, rtol=1e-5)
    # per sample (set 1 for samples 1 and 3): each sample as if alone with its set
    idx = torch.tensor([0, 1, 0, 1])
    out = model(**b, mod=ia3.mod(idx))
    for i in range(4):
        one = {k: v[i:i + 1] for k, v in b.items()}
        alone = model(**one, mod=ia3.mod(idx[i:i + 1]))
        torch.testing.assert_close(out[i:i + 1], alone, atol=1e-5, rtol=1e-5)
    a1, l1 = model.act(**b, mod=ia3.mod(idx), return_logits=True)
    a2, l2 = model.act_reference(**b, mod=ia3.mod(idx), return_logits=True)
    torch.testing.assert_close(l1, l2, atol=1e-5, rtol=1e-5)
    # the L2M-(IA)3 pool, as the authors', leaves the embeddings alone
    assert ModulationPool(model.cfg, size=2, kind="ia3").modulators.emb is None
    plain = IA3(model.cfg, embeds=False)
    perturb(plain)
    kw, _ = plain(model, b)
    embedded = lambda **kw: model(**b, **kw, return_hidden=True)[1][0]
    assert torch.equal(embedded(**kw), embedded())
