"""Stage 1 of the L2M pipeline: environments, the dataset format, and the data collectors.

    python collect.py --suite mt40 --policy scripted --episodes 100    # -> data/small (--preset)
    python collect.py --suite dmc10 --policy sac --preset small
    python collect.py --import PATH --out data/paper
    python collect.py --check                                           # validate data/small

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
  * Collectors: `sac` (the paper's appendix 'Dataset': the whole replay buffer of a SAC agent),
    `scripted` (Meta-World's expert policies under a noise schedule from random to expert),
    `random`.
"""
from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import os
import re
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")  # no rendering: don't look for a display
import numpy as np
import torch
import torch.nn.functional as F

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
    "upright": (78, 1),
    "target": (79, 3), "head_height": (82, 1), "extremities": (83, 12), "torso_vertical": (95, 3),
    "com_velocity": (98, 3), "arm_pos": (101, 16), "arm_vel": (117, 8), "hand_pos": (125, 4),
    "object_pos": (129, 4), "object_vel": (133, 3), "target_pos": (136, 4), "orientation": (140, 2),
    "to_target": (142, 2), "joints": (144, 14), "body_velocities": (158, 45), "height": (203, 1),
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
    "button-press-topdown-wall": 1388.598,
    "button-press-wall": 1614.572, "coffee-button": 1698.32, "coffee-pull": 1475.0727,
    "coffee-push": 1694.6847, "dial-turn": 1887.328, "disassemble": 1536.4567, "door-close": 1587.8,
    "door-lock": 1831.5373, "door-open": 1608.812, "door-unlock": 1794.7213, "drawer-close": 1880.0,
    "drawer-open": 1762.81, "faucet-close": 1798.588, "faucet-open": 1783.7487, "hammer": 1724.842,
    "hand-insert": 1789.0467, "handle-press": 1929.8347, "handle-press-side": 1897.76,
    "handle-pull": 1759.07, "handle-pull-side": 1710.8367, "lever-pull": 1677.1973,
    "peg-insert-side": 1695.9867, "peg-unplug-side": 1619.82, "pick-out-of-hole": 1588.1173,
    "pick-place": 1300.692, "pick-place-wall": 1654.644, "plate-slide": 1713.0807,
    "plate-slide-back": 1806.1567, "plate-slide-back-side": 1833.7033, "plate-slide-side": 1748.304,
    "push": 1791.2247, "push-back": 1564.7233, "push-wall": 1746.7047, "reach": 1905.1067,
    "reach-wall": 1863.1053, "shelf-place": 1513.3307, "soccer": 1706.2247, "stick-pull": 1551.368,
    "stick-push": 1629.2633, "sweep": 1560.82, "sweep-into": 1815.9427, "window-close": 1559.3093,
    "window-open": 1717.4207,
    "ball_in_cup-catch": 1000.0, "cartpole-balance": 993.194, "cartpole-swingup": 857.492,
    "cheetah-run": 451.274, "finger-spin": 987.0, "finger-turn_easy": 1000.0,
    "finger-turn_hard": 1000.0, "fish-upright": 999.433, "hopper-stand": 975.575,
    "pendulum-swingup": 1000.0, "point_mass-easy": 998.373, "reacher-easy": 1000.0,
    "reacher-hard": 1000.0, "walker-run": 513.464, "walker-stand": 999.82, "walker-walk": 982.159,
}


class UserError(Exception):
    """Bad input. The scripts print it as one line, without a traceback, and exit with code 2."""


def run_main(main) -> None:
    """Run a stage's `main()`; bad input ends as one clear line instead of a traceback."""
    try:
        main()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose own errors (an unknown flag, a non-number) are one UserError line too."""

    def error(self, message):
        raise UserError(f"{message} (see --help)")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """--help shows every flag's default; a flag whose default is None explains it in its help."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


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
        return names
    names = []
    for s in suite.lower().split("+"):
        if s not in SUITES:
            raise UserError(f"unknown suite {s!r}; valid suites: {', '.join(SUITES)} "
                            "(join with '+')")
        names += SUITES[s]
    return names


def domain_of(task: str) -> str:
    return "metaworld" if task.endswith("-v3") else "dmcontrol"


def base_name(task: str) -> str:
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
            # success as the authors' code records it: the flag at the episode's last step;
            # success_any: at any step
            self.success[i] = info.get("success", False)
            self.success_any[i] |= self.success[i]
            self.done[i] = term or trunc
        return self.obs.copy(), rewards, self.done.copy()


