"""The Multi-Domain Decision Transformer (MDDT) of L2M (paper section 2.3, appendix 'MDDT').

One timestep is 9 tokens: state, RTG, 6 action tokens, reward; a context of 5 timesteps is 45 tokens.
The token before action token j (the RTG token for j = 1) predicts j's bin; acting decodes the task's
action dims one at a time with a KV cache. Imports nothing from the project: later stages (LoRA,
(IA)3, prompts, prefixes, the L2M pool) plug into the hooks documented on `MDDT.forward`.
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


# The paper's four sizes (appendix 'Pre-training', table of MDDT variants) and small ones for CPUs.
SIZES = {
    "tiny": dict(n_layer=2, n_head=2, n_embd=64),
    "small": dict(n_layer=4, n_head=4, n_embd=256),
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
    """nn.Linear with a per-sample modulation hook, for the L2M pool (section 2.2; LoRA is eq. 1).

    `mod` maps this layer's name (e.g. 'blocks.0.attn.q') to either (A, B) with A (Bsz, in, r) and
    B (Bsz, r, out), adding x A B per sample (LoRA; fold any scale into B), or a callable
    f(layer, x, y) -> y for anything else (e.g. per-sample (IA)3 scaling of y, or of the input x via
    layer.weight). One batched pass over all samples, no loop.
    """
    name = ""  # set by MDDT.__init__

    def forward(self, x, mod=None):
        y = super().forward(x)
        m = mod.get(self.name) if mod else None
        if m is None:
            return y
        return m(self, x, y) if callable(m) else y + (x @ m[0]) @ m[1]


class Attention(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d, b = cfg.n_embd, cfg.bias
        # separate q/k/v (not one c_attn) so LoRA on query and value only wraps exactly those
        self.q, self.k, self.v, self.proj = Linear(d, d, b), Linear(d, d, b), Linear(d, d, b), Linear(d, d, b)
        self.n_head, self.dropout = cfg.n_head, cfg.dropout
        self.resid_drop = nn.Dropout(cfg.dropout)

    def forward(self, x, mod=None, past=None):
        """past: (k, v) each (B, n_head, S, head_dim) seen by every query: a prefix or a KV cache."""
        B, L, d = x.shape
        heads = lambda t: t.view(B, L, self.n_head, d // self.n_head).transpose(1, 2)
        q, k, v = heads(self.q(x, mod)), heads(self.k(x, mod)), heads(self.v(x, mod))
        if past is not None:
            k, v = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        S = k.shape[2]
        # causal among the L new tokens, all S - L earlier keys visible (bottom-right aligned mask);
        # a single new token sees everything, and without earlier keys is_causal takes the fast path
        mask = None if L == 1 or S == L else torch.ones(L, S, dtype=torch.bool, device=x.device).tril(S - L)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=(S == L and L > 1),
                                           dropout_p=self.dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(B, L, d)
        return self.resid_drop(self.proj(y, mod)), (k, v)


class MLP(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.fc = Linear(cfg.n_embd, 4 * cfg.n_embd, cfg.bias)
        self.proj = Linear(4 * cfg.n_embd, cfg.n_embd, cfg.bias)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x, mod=None):
        return self.drop(self.proj(F.gelu(self.fc(x, mod)), mod))


class Block(nn.Module):
    """GPT-2 block: pre-LayerNorm attention and 4x GELU MLP, each with a residual."""

    def __init__(self, cfg):
        super().__init__()
        self.ln_1, self.attn = nn.LayerNorm(cfg.n_embd), Attention(cfg)
        self.ln_2, self.mlp = nn.LayerNorm(cfg.n_embd), MLP(cfg)

    def forward(self, x, mod=None, past=None):
        a, kv = self.attn(self.ln_1(x), mod, past)
        x = x + a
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
        self.drop = nn.Dropout(cfg.dropout)  # no embedding LayerNorm: GPT-2 and DT have none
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

    def embed(self, states, actions, rewards, rtg, timesteps, act_mask):
        """-> (B, 9T, d) token embeddings, timestep embedding included; state tokens are [:, 0::9]
        (the L2M query mean-pools them, section 2.2)."""
        B, T, _ = states.shape
        a = self.embed_actions(actions, act_mask[:, None, :].expand(B, T, -1))  # (B, T, 6, d)
        x = torch.cat([self.state_emb(states)[:, :, None], self.rtg_emb(rtg[..., None])[:, :, None],
                       a, self.rew_emb(rewards[..., None])[:, :, None]], dim=2)
        x = x + self.time_emb(timesteps)[:, :, None]
        return x.reshape(B, T * TOKENS_PER_STEP, -1)

    def trunk(self, x, mod=None, past=None, return_hidden=False):
        """x (B, L, d) embedded tokens -> (ln_f output, per-layer (k, v), hidden states or None).
        past: per-layer (k, v) or None, visible to every token (prefixes or a KV cache)."""
        x = self.drop(x)
        hidden, kvs = [x] if return_hidden else None, []
        for i, block in enumerate(self.blocks):
            x, kv = block(x, mod, past[i] if past is not None else None)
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
        h, _, hidden = self.trunk(x, mod, prefix, return_hidden)
        # the token before a_j predicts a_j: positions 1 (RTG) .. 6 (a_5) of each timestep
        pred = self.predict(h[:, P:].view(B, T, TOKENS_PER_STEP, -1)[:, :, 1:1 + self.cfg.act_dim])
        return (pred, [z[:, P:] for z in hidden]) if return_hidden else pred

    def loss(self, pred, actions, act_mask):
        """Mean CE (or MSE) over the valid action dims of all timesteps; padded dims get no gradient."""
        mask = act_mask[:, None, :].expand_as(actions)
        if self.cfg.action_head == "mse":
            return F.mse_loss(pred[mask], actions[mask])
        target = self.tokenizer.encode(actions).masked_fill(~mask, -100)  # -100: ignored by CE
        return F.cross_entropy(pred.flatten(0, 2), target.flatten(), ignore_index=-100)

    def configure_optimizer(self, weight_decay=0.01, lr=1e-4, betas=(0.9, 0.95)):
        """AdamW (appendix 'Pre-training'); decay only matmul weights, not biases, LayerNorms or
        embedding tables. Only trainable parameters, so fine-tuning can freeze the rest first."""
        emb = {id(m.weight) for m in self.modules() if isinstance(m, nn.Embedding)}
        params = [p for p in self.parameters() if p.requires_grad]
        decay = [p for p in params if p.dim() >= 2 and id(p) not in emb]
        no_decay = [p for p in params if p.dim() < 2 or id(p) in emb]
        groups = [dict(params=decay, weight_decay=weight_decay), dict(params=no_decay, weight_decay=0.0)]
        fused = bool(params) and all(p.is_cuda for p in params)  # one kernel for all params on GPU
        return torch.optim.AdamW(groups, lr=lr, betas=betas, fused=fused or None)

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
        h, cache, _ = self.trunk(x, mod, prefix)
        k, t_emb = int(act_mask.sum(1).max()), self.time_emb(timesteps[:, -1])[:, None]
        out, logits = torch.zeros(B, self.cfg.act_dim, device=states.device), []
        for j in range(k):
            logits.append(self.predict(h[:, -1]))
            out[:, j] = self._choose(logits[-1], greedy)
            if j + 1 < k:  # feed a_j (PAD where the task lacks dim j, as in training) to predict a_{j+1}
                e = self.embed_actions(out[:, j:j + 1], act_mask[:, j:j + 1], slice(j, j + 1)) + t_emb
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


def n_params(model_or_cfg):
    """Parameter count of a model, or of a Config without allocating it (built on the meta device)."""
    if isinstance(model_or_cfg, Config):
        with torch.device("meta"):
            model_or_cfg = MDDT(model_or_cfg)
    return sum(p.numel() for p in model_or_cfg.parameters())
