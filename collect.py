"""Stage 1 of the L2M pipeline: environments, the dataset format, and the data collectors.

    python collect.py --suite mt40+dmc10                  # scripted + shipped experts -> data/small
    python collect.py --suite dmc6 --policy sac           # SAC's replay buffer (the paper's)
    python collect.py --tasks cheetah-run --train-experts # a DMControl expert -> experts/
    python collect.py --check                             # validate data/small

Everything later reads what this file writes:
  * `make_env(task)`: Meta-World and DMControl tasks behind one gymnasium-style interface whose
    observations are the paper's 204-dim *unified state* (appendix 'MDDT': every observation type
    of every task has its own slice; unused dims are zero), and `VecEnv`, which steps many of them
    as a batch.
  * The dataset format (appendix 'Dataset'): one folder per task, `data/<domain>/<task>/`, holding
    `observations.npy` (raw, unpadded), `actions.npy`, `rewards.npy`, `episode_ends.npy` and
    `meta.json` (statistics, settings, sha256 of each array). `load_dataset` memory-maps and
    validates it and samples context windows by index arithmetic, so a 100M-transition dataset
    never has to fit in memory.
  * DMControl's score normalized by the authors' constants (`normalized_score`).
  * Collectors: `scripted` (Meta-World's experts, holding success), `expert` (the shipped DMControl
    SAC actors), `sac` (the paper's: the whole replay buffer of a SAC agent, sac.py), `random`;
    the first two under a noise schedule from random to competent, the shape of a replay buffer.
    `import_data.py` converts the authors' released datasets into this format.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import multiprocessing
import os
import re
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")  # no rendering: don't look for a display
import numpy as np
import torch

import sac
from plumbing import (ArgumentParser, HelpFormatter, Progress, UserError, bf16_available,
                      check_writable, pid_alive, run_main, sha256, write_json)
from sac import SACConfig

# --------------------------------------------------------------------------------------------------
# Facts from the paper and the authors' release (appendix 'Environments', 'MDDT', 'Dataset')

CW10 = ["hammer", "push-wall", "faucet-close", "push-back", "stick-pull", "handle-press-side",
        "push", "shelf-place", "window-close", "peg-unplug-side"]  # Continual World's fixed order
MT40 = ["assembly", "basketball", "bin-picking", "box-close", "button-press",
        "button-press-topdown", "button-press-topdown-wall", "button-press-wall", "coffee-button",
        "coffee-pull", "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock",
        "door-open", "door-unlock", "drawer-close", "drawer-open", "faucet-open", "hand-insert",
        "handle-press", "handle-pull", "handle-pull-side", "lever-pull", "peg-insert-side",
        "pick-out-of-hole", "pick-place", "pick-place-wall", "plate-slide", "plate-slide-back",
        "plate-slide-back-side", "plate-slide-side", "reach", "reach-wall", "soccer", "stick-push",
        "sweep", "sweep-into", "window-open"]
DMC10 = ["cartpole-balance", "finger-turn_easy", "finger-turn_hard", "fish-upright", "hopper-stand",
         "pendulum-swingup", "point_mass-easy", "reacher-hard", "walker-run", "walker-stand"]
DMC6 = ["ball_in_cup-catch", "cartpole-swingup", "cheetah-run", "finger-spin", "reacher-easy",
        "walker-walk"]
SUITES = {
    "mt40": [t + "-v3" for t in MT40], "cw10": [t + "-v3" for t in CW10],
    "mt50": [t + "-v3" for t in MT40 + CW10], "dmc10": DMC10, "dmc6": DMC6, "dmc16": DMC10 + DMC6,
}

STATE_DIM = 204     # the unified state space (appendix 'MDDT')
MAX_ACT_DIM = 6     # actions are padded to 6 tokens
# DMControl observation type -> (first index, width) in the unified state; Meta-World uses 0..38.
UNIFIED_LAYOUT = {
    "orientations": (0, 14), "velocity": (14, 27), "position": (41, 8), "touch": (49, 5),
    "target_position": (54, 2), "dist_to_target": (56, 1), "joint_angles": (57, 21),
    "upright": (78, 1), "target": (79, 3), "head_height": (82, 1), "extremities": (83, 12),
    "torso_vertical": (95, 3), "com_velocity": (98, 3), "arm_pos": (101, 16), "arm_vel": (117, 8),
    "hand_pos": (125, 4), "object_pos": (129, 4), "object_vel": (133, 3), "target_pos": (136, 4),
    "orientation": (140, 2), "to_target": (142, 2), "joints": (144, 14),
    "body_velocities": (158, 45), "height": (203, 1),
}
# RTGs land roughly in [0, 10] (section 2.3)
REWARD_SCALE = {"metaworld": 200.0, "dmcontrol": 100.0}
EPISODE_STEPS = {"metaworld": 200, "dmcontrol": 1000}
# DMControl [random-policy return, mean return of the authors' dataset]: the constants of the
# paper's data-normalized score, (score - random) / (data mean - random) (appendix 'Environments').
DMC_RANDOM_AND_DATA_MEAN = {
    "ball_in_cup-catch": (0.0, 926.719), "cartpole-balance": (350.391, 938.506),
    "cartpole-swingup": (27.414, 766.15), "cheetah-run": (3.207, 324.045),
    "finger-spin": (0.2, 834.629), "finger-turn_easy": (57.8, 800.645),
    "finger-turn_hard": (40.6, 676.144), "fish-upright": (229.406, 547.962),
    "hopper-stand": (1.296, 266.783), "pendulum-swingup": (0.0, 614.491),
    "point_mass-easy": (1.341, 779.273), "reacher-easy": (33.0, 849.241),
    "reacher-hard": (8.0, 779.947), "walker-run": (23.427, 344.794),
    "walker-stand": (134.701, 816.322), "walker-walk": (30.193, 773.174),
}
# Maximum return in the authors' datasets: the target return when acting on their imported data.
PAPER_TARGET_RETURN = {
    "assembly": 1285.642, "basketball": 1597.018, "bin-picking": 1308.598, "box-close": 1127.9013,
    "button-press": 1604.5227, "button-press-topdown": 1384.7,
    "button-press-topdown-wall": 1388.598, "button-press-wall": 1614.572, "coffee-button": 1698.32,
    "coffee-pull": 1475.0727, "coffee-push": 1694.6847, "dial-turn": 1887.328,
    "disassemble": 1536.4567, "door-close": 1587.8, "door-lock": 1831.5373, "door-open": 1608.812,
    "door-unlock": 1794.7213, "drawer-close": 1880.0, "drawer-open": 1762.81,
    "faucet-close": 1798.588, "faucet-open": 1783.7487, "hammer": 1724.842,
    "hand-insert": 1789.0467, "handle-press": 1929.8347, "handle-press-side": 1897.76,
    "handle-pull": 1759.07, "handle-pull-side": 1710.8367, "lever-pull": 1677.1973,
    "peg-insert-side": 1695.9867, "peg-unplug-side": 1619.82, "pick-out-of-hole": 1588.1173,
    "pick-place": 1300.692, "pick-place-wall": 1654.644, "plate-slide": 1713.0807,
    "plate-slide-back": 1806.1567, "plate-slide-back-side": 1833.7033,
    "plate-slide-side": 1748.304, "push": 1791.2247, "push-back": 1564.7233,
    "push-wall": 1746.7047, "reach": 1905.1067, "reach-wall": 1863.1053, "shelf-place": 1513.3307,
    "soccer": 1706.2247, "stick-pull": 1551.368, "stick-push": 1629.2633, "sweep": 1560.82,
    "sweep-into": 1815.9427, "window-close": 1559.3093, "window-open": 1717.4207,
    "ball_in_cup-catch": 1000.0, "cartpole-balance": 993.194, "cartpole-swingup": 857.492,
    "cheetah-run": 451.274, "finger-spin": 987.0, "finger-turn_easy": 1000.0,
    "finger-turn_hard": 1000.0, "fish-upright": 999.433, "hopper-stand": 975.575,
    "pendulum-swingup": 1000.0, "point_mass-easy": 998.373, "reacher-easy": 1000.0,
    "reacher-hard": 1000.0, "walker-run": 513.464, "walker-stand": 999.82, "walker-walk": 982.159,
}


# --------------------------------------------------------------------------------------------------
# Task names

ALL_TASKS = SUITES["mt50"] + SUITES["dmc16"]
_ALIASES = {re.sub(r"-v[0-9]$", "", t).replace("_", "-"): t for t in ALL_TASKS}


def canonical_task(name: str) -> str:
    """'hammer', 'hammer-v2', 'hammer-v3' -> 'hammer-v3'; 'cheetah_run' -> 'cheetah-run'."""
    key = re.sub(r"[-_]v[0-9]$", "", name.strip().lower()).replace("_", "-")
    if key not in _ALIASES:
        raise UserError(f"unknown task {name!r}; valid tasks: {', '.join(ALL_TASKS)}")
    return _ALIASES[key]


def resolve_tasks(suite: str | None = None, tasks: str | None = None) -> list[str]:
    """A suite ('mt40', 'mt40+dmc10') or a comma-separated task list -> canonical task names."""
    if bool(suite) == bool(tasks):
        raise UserError("give exactly one of --suite and --tasks")
    if tasks:
        names = [canonical_task(t) for t in tasks.split(",") if t.strip()]
        if not names:
            raise UserError(f"--tasks {tasks!r} names no task; e.g. --tasks hammer-v3,cheetah-run")
    else:
        names = []
        for s in suite.lower().split("+"):
            if s not in SUITES:
                raise UserError(f"unknown suite {s!r}; valid suites: {', '.join(SUITES)} "
                                "(join with '+')")
            names += SUITES[s]
    twice = sorted({t for t in names if names.count(t) > 1})
    if twice:   # a task named twice would be trained on twice
        raise UserError(f"{'--tasks' if tasks else '--suite'} names {', '.join(twice)} more than "
                        "once; name each task once")
    return names


def domain_of(task: str) -> str:
    return "metaworld" if task.endswith("-v3") else "dmcontrol"


def paper_name(task: str) -> str:
    """The paper's name without the Meta-World version: the key of the constant tables above."""
    return task[:-3] if task.endswith("-v3") else task


