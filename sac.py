"""Soft Actor-Critic, the paper's data collector (appendix 'Dataset'), in one file.

    import sac
    run = sac.train(env, 100_000, sac.SACConfig.dmcontrol(), act_dim=6)   # -> its replay buffer
    run["agent"].act(obs, deterministic=True)                            # the trained policy

The algorithm knows no task: `collect.py` gives it the environments and writes its replay buffers
(`--policy sac`); at the end, resumable runs and the shipped DMControl experts (`train_expert`,
`Expert`; `collect.py --train-experts`, `--policy expert`).
"""
from __future__ import annotations

import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from plumbing import Progress, UserError, atomic_write

# SAC, the paper's data collector (appendix 'Dataset'): one expert per task, trained online; its
# whole replay buffer (random to expert behaviour) is the dataset.
#
# * The networks of Continual World (Wolczyk et al. 2021) for actor and critic: "4 linear layers
#   with 256 neurons, LayerNorm after the first layer, LeakyReLU activations" with slope 0.01; 1024
#   neurons for DMControl. The authors' code (ml-jku/L2M `create_cwnet`, net_arch [256, 256, 256])
#   makes that 3 hidden layers + the output layer, Linear-LayerNorm-Tanh, (Linear-LeakyReLU(0.01))
#   x 2, Linear: a Tanh after the LayerNorm, as in Continual World (`ln_act="leaky_relu"`: the
#   sentence literally).
# * Everything else at stable-baselines3's SAC defaults: Adam 3e-4, batch 256, gamma 0.99, tau
#   0.005 after every gradient step, automatic entropy tuning (alpha from 1.0, target entropy
#   -act_dim), twin critics, tanh-squashed Gaussian with log_std in [-20, 2], 100 random steps
#   first; only termination stops bootstrapping. Meta-World: 50 gradient steps after every 50
#   environment steps; DMControl: 1 after every step.
# * Speed: the networks are plain functions of weight tensors, the twin critics one ensemble (a
#   leading dimension of 2: one batched matmul per layer for both), gradients from torch.func.grad,
#   Adam and the Polyak update `_foreach` ops. So one update is one pure function that
#   torch.compile turns into a single graph of fused loops; `bf16` runs the hidden h x h matmuls in
#   bfloat16 (AMX) while the first and last layers, losses, master weights and Adam stay fp32.
#   bench.py measures the update (section `sac`) and this Adam against torch's (`sac_adam`).

@dataclass
class SACConfig:
    """The paper's settings for Meta-World (the defaults); `SACConfig.dmcontrol()`: DMControl's."""
    hidden: int = 256              # 1024 for DMControl
    n_hidden: int = 3              # hidden layers; + the output layer: "4 linear layers"
    ln_act: str = "tanh"           # activation after the first layer's LayerNorm (authors' code)
    leaky_slope: float = 0.01      # LeakyReLU slope of the other hidden layers (paper; CW: 0.2)
    lr: float = 3e-4               # Adam, for actor, critics and entropy coefficient (SB3 default)
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005             # Polyak coefficient; target synced after every gradient step
    init_alpha: float = 1.0        # SB3 ent_coef="auto" starts at 1.0
    target_entropy: float | None = None   # None: -act_dim (SB3 "auto")
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    learning_starts: int = 100     # uniformly random actions for the first 100 steps (SB3 default)
    update_every: int = 50         # environment steps between training phases (SB3 train_freq)
    gradient_steps: int = 50       # per phase: Meta-World 50 every 50, DMControl 1 every 1
    # speed knobs: how fast the update runs, not what it computes (bf16: up to rounding)
    compile: bool = True           # torch.compile the update (compiles once, ~1 min)
    bf16: bool = True              # bfloat16 matmuls in the hidden h x h layers (False: as SB3)
    threads: int = 1               # torch intra-op threads (1: run one process per core instead)

    @classmethod
    def dmcontrol(cls, **kw) -> "SACConfig":
        return cls(**{"hidden": 1024, "update_every": 1, "gradient_steps": 1, **kw})


# --------------------------------------------------------------------------------------------------
# Networks: n independent MLPs at once; weights (n, fan_in, fan_out), activations (n, B, dim)

