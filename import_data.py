"""Convert the authors' released datasets (ml-jku/L2M) into collect.py's dataset format.

    python import_data.py PATH --out data/paper    # PATH: a folder of their files, or one file
    python import_data.py PATH --allow-pickle      # .pkl files too (loading one can run code)

Two layouts (appendix 'Dataset'): a folder of per-trajectory files (`states`, `actions`,
`rewards`, `dones`) named after its task, or one file per task holding a flat replay buffer
(`observations`, `next_observations`, `actions`, `rewards`, `dones`), named like
`cartpole_balance.npz`; .npz, .hdf5 or .pkl. Each task becomes one dataset folder that records
`collector: import`; acting on it conditions on the authors' maximum return
(`collect.PAPER_TARGET_RETURN`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import collect
import plumbing
from plumbing import UserError


def read_arrays(f: Path, allow_pickle: bool):
    """One file's arrays (a dict, or a list of per-trajectory dicts from a .pkl)."""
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


def pick(d: dict, f: Path, *names):
    """The first of `names` that `d` has (the layouts name the same array differently)."""
    for n in names:
        if n in d:
            return np.asarray(d[n])
    raise UserError(f"{f}: no {' or '.join(names)} array (has {', '.join(d)})")


def episode_ends(n: int, dones: np.ndarray, flat: bool, spec: collect.TaskSpec) -> list[int]:
    """Exclusive episode ends within one file of n transitions."""
    if not flat:
        return [n]                                    # one file, one trajectory
    if dones.any():
        ends = list(np.flatnonzero(dones) + 1)
    elif n % spec.max_steps == 0:                     # time-limit ends are often not marked done
        ends = list(range(spec.max_steps, n + 1, spec.max_steps))
    else:
        raise UserError(f"{spec.name}: no episode ends (dones) and {n} transitions are not "
                        f"whole {spec.max_steps}-step episodes")
    return ends if ends[-1] == n else ends + [n]


def import_datasets(src, out, allow_pickle: bool = False) -> list[Path]:
    """Every task found under `src` -> out/<domain>/<task>/ (collect.write_dataset)."""
    src = Path(src)
    if not src.exists():
        raise UserError(f"{src}: no such file or folder to import")
    files = [src] if src.is_file() else sorted(
        p for p in src.rglob("*") if p.suffix in (".npz", ".hdf5", ".h5", ".pkl"))
    if not files:
        raise UserError(f"{src}: no .npz, .hdf5 or .pkl files to import")
    episodes: dict[str, list] = {}   # task -> list of (obs, act, rew, dones, flat)
    for f in files:
        data = read_arrays(f, allow_pickle)
        for d in data if isinstance(data, list) else [data]:
            flat = "observations" in d   # a replay buffer: the file names the task
            task = collect.canonical_task(f.stem if flat else f.parent.name)
            episodes.setdefault(task, []).append(
                (pick(d, f, "observations", "states"), pick(d, f, "actions"),
                 pick(d, f, "rewards"), pick(d, f, "dones", "terminals").astype(bool), flat))
    written = []
    for task, parts in episodes.items():
        spec = collect.task_spec(task)
        obs = np.concatenate([p[0] for p in parts]).astype(np.float32)
        if obs.ndim != 2 or obs.shape[1] not in (spec.obs_dim, collect.STATE_DIM):
            raise UserError(f"{task}: observations of shape {obs.shape}, expected "
                            f"(N, {spec.obs_dim}) or (N, {collect.STATE_DIM})")
        if obs.shape[1] == collect.STATE_DIM:   # already unified: keep the task's own dims
            obs = obs[:, spec.index]
        act = np.concatenate([p[1].reshape(len(p[1]), -1)[:, : spec.act_dim] for p in parts])
        if np.abs(act).max() > 1.0 + 1e-6:
            raise UserError(f"{task}: imported actions outside [-1, 1]")
        offsets = np.cumsum([0] + [len(p[0]) for p in parts])
        ends = [o + e for o, (x, _, _, dones, flat) in zip(offsets, parts)
                for e in episode_ends(len(x), dones, flat, spec)]
        data = {"observations": obs, "actions": np.clip(act, -1, 1).astype(np.float32),
                "rewards": np.concatenate([p[2].reshape(-1) for p in parts]).astype(np.float32),
                "episode_ends": np.array(ends, np.int64)}
        info = {"collector": "import", "source": str(src)}
        written.append(collect.write_dataset(out, task, data, info))
        print(f"imported {task}: {len(obs)} transitions, {len(ends)} episodes -> {written[-1]}")
    return written


def main(argv=None):
    p = plumbing.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=plumbing.HelpFormatter)
    p.add_argument("path", help="the authors' files: a folder (searched recursively) or one file")
    p.add_argument("--out", default="data/paper", help="dataset root: writes OUT/<domain>/<task>/")
    p.add_argument("--allow-pickle", action="store_true",
                   help="read .pkl files too (loading one can run code)")
    args = p.parse_args(argv)
    out = Path(args.out)
    plumbing.check_writable(out, [out])
    import_datasets(args.path, out, args.allow_pickle)


if __name__ == "__main__":
    plumbing.run_main(main)