@dataclass(frozen=True)
class TaskSpec:
    name: str
    domain: str
    obs_dim: int            # raw observation size (what the dataset stores)
    act_dim: int
    state_index: tuple      # where each raw observation dim sits in the 204-dim unified state
    obs_keys: tuple         # DMControl: observation-dict keys in order (empty for Meta-World)

    @property
    def reward_scale(self) -> float:
        return REWARD_SCALE[self.domain]

    @property
    def max_steps(self) -> int:
        return EPISODE_STEPS[self.domain]

    @functools.cached_property
    def index(self) -> np.ndarray:   # state_index as an array, for fancy indexing
        return np.array(self.state_index)


@functools.lru_cache(maxsize=None)
def task_spec(task: str) -> TaskSpec:
    task = canonical_task(task)
    if domain_of(task) == "metaworld":
        return TaskSpec(task, "metaworld", 39, 4, tuple(range(39)), ())
    from dm_control import suite
    dom, name = task.split("-", 1)
    spec = suite.load(dom, name).observation_spec()
    index, keys = [], []
    for key, arr in spec.items():
        start, width = UNIFIED_LAYOUT[key]
        size = int(np.prod(arr.shape))
        assert size <= width, (task, key)
        index += range(start, start + size)
        keys.append(key)
    act_dim = suite.load(dom, name).action_spec().shape[0]
    return TaskSpec(task, "dmcontrol", len(index), act_dim, tuple(index), tuple(keys))


def to_unified(spec: TaskSpec, raw: np.ndarray) -> np.ndarray:
    """Raw observations (..., obs_dim) -> unified states (..., 204), zero in the dims the task
    does not have."""
    out = np.zeros(raw.shape[:-1] + (STATE_DIM,), np.float32)
    out[..., spec.index] = raw
    return out


# --------------------------------------------------------------------------------------------------
# Environments: reset() -> (obs, info); step(a) -> (obs, reward, terminated, truncated, info)

class MetaWorldEnv:
    """A Meta-World v3 task; object and goal positions re-drawn at every reset (goal observed)."""

    def __init__(self, task: str, seed: int = 0):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        self.spec = task_spec(task)
        env = ALL_V3_ENVIRONMENTS[self.spec.name]()
        # the MT benchmarks' setting: the goal is part of the state
        env._partially_observable = False
        # cached while the goal was hidden: it would clip the goal dims
        env.__dict__.pop("sawyer_observation_space", None)
        env._freeze_rand_vec = False        # new object/goal positions every episode ...
        env.seeded_rand_vec = True          # ... drawn from the env's own seeded generator
        env._set_task_called = True
        env.max_path_length = self.spec.max_steps   # the paper's 200-step episodes
        env.seed(seed)
        self.env = env

    @staticmethod
    def _obs(obs) -> np.ndarray:
        out = np.zeros(STATE_DIM, np.float32)
        out[:39] = obs   # Meta-World's 39 dims are the unified state's first 39
        return out

    def reset(self):
        obs, info = self.env.reset()
        return self._obs(obs), info

    def get_rng_state(self):  # object and goal positions come from here: for exact resumes
        return self.env.np_random.bit_generator.state

    def set_rng_state(self, state):
        self.env.np_random.bit_generator.state = state

    def step(self, action):
        obs, reward, _, truncated, info = self.env.step(np.clip(action[: self.spec.act_dim], -1, 1))
        info["success"] = bool(info["success"])
        return self._obs(obs), float(reward), False, bool(truncated), info