def init_mlp(n: int, inp: int, out: int, cfg: SACConfig, gen: torch.Generator) -> dict:
    """Weights of n MLPs inp -> hidden x n_hidden -> out, initialised as nn.Linear, nn.LayerNorm."""
    def linear(fan_in, fan_out):
        bound = 1 / math.sqrt(fan_in)       # nn.Linear's: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        return ((torch.rand(n, fan_in, fan_out, generator=gen) * 2 - 1) * bound,
                (torch.rand(n, 1, fan_out, generator=gen) * 2 - 1) * bound)
    h = cfg.hidden
    p = {}
    p["in_w"], p["in_b"] = linear(inp, h)
    p["ln_w"], p["ln_b"] = torch.ones(n, 1, h), torch.zeros(n, 1, h)
    for i in range(cfg.n_hidden - 1):
        p[f"h{i}_w"], p[f"h{i}_b"] = linear(h, h)
    p["out_w"], p["out_b"] = linear(h, out)
    return p


def _tanh(x: torch.Tensor) -> torch.Tensor:
    """tanh; when compiled written as `_tanh_fused`, for which inductor's CPU code is faster than
    for torch.tanh."""
    return _tanh_fused(x) if torch.compiler.is_compiling() else torch.tanh(x)


def _tanh_fused(x: torch.Tensor) -> torch.Tensor:
    """tanh as 1 - 2 / (exp(2x) + 1), x clamped to +-20 first: float32's tanh is +-1 from 9.1 on,
    but past 44 exp(2x) overflows and the gradient is inf / inf = NaN (finger-turn_hard's actor
    diverged that way after 258K steps)."""
    return 1 - 2 / (torch.exp(2 * x.clamp(-20, 20)) + 1)


def mlp(p: dict, x: torch.Tensor, cfg: SACConfig) -> torch.Tensor:
    """x (n, B, inp) -> (n, B, out): Linear-LayerNorm-act, (Linear-LeakyReLU) x (n_hidden - 1)
    and a last Linear.

    The hidden h x h layers run in the dtype of their weights (see `lowp`); the first layer (small,
    raw observations) and the output layer (Q-values, action means) always in float32.
    """
    x = torch.baddbmm(p["in_b"], x, p["in_w"])
    x = torch.addcmul(p["ln_b"], F.layer_norm(x, x.shape[-1:]), p["ln_w"])
    x = _tanh(x) if cfg.ln_act == "tanh" else F.leaky_relu(x, cfg.leaky_slope)
    for i in range(cfg.n_hidden - 1):
        w = p[f"h{i}_w"]
        x = F.leaky_relu(torch.baddbmm(p[f"h{i}_b"], x.to(w.dtype), w), cfg.leaky_slope)
    return torch.baddbmm(p["out_b"], x.float(), p["out_w"])


def lowp(p: dict, cfg: SACConfig) -> dict:
    """The weights the forward pass uses: the hidden h x h layers cast to bf16 when cfg.bf16."""
    if not cfg.bf16:
        return p
    return {k: v.to(torch.bfloat16) if k[0] == "h" else v for k, v in p.items()}


def _refresh(lp: dict, p: dict) -> None:
    """Copy updated fp32 weights into their low-precision copies (nothing to do in fp32)."""
    keys = [k for k in p if lp[k] is not p[k]]
    if keys:
        torch._foreach_copy_([lp[k] for k in keys], [p[k] for k in keys])


def policy(p: dict, obs: torch.Tensor, cfg: SACConfig, noise: torch.Tensor | None):
    """Tanh-squashed Gaussian (SB3's SquashedDiagGaussianDistribution).

    obs (B, obs_dim); noise (B, act_dim) standard normal, or None for the deterministic action.
    Returns (action in [-1, 1], log-probability of it or None).
    """
    mu, log_std = mlp(p, obs[None], cfg)[0].chunk(2, dim=-1)
    if noise is None:
        return torch.tanh(mu), None
    log_std = log_std.clamp(cfg.log_std_min, cfg.log_std_max)
    u = mu + noise * log_std.exp()
    a = torch.tanh(u)
    # Gaussian log-density of u minus log|da/du| (SB3's formula, with its epsilon 1e-6)
    logp = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    logp = logp - torch.log(1 - a.pow(2) + 1e-6).sum(-1)
    return a, logp


