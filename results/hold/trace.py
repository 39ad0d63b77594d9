"""Where a fine-tuned policy leaves the data's path (results/README.md, "The imitable hold").

    python results/hold/trace.py results/hold/runs/finetune/ft/stick-pull-v3 [--episodes 20]

Rolls out the run's finetuned.pt (pretrain.evaluate: fp32, the evaluation seeds) and, from the
same start seeds, the holding expert without noise (the data's own path). For each it prints the
share of episodes that pass the task's milestones and the median step each is passed (see
`milestones`), and, per phase, how far the policy's action is from the scripted expert's at the
policy's own states.
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import collect  # noqa: E402
import finetune  # noqa: E402
import plumbing  # noqa: E402
import pretrain  # noqa: E402


class Recorder:
    """The model, with every act() call's last states and chosen actions kept (all Meta-World
    environments run in lockstep, so each call covers every episode)."""

    def __init__(self, net):
        self.net, self.states, self.actions = net, [], []

    def __getattr__(self, name):
        return getattr(self.net, name)

    def act(self, **inputs):
        a = self.net.act(**inputs)
        self.states.append(inputs["states"][:, -1].numpy().copy())
        self.actions.append(a[:, :4].numpy().copy())
        return a


def milestones(obs: np.ndarray, success: np.ndarray) -> dict:
    """obs (E, T, 39), success (E, T) bool -> each milestone's step per episode (-1: never): each
    object (obs 4:7, and 11:14 where the task has a second) moved 2 cm from its start, success
    first and at the last step."""
    first = lambda hit: np.where(hit.any(1), hit.argmax(1), -1)
    moved = lambda sl: np.linalg.norm(obs[..., sl] - obs[:, :1, sl], axis=-1) > 0.02
    out = {"object moved": first(moved(slice(4, 7)))}
    if np.abs(obs[..., 11:14]).sum() > 0:
        out["second object moved"] = first(moved(slice(11, 14)))
    return {**out, "success": first(success), "end": np.where(success[:, -1], obs.shape[1] - 1, -1)}


def show(name: str, steps: dict) -> str:
    cells = [f"{k} {np.mean(v >= 0):.2f} @ {int(np.median(v[v >= 0])) if (v >= 0).any() else '-'}"
             for k, v in steps.items()]
    return f"{name}: " + ", ".join(cells)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("run")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--data", default="data/small")
    args = p.parse_args()
    cfg = plumbing.read_json(Path(args.run) / "config.json")
    task = cfg["tasks"][0]
    spec = collect.task_spec(task)
    data = collect.load_dataset(Path(args.data) / spec.domain / spec.name)
    net = Recorder(finetune.load_finetuned(Path(args.run) / "finetuned.pt"))
    flags, step = [], collect.VecEnv.step

    def recording_step(self, actions):   # each step's success flags, which evaluate() only sums
        out = step(self, actions)
        flags.append(self.success.copy())
        return out
    collect.VecEnv.step = recording_step
    seed = cfg["settings"]["seed"] + pretrain.EVAL_SEED_OFFSET
    r = pretrain.evaluate(net, [task], {task: data}, args.episodes, seed, label=task)["tasks"][task]
    collect.VecEnv.step = step
    obs, acts = np.stack(net.states, 1)[..., :39], np.stack(net.actions, 1)   # (E, T, 39), (E, T, 4)
    ours = milestones(obs, np.stack(flags, 1))
    print(f"{task}: policy success {r['success_rate']:.2f} last, {r['success_rate_any']:.2f} any "
          f"({args.episodes} episodes, fp32); action repeat {r['action_repeat']:.2f}")
    print(show("policy", ours))
    # the holding expert without noise from start states of the same seeds: the data's own path
    seen, expert = [], collect.HoldingExpert(spec.name)

    def policy(o, ep, info):
        seen.append((o[:39].copy(), bool(info.get("success", False))))
        return expert.act(o, info)
    last = collect.rollout(task, args.episodes, seed, policy)["outcomes"][:, 0]
    eobs = np.stack([o for o, _ in seen]).reshape(args.episodes, spec.max_steps, 39)
    before = np.array([f for _, f in seen]).reshape(args.episodes, -1)   # the flag a step late
    print(show("expert", milestones(eobs, np.concatenate([before[:, 1:], last[:, None] > 0], 1))))
    plain = collect.HoldingExpert(spec.name, hold=False)   # the scripted policy at our states
    want = np.clip(np.stack([[plain.act(o, {}) for o in ep] for ep in obs]), -1, 1)
    gap = np.abs(acts[..., :3] - want[..., :3]).max(-1)   # (E, T): the largest dim's difference
    t = np.arange(obs.shape[1])[None]
    at = lambda k: np.where(ours[k] < 0, 10**9, ours[k])[:, None]
    phases = {"before the object moves": t < at("object moved"),
              "until success": (t >= at("object moved")) & (t < at("success")),
              "after success": t >= at("success")}
    print("policy vs scripted expert at the policy's states, |action difference| (largest dim), "
          "mean by phase: " + ", ".join(f"{k} {gap[m].mean():.2f} ({m.sum()} steps)"
                                        for k, m in phases.items() if m.any()))


if __name__ == "__main__":
    main()