class DMControlEnv:
    """A dm_control suite task with action repeat 1 and 1000-step episodes."""

    def __init__(self, task: str, seed: int = 0):
        from dm_control import suite
        self.spec = task_spec(task)
        dom, name = self.spec.name.split("-", 1)
        self.env = suite.load(dom, name, task_kwargs={"random": seed})
        # each observation key fills one contiguous slice of the unified state
        starts = [UNIFIED_LAYOUT[k][0] for k in self.spec.obs_keys]
        self.slices = [(k, slice(s, s + int(np.prod(v.shape)))) for k, s, v in
                       zip(self.spec.obs_keys, starts, self.env.observation_spec().values())]

    def _obs(self, ts) -> np.ndarray:
        out = np.zeros(STATE_DIM, np.float32)
        for key, sl in self.slices:
            out[sl] = np.ravel(ts.observation[key])
        return out

    def reset(self):
        return self._obs(self.env.reset()), {}

    def get_rng_state(self):  # the task's initial-state randomness: for exact resumes
        kind, key, pos, has_gauss, gauss = self.env.task.random.get_state()
        return {"key": torch.from_numpy(key.astype(np.int64)), "pos": pos, "has_gauss": has_gauss,
                "gauss": gauss}

    def set_rng_state(self, s):
        self.env.task.random.set_state(("MT19937", s["key"].numpy().astype(np.uint32), s["pos"],
                                        s["has_gauss"], s["gauss"]))

    def step(self, action):
        ts = self.env.step(np.clip(action[: self.spec.act_dim], -1, 1))
        terminated = ts.last() and ts.discount == 0.0   # none of our 16 tasks terminates early
        return self._obs(ts), float(ts.reward), bool(terminated), ts.last() and not terminated, {}


def make_env(task: str, seed: int = 0):
    """A gymnasium-style environment whose observations are float32 204-dim unified states."""
    spec = task_spec(task)
    return (MetaWorldEnv if spec.domain == "metaworld" else DMControlEnv)(spec.name, seed)


class VecEnv:
    """Steps many environments (any mix of tasks) as one batch, one episode each.

    Actions come as one (n, 6) array, padded beyond each task's action dims. An environment whose
    episode has ended stays done: its reward is 0 and its observation repeats, so a caller can keep
    stepping the whole batch until `all(done)` (Meta-World ends at 200 steps, DMControl at 1000).
    """

    def __init__(self, tasks: list[str], seed: int = 0):
        self.envs = [make_env(t, seed + i) for i, t in enumerate(tasks)]
        self.specs = [e.spec for e in self.envs]
        self.act_dims = np.array([s.act_dim for s in self.specs])

    def reset(self) -> np.ndarray:
        n = len(self.envs)
        self.done = np.zeros(n, bool)
        self.returns, self.lengths = np.zeros(n), np.zeros(n, int)
        self.success, self.success_any = np.zeros(n, bool), np.zeros(n, bool)
        self.obs = np.stack([e.reset()[0] for e in self.envs])
        return self.obs.copy()

    def step(self, actions: np.ndarray):
        rewards = np.zeros(len(self.envs), np.float32)
        for i in np.flatnonzero(~self.done):
            obs, r, term, trunc, info = self.envs[i].step(actions[i])
            self.obs[i], rewards[i] = obs, r
            self.returns[i] += r
            self.lengths[i] += 1
            # success as the authors' code records it: the flag at the last step; _any: any step
            self.success[i] = info.get("success", False)
            self.success_any[i] |= self.success[i]
            self.done[i] = term or trunc
        return self.obs.copy(), rewards, self.done.copy()


# --------------------------------------------------------------------------------------------------
# The dataset format (appendix 'Dataset'): OUT/<domain>/<task>/{arrays .npy, meta.json}

ARRAYS = {  # file -> dtype
    "observations": np.float32, "actions": np.float32, "rewards": np.float32,
    "episode_ends": np.int64,
}


def episode_stats(rewards: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    """Per-episode returns from the flat reward array (one vectorized pass)."""
    csum = np.concatenate([[0.0], np.cumsum(rewards, dtype=np.float64)])
    return csum[episode_ends] - csum[np.concatenate([[0], episode_ends[:-1]])]


def write_dataset(folder: Path, task: str, arrays: dict, info: dict) -> Path:
    """Write one task's dataset to `folder/<domain>/<task>/` atomically: into a temporary folder
    that is renamed only when complete, so a killed run never leaves a complete-looking dataset."""
    spec = task_spec(task)
    final = Path(folder) / spec.domain / spec.name
    tmp = final.parent / f".{spec.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    meta = {"task": spec.name, "domain": spec.domain, "obs_dim": spec.obs_dim,
            "act_dim": spec.act_dim}
    for name, dtype in ARRAYS.items():
        np.save(tmp / f"{name}.npy", np.ascontiguousarray(arrays[name], dtype=dtype))
    returns = episode_stats(arrays["rewards"], arrays["episode_ends"])
    meta.update(episodes=len(returns), transitions=len(arrays["rewards"]),
                return_mean=float(returns.mean()), return_max=float(returns.max()),
                return_min=float(returns.min()), return_std=float(returns.std()))
    meta.update(info)
    meta["sha256"] = {f"{n}.npy": sha256(tmp / f"{n}.npy") for n in ARRAYS}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    return final


def is_complete(folder: Path, task: str) -> bool:
    return (Path(folder) / task_spec(task).domain / canonical_task(task) / "meta.json").exists()


