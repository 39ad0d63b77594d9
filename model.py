"""The Multi-Domain Decision Transformer (MDDT) of L2M (paper section 2.3, appendix 'MDDT').

One timestep is 9 tokens: state, RTG, 6 action tokens, reward; a context of 5 timesteps is 45
tokens. The token before action token j (the RTG token for j = 1) predicts j's bin; acting decodes
the task's action dims one at a time with a KV cache. action_head='mse' is the appendix's
single-domain DT instead: one continuous action token, 4 tokens a timestep. Imports nothing from
the project.

Below the model: every fine-tuning method of sections 3.2-3.3 (LoRA, (IA)3, adapters,
prompt-tuning, prefix-tuning, P-tuning v2) and the two pools (the L2P prompt pool, the L2M
modulation pool). Each is an nn.Module called as `kwargs, aux = method(model, batch, task)`, giving
the prompt / prefix / mod arguments of `MDDT.forward` and `MDDT.act`; the MDDT itself is never
changed.
"""
import math
import re
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


class MinMaxTokenizer:
    """Min-max normalise to [0, 1], then split uniformly into n_bins (section 2.3)."""

    def __init__(self, n_bins=64, low=-1.0, high=1.0):
        self.n_bins, self.low, self.high = n_bins, low, high
        self.width = (high - low) / n_bins

    def encode(self, a):
        a = a.clamp(self.low, self.high)
        bins = ((a - self.low) / self.width).long()
        return bins.clamp_(0, self.n_bins - 1)  # a = high -> last bin

    def decode(self, bins):
        # bin centres: round trip error <= width / 2
        return self.low + (bins.float() + 0.5) * self.width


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
    action_head: str = "ce"    # 'ce': tokenized actions (MDDT); 'mse': continuous (single-domain)
    bias: bool = True
    embed_ln: bool = True      # LayerNorm over the embedded tokens, as the authors' HF DT
    history_drop: float = 0.0  # training: chance a past step's actions, reward are hidden (paper 0)

    @property
    def slots(self):
        """Token type -> its places in a timestep. 'ce': one action token per dim (appendix MDDT,
        'Context representation'); 'mse': one for the whole action (appendix 'Single-domain DT on
        Meta-World'; the authors' continuous DT with rewards: state, RTG, action, reward)."""
        n = self.act_dim if self.action_head == "ce" else 1
        return {"state": [0], "rtg": [1], "action": list(range(2, 2 + n)), "reward": [2 + n]}

    @property
    def tokens_per_step(self):
        return 3 + len(self.slots["action"])


# The MDDT's values, for code that only handles it; any config: cfg.tokens_per_step, cfg.slots.
TOKENS_PER_STEP = Config().tokens_per_step  # 9
TOKEN_TYPES = list(Config().slots)  # state, rtg, action, reward: the (IA)3 embedding vectors' order

# The paper's four sizes (appendix 'Pre-training', table of MDDT variants) and small ones for CPUs.
SIZES = {
    "tiny": dict(n_layer=2, n_head=2, n_embd=64),
    "small": dict(n_layer=2, n_head=4, n_embd=128),  # the earlier small base's (LxW for others)
    "40M": dict(n_layer=6, n_head=12, n_embd=768),
    "58M": dict(n_layer=8, n_head=12, n_embd=768),
    "102M": dict(n_layer=8, n_head=16, n_embd=1024),
    "200M": dict(n_layer=10, n_head=20, n_embd=1280),
}


def size_of(size: str) -> dict:
    """SIZES[size], or 'LxW' (e.g. 4x256): L layers W wide, heads of 32 dims (the small ones')."""
    if size in SIZES:
        return SIZES[size]
    m = re.fullmatch(r"(\d+)x(\d+)", size)
    if not m or int(m[1]) < 1 or int(m[2]) < 32 or int(m[2]) % 32:
        raise ValueError(f"unknown model size {size!r}; choose one of {', '.join(SIZES)} or "
                         "LxW (layers x width, the width a multiple of 32), e.g. 4x256")
    return dict(n_layer=int(m[1]), n_head=int(m[2]) // 32, n_embd=int(m[2]))


def config_for(size, **overrides):
    return Config(**{**size_of(size), **overrides})


class ModulatedLinear(nn.Linear):
    """nn.Linear with a per-sample hook, the one mechanism every weight-modulating method uses:
    `mod[self.name]`, if present, is a callable m(layer, x) -> y that replaces the forward (LoRA
    eq. 1, (IA)3, adapters); its tensors may carry a leading batch dim, so each sample of a batch
    can be modulated differently (the L2M pool, section 2.2). mod['embed'] is (IA)3's scaling of
    the embedded tokens (MDDT.embed)."""
    name = ""  # set by MDDT.__init__

    def forward(self, x, mod=None):
        m = mod.get(self.name) if mod else None
        return super().forward(x) if m is None else m(self, x)


def dropout_mask(shape, p, dtype, device):
    """A dropout mask already scaled by 1 / (1 - p): 0 with probability p (to 1 / 65536), else
    1 / (1 - p). Four 16-bit draws per 64-bit random integer: on a CPU several times cheaper than
    torch's Bernoulli sampler, a large part of a small model's training step."""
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
        self.q, self.k, self.v = (ModulatedLinear(d, d, b) for _ in range(3))
        self.proj = ModulatedLinear(d, d, b)
        self.n_head, self.dropout = cfg.n_head, cfg.dropout
        self.resid_drop = Dropout(cfg.dropout)

    def forward(self, x, mod=None, past=None, last_only=False, hide=None):
        """x (B, L, d). past: (k, v) each (B, n_head, S, head_dim) seen by every query: a prefix or
        a KV cache. last_only: the output of the last token alone (keys and values still of every
        token). hide: (B, L, L) bool, True where a query may not see a key (training only: history
        dropout)."""
        B, _, d = x.shape
        heads = lambda t: t.view(B, t.shape[1], self.n_head, d // self.n_head).transpose(1, 2)
        q = heads(self.q(x[:, -1:] if last_only else x, mod))
        k, v = heads(self.k(x, mod)), heads(self.v(x, mod))
        L = q.shape[2]
        if past is not None:
            k, v = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        S = k.shape[2]
        # causal among the L new tokens, all S - L earlier keys visible (bottom-right aligned);
        # a single new token sees everything, and without earlier keys is_causal is the fast path
        causal = torch.ones(L, S, dtype=torch.bool, device=x.device).tril(S - L)
        if torch.is_grad_enabled():
            # training: attention written out. On a CPU its backward is far faster than SDPA's
            # (the flash kernel's), and it takes the dropout on the probabilities with our mask
            att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(q.shape[-1]))
            if hide is not None:  # earlier keys (prefixes) are never hidden
                causal = causal & ~F.pad(hide, (S - L, 0))[:, None]
            att = F.softmax(att.masked_fill(~causal, -math.inf), dim=-1)
            if self.training and self.dropout > 0:
                att = att * dropout_mask(att.shape, self.dropout, att.dtype, att.device)
            y = att @ v
        else:  # acting: the fused kernel
            mask = None if L == 1 or S == L else causal
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                               is_causal=(S == L and L > 1))
        y = y.transpose(1, 2).reshape(B, L, d)
        return self.resid_drop(self.proj(y, mod)), (k, v)