def twin_q(p: dict, obs: torch.Tensor, act: torch.Tensor, cfg: SACConfig) -> torch.Tensor:
    """Both critics at once: (B, obs_dim), (B, act_dim) -> (2, B) Q-values."""
    x = torch.cat([obs, act], -1)
    return mlp(p, x.expand(2, *x.shape), cfg).squeeze(-1)


# --------------------------------------------------------------------------------------------------
# Adam (torch.optim.Adam's arithmetic, SB3's defaults) on lists of tensors. Kept over torch's own:
# torch.optim.Adam.step always breaks the compiled graph (`python bench.py --only sac_adam`
# compares them).

class Adam:
    def __init__(self, params: list, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps = params, lr, betas, eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        # beta1^t and beta2^t as running products in tensors: no recompiles as t grows, and no
        # per-element pow in the fused kernel
        self.beta_pows, self._betas = torch.ones(2), torch.tensor(betas)

    def step(self, grads: list) -> None:
        b1, b2 = self.betas
        grads = [g.float() for g in grads]                 # bf16 weight gradients -> fp32
        self.beta_pows.mul_(self._betas)
        bc1, bc2 = (1 - self.beta_pows).unbind(0)          # bias corrections 1 - beta^t
        torch._foreach_lerp_(self.m, grads, 1 - b1)        # m = b1 m + (1 - b1) g
        torch._foreach_mul_(self.v, b2)
        torch._foreach_addcmul_(self.v, grads, grads, value=1 - b2)   # v = b2 v + (1 - b2) g^2
        denom = torch._foreach_div(torch._foreach_sqrt(self.v), bc2.sqrt())
        torch._foreach_add_(denom, self.eps)
        update = torch._foreach_div(self.m, denom)
        torch._foreach_mul_(update, self.lr / bc1)
        torch._foreach_sub_(self.params, update)           # p -= lr/bc1 m / (sqrt(v/bc2) + eps)

    def state_dict(self) -> dict:
        return {"m": self.m, "v": self.v, "beta_pows": self.beta_pows}

    def load_state_dict(self, state: dict) -> None:
        torch._foreach_copy_(self.m, state["m"])
        torch._foreach_copy_(self.v, state["v"])
        self.beta_pows.copy_(state["beta_pows"])


# --------------------------------------------------------------------------------------------------
# The agent

def _clone(x):
    if isinstance(x, torch.Tensor):
        return x.clone()
    if isinstance(x, (dict, list)):
        if isinstance(x, dict):
            return {k: _clone(v) for k, v in x.items()}
        return [_clone(v) for v in x]
    return x


class SAC:
    """Soft Actor-Critic as stable-baselines3 runs it (same losses, same order of the updates)."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig = SACConfig(), seed: int = 0):
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(seed)                              # the policy noise stream
        gen = torch.Generator().manual_seed(seed)
        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        self.actor = init_mlp(1, obs_dim, 2 * act_dim, cfg, gen)   # -> mean and log_std
        self.critic = init_mlp(2, obs_dim + act_dim, 1, cfg, gen)
        self.critic_target = {k: v.clone() for k, v in self.critic.items()}
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha))
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        # SB3 has separate Adams for actor and entropy coefficient with the same settings; Adam is
        # per-parameter, so one Adam over both changes nothing.
        self.critic_opt = Adam(list(self.critic.values()), cfg.lr)
        self.actor_opt = Adam([*self.actor.values(), self.log_alpha], cfg.lr)
        # the weights the forward passes use (bf16 copies of the hidden layers, or the same dicts),
        # refreshed right after each weight update, where inductor fuses the cast into Adam's loop
        self.actor_lp, self.critic_lp, self.target_lp = (
            lowp(p, cfg) for p in (self.actor, self.critic, self.critic_target))
        self._step = self._update
        if cfg.compile:
            self._step = torch.compile(self._update, fullgraph=True, dynamic=False)

    # -- acting ------------------------------------------------------------------------------------
    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """obs (obs_dim,) or (n, obs_dim) -> actions in [-1, 1] (float32), same leading shape."""
        x = torch.as_tensor(np.asarray(obs, np.float32))
        xb = x[None] if x.dim() == 1 else x
        noise = None if deterministic else torch.randn(xb.shape[0], self.act_dim)
        a = policy(self.actor, xb, self.cfg, noise)[0].numpy()   # fp32 weights: the exact network
        return a[0] if x.dim() == 1 else a

    # -- learning ----------------------------------------------------------------------------------
    def update(self, obs, act, rew, next_obs, done) -> dict:
        """One gradient step on a batch: obs (B, obs_dim), act (B, act_dim), rew (B,), next_obs
        (B, obs_dim), done (B,) tensors.

        `done` is 1 only where the episode *terminated*; time-limit truncations bootstrap.
        Returns the losses as 0-dim tensors (no synchronisation: call .item() only when logging).
        """
        # SB3 samples the policy on obs, then on next_obs: both noises are drawn here, in that order
        # (outside the compiled function: inductor's own randn is slow and a different stream)
        noise = torch.randn(2, obs.shape[0], self.act_dim)
        return self._step(obs, act, rew, next_obs, done, noise)

    def _update(self, obs, act, rew, next_obs, done, noise):
        cfg = self.cfg
        alpha = self.log_alpha.exp()             # the coefficient *before* this step's update
        # (the action on obs is only needed after the critic step)
        noise_pi, noise_next = noise.unbind(0)

        # 1. critics: regress both Q-networks on the soft TD target of the target critics
        a_next, logp_next = policy(self.actor_lp, next_obs, cfg, noise_next)
        q_next = twin_q(self.target_lp, next_obs, a_next, cfg).min(0).values
        target = rew + cfg.gamma * (1.0 - done) * (q_next - alpha * logp_next)

        def critic_loss_fn(w):
            q = twin_q(w, obs, act, cfg)
            loss = 0.5 * (q - target).pow(2).mean(-1).sum()        # SB3: 0.5 * sum of both MSEs
            return loss, (loss, q)

        grads, (critic_loss, q) = torch.func.grad(critic_loss_fn, has_aux=True)(self.critic_lp)
        self.critic_opt.step(list(grads.values()))
        _refresh(self.critic_lp, self.critic)

        # 2. actor and entropy coefficient, through the *updated* critics (as SB3); the critic
        #    weights are not differentiated (argnums), so no weight gradients are wasted on them
        def actor_loss_fn(w, log_alpha):
            a, logp = policy(w, obs, cfg, noise_pi)
            q_pi = twin_q(self.critic_lp, obs, a, cfg).min(0).values
            actor_loss = (alpha * logp - q_pi).mean()
            alpha_loss = -(log_alpha * (logp.detach() + self.target_entropy)).mean()
            return actor_loss + alpha_loss, (actor_loss, alpha_loss, logp)   # disjoint gradients

        (g_actor, g_alpha), (actor_loss, alpha_loss, logp) = torch.func.grad(
            actor_loss_fn, argnums=(0, 1), has_aux=True)(self.actor_lp, self.log_alpha)
        self.actor_opt.step([*g_actor.values(), g_alpha])
        _refresh(self.actor_lp, self.actor)

        # 3. Polyak-average the target critics: t += tau * (online - t)
        torch._foreach_lerp_(list(self.critic_target.values()), list(self.critic.values()), cfg.tau)
        _refresh(self.target_lp, self.critic_target)
        return {"critic_loss": critic_loss, "actor_loss": actor_loss, "alpha_loss": alpha_loss,
                "alpha": alpha, "q": q.mean(), "entropy": -logp.mean()}

    # -- checkpoints -------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything a resumed run needs (copies): weights, Adam moments, log_alpha, torch's
        RNG."""
        return _clone({"actor": self.actor, "critic": self.critic,
                       "critic_target": self.critic_target, "log_alpha": self.log_alpha,
                       "actor_opt": self.actor_opt.state_dict(),
                       "critic_opt": self.critic_opt.state_dict(),
                       "torch_rng": torch.get_rng_state(), "config": asdict(self.cfg)})

    def load_state_dict(self, state: dict) -> None:
        # copy in place: the compiled update keeps pointing at the same tensors
        for name in ("actor", "critic", "critic_target"):
            for k, v in getattr(self, name).items():
                v.copy_(state[name][k])
        self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        torch.set_rng_state(state["torch_rng"])
        for lp, p in ((self.actor_lp, self.actor), (self.critic_lp, self.critic),
                      (self.target_lp, self.critic_target)):
            _refresh(lp, p)


# --------------------------------------------------------------------------------------------------
# Data collection: SAC online in one environment; the whole replay buffer is the dataset

class ReplayBuffer:
    """Every transition of the run, in order (nothing is overwritten: it becomes the dataset)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.obs = torch.zeros(capacity, obs_dim)
        self.act = torch.zeros(capacity, act_dim)
        self.rew = torch.zeros(capacity)
        self.next_obs = torch.zeros(capacity, obs_dim)
        self.done = torch.zeros(capacity)   # 1.0 where the episode *terminated* (not truncated)
        self.n = 0

    def add(self, obs, act, rew, next_obs, terminated) -> None:
        i = self.n
        self.obs[i] = torch.from_numpy(obs)
        self.act[i] = torch.from_numpy(act)
        self.rew[i] = rew
        self.next_obs[i] = torch.from_numpy(next_obs)
        self.done[i] = float(terminated)
        self.n += 1

    def sample(self, batch_size: int):
        idx = torch.randint(0, self.n, (batch_size,))   # uniform with replacement, as SB3
        arrays = (self.obs, self.act, self.rew, self.next_obs, self.done)
        return tuple(x.index_select(0, idx) for x in arrays)

    def arrays(self) -> dict:
        """The first n transitions as numpy views (no copy)."""
        n = self.n
        return {"obs": self.obs[:n].numpy(), "act": self.act[:n].numpy(),
                "rew": self.rew[:n].numpy(),
                "next_obs": self.next_obs[:n].numpy(), "done": self.done[:n].numpy()}

    def load(self, arrays: dict) -> None:
        n = len(arrays["rew"])
        for name in ("obs", "act", "rew", "next_obs", "done"):
            getattr(self, name)[:n] = torch.as_tensor(arrays[name])
        self.n = n


def evaluate(agent: SAC, env, episodes: int) -> tuple[float, float]:
    """Mean return and success rate of the deterministic policy (success: info['success'] at some
    step of the episode)."""
    returns, successes = [], []
    for _ in range(episodes):
        obs, _ = env.reset()
        ret, success, done = 0.0, False, False
        while not done:
            obs, r, terminated, truncated, info = env.step(agent.act(obs, deterministic=True))
            ret += r
            success |= bool(info.get("success", False))
            done = terminated or truncated
        returns.append(ret)
        successes.append(success)
    return float(np.mean(returns)), float(np.mean(successes))


def _rng_state(env):
    return env.get_rng_state() if hasattr(env, "get_rng_state") else None


def restore(state: dict, run: dict, agent: SAC, buf: ReplayBuffer, rng, env, eval_env) -> dict:
    """A checkpointed run's agent, buffer, RNGs and environments' RNGs back in place; -> its
    bookkeeping (the keys of `run`)."""
    agent.load_state_dict(state["agent"])
    buf.load(state["buffer"])
    rng.bit_generator.state = state["np_rng"]
    for e, key in ((env, "env_rng"), (eval_env, "eval_env_rng")):
        if e is not None and state.get(key) is not None and hasattr(e, "set_rng_state"):
            e.set_rng_state(state[key])
    return {k: (list(state.get(k, v)) if isinstance(v, list) else state[k]) for k, v in run.items()}


def train(env, steps: int, cfg: SACConfig = SACConfig(), seed: int = 0, progress=None,
          eval_env=None, eval_every: int = 10_000, eval_episodes: int = 10,
          state: dict | None = None, checkpoint_every: int = 0, on_checkpoint=None,
          act_dim: int = None, on_eval=None) -> dict:
    """Train SAC for `steps` environment steps in total and return its whole replay buffer.

    env: gym-style, reset() -> (obs, info), step(a) -> (obs, reward, terminated, truncated, info),
         float32 observations of the task's raw size, actions in [-1, 1]^act_dim.
    progress: optional callable(step, stats: dict), called about every 1000 steps.
    eval_env: a second environment for the deterministic evaluations every `eval_every` steps
         (0: none).
    on_eval: optional callable(step, mean return, agent) -> bool, after each evaluation; True
         ends the run early, at the next episode boundary.
    state / checkpoint_every / on_checkpoint: resuming. Every `checkpoint_every` steps (0: never),
         at the next episode boundary, `on_checkpoint(state)` receives the run's state (it holds
         numpy *views* of the buffer: serialise it before returning). Passing that state back
         continues the run from that boundary: an episode that was in progress when the process
         died is simply collected anew. `steps` may grow between calls. The environment continues
         from its own state: if it has get_rng_state()/set_rng_state(), that is saved and restored
         too, otherwise the resumed run sees a different (equally distributed) stream of episodes.
    Returns {observations (N, obs_dim) f32, actions (N, act_dim) f32, rewards (N,) f32,
             terminals (N,) bool, episode_ends (E,) int64 (exclusive ends, last == N),
             episode_returns (E,), episode_successes (E,) bool (at any step), episode_last_successes
             (E,) bool (the flag at the last step), curve [{step, return, success}],
             state (as for on_checkpoint), agent (the SAC)}.
    """
    if state is None:
        obs = np.asarray(env.reset()[0], np.float32)
        obs_dim = obs.shape[0]
    else:
        obs, obs_dim = None, state["buffer"]["obs"].shape[1]   # resume at an episode boundary
    agent = SAC(obs_dim, act_dim, cfg, seed)
    buf = ReplayBuffer(steps, obs_dim, act_dim)
    rng = np.random.default_rng(seed)                  # the uniformly random warm-up actions
    run = {"step": 0, "episode_ends": [], "episode_returns": [], "episode_successes": [],
           "episode_last_successes": [], "curve": []}
    if state is not None:
        run = restore(state, run, agent, buf, rng, env, eval_env)

    def snapshot() -> dict:
        return {**{k: (list(v) if isinstance(v, list) else v) for k, v in run.items()},
                "agent": agent.state_dict(), "buffer": buf.arrays(),
                "np_rng": rng.bit_generator.state, "env_rng": _rng_state(env),
                "eval_env_rng": _rng_state(eval_env)}

    t, last_ckpt = run["step"], run["step"]
    ep_ret, ep_success, losses, stop = 0.0, False, None, False
    while t < steps and not (stop and obs is None):
        if obs is None:                                 # a new episode
            obs = np.asarray(env.reset()[0], np.float32)
        if t < cfg.learning_starts:
            act = rng.uniform(-1, 1, act_dim).astype(np.float32)
        else:
            act = agent.act(obs)
            if not np.isfinite(act).all():   # NaN weights: every later step would be NaN too
                raise FloatingPointError(
                    f"SAC diverged: its action after {t} steps is not finite (resuming from the "
                    f"last checkpoint, step {last_ckpt}, repeats it); start afresh with another "
                    "--seed")
        next_obs, rew, terminated, truncated, info = env.step(act)
        next_obs = np.asarray(next_obs, np.float32)
        buf.add(obs, act, rew, next_obs, terminated)
        t += 1
        ep_ret += rew
        ep_success |= bool(info.get("success", False))
        obs = next_obs
        if terminated or truncated or t == steps:   # (the last episode may be cut at `steps`)
            run["episode_ends"].append(t)
            run["episode_returns"].append(ep_ret)
            run["episode_successes"].append(ep_success)
            run["episode_last_successes"].append(bool(info.get("success", False)))
            ep_ret, ep_success, obs = 0.0, False, None
        # SB3's schedule: after every `update_every` steps, once past learning_starts
        if t > cfg.learning_starts and t % cfg.update_every == 0:
            for _ in range(cfg.gradient_steps):
                losses = agent.update(*buf.sample(cfg.batch_size))
        if eval_env is not None and eval_every and t % eval_every == 0:
            ret, success = evaluate(agent, eval_env, eval_episodes)
            run["curve"].append({"step": t, "return": ret, "success": success})
            stop = on_eval is not None and bool(on_eval(t, ret, agent))
        if progress is not None and (t % 1000 == 0 or t == steps):
            returns = run["episode_returns"]
            stats = {"episodes": len(returns), "return": returns[-1] if returns else float("nan")}
            if losses is not None:   # the only synchronisation, every 1000 steps
                stats.update({k: v.item() for k, v in losses.items()})
            progress(t, stats)
        due = on_checkpoint is not None and checkpoint_every and t - last_ckpt >= checkpoint_every
        at_boundary = len(run["episode_ends"]) and run["episode_ends"][-1] == t
        if due and at_boundary and t < steps:
            run["step"] = last_ckpt = t   # a boundary, after this step's updates and evaluation
            on_checkpoint(snapshot())
    run["step"] = t
    data = buf.arrays()
    return {"observations": data["obs"], "actions": data["act"], "rewards": data["rew"],
            "terminals": data["done"].astype(bool), "curve": run["curve"], "state": snapshot(),
            "agent": agent, **{k: np.asarray(run[k], dtype) for k, dtype in (
                ("episode_ends", np.int64), ("episode_returns", np.float64),
                ("episode_successes", bool), ("episode_last_successes", bool))}}


# --------------------------------------------------------------------------------------------------
# Resumable runs and the shipped DMControl experts (collect.py --train-experts, --policy expert)

# SACConfig fields that only change speed: a run may resume with other values of these
SPEED_FIELDS = ("compile", "bf16", "threads")


def checkpointable(x):
    """numpy arrays -> tensors, recursively: a checkpoint torch.load(weights_only=True) can read."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x.copy())
    if isinstance(x, dict):
        return {k: checkpointable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [checkpointable(v) for v in x]
    return x.item() if isinstance(x, np.generic) else x


def read_state(state_file: Path, cfg: SACConfig, steps: int) -> dict:
    """A killed run's state (train's on_checkpoint), checked against this run's settings; any
    problem is one UserError that names the resume folder to delete (never torch's advice to
    unpickle it with weights_only=False, which could run code)."""
    fresh = f"delete {state_file.parent} to start this task's SAC run afresh"
    try:
        state = torch.load(state_file, weights_only=True)
        saved = state["agent"]["config"]
        step = int(state["step"])
    except Exception as e:   # truncated, foreign or from another version; torch raises many kinds
        raise UserError(f"{state_file}: unreadable SAC resume state ({type(e).__name__}); {fresh}")
    diff = [f"{k}={saved.get(k)!r}, now {v!r}" for k, v in asdict(cfg).items()
            if k not in SPEED_FIELDS and saved.get(k) != v]
    if diff:
        raise UserError(f"{state_file}: saved by a run with other settings ({'; '.join(diff)}); "
                        f"resume with that run's --preset, or {fresh}")
    if step > steps:
        raise UserError(f"{state_file}: the saved run is at step {step}, past --steps {steps}; "
                        f"give --steps {step} or more, or {fresh}")
    return state


def save_state(state_file: Path, state: dict) -> None:
    """train's on_checkpoint state -> state_file, atomically (a kill mid-write keeps the last)."""
    state_file.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(state_file, lambda tmp: torch.save(checkpointable(state), tmp))


# 2 hidden layers (standard SAC) instead of the paper's 3: twice the updates/s on a CPU core
EXPERT_SAC = dict(hidden=256, n_hidden=2)


def save_expert(path: Path, agent: SAC) -> None:
    """The actor alone, in fp16 (a few hundred KB: it ships in git); the file's name is its task."""
    cfg = agent.cfg
    atomic_write(path, lambda tmp: torch.save({
        "task": Path(path).stem,
        "sac": {k: getattr(cfg, k) for k in ("hidden", "n_hidden", "ln_act", "leaky_slope")},
        "actor": {k: v.half() for k, v in agent.actor.items()}}, tmp))


class Expert:
    """A shipped actor (experts/<task>.pt): obs (obs_dim,) raw task dims -> action in [-1, 1]."""

    def __init__(self, path: Path, obs_dim: int):
        path, task = Path(path), Path(path).stem
        retrain = f"python collect.py --tasks {task} --train-experts"
        if not path.exists():
            have = sorted(p.stem for p in path.parent.glob("*.pt"))
            raise UserError(f"{path}: no expert for {task} (experts exist for "
                            f"{', '.join(have) or 'no task'}); train one with `{retrain}`, or use "
                            "--policy sac")
        try:
            ckpt = torch.load(path, weights_only=True)
            self.cfg = SACConfig(**ckpt["sac"], compile=False, bf16=False)
            self.actor = {k: v.float() for k, v in ckpt["actor"].items()}
            ok = ckpt["task"] == task and self.actor["in_w"].shape[1] == obs_dim
        except Exception as e:   # torn, foreign, or from another version
            raise UserError(f"{path}: unreadable expert ({type(e).__name__}); restore it with "
                            f"`git checkout -- {path}` or train it again with `{retrain}`")
        if not ok:
            raise UserError(f"{path}: holds an expert for another task or observation size; "
                            f"restore it with `git checkout -- {path}`")

    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool = True,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """The tanh of the Gaussian's mean, or (deterministic False) a sample drawn with `rng`."""
        x = torch.as_tensor(np.asarray(obs, np.float32))[None]
        noise = None if deterministic else torch.from_numpy(
            rng.standard_normal((1, self.actor["out_w"].shape[-1] // 2)).astype(np.float32))
        return policy(self.actor, x, self.cfg, noise)[0][0].numpy()


def train_expert(make_env, target: float, path: Path, seed: int = 0, max_steps: int = 500_000,
                 eval_every: int = 5_000, eval_episodes: int = 10, confirm_episodes: int = 50,
                 final_episodes: int = 20, work: Path = Path("runs/experts"),
                 compile: bool = True) -> dict:
    """Train SAC on a DMControl task until its deterministic return over `eval_episodes` reaches
    `target` and, on `confirm_episodes` fresh episodes, still does (the best of many short
    evaluations overstates a policy that sometimes falls); ship that actor to `path` (at
    `max_steps`: the best by evaluation), evaluate it on `final_episodes` unseen episodes and
    return the learning curve and those figures. make_env(seed) -> the task's environment, raw
    observations, with an `act_dim`. A killed run resumes from work/.<task>.partial/ (its replay
    buffer: not for git)."""
    task, cfg = Path(path).stem, SACConfig.dmcontrol(**EXPERT_SAC, compile=compile, bf16=False)
    partial = Path(work) / f".{task}.partial"
    state_file, best_file = partial / "sac_state.pt", partial / f"{task}.pt"  # the best actor
    state = read_state(state_file, cfg, max_steps) if state_file.exists() else None
    best = {"return": -math.inf, "step": 0, "cpu_s": 0.0, "confirmations": []}
    if state is not None:
        best.update(state["best"])
        print(f"{task}: resuming SAC at step {state['step']}", file=sys.stderr)
    confirmations = best["confirmations"]   # [step, return on fresh episodes] of each try
    cpu0 = time.process_time() - best["cpu_s"]      # CPU seconds, summed over resumed runs
    prog = Progress(max_steps, f"expert {task}")
    env, confirm_env = make_env(seed), make_env(seed + 30_000)

    def on_eval(t, ret, agent):
        partial.mkdir(parents=True, exist_ok=True)
        if ret > best["return"]:
            best.update({"return": ret, "step": t})
            save_expert(best_file, agent)
        if ret < target:
            return False
        confirmed = evaluate(agent, confirm_env, confirm_episodes)[0]
        confirmations.append([t, confirmed])
        if confirmed >= target:   # this actor ships
            best.update({"return": ret, "step": t})
            save_expert(best_file, agent)
        return confirmed >= target

    def on_checkpoint(s):
        best["cpu_s"] = time.process_time() - cpu0
        save_state(state_file, {**s, "best": dict(best)})   # serialised at once: copies suffice

    res = train(env, max_steps, cfg, seed,
                progress=lambda t, s: prog.update(t, f"return {s['return']:.0f}, best eval "
                                                     f"{best['return']:.0f} (target {target:.0f})"),
                eval_env=make_env(seed + 10_000), eval_every=eval_every,
                eval_episodes=eval_episodes, state=state, checkpoint_every=50_000,
                on_checkpoint=on_checkpoint, act_dim=env.act_dim, on_eval=on_eval)
    cpu_s = time.process_time() - cpu0
    # the shipped (fp16) actor, on episodes neither training nor its evaluations saw
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    os.replace(best_file, path)
    expert, final_env = Expert(path, res["observations"].shape[1]), make_env(seed + 20_000)
    returns = [evaluate(expert, final_env, 1)[0] for _ in range(final_episodes)]
    shutil.rmtree(partial, ignore_errors=True)
    return {"task": task, "seed": seed, "steps": int(res["state"]["step"]),
            "best_eval_step": best["step"], "best_eval_return": best["return"],
            "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "confirmations": confirmations, "final_episodes": final_episodes, "target": target,
            "cpu_s": round(cpu_s, 1), "sac": asdict(cfg), "eval_curve": res["curve"]}
