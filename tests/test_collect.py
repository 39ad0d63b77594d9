"""Environments, the dataset format, the importer and collect.py's command line, all on the real
simulators."""
import dataclasses
import json
import os
import pickle
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import collect
import import_data
import pretrain
import sac
from plumbing import UserError
import plumbing

ROOT = Path(__file__).resolve().parents[1]
# The paper's table of DMControl state / action dims (appendix 'Environments').
PAPER_DMC_DIMS = {
    "cartpole-balance": (5, 1), "finger-turn_easy": (12, 2), "finger-turn_hard": (12, 2),
    "fish-upright": (21, 5), "hopper-stand": (15, 4), "pendulum-swingup": (3, 1),
    "point_mass-easy": (4, 2), "reacher-hard": (6, 2), "walker-run": (24, 6),
    "walker-stand": (24, 6), "ball_in_cup-catch": (8, 2), "cartpole-swingup": (5, 1),
    "cheetah-run": (17, 6), "finger-spin": (9, 2), "reacher-easy": (6, 2), "walker-walk": (24, 6),
}


def run_cli(*args, timeout=120, script="collect.py"):
    return subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_suites_and_names():
    assert len(collect.SUITES["mt40"]) == 40 and len(collect.SUITES["cw10"]) == 10
    assert len(set(collect.SUITES["mt50"])) == 50 and len(collect.SUITES["dmc16"]) == 16
    cw10 = collect.SUITES["cw10"]
    assert cw10[0] == "hammer-v3" and cw10[-1] == "peg-unplug-side-v3"
    for name in ("hammer", "hammer-v2", "hammer-v3", "HAMMER_V2"):
        assert collect.canonical_task(name) == "hammer-v3"
    assert collect.canonical_task("cartpole_balance") == "cartpole-balance"
    assert collect.canonical_task("finger_turn_easy") == "finger-turn_easy"
    assert collect.resolve_tasks(suite="dmc6+cw10") == collect.SUITES["dmc6"] + cw10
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
    # not zeroed after a step
    assert np.allclose(obs[36:39], goals[-1]) and np.abs(goals[-1]).sum() > 0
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
    Two reach episodes: the expert throughout, and the expert for 100 steps, then the hand driven
    away."""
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
    """noise_frac 0.25 of 8 episodes: episode 0 is random, episode 1 onwards the expert's alone, so
    from there the data equals a noise-free collection's (the same object and goal positions)."""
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
    rtg = [data["rewards"][s:e].sum() / 100 for s in range(start, start + 5)]
    np.testing.assert_allclose(b["rtg"][i], rtg, rtol=1e-5)
    np.testing.assert_allclose(b["rewards"][i], data["rewards"][start:start + 5] / 100, rtol=1e-6)
    assert np.all(b["actions"][..., 1:] == 0) and np.all(b["act_dim"] == 1)
    early = ds.sample(4096, 5, np.random.default_rng(0), first=16)["timesteps"][:, 0]
    assert np.array_equal(np.unique(early), np.arange(16))  # every early start, and only those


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
    meta["sha256"]["actions.npy"] = plumbing.sha256(path / "actions.npy")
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
    import_data.import_datasets(src, tmp_path / "data")
    ham = collect.load_dataset(tmp_path / "data" / "metaworld" / "hammer-v3")
    assert len(ham) == 600 and list(ham.episode_ends) == [200, 400, 600]
    np.testing.assert_array_equal(ham.actions[200:400], trajs[1]["actions"])
    assert ham.target_return == collect.PAPER_TARGET_RETURN["hammer"]
    che = collect.load_dataset(tmp_path / "data" / "dmcontrol" / "cheetah-run")
    np.testing.assert_array_equal(che.observations[1000:], h5trajs[1]["states"])
    cp = collect.load_dataset(tmp_path / "data" / "dmcontrol" / "cartpole-balance")
    assert list(cp.episode_ends) == [1000, 2000] and cp.meta["collector"] == "import"


def test_normalized_score_uses_the_papers_constants():
    # cheetah-run: random 3.207, the authors' data mean 324.045; (162.0 - 3.207) / 320.838
    assert collect.normalized_score("cheetah-run", 162.0) == pytest.approx(0.494932, abs=1e-6)
    assert collect.normalized_score("cheetah_run", 3.207) == 0.0
    assert collect.normalized_score("walker-walk", 773.174) == pytest.approx(1.0)
    # every DMC score of every stage goes through it, whatever the dataset's own mean
    assert pretrain.task_score("cheetah-run", {"return": 162.0, "normalized_score": 9.9}) == \
        pytest.approx(0.494932, abs=1e-6)
    # beside it, labelled: by our own dataset's mean return (no scale at or below random)
    assert collect.own_data_score("cheetah-run", 162.0, {"return_mean": 162.0}) == 1.0
    assert collect.own_data_score("cheetah-run", 162.0, {"return_mean": 2.0}) is None