class MLP(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.fc = ModulatedLinear(cfg.n_embd, 4 * cfg.n_embd, cfg.bias)
        self.proj = ModulatedLinear(4 * cfg.n_embd, cfg.n_embd, cfg.bias)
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


def safe_std(std):
    """The std a state dim is divided by: dims that never vary (padding) keep scale 1."""
    std = torch.as_tensor(std)
    return torch.where(std > 1e-6, std, 1.0)


class MDDT(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg, d = cfg, cfg.n_embd
        self.tokenizer = MinMaxTokenizer(cfg.n_bins)
        self.state_emb = nn.Linear(cfg.state_dim, d)
        self.rtg_emb = nn.Linear(1, d)  # scalars are embedded, not discretised (appendix MDDT)
        self.rew_emb = nn.Linear(1, d)
        if cfg.action_head == "ce":
            self.act_emb = nn.Embedding(cfg.n_bins + 1, d)  # index n_bins = PAD for absent dims
            self.head = nn.Linear(d, cfg.n_bins)  # shared across action dims
            # The 9 tokens of a timestep share one timestep embedding and there is no other
            # position signal, so without this the 6 action tokens would not know their dim.
            self.dim_emb = nn.Embedding(cfg.act_dim, d)
        elif cfg.action_head == "mse":
            # one token of the whole (padded) action, one continuous prediction per step, as the
            # authors' continuous DT (HF's: a Linear over the action vector, tanh on the output)
            self.act_emb = nn.Linear(cfg.act_dim, d)
            self.head = nn.Linear(d, cfg.act_dim)
        else:
            raise ValueError(f"action_head must be 'ce' or 'mse', not {cfg.action_head!r}")
        # 'we learn an embedding for each timestep and add this embedding to every embedded token'
        self.time_emb = nn.Embedding(cfg.max_timestep, d)
        # the authors' model (HF's Decision Transformer) normalises the embedded tokens
        self.embed_ln = nn.LayerNorm(d) if cfg.embed_ln else nn.Identity()
        self.drop = Dropout(cfg.dropout)
        # Per-dim standardisation of the 204-dim state (identity unless the training stage sets it
        # from the data: pretrain.py --state-norm). Object and goal positions differ by centimetres
        # between episodes; a linear embedding initialised at std 0.02 barely sees that, so the
        # model learns to copy its past actions instead of reading the state. Buffers: saved with
        # the weights, so every later stage acts on the same scale.
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(d)
        # the TOKEN_TYPES index of each place in a timestep: (IA)3's embedding factors
        self.slot_type = [i for i, places in enumerate(cfg.slots.values()) for _ in places]
        for name, m in self.named_modules():
            if isinstance(m, ModulatedLinear):
                m.name = name  # the key of this layer in `mod`
        self.apply(self._init_weights)
        for name, p in self.named_parameters():  # GPT-2: residual projections by 1/sqrt(2 n_layer)
            if name.endswith("proj.weight"):
                nn.init.normal_(p, 0.0, 0.02 / math.sqrt(2 * cfg.n_layer))

    def _init_weights(self, m):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, 0.0, 0.02)
        if isinstance(m, nn.Linear) and m.bias is not None:
            nn.init.zeros_(m.bias)

    # ---- embedding -----------------------------------------------------------------------------
    def embed_actions(self, actions, act_mask, dims=slice(None)):
        """actions (..., k) float in [-1, 1], act_mask (..., k) bool -> action tokens: 'ce'
        (..., k, d), one per dim (`dims`: which of the 6 they are); 'mse' (..., 1, d), one for
        all 6 dims, padded dims zeroed."""
        if self.cfg.action_head == "mse":
            return self.act_emb(actions.masked_fill(~act_mask, 0.0))[..., None, :]
        e = self.act_emb(self.tokenizer.encode(actions).masked_fill(~act_mask, self.cfg.n_bins))
        return e + self.dim_emb.weight[dims]

    def embed(self, states, actions, rewards, rtg, timesteps, act_mask, time=True, mod=None):
        """Inputs as in forward -> (B, T * tokens_per_step, d) token embeddings after the embedding
        LayerNorm, each token type at cfg.slots (the L2M query mean-pools the state tokens,
        section 2.2). time=False leaves out the timestep embedding; mod['embed']: see
        ModulatedLinear; mod['state_norm']: (mean, std), each (B, 1, state_dim), standardise the
        states in place of the base's scale (ModulationPool's task_stats); mod['state_clip']: C,
        clip the standardised states to [-C, C] (KeyPool's query_clip)."""
        B, T, _ = states.shape
        a = self.embed_actions(actions, act_mask[:, None, :].expand(B, T, -1))  # (B, T, 6 or 1, d)
        # the state scale: the base's, or per sample the one of its L2M key (mod['state_norm'])
        mean, std = (mod or {}).get("state_norm", (self.state_mean, self.state_std))
        z = (states - mean) / std
        if (mod or {}).get("state_clip"):   # the L2M query's --query-clip (KeyPool)
            z = z.clamp(-mod["state_clip"], mod["state_clip"])
        s = self.state_emb(z)[:, :, None]
        g = self.rtg_emb(rtg[..., None])[:, :, None]
        r = self.rew_emb(rewards[..., None])[:, :, None]
        x = torch.cat([s, g, a, r], dim=2)  # (B, T, tokens_per_step, d)
        if time:
            x = x + self.time_emb(timesteps)[:, :, None]
        if mod and "embed" in mod:
            x = x * mod["embed"][..., self.slot_type, :]
        return self.embed_ln(x.flatten(1, 2))

    @torch.no_grad()
    def set_state_norm(self, mean, std):
        """mean, std (204,): the data's per-dim statistics; dims that never vary (padding) keep
        scale 1."""
        self.state_mean.copy_(torch.as_tensor(mean))
        self.state_std.copy_(safe_std(std))

    def trunk(self, x, mod=None, past=None, return_hidden=False, last_only=False, hide=None):
        """x (B, L, d) embedded tokens -> (ln_f output, per-layer (k, v), hidden states or None).
        past: per-layer (k, v) or None, visible to every token (prefixes or a KV cache).
        last_only: the output at the last token alone, (B, 1, d): its final block computes the
        queries, attention output and MLP of that token only (every other token just gives keys
        and values). hide: (B, L, L) keys each query may not see (history dropout), or None."""
        x = self.drop(x)
        hidden, kvs = [x] if return_hidden else None, []
        for i, block in enumerate(self.blocks):
            last = last_only and i == len(self.blocks) - 1
            x, kv = block(x, mod, past[i] if past is not None else None, last, hide)
            kvs.append(kv)
            if return_hidden:
                hidden.append(x)
        return self.ln_f(x), kvs, hidden

    def predict(self, h):
        """hidden (..., d) -> logits (..., n_bins) for 'ce', actions (..., 6) in [-1, 1] for
        'mse'."""
        out = self.head(h)
        return out if self.cfg.action_head == "ce" else torch.tanh(out)

    # ---- training ------------------------------------------------------------------------------
    def forward(self, states, actions, rewards, rtg, timesteps, act_mask,
                prompt=None, prefix=None, mod=None, return_hidden=False):
        """Teacher-forced predictions for every action dim of every timestep.

        states (B, T, 204) float; actions (B, T, 6) float in [-1, 1] (padded dims: anything);
        rewards, rtg (B, T) float, ALREADY divided by the domain's reward scale (Meta-World 200,
        DMControl 100: the caller's job); timesteps (B, T) long < max_timestep; act_mask (B, 6)
        bool, True for the task's real action dims. T <= context.
        Hooks: prompt (B, P, d) tokens prepended to the input (prompt-tuning); prefix: list over
        layers of (k, v) each (B, n_head, P, head_dim) or None (prefix-tuning, P-tuning v2); mod:
        see ModulatedLinear. Returns logits (B, T, 6, n_bins) ('mse': actions (B, T, 6)); with
        return_hidden also the n_layer + 1 hidden states (embedding output, then each block)
        (B, T * tokens_per_step, d), prompt removed.
        """
        B, T, _ = states.shape
        x = self.embed(states, actions, rewards, rtg, timesteps, act_mask, mod=mod)
        P = 0 if prompt is None else prompt.shape[1]
        if P:
            x = torch.cat([prompt, x], 1)  # the embedding dropout is the appendix's prompt dropout
        hide = None
        if self.training and self.cfg.history_drop > 0:
            hide = F.pad(self.history_mask(B, T, x.device), (P, 0, P, 0))
        h, _, hidden = self.trunk(x, mod, prefix, return_hidden, hide=hide)
        # the token before each action token predicts it: RTG -> a_1, a_j -> a_{j+1} ('mse': RTG ->
        # the whole action)
        n_act = len(self.cfg.slots["action"])
        h = h[:, P:].view(B, T, self.cfg.tokens_per_step, -1)[:, :, 1:1 + n_act]
        pred = self.predict(h)  # (B, T, 6, n_bins) or 'mse' (B, T, 1, 6)
        pred = pred if self.cfg.action_head == "ce" else pred[:, :, 0]
        return (pred, [z[:, P:] for z in hidden]) if return_hidden else pred

    def history_mask(self, B, T, device):
        """History dropout (not in the paper; --history-drop): each earlier timestep, with
        probability history_drop, hides its action and reward tokens from every later timestep of
        the sequence, so a small model cannot predict the next action by copying the last one and
        must read the state. -> (B, nT, nT) bool, True = hidden, n = tokens_per_step. Its own
        timestep still sees them (a_j conditions on a_<j)."""
        n = self.cfg.tokens_per_step
        step = torch.arange(n * T, device=device) // n
        slot = torch.arange(n * T, device=device) % n
        dropped = torch.rand(B, T, device=device) < self.cfg.history_drop  # (B, T)
        key_hidden = dropped[:, step] & (slot >= 2)  # (B, nT): the actions and the reward
        later = step[:, None] > step[None, :]  # (nT, nT)
        return key_hidden[:, None, :] & later

    def loss(self, pred, actions, act_mask):
        """pred: forward's output; actions (B, T, 6); act_mask (B, 6). Mean CE ('mse': MSE) over
        the valid action dims of all timesteps; padded dims get no gradient."""
        mask = act_mask[:, None, :].expand_as(actions)
        if self.cfg.action_head == "mse":
            return F.mse_loss(pred[mask], actions[mask])
        target = self.tokenizer.encode(actions).masked_fill(~mask, -100)  # -100: ignored by CE
        return F.cross_entropy(pred.flatten(0, 2), target.flatten(), ignore_index=-100)

    def configure_optimizer(self, weight_decay=0.01, lr=1e-4, betas=(0.9, 0.999), fused=True):
        """AdamW (appendix 'Pre-training'). As the authors' optimizer groups (minGPT's, which
        spare biases, LayerNorms, embedding tables and bare nn.Parameters), weight decay reaches
        only the weights of the MDDT's own nn.Linear layers: the state, RTG, reward ('mse': and
        action) embeddings, every block's q, k, v, proj, fc, mlp.proj, and the head. Nothing a
        fine-tuning method attaches as `self.peft` decays: LoRA's matrices, prompts and keys would
        shrink towards 0 (in a pool even while unselected), (IA)3's vectors towards 0 instead of
        their identity 1; adapters neither (the authors' rule would decay their Linear weights).
        Only trainable parameters, so fine-tuning can freeze the rest first."""
        own = (m for name, m in self.named_modules() if name.split(".")[0] != "peft")
        linear = {id(m.weight) for m in own if isinstance(m, nn.Linear)}
        params = [p for p in self.parameters() if p.requires_grad]
        groups = [dict(params=[p for p in params if id(p) in linear], weight_decay=weight_decay),
                  dict(params=[p for p in params if id(p) not in linear], weight_decay=0.0)]
        # fused: one kernel for all parameters (CPU and GPU), not a few small ops per tensor
        return torch.optim.AdamW(groups, lr=lr, betas=betas, fused=(fused and bool(params)) or None)

    # ---- acting --------------------------------------------------------------------------------
    def _choose(self, logits, greedy):
        """logits (B, n_bins) of one dim -> action values (B,): bin centre, greedy or sampled."""
        probs = F.softmax(logits.float(), -1)
        bins = logits.argmax(-1) if greedy else torch.multinomial(probs, 1)[:, 0]
        return self.tokenizer.decode(bins)

    @torch.no_grad()
    def act(self, states, actions, rewards, rtg, timesteps, act_mask, greedy=True,
            prompt=None, prefix=None, mod=None, return_logits=False):
        """Actions (B, 6) for the last timestep of the context, all environments in one batch.

        Inputs as in forward, T <= context timesteps (at the start of an episode pass only the
        steps so far: there is no position signal but the timestep embedding, so a short context
        computes exactly what the first T steps of a full window would). The last timestep's
        actions and reward are unknown and ignored. Runs the trunk once over every token up to
        and including the current RTG token (9(T-1) + 2 = 38 for T = 5), caching keys and values,
        then feeds a_1..a_{k-1} one token at a time, k = the largest act_dim in the batch ('mse':
        the RTG token gives the whole action, no decoding). Padded dims come back as 0.
        Call model.eval() first (dropout). return_logits: also (B, k, n_bins) ('mse': the
        actions before padding, (B, 6)).
        """
        B, T, _ = states.shape
        x = self.embed(states, actions, rewards, rtg, timesteps, act_mask, mod=mod)
        x = x[:, :self.cfg.tokens_per_step * (T - 1) + 2]
        if prompt is not None:
            x = torch.cat([prompt, x], 1)
        h, cache, _ = self.trunk(x, mod, prefix, last_only=True)  # the RTG token's output only
        if self.cfg.action_head == "mse":
            pred = self.predict(h[:, -1])  # (B, 6)
            out = pred.masked_fill(~act_mask, 0.0)
            return (out, pred) if return_logits else out
        k, t_emb = int(act_mask.sum(1).max()), self.time_emb(timesteps[:, -1])[:, None]
        # (IA)3's factor on action tokens: (d,) shared or (B, 1, d) per sample; 1 without
        scale = mod["embed"][..., TOKEN_TYPES.index("action"), :] if mod and "embed" in mod else 1
        out, logits = torch.zeros(B, self.cfg.act_dim, device=states.device), []
        for j in range(k):
            logits.append(self.predict(h[:, -1]))
            out[:, j] = self._choose(logits[-1], greedy)
            if j + 1 < k:  # feed a_j (PAD where the task lacks dim j, as in training) for a_{j+1}
                e = self.embed_actions(out[:, j:j + 1], act_mask[:, j:j + 1], slice(j, j + 1))
                h, cache, _ = self.trunk(self.embed_ln((e + t_emb) * scale), mod, cache)
        out = out.masked_fill(~act_mask, 0.0)
        return (out, torch.stack(logits, 1)) if return_logits else out

    @torch.no_grad()
    def act_reference(self, states, actions, rewards, rtg, timesteps, act_mask, greedy=True,
                      prompt=None, prefix=None, mod=None, return_logits=False):
        """The slow way, as the authors' code: recompute the full context once per action dim.
        Same arguments and result as `act`; for tests and the KV-cache benchmark."""
        actions, rewards = actions.clone(), rewards.clone()
        actions[:, -1], rewards[:, -1] = 0.0, 0.0  # unknown yet; causality keeps them out anyway
        if self.cfg.action_head == "mse":
            pred = self(states, actions, rewards, rtg, timesteps, act_mask, prompt, prefix, mod)
            out = pred[:, -1].masked_fill(~act_mask, 0.0)
            return (out, pred[:, -1]) if return_logits else out
        k, logits = int(act_mask.sum(1).max()), []
        for j in range(k):
            pred = self(states, actions, rewards, rtg, timesteps, act_mask, prompt, prefix, mod)
            logits.append(pred[:, -1, j])
            actions[:, -1, j] = self._choose(logits[-1], greedy)
        out = actions[:, -1].masked_fill(~act_mask, 0.0)
        return (out, torch.stack(logits, 1)) if return_logits else out


def from_checkpoint(ckpt: dict, **overrides) -> MDDT:
    """The MDDT of a checkpoint dict (pretrain.py's ckpt.pt or its bf16 export), in fp32.
    overrides: Config fields that hold no weights (dropout, history_drop) to change."""
    model = MDDT(Config(**{**ckpt["config"]["model"], **overrides}))
    model.load_state_dict({k: v.float() for k, v in ckpt["model"].items()})
    return model


def n_params(model_or_cfg):
    """Parameter count of a model, or of a Config without allocating it (on the meta device)."""
    if isinstance(model_or_cfg, Config):
        with torch.device("meta"):
            model_or_cfg = MDDT(model_or_cfg)
    return sum(p.numel() for p in model_or_cfg.parameters())


# ---- fine-tuning methods (section 3.2, appendices 'Methods', 'Single-Task Fine-Tuning') ----------
# The one interface: `kwargs, aux = method(model, batch, task)`. batch: forward's inputs (a dict);
# task: (B,) long task indices or None (only L2M-oracle reads them). kwargs go to
# model(**batch, **kwargs) and model.act(**batch, **kwargs); aux holds the pools' extra loss term
# and selected keys ({} otherwise). Only the method's parameters train
# (model.requires_grad_(False)); ft, ft-head and ft-last+head need no method, just requires_grad on
# the right part of the model.
# Every method here is position-wise or prepends fixed keys and values, so act's KV cache is exact.

# LoRA target -> (the layer it hooks, A's fan-in and B's fan-out in units of d, where it adds)
LORA_TARGETS = {"q": ("attn.q", 1, 1, "weight"), "k": ("attn.k", 1, 1, "weight"),
                "v": ("attn.v", 1, 1, "weight"), "proj": ("attn.proj", 1, 1, "weight"),
                # the paper's 'activation in the feed-forward block', as the authors' MLP: a
                # 4d -> 4d modulation of mlp.fc's output, before the GELU
                "fc": ("mlp.fc", 4, 4, "output"),
                "fc_weight": ("mlp.fc", 1, 4, "weight"),   # classic LoRA on mlp.fc's weight
                "mlp_proj": ("mlp.proj", 4, 1, "weight")}


def lora_hook(A, B):
    """LoRA, eq. 1, h = W x + B A x, written for row vectors: x W + (x A) B. A (in, r) and
    B (r, out) shared by all samples, or per sample A (Bsz, in, r), B (Bsz, r, out); fold the
    scale alpha / r into B."""
    return lambda layer, x: F.linear(x, layer.weight, layer.bias) + (x @ A) @ B


def lora_output_hook(A, B):
    """LoRA on a layer's output h = W x + b: h + (h A) B (A, B as lora_hook's, in = out)."""
    def hook(layer, x):
        h = F.linear(x, layer.weight, layer.bias)
        return h + (h @ A) @ B
    return hook


def scale_output(s):  # (IA)3 on keys and values
    return lambda layer, x: F.linear(x, layer.weight, layer.bias) * s


def scale_input(s):  # (IA)3 on the MLP's inner activation = the input of mlp.proj
    return lambda layer, x: F.linear(x * s, layer.weight, layer.bias)


class LoRA(nn.Module):
    """LoRA (Hu et al. 2021, eq. 1) of rank r on `targets` in every block, scaled by alpha / r.

    n sets of matrices: 1 for single-task fine-tuning, one per key in the L2M pool (pooled=True).
    Default targets: query, value and the MLP's activation (section 2.2; LORA_TARGETS). B starts
    at zero: no modulation at the start (section 2.2). A as the authors' code draws it: U(-b, b),
    b = 1 / sqrt(fan_in) of one flattened tensor (theirs: (n_layer, slots r d) single-task,
    (size, n_layer, slots, d, r) in the pool), slots counting d-wide pieces of A over the targets.
    """

    def __init__(self, cfg, rank=8, alpha=None, targets=("q", "v", "fc"), n=1, pooled=False):
        super().__init__()
        bad = set(targets) - set(LORA_TARGETS)
        if bad:
            raise ValueError(f"unknown LoRA targets {sorted(bad)}; "
                             f"choose from {', '.join(LORA_TARGETS)}")
        if {"fc", "fc_weight"} <= set(targets):
            raise ValueError("LoRA targets fc and fc_weight both hook mlp.fc: choose one")
        d, self.n_layer = cfg.n_embd, cfg.n_layer
        self.scale = (alpha or 2 * rank) / rank  # the authors': alpha = 2r, rank sweeps keep it
        slots = sum(LORA_TARGETS[t][1] for t in targets)
        bound = 1 / math.sqrt(slots * rank * d * (cfg.n_layer if pooled else 1))
        self.A, self.B = nn.ParameterDict(), nn.ParameterDict()
        for t in targets:
            _, fan_in, fan_out, _ = LORA_TARGETS[t]
            A = torch.empty(n, cfg.n_layer, fan_in * d, rank)
            self.A[t] = nn.Parameter(nn.init.uniform_(A, -bound, bound))
            self.B[t] = nn.Parameter(torch.zeros(n, cfg.n_layer, rank, fan_out * d))

    def mod(self, idx=None, keep=None):
        """Linear hooks: set 0 for every sample (idx None), or set idx[b] for sample b (idx (Bsz,)
        long), gathered in one index_select; keep (Bsz,) bool False = leave that sample
        unmodulated."""
        out = {}
        for t in self.A:
            A, B = self.A[t], self.B[t]
            if idx is None:
                A, B = A[0], B[0] * self.scale  # (n_layer, in, r): broadcast over the batch
            else:
                s = self.scale if keep is None else self.scale * keep.view(-1, 1, 1, 1)
                A, B = A.index_select(0, idx), B.index_select(0, idx) * s  # (Bsz, n_layer, in, r)
            layer_name, _, _, where = LORA_TARGETS[t]
            make = lora_output_hook if where == "output" else lora_hook
            for layer in range(self.n_layer):
                out[f"blocks.{layer}.{layer_name}"] = make(A[..., layer, :, :], B[..., layer, :, :])
        return out

    def forward(self, model, batch, task=None):
        return dict(mod=self.mod()), {}


class IA3(nn.Module):
    """(IA)3 (Liu et al. 2022): learned vectors, starting at one, scaling the keys, the values and
    the MLP's inner activation of every block and, with `embeds`, the embedded tokens (one vector
    per token type, TOKEN_TYPES), as the authors' single-task (IA)3 does; their L2M-(IA)3 pool
    scales no embeddings (ModulationPool: embeds=False). n sets as in LoRA."""

    def __init__(self, cfg, n=1, embeds=True):
        super().__init__()
        self.n_layer = cfg.n_layer
        self.k = nn.Parameter(torch.ones(n, cfg.n_layer, cfg.n_embd))
        self.v = nn.Parameter(torch.ones(n, cfg.n_layer, cfg.n_embd))
        self.ff = nn.Parameter(torch.ones(n, cfg.n_layer, 4 * cfg.n_embd))
        self.emb = nn.Parameter(torch.ones(n, len(TOKEN_TYPES), cfg.n_embd)) if embeds else None

    def mod(self, idx=None, keep=None):
        """As LoRA.mod."""
        def pick(p):  # -> (n_layer or 4, dim) shared, or (Bsz, 1, n_layer or 4, dim) per sample
            if idx is None:
                return p[0]
            p = p.index_select(0, idx)[:, None]  # 1: every token
            return p if keep is None else torch.where(keep.view(-1, 1, 1, 1), p, 1.0)
        k, v, ff = pick(self.k), pick(self.v), pick(self.ff)
        out = {} if self.emb is None else {"embed": pick(self.emb)}
        for layer in range(self.n_layer):
            out[f"blocks.{layer}.attn.k"] = scale_output(k[..., layer, :])
            out[f"blocks.{layer}.attn.v"] = scale_output(v[..., layer, :])
            out[f"blocks.{layer}.mlp.proj"] = scale_input(ff[..., layer, :])
        return out

    def forward(self, model, batch, task=None):
        return dict(mod=self.mod()), {}


class Adapter(nn.Module):
    """Houlsby et al. 2019: down-projection, nonlinearity (GELU, the trunk's), up-projection and a
    skip connection. A Linear hook on a sublayer's output projection: it acts before the residual
    add (and the sublayer's dropout). The up-projection starts at zero: the identity at the
    start."""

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
    """Two adapters per block, after the attention and after the MLP sublayer (appendix
    'Methods'), bottleneck d / reduction, reduction 16 (appendix 'Single-Task Fine-Tuning')."""

    def __init__(self, cfg, reduction=16):
        super().__init__()
        sublayers = ("attn.proj", "mlp.proj")
        self.names = [f"blocks.{i}.{s}" for i in range(cfg.n_layer) for s in sublayers]
        bottleneck = max(cfg.n_embd // reduction, 1)
        self.adapters = nn.ModuleList(Adapter(cfg.n_embd, bottleneck) for _ in self.names)

    def forward(self, model, batch, task=None):
        return dict(mod=dict(zip(self.names, self.adapters))), {}


class Prompt(nn.Module):
    """n learned prompts of `length` tokens (n = 1 single-task; the L2P pool keeps one per key),
    used as input tokens (PromptTuning), key/value prefixes of the first layer (PrefixTuning) or
    of every layer (PTuningV2). Initialised N(0, 0.02), the scale the model's embeddings start at.
    Prompt dropout (0.2, appendix): prompt tokens pass the model's embedding dropout like every
    input token (MDDT.trunk; keep the model in train mode), so only prefixes, which enter
    attention directly, get their own.
    """
    where = "input"  # 'input': prompt tokens; 'first' / 'every': prefixes of the first / all layers

    def __init__(self, cfg, length=25, n=1, dropout=0.2):
        super().__init__()
        self.n_layer, self.n_head = cfg.n_layer, cfg.n_head
        layers = {"input": 0, "first": 1, "every": cfg.n_layer}[self.where]
        d = cfg.n_embd
        shape = (n, length, d) if not layers else (n, layers, 2, length, d)  # 2: key, value
        self.p = nn.Parameter(torch.randn(shape) * 0.02)
        self.drop = Dropout(dropout if layers else 0.0)

    def tokens(self, idx):
        """idx (B, k) prompt indices -> forward kwargs with the k prompts concatenated
        (k * length tokens)."""
        p = self.drop(self.p[idx])  # (B, k, length, d) or (B, k, layers, 2, length, d)
        if p.dim() == 4:
            return dict(prompt=p.flatten(1, 2))
        B, k, layers, _, length, d = p.shape
        p = p.permute(2, 3, 0, 1, 4, 5).reshape(layers, 2, B, k * length, self.n_head, -1)
        p = p.transpose(3, 4)  # (layers, key/value, B, n_head, k * length, head_dim)
        prefix = [(p[i, 0], p[i, 1]) for i in range(layers)]
        return dict(prefix=prefix + [None] * (self.n_layer - layers))

    def forward(self, model, batch, task=None):
        idx = torch.zeros(batch["states"].shape[0], 1, dtype=torch.long, device=self.p.device)
        return self.tokens(idx), {}


class PromptTuning(Prompt):  # Lester et al. 2021: learned tokens prepended to the input
    where = "input"


class PrefixTuning(Prompt):  # Li & Liang 2021: key/value prefixes, first layer (appendix 'Methods')
    where = "first"


class PTuningV2(Prompt):  # Liu et al. 2021: key/value prefixes in every layer
    where = "every"


# ---- pools: L2P (Wang et al. 2022) and L2M (section 2.2, appendix 'Continual Fine-Tuning') ------
CONTRAST_TEMPERATURE = 0.1   # key_loss='contrast': cosines / 0.1, logits in [-10, 10]


class KeyPool(nn.Module):
    """Learned keys and the key-query selection that the L2P prompt pool and the L2M modulation
    pool share. Query (eq. 2): the mean over the last `history` timesteps of the `token` tokens
    ('state', or e.g. 'state+rtg') of the frozen model at `layer` (0: the embedding, with the
    timestep embedding when query_time; i: block i's output). query_clip C (a probe, not the
    paper's): the query's frozen model reads each standardised state dim clipped to [-C, C], so a
    dim far outside the base's scale (a new task's velocity at 29 stds) cannot drown the others in
    the embedding's LayerNorm (at C = 5 it also hid what tells finger-spin apart: results/README).
    Keys >= size are identity keys: no modulation (section 3.3). The training loop adds
    aux['loss'] (eq. 4's key term; key_loss: 'pull', the paper's, or 'contrast', see route) and
    calls freeze_counts() after each task (eq. 3's penalty)."""

    def __init__(self, cfg, size, top_k=1, lam=0.5, token="state", layer=0, history=None,
                 query_time=True, n_identity=0, keys=True, key_loss="pull", query_clip=None):
        super().__init__()
        bad = set(token.split("+")) - set(cfg.slots)
        if bad or not 0 <= layer <= cfg.n_layer:
            raise ValueError(f"query token must join {', '.join(cfg.slots)} with '+', "
                             f"layer be 0..{cfg.n_layer}")
        if key_loss not in ("pull", "contrast") or (key_loss == "contrast" and top_k != 1):
            raise ValueError("key loss must be 'pull', or 'contrast' with one key a sample")
        self.size, self.top_k, self.lam, self.layer = size, top_k, lam, layer
        self.key_loss = key_loss
        self.history, self.query_time = history or cfg.context, query_time
        self.query_mod = {"state_clip": query_clip} if query_clip else None
        self.slots = [s for t in token.split("+") for s in cfg.slots[t]]
        K = size + n_identity
        # U(-1, 1), as the authors' keys
        self.keys = nn.Parameter(torch.empty(K, cfg.n_embd).uniform_(-1, 1)) if keys else None
        self.register_buffer("identity", torch.arange(K) >= size)
        # n(k_i): selections while training (update_counts), and up to the previous task
        self.register_buffer("counts", torch.zeros(K))
        self.register_buffer("frozen", torch.zeros(K))

    @torch.no_grad()  # stopgrad(q_t), eq. 4: the query comes from the frozen model, trains nothing
    def query(self, model, batch):
        B, T = batch["timesteps"].shape
        n = model.cfg.tokens_per_step
        if self.layer == 0:
            # the embedded tokens after the embedding LayerNorm: the authors' query ('mean' over
            # the stacked input embeddings of the state tokens)
            x = model.embed(**batch, time=self.query_time, mod=self.query_mod).view(B, T, n, -1)
        else:  # one extra pass of the frozen model, unmodulated and without dropout
            was_training = model.training
            x = model.eval()(**batch, mod=self.query_mod, return_hidden=True)[1][self.layer]
            x = x.view(B, T, n, -1)
            model.train(was_training)
        w = torch.zeros(T, n, device=x.device)
        w[-self.history:, self.slots] = 1
        w[-1, 2:] = 0  # the last step's actions and reward: training's targets, unknown acting
        return (x * w[..., None]).sum((1, 2)) / w.sum().clamp(min=1)

    def select(self, q, among=None):
        """(B, top_k) indices of the best keys by cosine similarity; while training divided by
        the selection counts up to the previous task (eq. 3) so a new task takes fresh keys;
        acting: similarity alone. among: the keys that compete: 'tasks' (default while training),
        'identity' (training the identity keys on pre-training data), 'all' (default acting)."""
        return self.pick(self.similarity(q), among)

    def pick(self, sim, among=None):
        """select's choice from the (B, K) similarities."""
        if self.training:
            # as the authors' code, shift the cosine to [0, 1] first: a negative similarity
            # would gain from a large count; n + 1 keeps never-selected keys finite and still
            # ranked by similarity
            sim = (1 + sim) / 2 / (1 + self.frozen)
        among = among or ("tasks" if self.training else "all")
        allowed = {"tasks": ~self.identity, "identity": self.identity,
                   "all": torch.ones_like(self.identity)}[among]
        return sim.masked_fill(~allowed, -math.inf).topk(self.top_k, dim=-1).indices

    def similarity(self, q):
        """(B, K) cosine similarity of each query to every key, in fp32."""
        with torch.autocast(q.device.type, enabled=False):  # a discrete choice: no bf16 in it
            return F.normalize(q.float(), dim=-1) @ F.normalize(self.keys.float(), dim=-1).T

    def route(self, model, batch, among=None):
        return self.route_query(self.query(model, batch), among)

    def route_query(self, q, among=None):
        """route's choice and key loss for (B, d) queries already computed (a replay of the keys'
        training on cached queries, results/routing/coverage.py, calls it alone)."""
        sim = self.similarity(q)
        idx = self.pick(sim, among)
        if self.training:  # n(k_i) of eq. 3 counts the selections made while training
            self.update_counts(idx)
        if self.key_loss == "pull":
            # pull the selected keys toward the query: L2P's surrogate loss, the key term of eq. 4
            # (lambda 0.5); 1 - cos has the gradient of -cos and reads as a distance
            cos = F.cosine_similarity(q[:, None], self.keys[idx], dim=-1)  # (B, top_k)
            return idx, dict(loss=self.lam * (1 - cos).sum(1).mean(), idx=idx)
        # 'contrast' (not the paper's): a cross-entropy over all keys' similarities whose target
        # is the key chosen with eq. 3's penalty; it also pushes the keys acting would pick instead
        # (which lack the penalty) away from this query, so that acting picks what training did
        logits = sim / CONTRAST_TEMPERATURE
        return idx, dict(loss=self.lam * F.cross_entropy(logits, idx[:, 0]), idx=idx)

    @torch.no_grad()
    def update_counts(self, idx):
        self.counts += torch.bincount(idx.flatten(), minlength=len(self.counts))

    def freeze_counts(self):  # end of a task: its selections penalise keys from the next task on
        self.frozen.copy_(self.counts)


class ModulationPool(KeyPool):
    """L2M (section 2.2): `size` keys (30), each with its own modulator, LoRA matrices (kind
    'lora', rank 8, on `targets` of every block, see LoRA) or (IA)3
    vectors ('ia3', appendix 'Alternative Modulators'). Each sample is modulated by its best key's
    modulator (eq. 3); a batch may mix modulators, all in one pass.
    oracle: L2M-oracle, the modulator is the task index (pass task; size = number of tasks; no
    keys). n_identity: extra keys meaning 'no modulation' (task-agnostic retention): train them on
    pre-training data with among='identity' (only the key loss reaches them); acting, all keys
    compete. query: KeyPool's token, layer, history, query_time, key_loss.
    task_stats (not in the paper): each key also holds a state scale, set_key_stats's, which the
    states its modulator sees are standardised by in place of the base's; the query keeps the
    base's. A new task's states can lie far outside the base's scale in dims the pre-training
    tasks barely move (finger-spin's spinning hinge at 29 of its stds), where the frozen state
    embedding and its LayerNorm drown every other dim and no modulator recovers them.
    """

    def __init__(self, cfg, size=30, kind="lora", rank=8, alpha=None, targets=("q", "v", "fc"),
                 oracle=False, n_identity=0, task_stats=False, **query):
        super().__init__(cfg, size, n_identity=n_identity, keys=not oracle, **query)
        if kind not in ("lora", "ia3"):
            raise ValueError(f"modulator kind must be 'lora' or 'ia3', not {kind!r}")
        self.oracle, self.task_stats = oracle, task_stats
        if task_stats:
            self.register_buffer("state_mean", torch.zeros(size, cfg.state_dim))
            self.register_buffer("state_std", torch.ones(size, cfg.state_dim))
            self.register_buffer("has_stats", torch.zeros(size, dtype=torch.bool))
        if kind == "lora":
            self.modulators = LoRA(cfg, rank, alpha, targets, n=size, pooled=True)
        else:
            self.modulators = IA3(cfg, n=size, embeds=False)

    def forward(self, model, batch, task=None, among=None):
        """-> (dict(mod=...), aux): aux['loss'] the key term of eq. 4, aux['idx'] (B, 1) the
        selected keys."""
        if self.oracle:
            if task is None:
                raise ValueError("l2m-oracle routes by the task index: pass task, (B,) long")
            idx, aux = task[:, None], dict(idx=task[:, None])
        else:
            idx, aux = self.route(model, batch, among)
        j = idx[:, 0]
        k, keep = j.clamp(max=self.size - 1), ~self.identity[j]
        mod = self.modulators.mod(k, keep=keep)
        if self.task_stats:  # identity keys and keys without a scale: the base's
            own = (keep & self.has_stats[k])[:, None, None]
            mod["state_norm"] = (torch.where(own, self.state_mean[k][:, None], model.state_mean),
                                 torch.where(own, self.state_std[k][:, None], model.state_std))
        return dict(mod=mod), aux

    @torch.no_grad()
    def set_key_stats(self, keys, mean, std):
        """task_stats: keys (n,) long standardise states by mean, std (state_dim,) from now on
        (safe_std)."""
        self.state_mean[keys] = torch.as_tensor(mean).to(self.state_mean)
        self.state_std[keys] = safe_std(std).to(self.state_std)
        self.has_stats[keys] = True


class PromptPool(KeyPool):
    """L2P, the paper's baseline (section 3.3): `size` keys (100), each with a prompt of `length`
    tokens (5); a sample uses the concatenated prompts of its top_k keys (5 x 5 = 25 tokens) as
    prompt-tuning tokens (kind 'pt': L2P-PT, the original L2P), first-layer prefixes ('pret') or
    every-layer prefixes ('pv2'). query: KeyPool's token, layer, history, query_time."""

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
    """-> (trainable, total): the model's parameters with requires_grad plus all of the method's,
    and base + method. trainable / total is the fraction of parameters trained (section 3.2,
    Figure 'params vs score')."""
    extra = sum(p.numel() for p in method.parameters()) if method is not None else 0
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return trainable + extra, n_params(model) + extra