def bf16_available(device: torch.device) -> bool:
    """Whether bf16 is native here: a GPU that supports it, or a CPU with AMX or AVX512-BF16.
    Elsewhere a CPU emulates bf16, several times slower than fp32, so every stage runs fp32."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return bool(getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)()
                or getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)())


# --------------------------------------------------------------------------------------------------
# Progress with an ETA (stderr, at most once a second)

class Progress:
    def __init__(self, total: int, label: str = "", unit: str = "steps"):
        self.total, self.label, self.unit = total, label, unit
        self.start = self.last = time.time()
        self.done0 = None

    def update(self, done: int, extra: str = "", force: bool = False):
        now = time.time()
        if self.done0 is None:
            self.done0 = done  # resumed runs: the rate counts only this process's work
        if not force and now - self.last < 1.0 and done < self.total:
            return
        self.last = now
        rate = (done - self.done0) / max(now - self.start, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if eta < 1e6 else "?"
        print(f"\r{self.label} {done}/{self.total} ({100 * done / max(self.total, 1):.0f}%) "
              f"{rate:,.0f} {self.unit}/s ETA {eta_s} {extra}   ", end="", file=sys.stderr,
              flush=True)
        if done >= self.total:
            print(file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------------
# The dataset format (appendix 'Dataset'): OUT/<domain>/<task>/{arrays .npy, meta.json}

ARRAYS = {  # file -> dtype
    "observations": np.float32, "actions": np.float32, "rewards": np.float32,
    "episode_ends": np.int64,
}


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 24), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write(path, write) -> None:
    """Write a file so that a kill mid-write leaves the old file (or none), never a torn one:
    `write(tmp)` writes a temporary file beside `path`, which is then renamed over it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path, obj) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=1)))


def read_json(path) -> dict:
    """A JSON file of a run or dataset; a torn or invalid one is one UserError naming it."""
    try:
        return json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: corrupt JSON ({e}); the run that wrote it was killed or the file "
                        "was edited: remove that run folder and run it again")


def read_checkpoint(path, device="cpu") -> dict:
    """A torch checkpoint, tensors and plain containers only (weights_only: no pickle code runs)."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise UserError(f"{path}: no such checkpoint")
    except Exception as e:  # truncated or not a checkpoint; torch raises several kinds
        raise UserError(f"{path}: unreadable checkpoint ({type(e).__name__}): a truncated or "
                        "foreign file; make it again with the stage that wrote it")


def task_score(result: dict) -> float | None:
    """The paper's per-task measure of one evaluated task: success rate on Meta-World, normalized
    score on DMControl (None where undefined: the data's mean return equals random's)."""
    return result["success_rate"] if "success_rate" in result else result.get("normalized_score")


def episode_stats(rewards: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    """Per-episode returns from the flat reward array (one vectorized pass)."""
    csum = np.concatenate([[0.0], np.cumsum(rewards, dtype=np.float64)])
    return csum[episode_ends] - csum[np.concatenate([[0], episode_ends[:-1]])]


def pid_alive(pid: int) -> bool:
    """Whether process `pid` still runs (its temporary dataset folder may still be written)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # alive, owned by another user
        pass
    return True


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
    spec = task_spec(task)
    return (Path(folder) / spec.domain / spec.name / "meta.json").exists()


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
            return PAPER_TARGET_RETURN[base_name(self.spec.name)]
        return float(self.meta["return_max"])

    def sample(self, n: int, context: int, rng: np.random.Generator) -> dict:
        """n windows of `context` consecutive timesteps, uniform over every window that lies inside
        one episode. Rewards and RTGs are divided by the domain's reward scale (section 2.3); states
        are padded to 204 dims and actions to 6 (padding is 0; `act_dim` says how many are real)."""
        valid = self.episode_ends - self.episode_starts - context + 1   # window starts per episode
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


def remake(path: Path, meta: dict | None = None) -> str:
    """How to replace a bad dataset folder: from the authors' files again if it was imported (an
    input to find, not a file to delete), else by collecting it again."""
    root, how = path.parent.parent, (meta or {}).get("collector")
    if how == "import":
        src = meta.get("source", "PATH")
        return f"import it again from the authors' files: `collect.py --import {src} --out {root}`"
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
                        f"--out {path.parent.parent}` or import the authors' data with `--import`")
    try:
        meta = json.loads((path / "meta.json").read_text())
        spec = task_spec(meta["task"])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise UserError(f"{path / 'meta.json'}: corrupt ({e}); {remake(path)}")
    arrays = {}
    for name, dtype in ARRAYS.items():
        f = path / f"{name}.npy"
        try:
            arrays[name] = np.load(f, mmap_mode="r")
        except (OSError, ValueError, EOFError) as e:
            raise UserError(f"{f}: unreadable or truncated ({e}); {remake(path, meta)}")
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
                                f"corrupt); {remake(path, meta)}")
        chunk = 1 << 20
        for name in ("observations", "actions", "rewards"):
            for i in range(0, n, chunk):
                block = np.asarray(arrays[name][i: i + chunk])
                if not np.isfinite(block).all():
                    raise UserError(f"{path / name}.npy: non-finite values near row {i}")
                if name == "actions" and np.abs(block).max(initial=0) > 1.0:
                    raise UserError(f"{path}/actions.npy: actions outside [-1, 1] near row {i}")
    return Dataset(path, meta, arrays)