def test_pickle_needs_the_flag(tmp_path):
    src = tmp_path / "push-v2"
    src.mkdir()
    with open(src / "trajs.pkl", "wb") as f:
        pickle.dump(_trajectories("push", 2, 200, 39, 4), f)
    r = run_cli(str(tmp_path), "--out", str(tmp_path / "data"), script="import_data.py")
    assert r.returncode == 2 and "--allow-pickle" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "data" / "metaworld" / "push-v3").exists()
    r = run_cli(str(tmp_path), "--out", str(tmp_path / "data"), "--allow-pickle",
                script="import_data.py")
    assert r.returncode == 0, r.stderr
    assert len(collect.load_dataset(tmp_path / "data" / "metaworld" / "push-v3")) == 400


def _sac_state(out, task, step, **cfg):
    """A SAC resume state as a killed `collect.py --policy sac` leaves it (only what is checked)."""
    spec = collect.task_spec(task)
    path = out / spec.domain / f".{spec.name}.partial" / "sac_state.pt"
    path.parent.mkdir(parents=True)
    config = dataclasses.asdict(collect.SACConfig.dmcontrol(**cfg))
    torch.save({"step": step, "agent": {"config": config}}, path)
    return path


def test_cli_bad_input_is_one_line(tmp_path, fails_in_one_line):
    """Each bad input ends before any collection work as one line (exit code 2, no traceback) and
    leaves nothing behind: OUT is not even created."""
    path, _ = _write_random(tmp_path / "data")
    (path / "observations.npy").write_bytes((path / "observations.npy").read_bytes()[:1000])
    out, file = str(tmp_path / "out"), tmp_path / "a-file"
    file.write_text("not a folder")
    (tmp_path / "src" / "hammer-v2").mkdir(parents=True)
    (tmp_path / "src" / "hammer-v2" / "0.npz").write_bytes(b"PK\x03\x04 truncated")
    torn = _sac_state(tmp_path / "torn", "pendulum-swingup", 1000)
    torn.write_bytes(torn.read_bytes()[:50])
    small = _sac_state(tmp_path / "small", "pendulum-swingup", 5000, hidden=256)
    sac = ["--tasks", "pendulum-swingup", "--policy", "sac", "--no-compile"]
    torn_expert = tmp_path / "torn-experts" / "cheetah-run.pt"
    torn_expert.parent.mkdir()
    torn_expert.write_bytes(b"PK\x03\x04 torn")
    cases = [
        (["--tasks", "reach", "--policy", "random", "--episodes", "0", "--out", out],
         "--episodes must be at least 1, got 0"),
        (["--tasks", "reach", "--episodes", "-3", "--out", out], "--episodes must be at least 1"),
        ([*sac, "--steps", "0", "--out", out], "--steps must be at least 1, got 0"),
        ([*sac, "--steps", "-5", "--out", out], "--steps must be at least 1"),
        ([*sac, "--ckpt-every", "-1", "--out", out], "--ckpt-every must be at least 0"),
        ([*sac, "--eval-every", "-1", "--out", out], "--eval-every must be at least 0"),
        ([*sac, "--eval-episodes", "-2", "--out", out], "--eval-episodes must be at least 1"),
        (["--tasks", ",", "--out", out], "--tasks ',' names no task"),
        (["--tasks", "reach", "--noise-start", "1.5", "--out", out], "--noise-start must be in"),
        (["--tasks", "reach", "--seed", "-1", "--out", out], "--seed must be at least 0"),
        (["--tasks", "reach", "--episodes", "ten", "--out", out], "invalid int value: 'ten'"),
        (["--tasks", "reach", "--preset", "huge", "--out", out], "invalid choice: 'huge'"),
        (["--tasks", "reach", "--out", str(file)], "is a file, not a folder"),
        (["--tasks", "reach", "--out", str(file / "data")], f"{file} is a file, not a folder"),
        (["--tasks", "hamer", "--out", out], "valid tasks"),
        (["--suite", "mt41", "--out", out], "valid suites"),
        (["--out", out], "give exactly one of --suite and --tasks"),
        (["--tasks", "cheetah-run", "--policy", "scripted", "--out", out],
         "--policy scripted has no experts for cheetah-run"),
        (["--tasks", "reach", "--policy", "expert", "--out", out],
         "--policy expert has no experts for reach-v3"),
        (["--tasks", "cheetah-run", "--experts", str(tmp_path / "none"), "--out", out],
         "no expert for cheetah-run"),
        (["--tasks", "cheetah-run", "--experts", str(torn_expert.parent), "--out", out],
         "cheetah-run.pt: unreadable expert"),
        (["--tasks", "reach,hammer,reach-v3", "--out", out], "names reach-v3 more than once"),
        (["--suite", "cw10+mt50", "--out", out], "names faucet-close-v3, hammer-v3"),
        (["--check", "--out", str(tmp_path / "nothing")], "no datasets found"),
        (["--check", "--out", str(tmp_path / "data")], "observations.npy: unreadable or truncated"),
        ([*sac, "--out", str(tmp_path / "torn")], "unreadable SAC resume state"),
        ([*sac, "--preset", "paper", "--out", str(tmp_path / "small")],
         "saved by a run with other settings (hidden=256, now 1024)"),
        ([*sac, "--steps", "2000", "--out", str(tmp_path / "small")],
         f"at step 5000, past --steps 2000; give --steps 5000 or more, or delete {small.parent}"),
    ]
    read_only = tmp_path / "read-only"
    read_only.mkdir(mode=0o555)
    if os.access(read_only, os.W_OK):   # root writes into any folder, but not into procfs's
        read_only = Path("/proc/1")
    if read_only.is_dir() and not os.access(read_only, os.W_OK):
        cases.append((["--tasks", "reach", "--out", str(read_only / "data")], "is not writable"))
    for i, (args, msg) in enumerate(cases):
        fails_in_one_line("collect.py", args, msg, process=i == 0)
    for args, msg in (([tmp_path / "src", "--out", file], "is a file, not a folder"),
                      ([tmp_path / "missing", "--out", out], "no such file"),
                      ([tmp_path / "src", "--out", out], "0.npz: unreadable")):
        fails_in_one_line("import_data.py", args, msg)
    assert not (tmp_path / "out").exists() and file.read_text() == "not a folder"