class Dataset:
    """One task's dataset, memory-mapped. `sample` draws context windows by index arithmetic."""

    def __init__(self, path: Path, meta: dict, arrays: dict):
        self.path, self.meta = path, meta
        self.spec = task_spec(meta["task"])
        self.observations, self.actions = arrays["observations"], arrays["actions"]
        self.rewards, self.episode_ends = arrays["rewards"], arrays["episode_ends"]
        self.episode_starts = np.concatenate([[0], self.episode_ends[:-1]])
        # Prefix sums of rewards (float64): RTG_t = sum of rewards from t to the episode's end.
        self._csum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])

    def __len__(self):
        return len(self.rewards)

    @property
    def target_return(self) -> float:
        """What acting conditions on: the dataset's maximum return (appendix 'Pre-training')."""
        if self.meta.get("collector") == "import":
            return PAPER_TARGET_RETURN[paper_name(self.spec.name)]
        return float(self.meta["return_max"])

    def sample(self, n: int, context: int, rng: np.random.Generator,
               first: int | None = None) -> dict:
        """n windows of `context` consecutive timesteps, uniform over every window that lies inside
        one episode (first: only those starting in an episode's first `first` steps). Rewards and
        RTGs are divided by the domain's reward scale (section 2.3); states are padded to 204 dims
        and actions to 6 (padding is 0; `act_dim` says how many are real)."""
        valid = self.episode_ends - self.episode_starts - context + 1   # window starts per episode
        if first is not None:
            valid = np.minimum(valid, first)
        cum = np.cumsum(valid)
        u = rng.integers(0, cum[-1], size=n)
        ep = np.searchsorted(cum, u, side="right")
        start = self.episode_starts[ep] + u - (cum[ep] - valid[ep])
        idx = start[:, None] + np.arange(context)                            # (n, context)
        obs, act = self.observations[idx], self.actions[idx]   # memmap gather: (n, context, dim)
        scale = self.spec.reward_scale
        actions = np.zeros((n, context, MAX_ACT_DIM), np.float32)
        actions[..., : self.spec.act_dim] = act
        end = self.episode_ends[ep][:, None]
        return {
            "states": to_unified(self.spec, obs),
            "actions": actions,
            "rewards": self.rewards[idx] / scale,
            "rtg": ((self._csum[end] - self._csum[idx]) / scale).astype(np.float32),
            "timesteps": idx - self.episode_starts[ep][:, None],
            "act_dim": np.full(n, self.spec.act_dim),
        }


def remake_hint(path: Path, meta: dict | None = None) -> str:
    """How to replace a bad dataset folder: from the authors' files again if it was imported (an
    input to find, not a file to delete), else by collecting it again."""
    root, how = path.parent.parent, (meta or {}).get("collector")
    if how == "import":
        src = meta.get("source", "PATH")
        return f"import it again from the authors' files: `import_data.py {src} --out {root}`"
    policy = f" --policy {how}" if how in ("sac", "scripted", "random") else ""
    return (f"remove {path} and collect it again: `collect.py --tasks {path.name}{policy} "
            f"--out {root}`")


def load_dataset(path, verify: bool = True) -> Dataset:
    """Memory-map one task's dataset folder and check it. Any failed check raises a UserError that
    names the file and what is wrong. `verify` also hashes every array and scans the values (reads
    it all once)."""
    path = Path(path)
    if not (path / "meta.json").exists():
        what = "no dataset" if not path.exists() else "an incomplete dataset (no meta.json)"
        raise UserError(f"{path}: {what}; make it with `python collect.py --tasks {path.name} "
                        f"--out {path.parent.parent}` or import the authors' with import_data.py")
    try:
        meta = json.loads((path / "meta.json").read_text())
        spec = task_spec(meta["task"])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise UserError(f"{path / 'meta.json'}: corrupt ({e}); {remake_hint(path)}")
    arrays = {}
    for name, dtype in ARRAYS.items():
        f = path / f"{name}.npy"
        try:
            arrays[name] = np.load(f, mmap_mode="r")
        except (OSError, ValueError, EOFError) as e:
            raise UserError(f"{f}: unreadable or truncated ({e}); {remake_hint(path, meta)}")
        if arrays[name].dtype != dtype:
            raise UserError(f"{f}: dtype {arrays[name].dtype}, expected {np.dtype(dtype).name}")
    n = len(arrays["rewards"])
    shapes = {"observations": (n, spec.obs_dim), "actions": (n, spec.act_dim), "rewards": (n,)}
    for name, shape in shapes.items():
        if arrays[name].shape != shape:
            raise UserError(f"{path / name}.npy: shape {arrays[name].shape}, expected {shape} for "
                            f"{spec.name}")
    ends = arrays["episode_ends"]
    bad = ends.ndim != 1 or len(ends) == 0 or ends[0] <= 0 or ends[-1] != n
    if bad or np.any(np.diff(ends) <= 0):
        raise UserError(f"{path}/episode_ends.npy: must be strictly increasing episode end indices "
                        f"ending at {n}")
    if verify:
        for name in ARRAYS:
            f = path / f"{name}.npy"
            if meta.get("sha256", {}).get(f.name) != sha256(f):
                raise UserError(f"{f}: sha256 does not match meta.json (the file changed or is "
                                f"corrupt); {remake_hint(path, meta)}")
        chunk = 1 << 20
        for name in ("observations", "actions", "rewards"):
            for i in range(0, n, chunk):
                block = np.asarray(arrays[name][i: i + chunk])
                if not np.isfinite(block).all():
                    raise UserError(f"{path / name}.npy: non-finite values near row {i}")
                if name == "actions" and np.abs(block).max(initial=0) > 1.0:
                    raise UserError(f"{path}/actions.npy: actions outside [-1, 1] near row {i}")
    return Dataset(path, meta, arrays)


# --------------------------------------------------------------------------------------------------
# The paper's metrics (appendix 'Environments'): success rate, data-normalized score

def normalized_score(task: str, score: float) -> float:
    """DMControl's data-normalized score with the paper's constants (appendix 'Environments'):
    (score - random) / (authors' data mean - random), the same for every dataset."""
    random, data_mean = DMC_RANDOM_AND_DATA_MEAN[paper_name(canonical_task(task))]
    return (score - random) / (data_mean - random)


def own_data_score(task: str, score: float, meta: dict) -> float | None:
    """The same with our dataset's mean return in place of the authors': how close the model comes
    to the data it imitates (None where that mean is no better than random: no scale)."""
    random = DMC_RANDOM_AND_DATA_MEAN[paper_name(canonical_task(task))][0]
    data_mean = meta["return_mean"]
    return (score - random) / (data_mean - random) if data_mean > random else None


# --------------------------------------------------------------------------------------------------
# Collectors. Each returns the arrays of the dataset format and the settings meta.json records.

