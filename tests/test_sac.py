"""sac.py: the fused update computes what a plain stable-baselines3-style SAC computes;
the collection loop keeps the whole buffer and resumes exactly."""
import copy
import dataclasses
import math
import re

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import collect
import plumbing
import sac as S


# --------------------------------------------------------------------------------------------------
# A straightforward reference: two separate critic MLPs, three Adams, SB3's train() step by step.

def plain_mlp(inp, out, cfg):
    h = cfg.hidden
    act0 = nn.Tanh() if cfg.ln_act == "tanh" else nn.LeakyReLU(cfg.leaky_slope)
    layers = [nn.Linear(inp, h), nn.LayerNorm(h), act0]
    for _ in range(cfg.n_hidden - 1):
        layers += [nn.Linear(h, h), nn.LeakyReLU(cfg.leaky_slope)]
    return nn.Sequential(*layers, *([] if out is None else [nn.Linear(h, out)]))


class PlainActor(nn.Module):
    """SB3's Actor: latent_pi MLP, then separate mu and log_std layers; squashed Gaussian."""

    def __init__(self, obs_dim, act_dim, cfg):
        super().__init__()
        self.cfg = cfg
        self.latent = plain_mlp(obs_dim, None, cfg)
        self.mu = nn.Linear(cfg.hidden, act_dim)
        self.log_std = nn.Linear(cfg.hidden, act_dim)

    def forward(self, obs):
        z = self.latent(obs)
        mu, log_std = self.mu(z), self.log_std(z).clamp(self.cfg.log_std_min, self.cfg.log_std_max)
        std = log_std.exp()
        u = mu + torch.randn_like(mu) * std                     # rsample
        logp = torch.distributions.Normal(mu, std).log_prob(u).sum(-1)
        a = torch.tanh(u)
        return a, logp - torch.log(1 - a ** 2 + 1e-6).sum(-1)   # SB3's SquashedDiagGaussian


def load_linear(m: nn.Linear, w, b):
    with torch.no_grad():
        m.weight.copy_(w.T)
        m.bias.copy_(b.reshape(-1))


def load_mlp(net: nn.Sequential, p: dict, i: int, cfg):
    """Ensemble member i of our weight dict -> an nn.Sequential from plain_mlp."""
    lin = [m for m in net if isinstance(m, nn.Linear)]
    names = ["in"] + [f"h{j}" for j in range(cfg.n_hidden - 1)] + ["out"]
    for m, name in zip(lin, names):
        load_linear(m, p[name + "_w"][i], p[name + "_b"][i])
    with torch.no_grad():
        net[1].weight.copy_(p["ln_w"][i, 0])
        net[1].bias.copy_(p["ln_b"][i, 0])


class PlainSAC:
    def __init__(self, obs_dim, act_dim, cfg):
        self.cfg = cfg
        self.actor = PlainActor(obs_dim, act_dim, cfg)
        self.q = nn.ModuleList([plain_mlp(obs_dim + act_dim, 1, cfg) for _ in range(2)])
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_alpha)))
        self.target_entropy = -act_dim
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr)

    def copy_from(self, agent: S.SAC):
        """Same weights as the fused agent (ensemble member i -> network i)."""
        A, pa = agent.act_dim, agent.actor
        load_mlp(self.actor.latent, pa, 0, agent.cfg)     # its Linear layers but the last
        load_linear(self.actor.mu, pa["out_w"][0, :, :A], pa["out_b"][0, :, :A])
        load_linear(self.actor.log_std, pa["out_w"][0, :, A:], pa["out_b"][0, :, A:])
        for i in range(2):
            load_mlp(self.q[i], agent.critic, i, agent.cfg)
            load_mlp(self.q_target[i], agent.critic_target, i, agent.cfg)

    def update(self, obs, act, rew, next_obs, done):
        # stable_baselines3.sac.SAC.train, one gradient step
        a_pi, logp = self.actor(obs)
        alpha_loss = -(self.log_alpha * (logp + self.target_entropy).detach()).mean()
        alpha = torch.exp(self.log_alpha.detach())
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        with torch.no_grad():
            a2, logp2 = self.actor(next_obs)
            x2 = torch.cat([next_obs, a2], 1)
            qn = torch.min(self.q_target[0](x2), self.q_target[1](x2)).squeeze(-1) - alpha * logp2
            target = rew + (1 - done) * self.cfg.gamma * qn
        x = torch.cat([obs, act], 1)
        qs = [net(x).squeeze(-1) for net in self.q]
        critic_loss = 0.5 * sum(F.mse_loss(qi, target) for qi in qs)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        xp = torch.cat([obs, a_pi], 1)
        q_pi = torch.min(self.q[0](xp), self.q[1](xp)).squeeze(-1)
        actor_loss = (alpha * logp - q_pi).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.q.parameters(), self.q_target.parameters()):
                tp.mul_(1 - self.cfg.tau).add_(p, alpha=self.cfg.tau)
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                "alpha_loss": alpha_loss.detach()}


