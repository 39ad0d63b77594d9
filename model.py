"""The Multi-Domain Decision Transformer (MDDT) of L2M (paper section 2.3, appendix 'MDDT').

One timestep is 9 tokens: state, RTG, 6 action tokens, reward; a context of 5 timesteps is 45 tokens.
The token before action token j (the RTG token for j = 1) predicts j's bin; acting decodes the task's
action dims one at a time with a KV cache. Imports nothing from the project.

Below the model: every fine-tuning method of sections 3.2-3.3 (LoRA, (IA)3, adapters, prompt-tuning,
prefix-tuning, P-tuning v2) and the two pools (the L2P prompt pool, the L2M modulation pool). Each is an
nn.Module called as `kwargs, aux = method(model, batch)`, giving the prompt / prefix / mod arguments of
`MDDT.forward` and `MDDT.act`; the MDDT itself is never changed.
"""
import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

TOKENS_PER_STEP = 9  # state, RTG, a_1..a_6, reward (appendix MDDT, 'Context representation')


class MinMaxTokenizer:
    """Min-max normalise to [0, 1], then split uniformly into n_bins (section 2.3)."""

    def __init__(self, n_bins=64, low=-1.0, high=1.0):
        self.n_bins, self.low, self.high = n_bins, low, high
        self.width = (high - low) / n_bins

    def encode(self, a):
        a = a.clamp(self.low, self.high)
        return ((a - self.low) / self.width).long().clamp_(0, self.n_bins - 1)  # a = high -> last bin

    def decode(self, bins):
        return self.low + (bins.float() + 0.5) * self.width  # bin centres: round trip error <= width/2


@dataclass
class Config:
    n_layer: int = 2
    n_head: int = 2
    n_embd: int = 64
    dropout: float = 0.2       # appendix 'Pre-training'
    context: int = 5           # timesteps (45 tokens)
    state_dim: int = 204       # the unified state space, zero-padded by the data stage
    act_dim: int = 6           # max action dims over all tasks; smaller tasks are padded
    n_bins: int = 64
    max_timestep: int = 1000   # DMControl episodes are 1000 steps, Meta-World 200
    action_head: str = "ce"    # 'ce': tokenized actions (MDDT); 'mse': continuous (single-domain DT)
    bias: bool = True
    embed_ln: bool = True      # LayerNorm over the embedded tokens, as the authors' HF Decision Transformer
    history_drop: float = 0.0  # training: chance that a past timestep's actions and reward are hidden (0: paper)


# The paper's four sizes (appendix 'Pre-training', table of MDDT variants) and small ones for CPUs.
SIZES = {
    "tiny": dict(n_layer=2, n_head=2, n_embd=64),
    "small": dict(n_layer=2, n_head=4, n_embd=128),  # sized for one CPU core and an hour (pretrain.py small)
    "40M": dict(n_layer=6, n_head=12, n_embd=768),
    "58M": dict(n_layer=8, n_head=12, n_embd=768),
    "102M": dict(n_layer=8, n_head=16, n_embd=1024),
    "200M": dict(n_layer=10, n_head=20, n_embd=1280),
}


def config_for(size, **overrides):
    if size not in SIZES:
        raise ValueError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)}")
    return Config(**{**SIZES[size], **overrides})


class Linear(nn.Linear):
    """nn.Linear with a per-sample hook, the one mechanism every weight-modulating method uses.

    `mod` maps this layer's name (e.g. 'blocks.0.attn.q') to a callable m(layer, x) -> y that replaces
    this layer's forward: it computes the frozen map as F.linear(x, layer.weight, layer.bias) and changes
    its input or output (LoRA eq. 1, (IA)3, adapters). Tensors inside m may carry a leading batch dim,
    so every sample of a batch can be modulated differently in one pass (the L2M pool, section 2.2).
    """
    name = ""  # set by MDDT.__init__

    def forward(self, x, mod=None):
        m = mod.get(self.name) if mod else None
        return super().forward(x) if m is None else m(self, x)