def rollout(task: str, episodes: int, seed: int, policy, progress: Progress | None = None) -> dict:
    """Run `episodes` full episodes of `policy(obs, episode, info) -> action` (info: the step
    before's, {} after a reset) and record every transition (s_t, a_t, r_t). Observations are
    stored raw (unpadded), as the dataset format asks. For Meta-World, beside them: the success
    rate at the last step and at any step, and `outcomes`, per episode (success at the last step,
    at any step, the object's distance to its goal at the last step in metres)."""
    env, spec = make_env(task, seed), task_spec(task)
    T = spec.max_steps
    obs_buf = np.zeros((episodes * T, spec.obs_dim), np.float32)
    act_buf = np.zeros((episodes * T, spec.act_dim), np.float32)
    rew_buf = np.zeros(episodes * T, np.float32)
    ends, last, anywhere, dist, n, index = [], [], [], [], 0, spec.index
    for ep in range(episodes):
        obs, info = env.reset()
        ever, done = False, False
        while not done:
            a = np.clip(policy(obs, ep, info), -1.0, 1.0)
            obs_buf[n], act_buf[n] = obs[index], a
            obs, rew_buf[n], term, trunc, info = env.step(a)
            ever |= info.get("success", False)
            done, n = term or trunc, n + 1
        ends.append(n)
        last.append(info.get("success", False))
        anywhere.append(ever)
        dist.append(info.get("obj_to_target", np.nan))
        if progress:
            progress.update(n)
    out = {"observations": obs_buf[:n], "actions": act_buf[:n], "rewards": rew_buf[:n],
           "episode_ends": np.array(ends, np.int64)}
    if spec.domain == "metaworld":
        out["success_rate"] = float(np.mean(last))        # the paper's metric: the last step
        out["success_rate_any"] = float(np.mean(anywhere))
        out["outcomes"] = np.array([last, anywhere, dist], np.float64).T
    return out


def outcome_stats(outcomes: np.ndarray) -> dict:
    """rollout's per-episode outcomes -> success at the last step and at any step, and the median
    episode's distance of the object to its goal at the last step."""
    return {"episodes": len(outcomes), "success_rate": float(outcomes[:, 0].mean()),
            "success_rate_any": float(outcomes[:, 1].mean()),
            "obj_to_target_last": float(np.median(outcomes[:, 2]))}


def collect_random(task: str, episodes: int, seed: int, progress=None) -> tuple[dict, dict]:
    rng, act_dim = np.random.default_rng(seed), task_spec(task).act_dim
    data = rollout(task, episodes, seed, lambda obs, ep, info: rng.uniform(-1, 1, act_dim),
                   progress)
    return data, {"collector": "random"}


def noise_schedule(episodes: int, start: float, end: float, frac: float) -> np.ndarray:
    """The random-action rate of each episode: falls linearly from `start` (first episode) to `end`
    over the first `frac` of the episodes and stays there, the shape of a SAC replay buffer (the
    paper's data): a short random phase, then mostly competent behaviour."""
    if episodes == 1:
        return np.array([end])
    fall = max(1, round(frac * episodes))   # episodes over which the rate falls
    return np.interp(np.arange(episodes), [0, max(fall - 1, 1e-9)], [start, end])


class HoldingExpert:
    """Meta-World's scripted expert, ending its episodes inside the success region with a hold a
    policy can imitate from what it observes. The scripted policies never stop: past success they
    push on and leave the region before the last step, where the paper's metric reads success:
    1) settle: past the first success the expert goes on while its object still creeps nearer the
       goal (obj_to_target falls by > SETTLE a step, yet is > SETTLE_HORIZON such steps away), at
       most SETTLE_STEPS steps, so that the hold starts inside the region, not at its edge;
    2) hold: damp the hand to rest, a = -HOLD_DAMPING * (hand - the hand a frame before) with that
       step's grip: a function of the observation alone, which holds the previous frame; a task in
       HOLD_BEYOND also pulls toward a point a few cm on. Lost success: the expert takes over.
    hold=False: the plain expert."""

    def __init__(self, name: str, hold: bool = True):
        import warnings
        from metaworld.policies import ENV_POLICY_MAP
        warnings.filterwarnings("ignore", message="Constant.*may be too high")   # their gains
        self.expert, self.hold, self.beyond = ENV_POLICY_MAP[name](), hold, HOLD_BEYOND.get(name)
        self.holding, self.settling, self.grip, self.at, self.dist = False, 0, 0.0, None, math.inf

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        """obs: the unified state; info: the step before's (success, obj_to_target), {} at reset."""
        dist = info.get("obj_to_target", math.inf)
        fall, self.dist = self.dist - dist, dist
        creeping = SETTLE < fall and SETTLE_HORIZON * fall < dist
        if not (self.hold and info.get("success", False)):
            self.holding, self.settling = False, 0
            return self.expert.get_action(obs[:39].astype(np.float64))
        if not self.holding and creeping and self.settling < SETTLE_STEPS:
            self.settling += 1
            return self.expert.get_action(obs[:39].astype(np.float64))
        hand, before = obs[:3], obs[18:21]   # the observation holds the previous frame's too
        if not self.holding:
            self.holding, self.at = True, hand.copy()
            self.grip = self.expert.get_action(obs[:39].astype(np.float64))[3]
            if self.beyond:
                metres, obj = self.beyond
                to_goal = (obs[36:39] - obs[obj]) * [1, 1, 0]   # in the table's plane
                self.at = hand + metres * to_goal / max(np.linalg.norm(to_goal), 1e-6)
        pull = HOLD_GAIN * (self.at - hand) if self.beyond else 0.0
        return np.append(np.clip(pull - HOLD_DAMPING * (hand - before), -1, 1), self.grip)


SETTLE, SETTLE_HORIZON, SETTLE_STEPS = 1e-3, 8, 30   # metres a step; steps to the goal; steps
HOLD_DAMPING = 100.0   # 1 action unit per cm/step: a mocap step undoes the hand's last step
# Tasks whose hold pulls on: (metres past the hand toward the goal, the slice of the observation
# holding the object that has to reach it). stick-pull's stick hooks the thermos (obs 11:14) by a
# few mm, and a hold in place lets it slip out
HOLD_BEYOND = {"stick-pull-v3": (0.05, slice(11, 14))}
HOLD_GAIN = 25.0       # action units per metre of the pull: the scripted experts' own gain