def random_batch(g, b, obs_dim, act_dim):
    return (torch.randn(b, obs_dim, generator=g), torch.rand(b, act_dim, generator=g) * 2 - 1,
            torch.randn(b, generator=g), torch.randn(b, obs_dim, generator=g),
            (torch.rand(b, generator=g) < 0.2).float())


@pytest.mark.parametrize("ln_act", ["tanh", "leaky_relu"])
def test_ensemble_critic_matches_two_mlps(ln_act):
    cfg = S.SACConfig(hidden=64, ln_act=ln_act, compile=False, bf16=False)
    agent = S.SAC(7, 3, cfg, seed=1)
    ref = PlainSAC(7, 3, cfg)
    ref.copy_from(agent)
    obs, act = torch.randn(50, 7), torch.rand(50, 3)
    q = S.twin_q(agent.critic, obs, act, cfg)
    x = torch.cat([obs, act], 1)
    for i in range(2):
        torch.testing.assert_close(q[i], ref.q[i](x).squeeze(-1), rtol=1e-5, atol=1e-5)
    assert q.shape == (2, 50)
    a = agent.act(obs.numpy(), deterministic=True)
    torch.testing.assert_close(torch.from_numpy(a), torch.tanh(ref.actor.mu(ref.actor.latent(obs))))


def test_network_shapes_follow_the_paper():
    agent = S.SAC(39, 4, S.SACConfig(compile=False))
    def shapes(p):
        return [tuple(v.shape[1:]) for k, v in p.items() if k.endswith("_w") and k != "ln_w"]
    assert shapes(agent.actor) == [(39, 256), (256, 256), (256, 256), (256, 8)]   # 4 linear layers
    assert shapes(agent.critic) == [(43, 256), (256, 256), (256, 256), (256, 1)]
    assert agent.critic["in_w"].shape[0] == 2
    dmc = S.SACConfig.dmcontrol()
    assert dmc.hidden == 1024 and dmc.update_every == 1 and dmc.gradient_steps == 1


@pytest.mark.parametrize("compile", [False, True])
def test_fused_update_matches_plain_sac(compile):
    cfg = S.SACConfig(hidden=64, compile=compile, bf16=False)
    agent = S.SAC(11, 3, cfg, seed=0)
    ref = PlainSAC(11, 3, cfg)
    ref.copy_from(agent)
    g = torch.Generator().manual_seed(0)
    tol = dict(rtol=1e-4, atol=1e-4) if compile else dict(rtol=1e-5, atol=1e-5)
    for step in range(5):
        batch = random_batch(g, 32, 11, 3)
        torch.manual_seed(100 + step)      # same policy noise for both
        out = agent.update(*batch)
        torch.manual_seed(100 + step)
        ref_out = ref.update(*batch)
        for k in ("critic_loss", "actor_loss", "alpha_loss"):
            torch.testing.assert_close(out[k], ref_out[k], **tol)
    check = PlainSAC(11, 3, cfg)
    check.copy_from(agent)                 # our weights after 5 steps, in the reference's layout
    torch.testing.assert_close(agent.log_alpha, ref.log_alpha.detach(), **tol)
    pairs = ((check.actor, ref.actor), (check.q, ref.q), (check.q_target, ref.q_target))
    for mine, theirs in pairs:
        for p, r in zip(mine.parameters(), theirs.parameters()):
            torch.testing.assert_close(p.detach(), r.detach(), **tol)