def normalized_score(task: str, score: float, meta: dict | None = None) -> float:
    """DMControl's data-normalized score (score - random) / (data mean - random) (appendix
    'Environments'). The random reference is the paper's random-policy return (a property of the
    task; `--policy random` measures it); the data mean is the dataset's own when we collected it,
    the paper's for imported data."""
    random, data_mean = DMC_RANDOM_AND_DATA_MEAN[base_name(canonical_task(task))]
    if meta is not None and meta.get("collector") != "import" and meta["return_mean"] > random:
        # (a dataset no better than random has no scale: the paper's mean then)
        data_mean = meta["return_mean"]
    return (score - random) / (data_mean - random)


# --------------------------------------------------------------------------------------------------
# Collectors. Each returns the arrays of the dataset format and the settings meta.json records.

def rollout(task: str, episodes: int, seed: int, policy, progress: Progress | None = None) -> dict:
    """Run `episodes` full episodes of `policy(obs, episode) -> action` and record every transition
    (s_t, a_t, r_t). Observations are stored raw (unpadded), as the dataset format asks."""
    env, spec = make_env(task, seed), task_spec(task)
    T = spec.max_steps
    obs_buf = np.zeros((episodes * T, spec.obs_dim), np.float32)
    act_buf = np.zeros((episodes * T, spec.act_dim), np.float32)
    rew_buf = np.zeros(episodes * T, np.float32)
    ends, successes, n, index = [], [], 0, spec.index
    for ep in range(episodes):
        obs, _ = env.reset()
        success, done = False, False
        while not done:
            a = np.clip(policy(obs, ep), -1.0, 1.0)
            obs_buf[n], act_buf[n] = obs[index], a
            obs, rew_buf[n], term, trunc, info = env.step(a)
            success |= info.get("success", False)
            done, n = term or trunc, n + 1
        ends.append(n)
        successes.append(success)
        if progress:
            progress.update(n)
    out = {"observations": obs_buf[:n], "actions": act_buf[:n], "rewards": rew_buf[:n],
           "episode_ends": np.array(ends, np.int64)}
    if spec.domain == "metaworld":
        out["success_rate"] = float(np.mean(successes))
    return out


def collect_random(task: str, episodes: int, seed: int, progress=None) -> tuple[dict, dict]:
    rng, act_dim = np.random.default_rng(seed), task_spec(task).act_dim
    data = rollout(task, episodes, seed, lambda obs, ep: rng.uniform(-1, 1, act_dim), progress)
    return data, {"collector": "random"}


def collect_scripted(task: str, episodes: int, seed: int, noise_start: float = 1.0,
                     noise_end: float = 0.0, noise_frac: float = 0.25,
                     progress=None) -> tuple[dict, dict]:
    """Meta-World's scripted expert, epsilon-random: with probability eps a step takes a uniform
    random action. eps falls linearly from `noise_start` (first episode) to `noise_end` over the
    first `noise_frac` of the episodes and stays there, the shape of a SAC replay buffer (the
    paper's data): a short random phase, then mostly competent behaviour. noise_frac 1 spreads the
    fall over the whole dataset."""
    spec = task_spec(task)
    if spec.domain != "metaworld":
        raise UserError(f"--policy scripted has experts for Meta-World only, not {task}; "
                        "use sac or random")
    import warnings
    from metaworld.policies import ENV_POLICY_MAP
    # metaworld's experts warn about their own gains
    warnings.filterwarnings("ignore", message="Constant.*may be too high")
    expert, rng = ENV_POLICY_MAP[spec.name](), np.random.default_rng(seed)
    fall = max(1, round(noise_frac * episodes))  # episodes over which eps falls
    eps = np.array([noise_end])
    if episodes > 1:
        eps = np.interp(np.arange(episodes), [0, max(fall - 1, 1e-9)], [noise_start, noise_end])

    def policy(obs, ep):
        if rng.random() < eps[ep]:
            return rng.uniform(-1, 1, spec.act_dim)
        return expert.get_action(obs[: spec.obs_dim].astype(np.float64))

    data = rollout(task, episodes, seed, policy, progress)
    return data, {"collector": "scripted", "noise_start": noise_start, "noise_end": noise_end,
                  "noise_frac": noise_frac}