def collect_scripted(task: str, episodes: int, seed: int, noise_start: float = 1.0,
                     noise_end: float = 0.0, noise_frac: float = 0.25, progress=None,
                     hold: bool = True) -> tuple[dict, dict]:
    """Meta-World's scripted expert (holding success, see HoldingExpert), epsilon-random under
    `noise_schedule`: with the episode's rate a step takes a uniform random action."""
    spec = task_spec(task)
    if spec.domain != "metaworld":
        raise UserError(f"--policy scripted has experts for Meta-World only, not {task}; "
                        "use expert, sac or random")
    expert, rng = HoldingExpert(spec.name, hold), np.random.default_rng(seed)
    eps = noise_schedule(episodes, noise_start, noise_end, noise_frac)

    def policy(obs, ep, info):
        a = expert.act(obs, info)   # every step: a random one may end or begin a hold
        return rng.uniform(-1, 1, spec.act_dim) if rng.random() < eps[ep] else a

    data = rollout(task, episodes, seed, policy, progress)
    outcomes = data.pop("outcomes")
    return data, {"collector": "scripted", "hold": hold, "noise_start": noise_start,
                  "noise_end": noise_end, "noise_frac": noise_frac,
                  # the expert alone: what the held episodes show a policy
                  "noise_free": outcome_stats(outcomes[eps == 0]) if (eps == 0).any() else None}


def collect_expert(task: str, episodes: int, seed: int, noise_start: float = 1.0,
                   noise_end: float = 0.0, noise_frac: float = 0.25, progress=None,
                   root: Path | None = None) -> tuple[dict, dict]:
    """A shipped DMControl expert (see `ship_expert`) under the same schedule; its competent
    steps sample the SAC policy, as a replay buffer's do. Its fp32 actor rounds as the CPU's
    kernels do, so two CPU models may write two datasets (Meta-World's scripted data is one)."""
    spec, root = task_spec(task), root or EXPERTS
    expert, rng = load_expert(task, root), np.random.default_rng(seed)
    eps = noise_schedule(episodes, noise_start, noise_end, noise_frac)

    def policy(obs, ep, info):
        if rng.random() < eps[ep]:
            return rng.uniform(-1, 1, spec.act_dim)
        return expert.act(obs[spec.index], deterministic=False, rng=rng)

    data = rollout(task, episodes, seed, policy, progress)
    return data, {"collector": "expert", "expert_sha256": sha256(expert_path(task, root)),
                  "noise_start": noise_start, "noise_end": noise_end, "noise_frac": noise_frac}


# Episodes a task for the scripted and expert collectors: 100K transitions, 1/20 of the paper's
# Meta-World data and 1/10 of its DMControl data (appendix 'Dataset'); on fewer, a small model
# fits the data and then fails in closed loop
EPISODES = {"metaworld": 500, "dmcontrol": 100}


# --------------------------------------------------------------------------------------------------
# SAC's replay buffer as a dataset (`--policy sac`, the paper's collector)

# `--preset` of `--policy sac`: the paper's networks and budgets, and budgets for a CPU
SAC_PRESETS = {
    "paper": {"metaworld": dict(hidden=256, steps=2_000_000),
              "dmcontrol": dict(hidden=1024, steps=1_000_000)},
    # a replay buffer from random to a half-trained agent (the default DMControl data of `small` is
    # the shipped experts' instead: `--policy expert`)
    "small": {"metaworld": dict(hidden=256, steps=100_000),
              "dmcontrol": dict(hidden=256, steps=50_000)},
    # seconds: for tests and `reproduce.sh tiny`, where SAC only has to run, not to learn
    "tiny": {"metaworld": dict(hidden=64, steps=2_000), "dmcontrol": dict(hidden=64, steps=2_000)},
}


class RawObs:
    """SAC learns from the task's own observation dims, not the zero-padded unified state."""

    def __init__(self, env):
        self.env, self.index, self.act_dim = env, env.spec.index, env.spec.act_dim

    def reset(self):
        obs, info = self.env.reset()
        return obs[self.index], info

    def step(self, action):
        obs, *rest = self.env.step(action)
        return (obs[self.index], *rest)

    def get_rng_state(self):
        return self.env.get_rng_state()

    def set_rng_state(self, state):
        self.env.set_rng_state(state)


def collect_sac(task: str, steps: int | None, seed: int, out: Path, label: str = "",
                preset: str = "small", eval_every: int = 10_000, eval_episodes: int = 10,
                ckpt_every: int = 10_000, compile: bool = True,
                bf16: bool = True) -> tuple[dict, dict]:
    """Train a SAC expert on `task` and return its whole replay buffer (`steps` None: the preset's
    budget). Every `ckpt_every` steps (at an episode boundary; 0: never) the run's state goes to
    OUT/<domain>/.<task>.partial/, so a killed run resumes there. `eval_every` 0: no evaluations."""
    spec = task_spec(task)
    p = SAC_PRESETS[preset][spec.domain]
    make_cfg = SACConfig if spec.domain == "metaworld" else SACConfig.dmcontrol
    cfg = make_cfg(hidden=p["hidden"], compile=compile,
                   bf16=bf16 and bf16_available(torch.device("cpu")))
    steps = p["steps"] if steps is None else steps
    state_file = Path(out) / spec.domain / f".{spec.name}.partial" / "sac_state.pt"
    state = sac.read_state(state_file, cfg, steps) if state_file.exists() else None
    if state:
        print(f"{label}: resuming SAC at step {state['step']}", file=sys.stderr)
    prog, t0 = Progress(steps, label), time.time()
    start = state["step"] if state else 0
    res = sac.train(RawObs(make_env(task, seed)), steps, cfg, seed,
                    progress=lambda t, s: prog.update(t, f"episode return {s['return']:.1f}"),
                    eval_env=RawObs(make_env(task, seed + 10_000)), eval_every=eval_every,
                    eval_episodes=eval_episodes, state=state, checkpoint_every=ckpt_every,
                    on_checkpoint=lambda s: sac.save_state(state_file, s), act_dim=spec.act_dim)
    wall = time.time() - t0
    phases = max(steps - max(start, cfg.learning_starts), 0) // cfg.update_every
    updates = phases * cfg.gradient_steps
    data = {k: res[k] for k in ("observations", "actions", "rewards", "episode_ends")}
    if spec.domain == "metaworld":
        data["success_rate"] = float(res["episode_last_successes"].mean())
        data["success_rate_any"] = float(res["episode_successes"].mean())
    info = {"collector": "sac", "preset": preset, "steps": steps, "sac": asdict(cfg),
            "eval_curve": res["curve"], "updates": updates,
            "updates_per_s_incl_env": round(updates / wall, 1)}
    return data, info


# --------------------------------------------------------------------------------------------------
# DMControl experts: the paper's data is SAC's replay buffer after 1M steps, CPU-hours a task.
# Instead SAC trains once per task to the authors' data mean, its actor ships in experts/, and
# `--policy expert` rolls it out under the noise schedule: a task's dataset in seconds.