def test_bf16_update_stays_close_to_fp32_and_keeps_fp32_masters():
    g = torch.Generator().manual_seed(0)
    batches = [random_batch(g, 64, 11, 3) for _ in range(3)]
    outs = []
    for bf16 in (False, True):
        agent = S.SAC(11, 3, S.SACConfig(hidden=128, compile=False, bf16=bf16), seed=0)
        torch.manual_seed(0)
        outs.append([agent.update(*b) for b in batches])
        masters = [*agent.critic.values(), *agent.actor.values()]
        assert all(v.dtype == torch.float32 for v in masters)
    for o32, o16 in zip(*outs):
        for k in ("critic_loss", "actor_loss", "q"):
            torch.testing.assert_close(o16[k], o32[k], rtol=0.05, atol=0.02)


def test_compiled_bf16_matches_eager_bf16():
    """The compiled update keeps the bf16 weight copies in step with the fp32 masters."""
    g = torch.Generator().manual_seed(0)
    batches = [random_batch(g, 64, 11, 3) for _ in range(8)]
    agents = [S.SAC(11, 3, S.SACConfig(hidden=64, compile=c, bf16=True), seed=0)
              for c in (False, True)]
    for step, b in enumerate(batches):
        outs = []
        for agent in agents:
            torch.manual_seed(step)
            outs.append(agent.update(*b))
        for k in ("critic_loss", "actor_loss", "alpha_loss"):
            torch.testing.assert_close(outs[1][k], outs[0][k], rtol=2e-2, atol=2e-3)
    for k in agents[0].critic_lp:
        lp = agents[1].critic_lp[k]
        torch.testing.assert_close(lp.float(), agents[1].critic[k].to(lp.dtype).float())
        torch.testing.assert_close(agents[1].critic[k], agents[0].critic[k], rtol=2e-2, atol=2e-3)


# --------------------------------------------------------------------------------------------------
# The collection loop

class ToyEnv:
    """1-D point mass: reward -|x|; 40-step episodes; terminates when |x| > 1.5 (to exercise both
    ends)."""
    act_dim = 1

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)

    def _obs(self):
        return np.array([self.x, self.t / 40], np.float32)

    def reset(self):
        self.x, self.t = self.rng.uniform(-1, 1), 0
        return self._obs(), {}

    def step(self, a):
        self.x += 0.3 * float(a[0])
        self.t += 1
        terminated = abs(self.x) > 1.5
        truncated = self.t >= 40 and not terminated
        return self._obs(), -abs(self.x), terminated, truncated, {"success": abs(self.x) < 0.1}

    def get_rng_state(self):
        return copy.deepcopy(self.rng.bit_generator.state)

    def set_rng_state(self, state):
        self.rng.bit_generator.state = state


SMALL = dict(hidden=32, compile=False, update_every=5, gradient_steps=5, batch_size=32,
             learning_starts=50)


def test_on_eval_ends_the_run_at_the_next_episode_boundary():
    """--train-experts' early stop: on_eval returning True after the evaluation at step 100 ends
    the run at the first episode end after it, with the whole buffer up to there."""
    calls = []

    def stop_at_100(step, ret, agent):
        calls.append(step)
        return step >= 100

    out = S.train(ToyEnv(0), 500, S.SACConfig(**SMALL), seed=0, act_dim=1, eval_env=ToyEnv(1),
                  eval_every=50, eval_episodes=1, on_eval=stop_at_100)
    ends = out["episode_ends"]
    assert calls == [50, 100] and 100 <= ends[-1] < 140 and ends[-1] == len(out["rewards"])
    assert out["state"]["step"] == ends[-1] and len(out["curve"]) == 2