# --------------------------------------------------------------------------------------------------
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
    """Paper defaults for Meta-World; `SACConfig.dmcontrol()` gives DMControl's."""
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
    compile: bool = True           # torch.compile the update: ~40 s once (s with inductor's cache)
    bf16: bool = True              # bfloat16 matmuls in the hidden h x h layers (False: as SB3)
    threads: int = 1               # torch intra-op threads (1: run one process per core instead)

    @classmethod
    def metaworld(cls, **kw) -> "SACConfig":
        return cls(**kw)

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
    """tanh; when compiled written as 1 - 2 / (exp(2x) + 1), the same function, for which inductor's
    CPU code is ~3x faster than for torch.tanh (measured: 82 vs 246 us on 2x256x256)."""
    return 1 - 2 / (torch.exp(2 * x) + 1) if torch.compiler.is_compiling() else torch.tanh(x)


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
# torch.optim.Adam.step always breaks the compiled graph, and inside the compiled update it ran at
# 0.7-0.9x this one's updates/s (foreach or fused; `python bench.py --only sac_adam`, one thread);
# torch's functional foreach Adam, which does fit the one graph, at 0.8-1.0x.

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


def sac_evaluate(agent: SAC, env, episodes: int) -> tuple[float, float]:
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


def sac_collect(env, steps: int, cfg: SACConfig = SACConfig(), seed: int = 0, progress=None,
                eval_env=None, eval_every: int = 10_000, eval_episodes: int = 10,
                state: dict | None = None, checkpoint_every: int = 0, on_checkpoint=None,
                act_dim: int = None) -> dict:
    """Train SAC for `steps` environment steps in total and return its whole replay buffer.

    env: gym-style, reset() -> (obs, info), step(a) -> (obs, reward, terminated, truncated, info),
         float32 observations of the task's raw size, actions in [-1, 1]^act_dim.
    progress: optional callable(step, stats: dict), called about every 1000 steps.
    eval_env: a second environment for the deterministic evaluations every `eval_every` steps
         (0: none).
    state / checkpoint_every / on_checkpoint: resuming. Every `checkpoint_every` steps (0: never),
         at the next episode boundary, `on_checkpoint(state)` receives the run's state (it holds
         numpy *views* of the buffer: serialise it before returning). Passing that state back
         continues the run from that boundary: an episode that was in progress when the process
         died is simply collected anew. `steps` may grow between calls. The environment continues
         from its own state: if it has get_rng_state()/set_rng_state(), that is saved and restored
         too, otherwise the resumed run sees a different (equally distributed) stream of episodes.
    Returns {observations (N, obs_dim) f32, actions (N, act_dim) f32, rewards (N,) f32,
             terminals (N,) bool, episode_ends (E,) int64 (exclusive ends, last == N),
             episode_returns (E,), episode_successes (E,) bool, curve [{step, return, success}],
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
           "curve": []}
    if state is not None:
        agent.load_state_dict(state["agent"])
        buf.load(state["buffer"])
        rng.bit_generator.state = state["np_rng"]
        run = {k: (list(state[k]) if isinstance(state[k], list) else state[k]) for k in run}
        for e, key in ((env, "env_rng"), (eval_env, "eval_env_rng")):
            if e is not None and state.get(key) is not None and hasattr(e, "set_rng_state"):
                e.set_rng_state(state[key])

    def rng_state(e):
        return e.get_rng_state() if hasattr(e, "get_rng_state") else None

    def snapshot() -> dict:
        return {**{k: (list(v) if isinstance(v, list) else v) for k, v in run.items()},
                "agent": agent.state_dict(), "buffer": buf.arrays(),
                "np_rng": rng.bit_generator.state, "env_rng": rng_state(env),
                "eval_env_rng": rng_state(eval_env)}

    t, last_ckpt = run["step"], run["step"]
    ep_ret, ep_success, losses = 0.0, False, None
    while t < steps:
        if obs is None:                                 # a new episode
            obs = np.asarray(env.reset()[0], np.float32)
        if t < cfg.learning_starts:
            act = rng.uniform(-1, 1, act_dim).astype(np.float32)
        else:
            act = agent.act(obs)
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
            ep_ret, ep_success, obs = 0.0, False, None
        # SB3's schedule: after every `update_every` steps, once past learning_starts
        if t > cfg.learning_starts and t % cfg.update_every == 0:
            for _ in range(cfg.gradient_steps):
                losses = agent.update(*buf.sample(cfg.batch_size))
        if eval_env is not None and eval_every and t % eval_every == 0:
            ret, success = sac_evaluate(agent, eval_env, eval_episodes)
            run["curve"].append({"step": t, "return": ret, "success": success})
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
            "terminals": data["done"].astype(bool),
            "episode_ends": np.asarray(run["episode_ends"], np.int64),
            "episode_returns": np.asarray(run["episode_returns"], np.float64),
            "episode_successes": np.asarray(run["episode_successes"], bool),
            "curve": run["curve"], "state": snapshot(), "agent": agent}


# `--preset` of `--policy sac`: the paper's networks and budgets, and a budget for a 2-core CPU
# (the 1024-wide DMControl networks run ~19 updates/s there, ~15 h per 1M-step task; 256 wide
# ~160/s).
SAC_PRESETS = {
    "paper": {"metaworld": dict(hidden=256, steps=2_000_000),
              "dmcontrol": dict(hidden=1024, steps=1_000_000)},
    # ~8 min per DMControl task on one core (~100 updates/s): the data spans random to a
    # half-trained expert, clearly above random on most tasks (25K steps was not: walker-run's data
    # mean 29, random 23); 100K steps (~23 min) gives 860 on cartpole-swingup
    "small": {"metaworld": dict(hidden=256, steps=100_000),
              "dmcontrol": dict(hidden=256, steps=50_000)},
    # seconds: for tests and `reproduce.sh tiny`, where SAC only has to run, not to learn
    "tiny": {"metaworld": dict(hidden=64, steps=2_000), "dmcontrol": dict(hidden=64, steps=2_000)},
}
# SACConfig fields that only change speed: a run may resume with other values of these
SPEED_FIELDS = ("compile", "bf16", "threads")


class RawObs:
    """SAC learns from the task's own observation dims, not the zero-padded unified state."""

    def __init__(self, env):
        self.env, self.index = env, env.spec.index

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