def dropout_mask(shape, p, dtype, device):
    """A dropout mask already scaled by 1 / (1 - p): 0 with probability p (to 1 / 65536), else 1 / (1 - p).
    Four 16-bit draws per 64-bit random integer: ~3x cheaper on a CPU than torch's Bernoulli sampler,
    which on a small model cost a third of every training step."""
    n = math.prod(shape)
    bits = torch.randint(-2 ** 62, 2 ** 62, ((n + 3) // 4,), dtype=torch.int64, device=device)
    keep = bits.view(torch.int16)[:n].view(shape) >= round(-32768 + p * 65536)
    return keep.to(dtype) * (1.0 / (1.0 - p))


class Dropout(nn.Module):
    """nn.Dropout with the mask of dropout_mask (same distribution, drawn from torch's RNG)."""

    def __init__(self, p):
        super().__init__()
        self.p = p

    def forward(self, x):
        if not self.training or self.p == 0:
            return x
        return x * dropout_mask(x.shape, self.p, x.dtype, x.device)


class Attention(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d, b = cfg.n_embd, cfg.bias
        # separate q/k/v (not one c_attn) so LoRA on query and value only wraps exactly those
        self.q, self.k, self.v, self.proj = Linear(d, d, b), Linear(d, d, b), Linear(d, d, b), Linear(d, d, b)
        self.n_head, self.dropout = cfg.n_head, cfg.dropout
        self.resid_drop = Dropout(cfg.dropout)

    def forward(self, x, mod=None, past=None, last_only=False, hide=None):
        """past: (k, v) each (B, n_head, S, head_dim) seen by every query: a prefix or a KV cache.
        last_only: the output of the last token alone (keys and values still of every token).
        hide: (B, L, L) bool, True where a query may not see a key (training only: history dropout)."""
        B, _, d = x.shape
        heads = lambda t: t.view(B, t.shape[1], self.n_head, d // self.n_head).transpose(1, 2)
        q = heads(self.q(x[:, -1:] if last_only else x, mod))
        k, v = heads(self.k(x, mod)), heads(self.v(x, mod))
        L = q.shape[2]
        if past is not None:
            k, v = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        S = k.shape[2]
        # causal among the L new tokens, all S - L earlier keys visible (bottom-right aligned mask);
        # a single new token sees everything, and without earlier keys is_causal takes the fast path
        mask = None if L == 1 or S == L else torch.ones(L, S, dtype=torch.bool, device=x.device).tril(S - L)
        if torch.is_grad_enabled():
            # training: attention written out. On a CPU its backward is ~10x faster than SDPA's (the flash
            # kernel's backward), and it takes the dropout on the probabilities with our fast mask
            att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(q.shape[-1]))
            causal = torch.ones(L, S, dtype=torch.bool, device=x.device).tril(S - L)
            if hide is not None:  # earlier keys (prefixes) are never hidden
                causal = causal & ~F.pad(hide, (S - L, 0))[:, None]
            att = F.softmax(att.masked_fill(~causal, -math.inf), dim=-1)
            if self.training and self.dropout > 0:
                att = att * dropout_mask(att.shape, self.dropout, att.dtype, att.device)
            y = att @ v
        else:  # acting: the fused kernel
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=(S == L and L > 1))
        y = y.transpose(1, 2).reshape(B, L, d)
        return self.resid_drop(self.proj(y, mod)), (k, v)


class MLP(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.fc = Linear(cfg.n_embd, 4 * cfg.n_embd, cfg.bias)
        self.proj = Linear(4 * cfg.n_embd, cfg.n_embd, cfg.bias)
        self.drop = Dropout(cfg.dropout)

    def forward(self, x, mod=None):
        return self.drop(self.proj(F.gelu(self.fc(x, mod)), mod))


class Block(nn.Module):
    """GPT-2 block: pre-LayerNorm attention and 4x GELU MLP, each with a residual."""

    def __init__(self, cfg):
        super().__init__()
        self.ln_1, self.attn = nn.LayerNorm(cfg.n_embd), Attention(cfg)
        self.ln_2, self.mlp = nn.LayerNorm(cfg.n_embd), MLP(cfg)

    def forward(self, x, mod=None, past=None, last_only=False, hide=None):
        a, kv = self.attn(self.ln_1(x), mod, past, last_only, hide)
        x = (x[:, -1:] if last_only else x) + a
        return x + self.mlp(self.ln_2(x), mod), kv


class MDDT(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg, d = cfg, cfg.n_embd
        self.tokenizer = MinMaxTokenizer(cfg.n_bins)
        self.state_emb = nn.Linear(cfg.state_dim, d)
        self.rtg_emb = nn.Linear(1, d)  # scalars are embedded, not discretised (appendix MDDT)
        self.rew_emb = nn.Linear(1, d)
        if cfg.action_head == "ce":
            self.act_emb = nn.Embedding(cfg.n_bins + 1, d)  # index n_bins = PAD for dims a task lacks
            self.head = nn.Linear(d, cfg.n_bins)  # shared across action dims
        elif cfg.action_head == "mse":
            self.act_emb = nn.Linear(1, d)  # continuous actions (appendix 'Single-domain DT')
            self.head = nn.Linear(d, 1)
        else:
            raise ValueError(f"action_head must be 'ce' or 'mse', not {cfg.action_head!r}")
        # The 9 tokens of a timestep share one timestep embedding and there is no other position
        # signal, so without this the 6 action tokens would not know which dim they are.
        self.dim_emb = nn.Embedding(cfg.act_dim, d)
        # 'we learn an embedding for each timestep and add this embedding to every embedded token'
        self.time_emb = nn.Embedding(cfg.max_timestep, d)
        # the authors' model (HF's Decision Transformer) normalises the embedded tokens before the trunk
        self.embed_ln = nn.LayerNorm(d) if cfg.embed_ln else nn.Identity()
        self.drop = Dropout(cfg.dropout)
        # Per-dim standardisation of the 204-dim state (identity unless the training stage sets it from the
        # data: pretrain.py --state-norm). Object and goal positions differ by centimetres between episodes;
        # a linear embedding initialised at std 0.02 barely sees that, so the model learns to copy its past
        # actions instead of reading the state. Buffers: saved with the weights, so every later stage acts on
        # the same scale.
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(d)
        for name, m in self.named_modules():
            if isinstance(m, Linear):
                m.name = name  # the key of this layer in `mod`
        self.apply(self._init_weights)
        for name, p in self.named_parameters():  # GPT-2: scale residual projections by 1/sqrt(2 n_layer)
            if name.endswith("proj.weight"):
                nn.init.normal_(p, 0.0, 0.02 / math.sqrt(2 * cfg.n_layer))

    def _init_weights(self, m):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, 0.0, 0.02)
        if isinstance(m, nn.Linear) and m.bias is not None:
            nn.init.zeros_(m.bias)

    # ---- embedding -------------------------------------------------------------------------------
    def embed_actions(self, actions, act_mask, dims=slice(None)):
        """actions (..., k) float in [-1, 1], act_mask (..., k) bool -> tokens (..., k, d) of dims `dims`."""
        if self.cfg.action_head == "ce":
            e = self.act_emb(self.tokenizer.encode(actions).masked_fill(~act_mask, self.cfg.n_bins))
        else:
            e = self.act_emb(actions.masked_fill(~act_mask, 0.0)[..., None])
        return e + self.dim_emb.weight[dims]

    def embed(self, states, actions, rewards, rtg, timesteps, act_mask, time=True):
        """-> (B, 9T, d) token embeddings after the embedding LayerNorm; state tokens are [:, 0::9]
        (the L2M query mean-pools them, section 2.2). time=False leaves out the timestep embedding."""
        B, T, _ = states.shape
        a = self.embed_actions(actions, act_mask[:, None, :].expand(B, T, -1))  # (B, T, 6, d)
        s = self.state_emb((states - self.state_mean) / self.state_std)
        x = torch.cat([s[:, :, None], self.rtg_emb(rtg[..., None])[:, :, None],
                       a, self.rew_emb(rewards[..., None])[:, :, None]], dim=2)
        if time:
            x = x + self.time_emb(timesteps)[:, :, None]
        return self.embed_ln(x.reshape(B, T * TOKENS_PER_STEP, -1))

    @torch.no_grad()
    def set_state_norm(self, mean, std):
        """mean, std (204,): the data's per-dim statistics; dims that never vary (padding) keep scale 1."""
        self.state_mean.copy_(torch.as_tensor(mean))
        self.state_std.copy_(torch.where(torch.as_tensor(std) > 1e-6, torch.as_tensor(std), 1.0))

    def trunk(self, x, mod=None, past=None, return_hidden=False, last_only=False, hide=None):
        """x (B, L, d) embedded tokens -> (ln_f output, per-layer (k, v), hidden states or None).
        past: per-layer (k, v) or None, visible to every token (prefixes or a KV cache).
        last_only: the output at the last token alone, (B, 1, d): its final block computes the queries,
        attention output and MLP of that token only (every other token just gives keys and values).
        hide: (B, L, L) keys each query may not see (history dropout), or None."""
        x = self.drop(x)
        hidden, kvs = [x] if return_hidden else None, []
        for i, block in enumerate(self.blocks):
            x, kv = block(x, mod, past[i] if past is not None else None, last_only and i == len(self.blocks) - 1,
                          hide)
            kvs.append(kv)
            if return_hidden:
                hidden.append(x)
        return self.ln_f(x), kvs, hidden

    def predict(self, h):
        """hidden (..., d) -> logits (..., n_bins) for 'ce', action in [-1, 1] (...,) for 'mse'."""
        out = self.head(h)
        return out if self.cfg.action_head == "ce" else torch.tanh(out[..., 0])

    # ---- training --------------------------------------------------------------------------------
    def forward(self, states, actions, rewards, rtg, timesteps, act_mask,
                prompt=None, prefix=None, mod=None, return_hidden=False):
        """Teacher-forced predictions for every action dim of every timestep.

        states (B, T, 204) float; actions (B, T, 6) float in [-1, 1] (padded dims: anything);
        rewards, rtg (B, T) float, ALREADY divided by the domain's reward scale (Meta-World 200,
        DMControl 100: the caller's job); timesteps (B, T) long < max_timestep; act_mask (B, 6) bool,
        True for the task's real action dims. T <= context.
        Hooks: prompt (B, P, d) tokens prepended to the input (prompt-tuning); prefix: list over layers
        of (k, v) each (B, n_head, P, head_dim) or None (prefix-tuning, P-tuning v2); mod: see Linear.
        Returns logits (B, T, 6, n_bins) ('mse': actions (B, T, 6)); with return_hidden also the
        n_layer + 1 hidden states (embedding output, then each block) (B, 9T, d), prompt removed.
        """
        B, T, _ = states.shape
        x = self.embed(states, actions, rewards, rtg, timesteps, act_mask)
        P = 0 if prompt is None else prompt.shape[1]
        if P:
            x = torch.cat([prompt, x], 1)  # gets the embedding dropout: the appendix's prompt dropout 0.2
        hide = None
        if self.training and self.cfg.history_drop > 0:
            hide = F.pad(self.history_mask(B, T, x.device), (P, 0, P, 0))
        h, _, hidden = self.trunk(x, mod, prefix, return_hidden, hide=hide)
        # the token before a_j predicts a_j: positions 1 (RTG) .. 6 (a_5) of each timestep
        pred = self.predict(h[:, P:].view(B, T, TOKENS_PER_STEP, -1)[:, :, 1:1 + self.cfg.act_dim])
        return (pred, [z[:, P:] for z in hidden]) if return_hidden else pred

    def history_mask(self, B, T, device):
        """History dropout (not in the paper; --history-drop): each earlier timestep, with probability
        history_drop, hides its action and reward tokens from every later timestep of the sequence, so a
        small model cannot predict the next action by copying the last one and must read the state.
        -> (B, 9T, 9T) bool, True = hidden. Its own timestep still sees them (a_j conditions on a_<j)."""
        n = T * TOKENS_PER_STEP
        step = torch.arange(n, device=device) // TOKENS_PER_STEP
        slot = torch.arange(n, device=device) % TOKENS_PER_STEP
        dropped = torch.rand(B, T, device=device) < self.cfg.history_drop           # (B, T)
        key_hidden = dropped[:, step] & (slot >= 2)                                  # (B, n): a_1..a_6, r
        later = step[:, None] > step[None, :]                                        # (n, n)
        return key_hidden[:, None, :] & later

    def loss(self, pred, actions, act_mask):
        """Mean CE (or MSE) over the valid action dims of all timesteps; padded dims get no gradient."""
        mask = act_mask[:, None, :].expand_as(actions)
        if self.cfg.action_head == "mse":
            return F.mse_loss(pred[mask], actions[mask])
        target = self.tokenizer.encode(actions).masked_fill(~mask, -100)  # -100: ignored by CE
        return F.cross_entropy(pred.flatten(0, 2), target.flatten(), ignore_index=-100)

    def configure_optimizer(self, weight_decay=0.01, lr=1e-4, betas=(0.9, 0.999), fused=True):
        """AdamW (appendix 'Pre-training'); decay only matmul weights, not biases, LayerNorms or
        embedding tables. Only trainable parameters, so fine-tuning can freeze the rest first."""
        emb = {id(m.weight) for m in self.modules() if isinstance(m, nn.Embedding)}
        params = [p for p in self.parameters() if p.requires_grad]
        decay = [p for p in params if p.dim() >= 2 and id(p) not in emb]
        no_decay = [p for p in params if p.dim() < 2 or id(p) in emb]
        groups = [dict(params=decay, weight_decay=weight_decay), dict(params=no_decay, weight_decay=0.0)]
        # fused: one kernel for all parameters (CPU and GPU), not a few small ops per tensor
        return torch.optim.AdamW(groups, lr=lr, betas=betas, fused=(fused and bool(params)) or None)

    # ---- acting ----------------------------------------------------------------------------------
    def _choose(self, out, greedy):
        """predict() output for one dim -> action values (B,): bin centre (greedy or sampled) or MSE value."""
        if self.cfg.action_head == "mse":
            return out
        bins = out.argmax(-1) if greedy else torch.multinomial(F.softmax(out.float(), -1), 1)[:, 0]
        return self.tokenizer.decode(bins)

    @torch.no_grad()
    def act(self, states, actions, rewards, rtg, timesteps, act_mask, greedy=True,
            prompt=None, prefix=None, mod=None, return_logits=False):
        """Actions (B, 6) for the last timestep of the context, all environments in one batch.

        Inputs as in forward, T <= context timesteps (at the start of an episode pass only the steps
        so far: there is no position signal but the timestep embedding, so a short context computes
        exactly what the first T steps of a full window would). The last timestep's actions and
        reward are unknown and ignored. Runs the trunk once over every token up to and including the
        current RTG token (9(T-1) + 2 = 38 for T = 5), caching keys and values, then feeds a_1..a_{k-1}
        one token at a time, k = the largest act_dim in the batch. Padded dims come back as 0.
        Call model.eval() first (dropout). return_logits: also (B, k, n_bins) ('mse': (B, k)).
        """
        B, T, _ = states.shape
        x = self.embed(states, actions, rewards, rtg, timesteps, act_mask)[:, :TOKENS_PER_STEP * (T - 1) + 2]
        if prompt is not None:
            x = torch.cat([prompt, x], 1)
        h, cache, _ = self.trunk(x, mod, prefix, last_only=True)  # only the RTG token's output is needed
        k, t_emb = int(act_mask.sum(1).max()), self.time_emb(timesteps[:, -1])[:, None]
        out, logits = torch.zeros(B, self.cfg.act_dim, device=states.device), []
        for j in range(k):
            logits.append(self.predict(h[:, -1]))
            out[:, j] = self._choose(logits[-1], greedy)
            if j + 1 < k:  # feed a_j (PAD where the task lacks dim j, as in training) to predict a_{j+1}
                e = self.embed_actions(out[:, j:j + 1], act_mask[:, j:j + 1], slice(j, j + 1))
                e = self.embed_ln(e + t_emb)
                h, cache, _ = self.trunk(e, mod, cache)
        out = out.masked_fill(~act_mask, 0.0)
        return (out, torch.stack(logits, 1)) if return_logits else out

    @torch.no_grad()
    def act_reference(self, states, actions, rewards, rtg, timesteps, act_mask, greedy=True,
                      prompt=None, prefix=None, mod=None, return_logits=False):
        """The slow way, as the authors' code: recompute the full context once per action dim.
        Same arguments and result as `act`; for tests and the KV-cache benchmark."""
        actions, rewards = actions.clone(), rewards.clone()
        actions[:, -1], rewards[:, -1] = 0.0, 0.0  # unknown yet; causality keeps them out of a_1..a_k
        k, logits = int(act_mask.sum(1).max()), []
        for j in range(k):
            pred = self(states, actions, rewards, rtg, timesteps, act_mask, prompt, prefix, mod)
            logits.append(pred[:, -1, j])
            actions[:, -1, j] = self._choose(logits[-1], greedy)
        out = actions[:, -1].masked_fill(~act_mask, 0.0)
        return (out, torch.stack(logits, 1)) if return_logits else out


def from_checkpoint(ckpt: dict) -> MDDT:
    """The MDDT of a checkpoint dict (pretrain.py's ckpt.pt or its bf16 export), in fp32."""
    model = MDDT(Config(**ckpt["config"]["model"]))
    model.load_state_dict({k: v.float() for k, v in ckpt["model"].items()})
    return model


def n_params(model_or_cfg):
    """Parameter count of a model, or of a Config without allocating it (built on the meta device)."""
    if isinstance(model_or_cfg, Config):
        with torch.device("meta"):
            model_or_cfg = MDDT(model_or_cfg)
    return sum(p.numel() for p in model_or_cfg.parameters())


# ---- fine-tuning methods (section 3.2, appendices 'Methods', 'Single-Task Fine-Tuning') --------------
# A method is called as `kwargs, aux = method(model, batch, task=None)`: kwargs go to model(**batch, **kwargs)
# and model.act(**batch, **kwargs); aux holds the pools' extra loss term and selected keys ({} otherwise).
# Only the method's parameters train (model.requires_grad_(False)); ft, ft-head and ft-last+head need no
# method, just requires_grad on the right part of the model. Every method here is position-wise or
# prepends fixed keys and values, so the KV cache of `act` stays exact.

LORA_TARGETS = {"q": "attn.q", "k": "attn.k", "v": "attn.v", "proj": "attn.proj",  # name -> layer in a block
                "fc": "mlp.fc", "mlp_proj": "mlp.proj"}


def lora_hook(A, B):
    """LoRA, eq. 1, h = W x + B A x, written for row vectors: x W + (x A) B. A (in, r) and B (r, out) shared
    by all samples, or per sample A (Bsz, in, r), B (Bsz, r, out); fold the scale alpha / r into B."""
    return lambda layer, x: F.linear(x, layer.weight, layer.bias) + (x @ A) @ B


def scale_output(s):  # (IA)3 on keys and values
    return lambda layer, x: F.linear(x, layer.weight, layer.bias) * s


def scale_input(s):  # (IA)3 on the MLP's inner activation = the input of mlp.proj
    return lambda layer, x: F.linear(x * s, layer.weight, layer.bias)


class LoRA(nn.Module):
    """LoRA (Hu et al. 2021, eq. 1) of rank r on `targets` in every block, scaled by alpha / r.

    Holds n sets of matrices: n = 1 for single-task fine-tuning; the L2M pool keeps one set per key.
    Default targets: query, value and the MLP (section 2.2). The authors' code modulates the MLP's
    'activation' with a 4d x 4d low-rank map on fc's output, h + h A B = x (W + W A B): a rank-r update
    of fc, the family LoRA on fc gives with r (d + 4d) instead of r (4d + 4d) parameters; we use that.
    """

    def __init__(self, cfg, rank=8, alpha=None, targets=("q", "v", "fc"), n=1):
        super().__init__()
        bad = set(targets) - set(LORA_TARGETS)
        if bad:
            raise ValueError(f"unknown LoRA targets {sorted(bad)}; choose from {', '.join(LORA_TARGETS)}")
        d, self.n_layer = cfg.n_embd, cfg.n_layer
        self.scale = (alpha or 2 * rank) / rank  # the authors' code: alpha = 2r, so rank sweeps keep the scale
        self.A, self.B = nn.ParameterDict(), nn.ParameterDict()
        for t in targets:
            fan_in, fan_out = 4 * d if t == "mlp_proj" else d, 4 * d if t == "fc" else d
            # A normal, B zero: no modulation at the start (section 2.2); std 1/sqrt(in), loralib's scale
            self.A[t] = nn.Parameter(torch.randn(n, cfg.n_layer, fan_in, rank) / math.sqrt(fan_in))
            self.B[t] = nn.Parameter(torch.zeros(n, cfg.n_layer, rank, fan_out))

    def mod(self, idx=None, keep=None):
        """Linear hooks: set 0 for every sample (idx None), or set idx[b] for sample b (idx (Bsz,) long),
        gathered in one index_select; keep (Bsz,) bool False = leave that sample unmodulated."""
        out = {}
        for t in self.A:
            A, B = self.A[t], self.B[t]
            if idx is None:
                A, B = A[0], B[0] * self.scale  # (n_layer, in, r): broadcast over the batch
            else:
                s = self.scale if keep is None else self.scale * keep.view(-1, 1, 1, 1)
                A, B = A.index_select(0, idx), B.index_select(0, idx) * s  # (Bsz, n_layer, in, r)
            for layer in range(self.n_layer):
                out[f"blocks.{layer}.{LORA_TARGETS[t]}"] = lora_hook(A[..., layer, :, :], B[..., layer, :, :])
        return out

    def forward(self, model=None, batch=None, task=None):
        return dict(mod=self.mod()), {}


class IA3(nn.Module):
    """(IA)3 (Liu et al. 2022): learned vectors scaling the keys, the values and the MLP's inner activation
    (after GELU), initialised to one, so the model is unchanged at the start. n sets as in LoRA."""

    def __init__(self, cfg, n=1):
        super().__init__()
        self.n_layer = cfg.n_layer
        self.k = nn.Parameter(torch.ones(n, cfg.n_layer, cfg.n_embd))
        self.v = nn.Parameter(torch.ones(n, cfg.n_layer, cfg.n_embd))
        self.ff = nn.Parameter(torch.ones(n, cfg.n_layer, 4 * cfg.n_embd))

    def mod(self, idx=None, keep=None):
        """As LoRA.mod."""
        def pick(p):  # -> (n_layer, dim) shared, or (Bsz, 1, n_layer, dim) per sample (1: every token)
            if idx is None:
                return p[0]
            p = p.index_select(0, idx)[:, None]
            return p if keep is None else torch.where(keep.view(-1, 1, 1, 1), p, 1.0)
        k, v, ff = pick(self.k), pick(self.v), pick(self.ff)
        out = {}
        for layer in range(self.n_layer):
            out[f"blocks.{layer}.attn.k"] = scale_output(k[..., layer, :])
            out[f"blocks.{layer}.attn.v"] = scale_output(v[..., layer, :])
            out[f"blocks.{layer}.mlp.proj"] = scale_input(ff[..., layer, :])
        return out

    def forward(self, model=None, batch=None, task=None):
        return dict(mod=self.mod()), {}


class Adapter(nn.Module):
    """Houlsby et al. 2019: down-projection, nonlinearity (GELU, the trunk's), up-projection and a skip
    connection. A Linear hook on a sublayer's output projection: it acts before the residual add (and the
    sublayer's dropout). The up-projection starts at zero: the identity at the start."""

    def __init__(self, d, bottleneck):
        super().__init__()
        self.down, self.up = nn.Linear(d, bottleneck), nn.Linear(bottleneck, d)
        nn.init.normal_(self.down.weight, 0.0, 0.02)
        nn.init.zeros_(self.down.bias)
        nn.init.zeros_(self.up.weight)
        nn.init.zeros_(self.up.bias)

    def forward(self, layer, x):
        y = F.linear(x, layer.weight, layer.bias)
        return y + self.up(F.gelu(self.down(y)))


class Adapters(nn.Module):
    """Two adapters per block, after the attention and after the MLP sublayer (appendix 'Methods'),
    bottleneck d / reduction, reduction 16 (appendix 'Single-Task Fine-Tuning')."""

    def __init__(self, cfg, reduction=16):
        super().__init__()
        self.names = [f"blocks.{i}.{s}" for i in range(cfg.n_layer) for s in ("attn.proj", "mlp.proj")]
        self.adapters = nn.ModuleList(Adapter(cfg.n_embd, max(cfg.n_embd // reduction, 1)) for _ in self.names)

    def forward(self, model=None, batch=None, task=None):
        return dict(mod=dict(zip(self.names, self.adapters))), {}


class Prompt(nn.Module):
    """n learned prompts of `length` tokens (n = 1 single-task; the L2P pool keeps one per key), used as
    input tokens (PromptTuning), key/value prefixes of the first layer (PrefixTuning) or of every layer
    (PTuningV2). Initialised N(0, 0.02), the scale the model's own embeddings start from.
    Prompt dropout (0.2, appendix): prompt tokens pass the model's embedding dropout like every input token
    (MDDT.trunk; keep the model in train mode), so only prefixes, which enter attention directly, get their own.
    """
    where = "input"  # 'input': prompt tokens; 'first' / 'every': key/value prefixes of the first / every layer

    def __init__(self, cfg, length=25, n=1, dropout=0.2):
        super().__init__()
        self.n_layer, self.n_head = cfg.n_layer, cfg.n_head
        layers = {"input": 0, "first": 1, "every": cfg.n_layer}[self.where]
        shape = (n, length, cfg.n_embd) if not layers else (n, layers, 2, length, cfg.n_embd)  # 2: key, value
        self.p = nn.Parameter(torch.randn(shape) * 0.02)
        self.drop = Dropout(dropout if layers else 0.0)

    def tokens(self, idx):
        """idx (B, k) prompt indices -> forward kwargs with the k prompts concatenated (k * length tokens)."""
        p = self.drop(self.p[idx])  # (B, k, length, d) or (B, k, layers, 2, length, d)
        if p.dim() == 4:
            return dict(prompt=p.flatten(1, 2))
        B, k, layers, _, length, d = p.shape
        p = p.permute(2, 3, 0, 1, 4, 5).reshape(layers, 2, B, k * length, self.n_head, d // self.n_head)
        p = p.transpose(3, 4)  # (layers, key/value, B, n_head, k * length, head_dim)
        return dict(prefix=[(p[i, 0], p[i, 1]) for i in range(layers)] + [None] * (self.n_layer - layers))

    def forward(self, model, batch, task=None):
        idx = torch.zeros(batch["states"].shape[0], 1, dtype=torch.long, device=self.p.device)
        return self.tokens(idx), {}


class PromptTuning(Prompt):  # Lester et al. 2021: learned tokens prepended to the input
    where = "input"


class PrefixTuning(Prompt):  # Li & Liang 2021: learned key/value prefixes, first layer only (appendix 'Methods')
    where = "first"


class PTuningV2(Prompt):  # Liu et al. 2021: key/value prefixes in every layer
    where = "every"


# ---- pools: L2P (Wang et al. 2022) and L2M (section 2.2, appendix 'Continual Fine-Tuning') --------------
QUERY_SLOTS = {"state": [0], "rtg": [1], "action": list(range(2, 8)), "reward": [8]}  # places in a timestep


class KeyPool(nn.Module):
    """Learned keys, the query and key selection that the L2P prompt pool and the L2M modulation pool share.

    Query q_t (eq. 2): mean over the last `history` timesteps of the `token` tokens ('state', the paper's;
    'rtg', 'action', 'reward' or '+'-joined, e.g. 'state+rtg') of the frozen model at `layer` (0: the
    embedding layer, i: block i's output; appendix 'Query Representation Ablations'). Keys >= size are
    'identity' keys: they mean no modulation (task-agnostic retention, section 3.3).
    Training loop: add aux['loss'] to the CE, call update_counts(aux['idx']) every step and freeze_counts()
    at the end of each task; the pool's own train()/eval() switches the count penalty.
    """

    def __init__(self, cfg, size, top_k=1, lam=0.5, token="state", layer=0, history=None, n_identity=0, keys=True):
        super().__init__()
        bad = set(token.split("+")) - set(QUERY_SLOTS)
        if bad or not 0 <= layer <= cfg.n_layer:
            raise ValueError(f"query token must join {', '.join(QUERY_SLOTS)} with '+', layer be 0..{cfg.n_layer}")
        self.size, self.top_k, self.lam, self.layer = size, top_k, lam, layer
        self.history = history or cfg.context
        self.slots = [s for t in token.split("+") for s in QUERY_SLOTS[t]]
        K = size + n_identity
        self.keys = nn.Parameter(torch.empty(K, cfg.n_embd).uniform_(-1, 1)) if keys else None  # U(-1, 1)
        self.register_buffer("identity", torch.arange(K) >= size)
        self.register_buffer("counts", torch.zeros(K))  # n(k_i), selections while training (update_counts)
        self.register_buffer("frozen", torch.zeros(K))  # n(k_i) at the end of the previous task (freeze_counts)

    @torch.no_grad()  # stopgrad(q_t), eq. 4: the query comes from the frozen model and trains nothing
    def query(self, model, batch):
        B, T = batch["timesteps"].shape
        if self.layer == 0:
            # the embedding layer without the timestep embedding (the authors' code keeps it): route by which
            # task the states show, not by how far into the episode they are
            x = model.embed(**batch, time=False).view(B, T, TOKENS_PER_STEP, -1)
        else:  # one extra pass of the frozen model, unmodulated and without dropout
            was_training = model.training
            x = model.eval()(**batch, return_hidden=True)[1][self.layer].view(B, T, TOKENS_PER_STEP, -1)
            model.train(was_training)
        w = torch.zeros(T, TOKENS_PER_STEP, device=x.device)
        w[-self.history:, self.slots] = 1
        w[-1, 2:] = 0  # the last step's actions and reward: the targets in training, unknown while acting
        return (x * w[..., None]).sum((1, 2)) / w.sum().clamp(min=1)

    def select(self, q, among=None):
        """(B, top_k) indices of the best keys by cosine similarity; while training divided by the selection
        counts up to the previous task (eq. 3) so a new task takes fresh keys; acting: similarity alone.
        among: the keys that compete: 'tasks' (default while training), 'identity' (training the identity
        keys on pre-training data), 'all' (default while acting)."""
        with torch.autocast(q.device.type, enabled=False):  # a discrete choice: keep bf16 out of it
            sim = F.normalize(q.float(), dim=-1) @ F.normalize(self.keys.float(), dim=-1).T  # (B, K)
        if self.training:
            # as the authors' code, shift the cosine to [0, 1] first: a negative similarity would gain from a
            # large count; n + 1 keeps never-selected keys finite and still ranked by similarity
            sim = (1 + sim) / 2 / (1 + self.frozen)
        among = among or ("tasks" if self.training else "all")
        allowed = {"tasks": ~self.identity, "identity": self.identity, "all": torch.ones_like(self.identity)}[among]
        return sim.masked_fill(~allowed, -math.inf).topk(self.top_k, dim=-1).indices

    def route(self, model, batch, among=None):
        q = self.query(model, batch)
        idx = self.select(q, among)
        # pull the selected keys toward the query: L2P's surrogate loss, the key term of eq. 4 (lambda 0.5);
        # 1 - cos has the gradient of -cos and reads as a distance
        cos = F.cosine_similarity(q[:, None], self.keys[idx], dim=-1)  # (B, top_k)
        return idx, dict(loss=self.lam * (1 - cos).sum(1).mean(), idx=idx)

    @torch.no_grad()
    def update_counts(self, idx):
        self.counts += torch.bincount(idx.flatten(), minlength=len(self.counts))

    def freeze_counts(self):  # end of a task: its selections penalise the keys from the next task on
        self.frozen.copy_(self.counts)


class ModulationPool(KeyPool):
    """L2M (section 2.2): `size` keys (30), each with its own modulator, LoRA matrices (kind 'lora', rank 8,
    on `targets` of every block) or (IA)3 vectors ('ia3', appendix 'Alternative Modulators'). Each sample
    is modulated by its best key's modulator (eq. 3); a batch may mix modulators, all in one pass.
    oracle: L2M-oracle, the modulator is the task index (pass task; size = number of tasks; no keys).
    n_identity: extra keys meaning 'no modulation' (task-agnostic retention): train them on pre-training
    data with among='identity' (only the key loss reaches them); acting, all keys compete.
    """

    def __init__(self, cfg, size=30, kind="lora", rank=8, alpha=None, targets=("q", "v", "fc"), oracle=False,
                 n_identity=0, **query):
        super().__init__(cfg, size, n_identity=n_identity, keys=not oracle, **query)
        if kind not in ("lora", "ia3"):
            raise ValueError(f"modulator kind must be 'lora' or 'ia3', not {kind!r}")
        self.oracle = oracle
        self.modulators = LoRA(cfg, rank, alpha, targets, n=size) if kind == "lora" else IA3(cfg, n=size)

    def forward(self, model, batch, task=None, among=None):
        """-> (dict(mod=...), aux): aux['loss'] the key term of eq. 4, aux['idx'] (B, 1) the selected keys."""
        if self.oracle:
            if task is None:
                raise ValueError("l2m-oracle routes by the task index: pass task, a (B,) long tensor")
            idx, aux = task[:, None], dict(idx=task[:, None])
        else:
            idx, aux = self.route(model, batch, among)
        j = idx[:, 0]
        return dict(mod=self.modulators.mod(j.clamp(max=self.size - 1), keep=~self.identity[j])), aux


class PromptPool(KeyPool):
    """L2P, the paper's baseline (section 3.3): `size` keys (100), each with a prompt of `length` tokens (5);
    a sample uses the concatenated prompts of its top_k keys (5 x 5 = 25 tokens) as prompt-tuning tokens
    (kind 'pt': L2P-PT, the original L2P), first-layer prefixes ('pret') or every-layer prefixes ('pv2')."""

    def __init__(self, cfg, kind="pt", size=100, length=5, top_k=5, dropout=0.2, **query):
        super().__init__(cfg, size, top_k=top_k, **query)
        kinds = {"pt": PromptTuning, "pret": PrefixTuning, "pv2": PTuningV2}
        if kind not in kinds:
            raise ValueError(f"L2P kind must be one of {', '.join(kinds)}, not {kind!r}")
        self.prompts = kinds[kind](cfg, length, n=size, dropout=dropout)

    def forward(self, model, batch, task=None):
        idx, aux = self.route(model, batch)
        return self.prompts.tokens(idx), aux


METHODS = {  # name -> constructor(cfg, **options); the names finetune.py and continual.py accept
    "lora": LoRA, "ia3": IA3, "adapters": Adapters,
    "prompt-tuning": PromptTuning, "prefix-tuning": PrefixTuning, "p-tuning-v2": PTuningV2,
    "l2p-pt": lambda cfg, **kw: PromptPool(cfg, "pt", **kw),
    "l2p-pret": lambda cfg, **kw: PromptPool(cfg, "pret", **kw),
    "l2p-pv2": lambda cfg, **kw: PromptPool(cfg, "pv2", **kw),
    "l2m": ModulationPool,
    "l2m-oracle": lambda cfg, n_tasks, **kw: ModulationPool(cfg, n_tasks, oracle=True, **kw),
}


def trainable_params(model, method=None):
    """-> (trainable, total): the model's parameters with requires_grad plus all of the method's, and base +
    method. trainable / total is the fraction of parameters trained (section 3.2, Figure 'params vs score')."""
    extra = sum(p.numel() for p in method.parameters()) if method is not None else 0
    return sum(p.numel() for p in model.parameters() if p.requires_grad) + extra, n_params(model) + extra