def test_collect_keeps_live_tmp_folders_and_check_ignores_them(tmp_path):
    """`.<task>.tmp-<pid>` folders are datasets being written: a live collector's stay, a dead
    one's are removed at start, and --check counts neither as a dataset (even with a meta.json,
    as a kill between writing it and the rename leaves it)."""
    out = tmp_path / "data"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live_tmp = out / "metaworld" / f".push-v3.tmp-{os.getpid()}"
    dead_tmp = out / "metaworld" / f".push-v3.tmp-{dead.pid}"
    for d in (live_tmp, dead_tmp):
        d.mkdir(parents=True)
        (d / "meta.json").write_text('{"task": "push-v3"}')
    r = run_cli("--check", "--out", str(out))
    assert r.returncode == 2 and "no datasets found" in r.stderr, r.stderr
    r = run_cli("--tasks", "reach", "--policy", "random", "--episodes", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert live_tmp.exists() and not dead_tmp.exists()
    r = run_cli("--check", "--out", str(out))
    assert r.returncode == 0 and "| reach-v3 | 1 | 200 |" in r.stdout and "push" not in r.stdout


def test_flags_have_help_and_defaults_and_out_follows_preset(tmp_path, monkeypatch):
    """--preset means what it means in the other stages: default small, data in data/<preset>."""
    p = collect.make_parser()
    shown = plumbing.HelpFormatter("collect.py")
    for action in p._actions:
        assert action.help, action.option_strings
        if action.default is not None and action.dest != "help":
            assert "%(default)" in shown._get_help_string(action), action.option_strings
    assert p.parse_args([]).preset == "small" and "data/<preset>" in p.format_help()
    monkeypatch.chdir(tmp_path)   # (relative data/<preset> resolves here, not in the repository)
    for argv, root in (([], "data/small"), (["--preset", "paper"], "data/paper")):
        with pytest.raises(UserError, match=f"^{root}: no datasets found"):
            collect.main(["--check", *argv])


def test_cli_collects_skips_and_survives_a_kill(tmp_path):
    out = tmp_path / "data"
    r = run_cli("--tasks", "reach,pendulum-swingup", "--policy", "random", "--episodes", "2",
                "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "| reach-v3 | 2 | 400 |" in r.stdout and "| pendulum-swingup | 2 | 2000 |" in r.stdout
    stamp = (out / "metaworld" / "reach-v3" / "meta.json").stat().st_mtime
    r = run_cli("--tasks", "reach", "--policy", "random", "--episodes", "2", "--out", str(out))
    assert "complete, skipped" in r.stderr
    assert (out / "metaworld" / "reach-v3" / "meta.json").stat().st_mtime == stamp
    # a killed run leaves no complete-looking folder
    p = subprocess.Popen([sys.executable, str(ROOT / "collect.py"), "--tasks", "walker-walk",
                          "--policy", "random", "--episodes", "500", "--out", str(out)], cwd=ROOT,
                         stderr=subprocess.PIPE)
    time.sleep(4)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (out / "dmcontrol" / "walker-walk").exists()
    r = run_cli("--check", "--out", str(out))
    assert r.returncode == 0 and "walker-walk" not in r.stdout


def test_default_episodes_make_100k_transitions_a_task(tmp_path, monkeypatch):
    """Without --episodes each domain gets collect.EPISODES: 100K transitions a task in both (the
    small preset's data; 20K were too few, see EPISODES). Shrunk here to keep the test quick."""
    assert {d: n * collect.EPISODE_STEPS[d] for d, n in collect.EPISODES.items()} == {
        "metaworld": 100_000, "dmcontrol": 100_000}
    monkeypatch.setattr(collect, "EPISODES", {"metaworld": 3, "dmcontrol": 1})
    collect.main(["--tasks", "reach,pendulum-swingup", "--policy", "random",
                  "--out", str(tmp_path)])
    meta = {t: json.loads((tmp_path / d / t / "meta.json").read_text())
            for d, t in (("metaworld", "reach-v3"), ("dmcontrol", "pendulum-swingup"))}
    assert [(m["episodes"], m["transitions"]) for m in meta.values()] == [(3, 600), (1, 1000)]


def test_workers_collect_the_same_data_as_one_process(tmp_path, capsys):
    """--workers 2 collects the tasks in two processes at once: the same arrays as one process,
    one progress line for the whole run, and a worker's error ends the run as one UserError."""
    for w in (1, 2):
        collect.main(["--tasks", "reach,pendulum-swingup,push", "--policy", "random",
                      "--episodes", "2", "--workers", str(w), "--out", str(tmp_path / f"w{w}")])
    sha = lambda w: {m.parent.name: json.loads(m.read_text())["sha256"]
                     for m in (tmp_path / f"w{w}").glob("*/*/meta.json")}
    assert len(sha(1)) == 3 and sha(1) == sha(2)
    assert "3 tasks, 2 workers 2800/2800 (100%)" in capsys.readouterr().err
    with pytest.raises(UserError, match="must be at least 1, got 0"):
        collect.main(["--tasks", "reach", "--policy", "random", "--workers", "0"])


def test_expert_dataset_is_well_above_random():
    """--policy expert: a shipped actor's rollouts score near the authors' data mean, far above a
    random policy (cartpole-balance: random 350, the authors' data mean 939)."""
    data, info = collect.collect_expert("cartpole-balance", 2, seed=123, noise_start=0.0)
    returns = collect.episode_stats(data["rewards"], data["episode_ends"])
    random, data_mean = collect.DMC_RANDOM_AND_DATA_MEAN["cartpole-balance"]
    assert len(returns) == 2 and returns.min() > random + 0.8 * (data_mean - random)
    assert info["expert_sha256"] == plumbing.sha256(collect.expert_path("cartpole-balance"))


def test_shipped_files_match_the_readme():
    """Every shipped weight file (the DMControl experts, the small bases) has its sha256 in the
    README, and every file the README lists is shipped."""
    root = Path(__file__).parents[1]
    row = r"`((?:experts/[\w-]+|results/[\w-]+/model)\.pt)`\s*\|\s*`([0-9a-f]{64})`"
    listed = dict(re.findall(row, (root / "README.md").read_text()))
    shipped = sorted(p.relative_to(root).as_posix()
                     for p in [*root.glob("experts/*.pt"), *root.glob("results/*/model.pt")])
    assert sorted(listed) == shipped
    for name, digest in listed.items():
        assert plumbing.sha256(root / name) == digest, name


@pytest.mark.parametrize("task", ["faucet-close-v3", "peg-unplug-side-v3"])
def test_holding_expert_ends_in_success(task):
    """Meta-World's plain scripted experts push on past success (0 of 3 episodes succeed at the last
    step on these CW10 tasks); holding the success region, every episode ends in it."""
    plain, _ = collect.collect_scripted(task, 3, 5, 0.0, 0.0, hold=False)
    held, info = collect.collect_scripted(task, 3, 5, 0.0, 0.0, hold=True)
    assert plain["success_rate_any"] == 1.0 and plain["success_rate"] == 0.0
    assert held["success_rate"] == 1.0 and info["hold"] is True


@pytest.mark.parametrize("task,radius", [("push-v3", 0.05), ("push-wall-v3", 0.07)])
def test_the_hold_ends_well_inside_the_success_region(task, radius):
    """The expert goes on past the first success while the puck still nears its goal, so every
    noise-free episode ends at least 1 cm inside the success radius (Meta-World's: push 5 cm,
    push-wall 7 cm), the median one 2.5 cm; holding at the first success left it at the edge
    (median within 1 mm of the radius). The hold's actions are the observed hand velocity, damped:
    a function of the observation alone."""
    expert = collect.HoldingExpert(task)
    data = collect.rollout(task, 5, 5, lambda obs, ep, info: expert.act(obs, info))
    last, ever, dist = data["outcomes"].T
    assert last.all() and (dist <= radius - 0.01).all() and np.median(dist) <= radius - 0.025
    obs = np.zeros(collect.STATE_DIM, np.float32)
    obs[:3], obs[18:21] = [0.1, 0.6, 0.2], [0.1, 0.59, 0.2]   # the hand moved 1 cm along y
    expert.holding = True
    np.testing.assert_allclose(expert.act(obs, {"success": True})[:3], [0, -1, 0], atol=1e-5)


def test_the_hold_pulls_along_the_tasks_own_object():
    """A HOLD_BEYOND task pulls toward a point past the hand along its own object's way to the goal
    (stick-pull: the thermos, whose distance to the goal its success reads, not the stick); every
    other task pulls nowhere."""
    env = collect.make_env("stick-pull-v3", 0)
    obs, _ = env.reset()
    metres, obj = collect.HOLD_BEYOND["stick-pull-v3"]
    np.testing.assert_allclose(obs[obj], env.env._get_site_pos("insertion"), atol=1e-6)
    obs[:3] = obs[18:21] = [0.1, 0.6, 0.2]                      # the hand at rest
    obs[obj], obs[36:39] = [0.0, 0.7, 0.1], [0.3, 0.3, 0.4]     # the thermos and its goal
    for name, beyond in (("stick-pull-v3", metres), ("push-v3", 0.0)):
        expert = collect.HoldingExpert(name)
        expert.act(obs, {"success": True})
        np.testing.assert_allclose(expert.at, obs[:3] + beyond * np.array([0.6, -0.8, 0.0]),
                                   atol=1e-6)


def test_meta_and_check_give_success_at_the_last_and_at_any_step(tmp_path, capsys):
    out = tmp_path / "data"
    collect.main(["--tasks", "faucet-close", "--episodes", "2", "--noise-start", "0", "--no-hold",
                  "--seed", "5",
                  "--out", str(out)])
    meta = json.loads((out / "metaworld" / "faucet-close-v3" / "meta.json").read_text())
    assert meta["success_rate"] == 0.0 and meta["success_rate_any"] == 1.0 and not meta["hold"]
    capsys.readouterr()
    collect.main(["--check", "--out", str(out)])
    table = capsys.readouterr().out
    assert "success (last step) | success (any step) | noise-free episodes" in table
    assert "| faucet-close-v3 | 2 | 400 |" in table and "| 0.00 | 1.00 | 0.00 / 1.00, " in table


def test_an_expert_ships_only_once_fresh_episodes_confirm_its_evaluation(tmp_path, monkeypatch):
    """--train-experts stops when an evaluation reaches the target and a second one, on fresh
    episodes, confirms it (the best of many short evaluations overstates a policy that sometimes
    falls). A target below every return: the first evaluation stops the run once confirmed; above
    every return: no confirmation is tried and the run goes to --steps, shipping its best actor."""
    monkeypatch.setattr(sac, "EXPERT_SAC", dict(hidden=32, n_hidden=2))   # seconds, not hours
    for target in (-1.0, 1e9):
        monkeypatch.setattr(collect, "expert_target", lambda task: target)
        root = tmp_path / f"experts{target:g}"
        info = collect.ship_expert("pendulum-swingup", max_steps=3000, eval_every=1000,
                                   eval_episodes=1, confirm_episodes=1, final_episodes=1,
                                   root=root, work=tmp_path / "work", compile=False)
        if target < 0:
            assert len(info["confirmations"]) == 1 and info["steps"] <= 2000
            assert info["best_eval_step"] == info["confirmations"][0][0] == 1000
        else:
            assert info["confirmations"] == [] and info["steps"] == 3000
        expert = collect.load_expert("pendulum-swingup", root)
        assert expert.act(np.zeros(3, np.float32)).shape == (1,)
        assert not (tmp_path / "work" / ".pendulum-swingup.partial").exists()