def test_collect_returns_the_whole_buffer_as_episodes():
    out = S.train(ToyEnv(0), 500, S.SACConfig(**SMALL), seed=0, act_dim=1,
                  eval_env=ToyEnv(1), eval_every=250, eval_episodes=2)
    n = len(out["rewards"])
    ends = out["episode_ends"]
    assert n == 500 and out["observations"].shape == (500, 2) and out["actions"].shape == (500, 1)
    assert out["observations"].dtype == np.float32 and ends.dtype == np.int64
    assert ends[-1] == n and np.all(np.diff(ends) > 0) and len(out["episode_returns"]) == len(ends)
    assert np.all(np.abs(out["actions"]) <= 1)
    # episode returns are the sums of the stored rewards
    starts = np.concatenate([[0], ends[:-1]])
    sums = [out["rewards"][s:e].sum() for s, e in zip(starts, ends)]
    np.testing.assert_allclose(out["episode_returns"], sums, rtol=1e-5)
    # terminals only where an episode terminated; time-limit (40-step) truncations are no terminal
    term = out["terminals"]
    assert set(np.flatnonzero(term) + 1) <= set(ends.tolist())
    lengths = np.diff(np.concatenate([[0], ends]))
    assert np.all(term[ends[:-1][lengths[:-1] < 40] - 1])   # (the last one may be cut at 500)
    assert term.sum() < len(ends)
    assert [c["step"] for c in out["curve"]] == [250, 500]


@pytest.mark.parametrize("bf16", [False, True])
def test_collect_resumes_exactly_from_a_checkpoint(bf16):
    cfg = S.SACConfig(**SMALL, bf16=bf16)
    full = S.train(ToyEnv(0), 600, cfg, seed=3, act_dim=1)
    saved = []
    S.train(ToyEnv(0), 600, cfg, seed=3, act_dim=1, checkpoint_every=200,
            on_checkpoint=lambda st: saved.append(copy.deepcopy(st)))
    assert saved and all(st["step"] == st["episode_ends"][-1] for st in saved)
    state = saved[0]
    # the environment's RNG comes from the state, not from ToyEnv(123)
    resumed = S.train(ToyEnv(123), 600, cfg, seed=3, act_dim=1, state=state)
    for k in ("observations", "actions", "rewards", "episode_ends"):
        np.testing.assert_array_equal(resumed[k], full[k])
    for k in ("actor", "critic"):
        for name, v in full["state"]["agent"][k].items():
            torch.testing.assert_close(resumed["state"]["agent"][k][name], v)
    # and a finished run can be extended
    longer = S.train(ToyEnv(0), 700, cfg, seed=3, act_dim=1, state=full["state"])
    assert len(longer["rewards"]) == 700
    np.testing.assert_array_equal(longer["rewards"][:600], full["rewards"])


def test_collect_sac_resumes_a_real_task_exactly(tmp_path):
    """collect_sac checkpoints at episode boundaries into OUT/<domain>/.<task>.partial/ (removed by
    main once the dataset is written); a second call continues from it, environment RNG included,
    and gets the same data as the uninterrupted run."""
    kw = dict(ckpt_every=1000, eval_episodes=1, eval_every=1000, compile=False)
    first, info = collect.collect_sac("pendulum-swingup", 1100, 0, tmp_path, **kw)
    state = tmp_path / "dmcontrol" / ".pendulum-swingup.partial" / "sac_state.pt"
    assert torch.load(state, weights_only=True)["step"] == 1000
    assert [p.name for p in state.parent.iterdir()] == ["sac_state.pt"]   # atomic: no temp left
    again, _ = collect.collect_sac("pendulum-swingup", 1100, 0, tmp_path, **kw)
    for k in ("observations", "actions", "rewards", "episode_ends"):
        np.testing.assert_array_equal(again[k], first[k])
    assert first["observations"].shape == (1100, 3)
    assert list(first["episode_ends"]) == [1000, 1100]
    assert info["collector"] == "sac" and info["sac"]["hidden"] == 256 and info["updates"] == 1000
    # bf16 (the default) only where the CPU has it natively: emulated it is slower than fp32
    assert info["sac"]["bf16"] is plumbing.bf16_available(torch.device("cpu"))
    assert [c["step"] for c in info["eval_curve"]] == [1000]


