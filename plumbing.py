"""The plumbing every stage shares: one-line errors, the argument parser and the config flags,
atomic files, run files, progress with an ETA. Nothing here knows about tasks or models.

    import plumbing
    plumbing.run_main(main)     # bad input ends as one line `error: ...` and exit code 2
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time
from dataclasses import field
from pathlib import Path

import torch

# --------------------------------------------------------------------------------------------------
# Errors and the command line

class UserError(Exception):
    """Bad input. The scripts print it as one line, without a traceback, and exit with code 2."""


def run_main(main) -> None:
    """Run a stage's `main()`; bad input, or a training run gone NaN, ends as one clear line
    instead of a traceback."""
    try:
        main()
    except (UserError, FloatingPointError) as e:   # the latter: a training run gone NaN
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


def check_writable(out: Path, folders) -> None:
    """Fail before any work where the outputs could not be written: a file in the way of a folder,
    or no write permission (a read-only folder or file system)."""
    for folder in folders:
        existing = next(p for p in (folder, *folder.parents) if p.exists())
        name = f"--out {out}" if existing == out else f"--out {out}: {existing}"
        if not existing.is_dir():
            raise UserError(f"{name} is a file, not a folder")
        if not os.access(existing, os.W_OK | os.X_OK):
            raise UserError(f"{name} is not writable (a read-only folder or file system); "
                            "choose another --out")


# --------------------------------------------------------------------------------------------------
# Config dataclasses as flags: defaults < --preset < the flags given

DEFAULT_PRESET = "small"  # the same default preset in every stage
ABLATIONS = ("ablations", "probes beside the paper's method; every preset keeps their defaults")


def flag(default, help, low=None, ablation=False):
    """A dataclass field whose help text is also its --flag's help; `low`: the smallest valid
    value; `ablation`: a probe beside the method (--help lists it apart)."""
    return field(default=default, metadata={"help": help, "low": low, "ablation": ablation})


def add_config_flags(parser, cls, presets: dict, types=None, choices=None) -> None:
    """A --flag for every field of the dataclass `cls` (bools: --x / --no-x); its help shows the
    default and each preset's value. argparse's default is None = not given (so presets can fill
    it in). types: field -> type where the default (None) does not tell it;
    choices: field -> allowed values."""
    types, choices = types or {}, choices or {}
    groups = {g.title: g for g in parser._action_groups}   # one group, over several calls
    for f in dataclasses.fields(cls):
        name = "--" + f.name.replace("_", "-")
        kind = types.get(f.name) or (type(f.default) if f.default is not None else str)
        by_preset = ", ".join(f"{p} {v[f.name]}" for p, v in presets.items() if f.name in v)
        # a None default is explained by the help text itself ("default: ...")
        shown = [] if f.default is None else [f"default {f.default}"]
        shown += [by_preset] if by_preset else []
        help = (f.metadata["help"] + (f" ({'; '.join(shown)})" if shown else "")).replace("%", "%%")
        if f.metadata.get("ablation") and ABLATIONS[0] not in groups:
            groups[ABLATIONS[0]] = parser.add_argument_group(*ABLATIONS)
        where = groups[ABLATIONS[0]] if f.metadata.get("ablation") else parser
        if kind is bool:
            where.add_argument(name, action=argparse.BooleanOptionalAction, default=None,
                               help=help)
        else:
            where.add_argument(name, type=kind, default=None, choices=choices.get(f.name),
                               help=help)


def make_config(cls, args, preset: dict):
    """dataclass defaults < preset < the flags that were given; a value below a field's `low` is one
    UserError naming its flag."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
             if getattr(args, f.name, None) is not None}
    cfg = cls(**{k: v for k, v in {**preset, **given}.items() if k in cls.__dataclass_fields__})
    for f in dataclasses.fields(cls):
        value, low = getattr(cfg, f.name), f.metadata.get("low")
        if low is not None and value is not None and value < low:
            raise UserError(f"--{f.name.replace('_', '-')} must be at least {low}, "
                            f"got {value}")
    return cfg


def changed_fields(cfg, preset: dict) -> dict:
    """The settings of `cfg` that differ from its preset's: what the flags changed (an ablation's
    label in analyze.py)."""
    default = dataclasses.asdict(type(cfg)(**preset))
    return {k: v for k, v in dataclasses.asdict(cfg).items() if v != default[k]}


def add_preset_flag(parser, presets: dict, what: str) -> None:
    parser.add_argument("--preset", choices=list(presets), default=DEFAULT_PRESET,
                        help=f"{what}; data/<preset> and runs/<preset>/... are the default paths "
                             "(default %(default)s)")


# --------------------------------------------------------------------------------------------------
# Files: atomic writes, JSON, checkpoints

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


def read_jsonl(path, upto: int | None = None) -> list[dict]:
    """The records of a .jsonl file (metrics.jsonl; none if it is missing). A torn last line (a run
    killed mid-write) is dropped, a bad line before it is a corrupt file; `upto`: only the records
    of steps up to it (a resumed run drops what it logged after its checkpoint)."""
    lines = Path(path).read_text().splitlines() if Path(path).exists() else []
    records = []
    for i, line in enumerate(lines):
        try:
            records.append(json.loads(line))
        except ValueError:
            if i < len(lines) - 1:
                raise UserError(f"{path}: corrupt JSON on line {i + 1}; remove that run folder "
                                "and run it again")
    return [r for r in records if upto is None or r["step"] <= upto]


def read_checkpoint(path, device="cpu") -> dict:
    """A torch checkpoint, tensors and plain containers only (weights_only: no pickle code runs)."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise UserError(f"{path}: no such checkpoint")
    except Exception as e:  # truncated or not a checkpoint; torch raises several kinds
        raise UserError(f"{path}: unreadable checkpoint ({type(e).__name__}): a truncated or "
                        "foreign file; make it again with the stage that wrote it")


def pid_alive(pid: int) -> bool:
    """Whether process `pid` still runs (its temporary dataset folder may still be written)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # alive, owned by another user
        pass
    return True


# --------------------------------------------------------------------------------------------------
# Hardware and progress

def bf16_available(device: torch.device) -> bool:
    """Whether bf16 is native here: a GPU that supports it, or a CPU with AMX or AVX512-BF16.
    Elsewhere a CPU emulates bf16, several times slower than fp32, so every stage runs fp32."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return bool(getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)()
                or getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)())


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
