"""Environments, the dataset format, the importer and collect.py's command line, all on the real simulators."""
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import collect
from collect import UserError

ROOT = Path(__file__).resolve().parents[1]
# The paper's table of DMControl state / action dims (appendix 'Environments').
PAPER_DMC_DIMS = {
    "cartpole-balance": (5, 1), "finger-turn_easy": (12, 2), "finger-turn_hard": (12, 2),
    "fish-upright": (21, 5), "hopper-stand": (15, 4), "pendulum-swingup": (3, 1), "point_mass-easy": (4, 2),
    "reacher-hard": (6, 2), "walker-run": (24, 6), "walker-stand": (24, 6), "ball_in_cup-catch": (8, 2),
    "cartpole-swingup": (5, 1), "cheetah-run": (17, 6), "finger-spin": (9, 2), "reacher-easy": (6, 2),
    "walker-walk": (24, 6),
}


def run_cli(*args, timeout=120):
    return subprocess.run([sys.executable, str(ROOT / "collect.py"), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_suites_and_names():
    assert len(collect.SUITES["mt40"]) == 40 and len(collect.SUITES["cw10"]) == 10
    assert len(set(collect.SUITES["mt50"])) == 50 and len(collect.SUITES["dmc16"]) == 16
    assert collect.SUITES["cw10"][0] == "hammer-v3" and collect.SUITES["cw10"][-1] == "peg-unplug-side-v3"
    for name in ("hammer", "hammer-v2", "hammer-v3", "HAMMER_V2"):
        assert collect.canonical_task(name) == "hammer-v3"
    assert collect.canonical_task("cartpole_balance") == "cartpole-balance"
    assert collect.canonical_task("finger_turn_easy") == "finger-turn_easy"
    assert collect.resolve_tasks(suite="dmc6+cw10") == collect.SUITES["dmc6"] + collect.SUITES["cw10"]
    with pytest.raises(UserError, match="valid tasks: .*hammer-v3.*cheetah-run"):
        collect.canonical_task("hamer")
    with pytest.raises(UserError, match="valid suites"):
        collect.resolve_tasks(suite="mt41")


@pytest.mark.parametrize("task", collect.SUITES["mt50"] + collect.SUITES["dmc16"])
def test_every_task_steps_in_the_unified_state(task):
    env = collect.make_env(task, seed=1)
    spec = env.spec
    if spec.domain == "dmcontrol":
        assert (spec.obs_dim, spec.act_dim) == PAPER_DMC_DIMS[task]
    else:
        assert (spec.obs_dim, spec.act_dim) == (39, 4) and spec.state_index == tuple(range(39))
    obs, _ = env.reset()
    unused = np.setdiff1d(np.arange(collect.STATE_DIM), spec.state_index)
    for _ in range(3):
        assert obs.dtype == np.float32 and obs.shape == (collect.STATE_DIM,)
        assert np.all(obs[unused] == 0) and np.isfinite(obs).all()
        obs, r, term, trunc, info = env.step(np.random.uniform(-1, 1, spec.act_dim))
        assert np.isfinite(r) and not term and not trunc
        assert ("success" in info) == (spec.domain == "metaworld")


def test_metaworld_goal_is_observed_and_moves():
    env = collect.make_env("reach-v3", seed=0)
    goals = [env.reset()[0][36:39].copy() for _ in range(3)]
    obs, *_ = env.step(np.zeros(4))
    assert np.allclose(obs[36:39], goals[-1]) and np.abs(goals[-1]).sum() > 0  # not zeroed after a step
    assert not np.allclose(goals[0], goals[1])
    # same seed, same goals
    assert np.allclose(collect.make_env("reach-v3", seed=0).reset()[0][36:39], goals[0])


def test_episode_lengths_and_vecenv():
    vec = collect.VecEnv(["reach-v3", "pendulum-swingup", "hammer-v3"], seed=0)
    vec.reset()
    steps = 0
    while not vec.done.all():
        obs, rew, done = vec.step(np.random.uniform(-1, 1, (3, collect.MAX_ACT_DIM)))
        steps += 1
        if steps > 200:
            assert rew[0] == 0 and rew[2] == 0 and done[0] and done[2]
    assert steps == 1000 and list(vec.lengths) == [200, 1000, 200]
    assert obs.shape == (3, collect.STATE_DIM) and obs.dtype == np.float32


def test_success_is_the_flag_at_the_last_step():
    """The authors' success: info['success'] at the episode's last step; success_any: at any step.
    Two reach episodes: the expert throughout, and the expert for 100 steps, then the hand driven away."""
    from metaworld.policies import ENV_POLICY_MAP
    vec = collect.VecEnv(["reach-v3", "reach-v3"], seed=3)
    obs, expert, t = vec.reset(), ENV_POLICY_MAP["reach-v3"](), 0
    while not vec.done.all():
        a = np.zeros((2, collect.MAX_ACT_DIM))
        for i in range(2):
            a[i, :4] = expert.get_action(obs[i, :39].astype(np.float64))
        if t >= 100:
            a[1, :4] = [0, 0, 1, 0]  # straight up, away from the goal
        obs, _, _ = vec.step(a)
        t += 1
    assert list(vec.success_any) == [True, True] and list(vec.success) == [True, False]


def test_scripted_schedule_falls_over_the_first_fraction():
    """noise_frac 0.25 of 8 episodes: episode 0 is random, episode 1 onwards the expert's alone, so from
    there the data equals a noise-free collection's (the same object and goal positions)."""
    noisy, info = collect.collect_scripted("reach-v3", episodes=8, seed=0, noise_frac=0.25)
    clean, _ = collect.collect_scripted("reach-v3", episodes=8, seed=0, noise_start=0.0)
    a, b = noisy["actions"].reshape(8, 200, 4), clean["actions"].reshape(8, 200, 4)
    assert info["noise_frac"] == 0.25 and not np.allclose(a[0], b[0])
    np.testing.assert_array_equal(a[1:], b[1:])


def test_scripted_experts_solve_their_tasks():
    for task in ("push-v3", "window-close-v3"):
        data, _ = collect.collect_scripted(task, episodes=3, seed=0, noise_start=0, noise_end=0)
        assert data["success_rate"] == 1.0 and data["observations"].shape == (600, 39)


def _write_random(root, task="pendulum-swingup", episodes=3):
    data, info = collect.collect_random(task, episodes, seed=0)
    return collect.write_dataset(root, task, data, info), data


def test_dataset_roundtrip_and_windows(tmp_path):
    path, data = _write_random(tmp_path)
    assert path == tmp_path / "dmcontrol" / "pendulum-swingup"
    ds = collect.load_dataset(path)
    assert isinstance(ds.observations, np.memmap) and len(ds) == 3000
    np.testing.assert_array_equal(ds.actions, data["actions"])
    meta = json.loads((path / "meta.json").read_text())
    returns = [data["rewards"][i * 1000:(i + 1) * 1000].sum() for i in range(3)]
    assert meta["episodes"] == 3 and np.isclose(meta["return_max"], max(returns), rtol=1e-5)
    b = ds.sample(4096, 5, np.random.default_rng(0))
    assert b["states"].shape == (4096, 5, 204) and b["actions"].shape == (4096, 5, 6)
    t = b["timesteps"]
    assert np.all(np.diff(t, axis=1) == 1) and t.min() == 0 and t.max() == 999  # inside one episode
    i, ep = 123, t[123, 0]  # check one window against the raw arrays
    start = np.flatnonzero(np.all(np.isclose(data["observations"],
                                             b["states"][i, 0, list(ds.spec.state_index)]), 1))[0]
    e = (start // 1000 + 1) * 1000
    assert start % 1000 == ep
    np.testing.assert_allclose(b["rtg"][i], [data["rewards"][s:e].sum() / 100 for s in range(start, start + 5)],
                               rtol=1e-5)
    np.testing.assert_allclose(b["rewards"][i], data["rewards"][start:start + 5] / 100, rtol=1e-6)
    assert np.all(b["actions"][..., 1:] == 0) and np.all(b["act_dim"] == 1)


def test_corrupt_datasets_name_the_file(tmp_path):
    path, _ = _write_random(tmp_path)
    with pytest.raises(UserError, match="no dataset"):
        collect.load_dataset(tmp_path / "dmcontrol" / "cheetah-run")
    rewards = path / "rewards.npy"
    good = rewards.read_bytes()
    rewards.write_bytes(good[:-100])
    with pytest.raises(UserError, match="rewards.npy: unreadable or truncated"):
        collect.load_dataset(path)
    arr = np.load(path / "actions.npy")
    arr[5, 0] = 0.123
    np.save(path / "actions.npy", arr)
    rewards.write_bytes(good)
    with pytest.raises(UserError, match="actions.npy: sha256 does not match"):
        collect.load_dataset(path)
    arr[5, 0] = np.nan
    np.save(path / "actions.npy", arr)
    meta = json.loads((path / "meta.json").read_text())
    meta["sha256"]["actions.npy"] = collect.sha256(path / "actions.npy")
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match="actions.npy: non-finite"):
        collect.load_dataset(path)


def _trajectories(task, n_eps, length, obs_dim, act_dim, seed=0):
    rng = np.random.default_rng(seed)
    return [{"states": rng.normal(size=(length, obs_dim)).astype(np.float32),
             "actions": rng.uniform(-1, 1, (length, act_dim)).astype(np.float32),
             "rewards": rng.uniform(0, 1, length).astype(np.float32),
             "dones": np.eye(1, length, length - 1, dtype=bool)[0]} for _ in range(n_eps)]


def test_import_the_authors_layouts(tmp_path):
    h5py = pytest.importorskip("h5py")
    src = tmp_path / "src"
    # per-trajectory .npz files in a folder named after the task (v2 name)
    trajs = _trajectories("hammer", 3, 200, 39, 4)
    (src / "hammer-v2").mkdir(parents=True)
    for i, tr in enumerate(trajs):
        np.savez(src / "hammer-v2" / f"trj_{i}.npz", **tr)
    # per-trajectory .hdf5
    (src / "cheetah_run").mkdir()
    h5trajs = _trajectories("cheetah", 2, 1000, 17, 6, seed=1)
    for i, tr in enumerate(h5trajs):
        with h5py.File(src / "cheetah_run" / f"{i}.hdf5", "w") as f:
            for k, v in tr.items():
                f[k] = v
    # one flat replay buffer per task, underscore name, time-limit ends not marked
    rng = np.random.default_rng(2)
    np.savez(src / "cartpole_balance.npz", observations=rng.normal(size=(2000, 5)),
             next_observations=rng.normal(size=(2000, 5)), actions=rng.uniform(-1, 1, (2000, 1)),
             rewards=rng.uniform(size=2000), dones=np.zeros(2000, bool))
    collect.import_datasets(src, tmp_path / "data")
    ham = collect.load_dataset(tmp_path / "data" / "metaworld" / "hammer-v3")
    assert len(ham) == 600 and list(ham.episode_ends) == [200, 400, 600]
    np.testing.assert_array_equal(ham.actions[200:400], trajs[1]["actions"])
    assert ham.target_return == collect.PAPER_TARGET_RETURN["hammer"]
    che = collect.load_dataset(tmp_path / "data" / "dmcontrol" / "cheetah-run")
    np.testing.assert_array_equal(che.observations[1000:], h5trajs[1]["states"])
    cp = collect.load_dataset(tmp_path / "data" / "dmcontrol" / "cartpole-balance")
    assert list(cp.episode_ends) == [1000, 2000] and cp.meta["collector"] == "import"
    # imported data normalizes with the paper's constants
    rnd, mean = collect.DMC_RANDOM_AND_DATA_MEAN["cartpole-balance"]
    assert collect.normalized_score("cartpole-balance", mean, cp.meta) == pytest.approx(1.0)
    assert collect.normalized_score("cartpole-balance", rnd, cp.meta) == pytest.approx(0.0)
    # our own data normalizes with the dataset's mean return
    assert collect.normalized_score("cartpole-balance", 600.0, {"collector": "sac", "return_mean": 600.0}) == 1.0


def test_pickle_needs_the_flag(tmp_path):
    src = tmp_path / "push-v2"
    src.mkdir()
    with open(src / "trajs.pkl", "wb") as f:
        pickle.dump(_trajectories("push", 2, 200, 39, 4), f)
    r = run_cli("--import", str(tmp_path), "--out", str(tmp_path / "data"))
    assert r.returncode == 2 and "--allow-pickle" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "data" / "metaworld" / "push-v3").exists()
    r = run_cli("--import", str(tmp_path), "--out", str(tmp_path / "data"), "--allow-pickle")
    assert r.returncode == 0, r.stderr
    assert len(collect.load_dataset(tmp_path / "data" / "metaworld" / "push-v3")) == 400


def test_cli_bad_input_is_one_line(tmp_path):
    path, _ = _write_random(tmp_path / "data")
    (path / "observations.npy").write_bytes((path / "observations.npy").read_bytes()[:1000])
    cases = [
        (["--tasks", "hamer", "--out", str(tmp_path)], "valid tasks"),
        (["--check", "--out", str(tmp_path / "nothing")], "no datasets found"),
        (["--import", str(tmp_path / "missing"), "--out", str(tmp_path)], "no such file"),
        (["--check", "--out", str(tmp_path / "data")], "observations.npy: unreadable or truncated"),
        (["--tasks", "cheetah-run", "--policy", "scripted", "--out", str(tmp_path)], "Meta-World only"),
    ]
    for args, msg in cases:
        r = run_cli(*args)
        assert r.returncode == 2 and msg in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_cli_collects_skips_and_survives_a_kill(tmp_path):
    out = tmp_path / "data"
    r = run_cli("--tasks", "reach,pendulum-swingup", "--policy", "random", "--episodes", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "| reach-v3 | 2 | 400 |" in r.stdout and "| pendulum-swingup | 2 | 2000 |" in r.stdout
    stamp = (out / "metaworld" / "reach-v3" / "meta.json").stat().st_mtime
    r = run_cli("--tasks", "reach", "--policy", "random", "--episodes", "2", "--out", str(out))
    assert "complete, skipped" in r.stderr
    assert (out / "metaworld" / "reach-v3" / "meta.json").stat().st_mtime == stamp
    # a killed run leaves no complete-looking folder
    p = subprocess.Popen([sys.executable, str(ROOT / "collect.py"), "--tasks", "walker-walk", "--policy", "random",
                          "--episodes", "500", "--out", str(out)], cwd=ROOT, stderr=subprocess.PIPE)
    time.sleep(4)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (out / "dmcontrol" / "walker-walk").exists()
    r = run_cli("--check", "--out", str(out))
    assert r.returncode == 0 and "walker-walk" not in r.stdout