EXPERTS = Path(__file__).resolve().parent / "experts"
EXPERT_MARGIN = 0.05  # the experts through walker-stand and finger-spin trained to 0.1


def expert_target(task: str) -> float:
    """The deterministic return at which expert training stops: the authors' data mean plus
    EXPERT_MARGIN of the way to the maximum 1000, so that the best of many 10-episode evaluations
    still holds on unseen episodes and the noisy rollouts average near the mean."""
    data_mean = DMC_RANDOM_AND_DATA_MEAN[task][1]
    return data_mean + EXPERT_MARGIN * (1000.0 - data_mean)


def expert_path(task: str, root: Path = EXPERTS) -> Path:
    return Path(root) / f"{task}.pt"


def load_expert(task: str, root: Path = EXPERTS) -> sac.Expert:
    return sac.Expert(expert_path(task, root), task_spec(task).obs_dim)


def ship_expert(task: str, seed: int = 0, max_steps: int = 500_000, root: Path = EXPERTS,
                **kw) -> dict:
    """Train `task`'s expert (sac.train_expert, to `expert_target`) into root/<task>.pt; its
    figures and learning curve, beside the paper's constants, into root/<task>.json."""
    if domain_of(task) != "dmcontrol":
        raise UserError(f"--train-experts trains DMControl experts; {task} is Meta-World (its "
                        "scripted experts ship with metaworld)")
    random, data_mean = DMC_RANDOM_AND_DATA_MEAN[task]
    info = {**sac.train_expert(lambda s: RawObs(make_env(task, s)), expert_target(task),
                               expert_path(task, root), seed, max_steps, **kw),
            "paper_random": random, "paper_data_mean": data_mean}
    write_json(Path(root) / f"{task}.json", info)
    return info


# --------------------------------------------------------------------------------------------------
# The command line