def _tensors(x):
    """numpy arrays -> tensors, recursively: a checkpoint torch.load(weights_only=True) can read."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x.copy())
    if isinstance(x, dict):
        return {k: _tensors(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_tensors(v) for v in x]
    return x.item() if isinstance(x, np.generic) else x


def read_sac_state(state_file: Path, cfg: SACConfig, steps: int) -> dict:
    """A killed run's SAC state, checked against this run's settings; any problem is one UserError
    that names the resume folder to delete (never torch's advice to unpickle it with
    weights_only=False, which could run code)."""
    fresh = f"delete {state_file.parent} to start this task's SAC run afresh"
    try:
        state = torch.load(state_file, weights_only=True)
        saved = state["agent"]["config"]
        step = int(state["step"])
    except Exception as e:   # truncated, foreign or from another version; torch raises many kinds
        raise UserError(f"{state_file}: unreadable SAC resume state ({type(e).__name__}); {fresh}")
    mine = asdict(cfg)
    diff = [f"{k}={saved.get(k)!r}, now {v!r}" for k, v in mine.items()
            if k not in SPEED_FIELDS and saved.get(k) != v]
    if diff:
        raise UserError(f"{state_file}: saved by a run with other settings ({'; '.join(diff)}); "
                        f"resume with that run's --preset, or {fresh}")
    if step > steps:
        raise UserError(f"{state_file}: the saved run is at step {step}, past --steps {steps}; "
                        f"give --steps {step} or more, or {fresh}")
    return state


def collect_sac(task: str, steps: int | None, seed: int, out: Path, label: str = "",
                preset: str = "small", eval_every: int = 10_000, eval_episodes: int = 10,
                ckpt_every: int = 10_000, compile: bool = True,
                bf16: bool = True) -> tuple[dict, dict]:
    """Train a SAC expert on `task` and return its whole replay buffer (`steps` None: the preset's
    budget). Every `ckpt_every` steps (at an episode boundary; 0: never) the run's state goes to
    OUT/<domain>/.<task>.partial/, so a killed run resumes there. `eval_every` 0: no evaluations."""
    spec = task_spec(task)
    p = SAC_PRESETS[preset][spec.domain]
    make_cfg = SACConfig.metaworld if spec.domain == "metaworld" else SACConfig.dmcontrol
    cfg = make_cfg(hidden=p["hidden"], compile=compile,
                   bf16=bf16 and bf16_available(torch.device("cpu")))
    steps = p["steps"] if steps is None else steps
    state_file = Path(out) / spec.domain / f".{spec.name}.partial" / "sac_state.pt"
    state = None
    if state_file.exists():
        state = read_sac_state(state_file, cfg, steps)
        print(f"{label}: resuming SAC at step {state['step']}", file=sys.stderr)

    def on_checkpoint(s):
        state_file.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(state_file, lambda tmp: torch.save(_tensors(s), tmp))

    prog, t0 = Progress(steps, label), time.time()
    start = state["step"] if state else 0
    res = sac_collect(RawObs(make_env(task, seed)), steps, cfg, seed,
                      progress=lambda t, s: prog.update(t, f"episode return {s['return']:.1f}"),
                      eval_env=RawObs(make_env(task, seed + 10_000)), eval_every=eval_every,
                      eval_episodes=eval_episodes, state=state, checkpoint_every=ckpt_every,
                      on_checkpoint=on_checkpoint, act_dim=spec.act_dim)
    wall = time.time() - t0
    phases = max(steps - max(start, cfg.learning_starts), 0) // cfg.update_every
    updates = phases * cfg.gradient_steps
    data = {k: res[k] for k in ("observations", "actions", "rewards", "episode_ends")}
    if spec.domain == "metaworld":
        data["success_rate"] = float(res["episode_successes"].mean())
    info = {"collector": "sac", "preset": preset, "steps": steps, "sac": asdict(cfg),
            "eval_curve": res["curve"], "updates": updates,
            "updates_per_s_incl_env": round(updates / wall, 1)}
    return data, info


# --------------------------------------------------------------------------------------------------
# Import of the authors' released datasets

def _read_arrays(f: Path, allow_pickle: bool):
    if f.suffix == ".pkl" and not allow_pickle:
        raise UserError(f"{f}: a .pkl file can run code when it is loaded; pass --allow-pickle "
                        "only if you trust its source")
    try:
        if f.suffix == ".pkl":
            import pickle
            with open(f, "rb") as fh:
                return pickle.load(fh)
        if f.suffix in (".hdf5", ".h5"):
            import h5py
            with h5py.File(f, "r") as h:
                return {k: h[k][()] for k in h.keys()}
        with np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:   # numpy, zipfile, h5py and pickle each raise their own kinds
        raise UserError(f"{f}: unreadable ({type(e).__name__}): a truncated download or not a "
                        f"{f.suffix} file; fetch it again from the authors' release")


def _pick(d: dict, f: Path, *names):
    for n in names:
        if n in d:
            return np.asarray(d[n])
    raise UserError(f"{f}: no {' or '.join(names)} array (has {', '.join(d)})")


def import_datasets(src, out, allow_pickle: bool = False) -> list[Path]:
    """Convert the authors' layouts into ours: a folder of per-trajectory files (`states`,
    `actions`, `rewards`, `dones`) named after its task, or one file per task holding a flat replay
    buffer (`observations`, `next_observations`, `actions`, `rewards`, `dones`), named like
    `cartpole_balance.npz`."""
    src = Path(src)
    if not src.exists():
        raise UserError(f"{src}: no such file or folder to import")
    files = [src] if src.is_file() else sorted(
        p for p in src.rglob("*") if p.suffix in (".npz", ".hdf5", ".h5", ".pkl"))
    if not files:
        raise UserError(f"{src}: no .npz, .hdf5 or .pkl files to import")
    episodes: dict[str, list] = {}   # task -> list of (obs, act, rew, dones)
    for f in files:
        data = _read_arrays(f, allow_pickle)
        trajs = data if isinstance(data, list) else [data]
        for d in trajs:
            flat = "observations" in d   # a replay buffer: the file names the task
            task = canonical_task(f.stem if flat else f.parent.name)
            obs = _pick(d, f, "observations", "states")
            dones = _pick(d, f, "dones", "terminals")
            episodes.setdefault(task, []).append(
                (obs, _pick(d, f, "actions"), _pick(d, f, "rewards"), dones.astype(bool), flat))
    written = []
    for task, parts in episodes.items():
        spec = task_spec(task)
        obs = np.concatenate([p[0] for p in parts]).astype(np.float32)
        if obs.ndim != 2 or obs.shape[1] not in (spec.obs_dim, STATE_DIM):
            raise UserError(f"{task}: observations of shape {obs.shape}, expected "
                            f"(N, {spec.obs_dim}) or (N, {STATE_DIM})")
        if obs.shape[1] == STATE_DIM:   # already unified: keep the task's own dims
            obs = obs[:, spec.index]
        act = [p[1].reshape(len(p[1]), -1)[:, : spec.act_dim] for p in parts]
        act = np.concatenate(act).astype(np.float32)
        rew = np.concatenate([p[2].reshape(-1) for p in parts]).astype(np.float32)
        ends, offset = [], 0
        for o, _, _, dones, flat in parts:
            n = len(o)
            if not flat:
                e = [n]                               # one file, one trajectory
            elif dones.any():
                e = list(np.flatnonzero(dones) + 1)
            elif n % spec.max_steps == 0:             # time-limit ends are often not marked as done
                e = list(range(spec.max_steps, n + 1, spec.max_steps))
            else:
                raise UserError(f"{task}: no episode ends (dones) and {n} transitions are not "
                                f"whole {spec.max_steps}-step episodes")
            if e[-1] != n:
                e.append(n)
            ends += [offset + x for x in e]
            offset += n
        if np.abs(act).max() > 1.0 + 1e-6:
            raise UserError(f"{task}: imported actions outside [-1, 1]")
        data = {"observations": obs, "actions": np.clip(act, -1, 1), "rewards": rew,
                "episode_ends": np.array(ends, np.int64)}
        written.append(write_dataset(out, task, data, {"collector": "import", "source": str(src)}))
        print(f"imported {task}: {len(rew)} transitions, {len(ends)} episodes -> {written[-1]}")
    return written


# --------------------------------------------------------------------------------------------------
# The command line

def summary_table(out: Path, tasks: list[str]) -> str:
    """A Markdown table of the datasets' statistics (from meta.json), with the paper's random-policy
    return and the score normalized by the paper's constants for DMControl."""
    rows = ["| task | episodes | transitions | return mean | return max | success rate | "
            "paper random return | normalized (paper constants) |",
            "|---|---|---|---|---|---|---|---|"]
    for t in tasks:
        spec = task_spec(t)
        p = Path(out) / spec.domain / spec.name / "meta.json"
        if not p.exists():
            continue
        m = json.loads(p.read_text())
        sr = f"{m['success_rate']:.2f}" if "success_rate" in m else "-"
        rnd, ns = "-", "-"
        if spec.domain == "dmcontrol":
            rnd = f"{DMC_RANDOM_AND_DATA_MEAN[t][0]:.1f}"
            ns = f"{normalized_score(t, m['return_mean'], {'collector': 'import'}):.2f}"
        rows.append(f"| {t} | {m['episodes']} | {m['transitions']} | {m['return_mean']:.1f} | "
                    f"{m['return_max']:.1f} | {sr} | {rnd} | {ns} |")
    return "\n".join(rows)