def test_fused_tanh_is_tanh_with_finite_gradients_far_out():
    """The compiled tanh (1 - 2 / (exp(2x) + 1)) equals torch.tanh, and far out, where exp(2x)
    overflows float32 (x > 44), its gradient is 0 as tanh's, not inf / inf = NaN."""
    x = torch.tensor([-300.0, -60.0, -45.0, -9.0, -1.0, 0.0, 0.5, 9.0, 45.0, 60.0, 300.0],
                     requires_grad=True)
    y = S._tanh_fused(x)
    torch.testing.assert_close(y, torch.tanh(x), atol=1e-6, rtol=0)
    (g,) = torch.autograd.grad(y.sum(), x)
    assert torch.isfinite(g).all()
    torch.testing.assert_close(g, 1 - torch.tanh(x.detach()).pow(2), atol=1e-6, rtol=0)


def test_a_diverged_actor_ends_the_run_with_one_message(capsys):
    """NaN weights (a diverged update) stop SAC at its next action, and the scripts print that as
    one line and exit 2, instead of handing NaN to the physics."""
    cfg = S.SACConfig(**SMALL)
    saved = []
    S.train(ToyEnv(0), 200, cfg, seed=0, act_dim=1, checkpoint_every=100,
            on_checkpoint=lambda st: saved.append(copy.deepcopy(st)))
    state = saved[0]
    state["agent"]["actor"]["in_w"].fill_(float("nan"))
    with pytest.raises(SystemExit) as stop:
        plumbing.run_main(lambda: S.train(ToyEnv(0), 400, cfg, seed=0, act_dim=1, state=state))
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1
    assert err.startswith(f"error: SAC diverged: its action after {state['step']} steps is not")


def test_eval_every_zero_means_no_evaluation():
    out = S.train(ToyEnv(0), 200, S.SACConfig(**SMALL), seed=0, act_dim=1,
                  eval_env=ToyEnv(1), eval_every=0)
    assert out["curve"] == [] and len(out["rewards"]) == 200


def test_sac_resume_state_problems_are_one_user_error(tmp_path):
    """A torn, foreign or mismatched resume state is a UserError naming the folder to delete, not
    torch's advice to load it with weights_only=False (which could run code)."""
    cfg = S.SACConfig.dmcontrol(hidden=256)
    path = tmp_path / ".cheetah-run.partial" / "sac_state.pt"
    path.parent.mkdir()
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(plumbing.UserError, match="unreadable SAC resume state .*delete "
                       + re.escape(str(path.parent))) as e:
        S.read_state(path, cfg, 1000)
    assert "weights_only" not in str(e.value)
    torch.save({"step": 500, "agent": {"config": dataclasses.asdict(cfg)}}, path)
    speed_only = dataclasses.replace(cfg, compile=False, bf16=False, threads=2)
    assert S.read_state(path, speed_only, 1000)["step"] == 500   # speed knobs may change
    with pytest.raises(plumbing.UserError, match=r"other settings \(hidden=256, now 1024\)"):
        S.read_state(path, S.SACConfig.dmcontrol(), 1000)
    with pytest.raises(plumbing.UserError, match="at step 500, past --steps 400"):
        S.read_state(path, cfg, 400)