def summary_table(out: Path, tasks: list[str]) -> str:
    """A Markdown table of the datasets' statistics (from meta.json), with the paper's random-policy
    return and the score normalized by the paper's constants for DMControl."""
    rows = ["| task | episodes | transitions | return mean | return max | success (last step) | "
            "success (any step) | noise-free episodes: last / any step, distance to goal at the "
            "end | paper random return | paper data mean | normalized (paper constants) |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in tasks:
        spec = task_spec(t)
        p = Path(out) / spec.domain / spec.name / "meta.json"
        if not p.exists():
            continue
        m = json.loads(p.read_text())
        sr, sa = (f"{m[k]:.2f}" if k in m else "-" for k in ("success_rate", "success_rate_any"))
        rnd = mean = ns = held = "-"
        if m.get("noise_free"):
            h = m["noise_free"]
            held = (f"{h['success_rate']:.2f} / {h['success_rate_any']:.2f}, "
                    f"{100 * h['obj_to_target_last']:.1f} cm")
        if spec.domain == "dmcontrol":
            rnd, mean = (f"{x:.1f}" for x in DMC_RANDOM_AND_DATA_MEAN[t])
            ns = f"{normalized_score(t, m['return_mean']):.2f}"
        rows.append(f"| {t} | {m['episodes']} | {m['transitions']} | {m['return_mean']:.1f} | "
                    f"{m['return_max']:.1f} | {sr} | {sa} | {held} | {rnd} | {mean} | {ns} |")
    return "\n".join(rows)


def check_args(args) -> None:
    """Refuse flag values that make no run, before any work (0 means never where --help says so)."""
    lowest = {"--episodes": (args.episodes, 1, ""), "--steps": (args.steps, 1, ""),
              "--eval-episodes": (args.eval_episodes, 1, " (--eval-every 0 skips evaluation)"),
              "--eval-every": (args.eval_every, 0, " (0: never)"),
              "--ckpt-every": (args.ckpt_every, 0, " (0: never)"), "--seed": (args.seed, 0, ""),
              "--workers": (args.workers, 1, "")}
    for flag, (value, low, hint) in lowest.items():
        if value is not None and value < low:
            raise UserError(f"{flag} must be at least {low}, got {value}{hint}")
    if args.seed >= 2**31:   # dm_control seeds its tasks' RandomState with seed + i
        raise UserError(f"--seed must be below 2**31, got {args.seed}")
    for flag, value in (("--noise-start", args.noise_start), ("--noise-end", args.noise_end),
                        ("--noise-frac", args.noise_frac)):
        if not 0 <= value <= 1:   # (NaN fails this too)
            raise UserError(f"{flag} must be in [0, 1], got {value}")


def make_parser() -> ArgumentParser:
    p = ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    p.add_argument("--suite", help=f"one of {', '.join(SUITES)}, or several joined with '+' "
                   "(give this or --tasks)")
    p.add_argument("--tasks", help="comma-separated task names, e.g. hammer-v3,cheetah-run "
                   "(give this or --suite)")
    p.add_argument("--policy", choices=["sac", "scripted", "expert", "random"],
                   help="the collector: SAC's replay buffer (the paper's), Meta-World's scripted "
                   "or the shipped DMControl experts, or random actions (default: scripted on "
                   "Meta-World; on DMControl expert, sac at --preset paper)")
    p.add_argument("--preset", choices=list(SAC_PRESETS), default="small",
                   help="data goes to data/<preset>; for sac also its networks and budget "
                   "(SAC_PRESETS: paper 256/1024 wide, 2M/1M steps on Meta-World/DMControl)")
    p.add_argument("--out", help="dataset root: writes OUT/<domain>/<task>/ (default: "
                   "data/<preset>)")
    p.add_argument("--episodes", type=int,
                   help="scripted, expert, random: episodes per task (default: 500 on Meta-World, "
                   "100 on DMControl, whose episodes are 5x longer: 100K transitions a task)")
    p.add_argument("--steps", type=int, help="sac: environment steps per task (default: the "
                   "preset's)")
    p.add_argument("--eval-every", type=int, default=10_000,
                   help="sac: evaluate the agent every N steps (0: never)")
    p.add_argument("--eval-episodes", type=int, default=10, help="sac: episodes per evaluation")
    p.add_argument("--ckpt-every", type=int, default=10_000,
                   help="sac: save the run's resume state every N steps (0: never)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="sac: torch.compile the update (compiles once; faster after)")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True,
                   help="sac: bf16 hidden matmuls where the CPU has them natively (AMX, "
                   "AVX512-BF16); they round otherwise than fp32: other data from one seed")
    p.add_argument("--noise-start", type=float, default=1.0,
                   help="scripted, expert: random-action rate of the first episode")
    p.add_argument("--noise-end", type=float, default=0.0,
                   help="scripted, expert: random-action rate after the fall")
    p.add_argument("--hold", action=argparse.BooleanOptionalAction, default=True,
                   help="scripted: hold the success region once reached (see HoldingExpert; "
                   "--no-hold: Meta-World's plain experts, which push on past it)")
    p.add_argument("--noise-frac", type=float, default=0.25,
                   help="scripted, expert: fraction of the episodes over which the rate falls "
                   "(1: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the environments and collectors")
    p.add_argument("--workers", type=int, default=os.cpu_count(),
                   help="scripted, expert, random: tasks collected at once, one process each "
                   "(default: this machine's cores); the data are the same for any number")
    p.add_argument("--experts", default=str(EXPERTS), help="expert, --train-experts: the "
                   "folder of the DMControl experts (<task>.pt, <task>.json)")
    p.add_argument("--train-experts", action="store_true", help="instead of collecting, train a "
                   "SAC expert per DMControl task to the authors' data mean (--steps: at most; "
                   "default 500K) into --experts")
    p.add_argument("--check", action="store_true", help="instead of collecting, validate every "
                   "dataset under --out (sha256, shapes, values) and print their table")
    return p


def collect_task(task: str, policy: str, episodes: int, args, out: Path,
                 label: str | None) -> None:
    """Collect one task's dataset into out/<domain>/<task>/ (atomic). label None: no progress line
    (a worker of --workers; the parent shows the whole run's)."""
    spec, t0 = task_spec(task), time.time()
    if policy == "sac":
        data, info = collect_sac(task, args.steps, args.seed, out, label or task, args.preset,
                                 args.eval_every, args.eval_episodes, args.ckpt_every,
                                 args.compile, args.bf16)
    else:
        prog = Progress(episodes * spec.max_steps, label) if label else None
        noise = (args.noise_start, args.noise_end, args.noise_frac)
        if policy == "random":
            data, info = collect_random(task, episodes, args.seed, prog)
        elif policy == "scripted":
            data, info = collect_scripted(task, episodes, args.seed, *noise, prog, args.hold)
        else:
            data, info = collect_expert(task, episodes, args.seed, *noise, prog,
                                        Path(args.experts))
    info.update(seed=args.seed, wall_s=round(time.time() - t0, 1))
    for key in ("success_rate", "success_rate_any"):   # Meta-World: last step, any step
        if key in data:
            info[key] = data.pop(key)
    write_dataset(out, task, data, info)
    # the dataset is complete: SAC's resume state has served
    shutil.rmtree(out / spec.domain / f".{spec.name}.partial", ignore_errors=True)


def main(argv=None):
    args = make_parser().parse_args(argv)
    out = Path(args.out or f"data/{args.preset}")
    check_args(args)
    if args.check:
        # a `.<task>.tmp-<pid>` folder is a dataset still being written (or a killed run's): skip
        folders = sorted(m.parent for m in out.glob("*/*/meta.json")
                         if not m.parent.name.startswith("."))
        if not folders:
            raise UserError(f"{out}: no datasets found (expected {out}/<domain>/<task>/meta.json)")
        print(summary_table(out, [load_dataset(f).spec.name for f in folders]))
        return
    tasks = resolve_tasks(args.suite, args.tasks)
    if args.train_experts:
        for task in tasks:
            if (Path(args.experts) / f"{task}.json").exists():
                print(f"{task}: expert exists, skipped", file=sys.stderr)
                continue
            r = ship_expert(task, args.seed, args.steps or 500_000, Path(args.experts),
                            compile=args.compile)
            print(f"{task}: {r['steps']} steps, {r['cpu_s'] / 60:.0f} CPU-min, return "
                  f"{r['return_mean']:.0f} (authors' data mean {r['paper_data_mean']:.0f}, "
                  f"random {r['paper_random']:.0f})", flush=True)
        return
    def policy_of(task):
        if args.policy:
            return args.policy
        if domain_of(task) == "metaworld":
            return "scripted"
        return "sac" if args.preset == "paper" else "expert"
    for wrong, domain, hint in (("scripted", "dmcontrol", "expert, sac or random"),
                                ("expert", "metaworld", "scripted, sac or random")):
        bad = [t for t in tasks if policy_of(t) == wrong and domain_of(t) == domain]
        if bad:
            raise UserError(f"--policy {wrong} has no experts for {', '.join(bad)}; use {hint}")
    for t in tasks:   # a missing or torn expert file: before any work
        if policy_of(t) == "expert":
            load_expert(t, Path(args.experts))
    check_writable(out, sorted({out / domain_of(t) for t in tasks}))
    for d in out.glob("*/.*.tmp-*"):   # leftovers of killed runs; a live collector's are kept
        pid = d.name.rsplit("-", 1)[1]
        if pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)
    todo = []
    for i, task in enumerate(tasks):
        if is_complete(out, task):
            print(f"[{i + 1}/{len(tasks)}] {task}: complete, skipped", file=sys.stderr)
        else:
            episodes = args.episodes or EPISODES[domain_of(task)]
            todo.append((f"[{i + 1}/{len(tasks)}] {task}", task, policy_of(task), episodes))
    workers = min(args.workers, len(todo))
    if workers <= 1 or any(job[2] == "sac" for job in todo):   # SAC: one at a time, its threads
        for label, task, policy, episodes in todo:
            collect_task(task, policy, episodes, args, out, label)
    else:   # independent tasks, one process each; the progress counts finished tasks' steps
        steps = {task: n * task_spec(task).max_steps for _, task, _, n in todo}
        prog, done = Progress(sum(steps.values()), f"{len(todo)} tasks, {workers} workers"), 0
        prog.update(0, force=True)
        # spawn: no forked torch or MuJoCo state; one thread each: the experts are small MLPs
        with ProcessPoolExecutor(workers, multiprocessing.get_context("spawn"),
                                 initializer=torch.set_num_threads, initargs=(1,)) as pool:
            jobs = {pool.submit(collect_task, task, policy, n, args, out, None): task
                    for _, task, policy, n in todo}
            try:
                for job in as_completed(jobs):
                    job.result()   # a worker's UserError ends the run here, as one line
                    done += steps[jobs[job]]
                    prog.update(done, f"({jobs[job]} done)", force=True)
            except BaseException:
                pool.shutdown(cancel_futures=True)
                raise
    print(summary_table(out, tasks))


if __name__ == "__main__":
    run_main(main)