def check_args(args) -> None:
    """Refuse flag values that make no run, before any work (0 means never where --help says so)."""
    lowest = {"--episodes": (args.episodes, 1, ""), "--steps": (args.steps, 1, ""),
              "--eval-episodes": (args.eval_episodes, 1, " (--eval-every 0 skips evaluation)"),
              "--eval-every": (args.eval_every, 0, " (0: never)"),
              "--ckpt-every": (args.ckpt_every, 0, " (0: never)"), "--seed": (args.seed, 0, "")}
    for flag, (value, low, hint) in lowest.items():
        if value is not None and value < low:
            raise UserError(f"{flag} must be at least {low}, got {value}{hint}")
    if args.seed >= 2**31:   # dm_control seeds its tasks' RandomState with seed + i
        raise UserError(f"--seed must be below 2**31, got {args.seed}")
    for flag, value in (("--noise-start", args.noise_start), ("--noise-end", args.noise_end),
                        ("--noise-frac", args.noise_frac)):
        if not 0 <= value <= 1:   # (NaN fails this too)
            raise UserError(f"{flag} must be in [0, 1], got {value}")


def check_writable(out: Path, folders) -> None:
    """Fail before any collection work where the datasets could not be written: a file in the way
    of a folder, or no write permission (a read-only folder or file system)."""
    for folder in folders:
        existing = next(p for p in (folder, *folder.parents) if p.exists())
        name = f"--out {out}" if existing == out else f"--out {out}: {existing}"
        if not existing.is_dir():
            raise UserError(f"{name} is a file, not a folder")
        if not os.access(existing, os.W_OK | os.X_OK):
            raise UserError(f"{name} is not writable (a read-only folder or file system); "
                            "choose another --out")


def make_parser() -> ArgumentParser:
    p = ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    p.add_argument("--suite", help=f"one of {', '.join(SUITES)}, or several joined with '+' "
                   "(give this or --tasks)")
    p.add_argument("--tasks", help="comma-separated task names, e.g. hammer-v3,cheetah-run "
                   "(give this or --suite)")
    p.add_argument("--policy", choices=["sac", "scripted", "random"], default="scripted",
                   help="the collector: SAC's replay buffer (the paper's), Meta-World's scripted "
                   "experts, or uniform random actions")
    p.add_argument("--preset", choices=list(SAC_PRESETS), default="small",
                   help="as in the other stages: data goes to data/<preset>; for sac also the "
                   "networks and budget: 'paper' (256/1024 wide, 2M/1M steps on Meta-World/"
                   "DMControl) or 'small' (256 wide, 100K/50K steps)")
    p.add_argument("--out", help="dataset root: writes OUT/<domain>/<task>/ (default: "
                   "data/<preset>)")
    p.add_argument("--episodes", type=int, default=100,
                   help="scripted, random: episodes per task")
    p.add_argument("--steps", type=int, help="sac: environment steps per task (default: the "
                   "preset's)")
    p.add_argument("--eval-every", type=int, default=10_000,
                   help="sac: evaluate the agent every N steps (0: never)")
    p.add_argument("--eval-episodes", type=int, default=10, help="sac: episodes per evaluation")
    p.add_argument("--ckpt-every", type=int, default=10_000,
                   help="sac: save the run's resume state every N steps (0: never)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="sac: torch.compile the update (~1 min once; about 2x faster after)")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True,
                   help="sac: bf16 matmuls in the hidden layers where the CPU has them natively "
                        "(AMX, AVX512-BF16; elsewhere fp32). They round otherwise than fp32, so "
                        "the two collect other data from the same seed")
    p.add_argument("--noise-start", type=float, default=1.0,
                   help="scripted: random-action rate of the first episode")
    p.add_argument("--noise-end", type=float, default=0.0,
                   help="scripted: random-action rate after the fall")
    p.add_argument("--noise-frac", type=float, default=0.25,
                   help="scripted: fraction of the episodes over which the rate falls (1: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the environments and collectors")
    p.add_argument("--import", dest="import_path", metavar="PATH",
                   help="convert the authors' released data at PATH instead of collecting")
    p.add_argument("--allow-pickle", action="store_true",
                   help="--import: read .pkl files too (they can run code)")
    p.add_argument("--check", action="store_true", help="validate every dataset under --out "
                   "(sha256, shapes, values) and print their table instead of collecting")
    return p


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
    if args.import_path:
        check_writable(out, [out])
        import_datasets(args.import_path, out, args.allow_pickle)
        return
    tasks = resolve_tasks(args.suite, args.tasks)
    if args.policy == "scripted":
        bad = [t for t in tasks if domain_of(t) != "metaworld"]
        if bad:
            raise UserError(f"--policy scripted has experts for Meta-World only, not "
                            f"{', '.join(bad)}")
    check_writable(out, sorted({out / domain_of(t) for t in tasks}))
    for d in out.glob("*/.*.tmp-*"):   # leftovers of killed runs; a live collector's are kept
        pid = d.name.rsplit("-", 1)[1]
        if pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)
    for i, task in enumerate(tasks):
        if is_complete(out, task):
            print(f"[{i + 1}/{len(tasks)}] {task}: complete, skipped", file=sys.stderr)
            continue
        spec = task_spec(task)
        label = f"[{i + 1}/{len(tasks)}] {task}"
        t0 = time.time()
        if args.policy == "sac":
            data, info = collect_sac(task, args.steps, args.seed, out, label, args.preset,
                                     args.eval_every, args.eval_episodes, args.ckpt_every,
                                     args.compile, args.bf16)
        else:
            prog = Progress(args.episodes * spec.max_steps, label)
            if args.policy == "random":
                data, info = collect_random(task, args.episodes, args.seed, prog)
            else:
                data, info = collect_scripted(task, args.episodes, args.seed, args.noise_start,
                                              args.noise_end, args.noise_frac, prog)
        info.update(seed=args.seed, wall_s=round(time.time() - t0, 1))
        if "success_rate" in data:
            info["success_rate"] = data.pop("success_rate")
        write_dataset(out, task, data, info)
        # the dataset is complete: SAC's resume state has served
        shutil.rmtree(out / spec.domain / f".{spec.name}.partial", ignore_errors=True)
    print(summary_table(out, tasks))


if __name__ == "__main__":
    run_main(main)
