"""One intra-op thread per test process: the models here are tiny, and two OpenMP threads on a
2-core machine that is busy with anything else spin-wait and run the tests several times slower.
(pytest.ini runs one such process per core.)"""
import importlib
import os
import subprocess
import sys
from pathlib import Path

if not os.environ.get("OMP_NUM_THREADS", "").isdigit():
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the scripts the tests start

import pytest  # noqa: E402
import torch  # noqa: E402

import plumbing  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture
def fails_in_one_line(capfd):
    """check(script, args, msg, process=False): `python script args` ends with exit code 2 and one
    line on stderr that holds msg. process=False runs the script's main(args) in this process as
    the script does (plumbing.run_main; stderr read from fd 2, so C libraries' output counts too):
    the bad-input tables run one row as a process and the rest here, since a process per row,
    importing torch each time, cost a minute per table."""
    def check(script, args, msg, process=False):
        args = [str(a) for a in args]
        if process:
            r = subprocess.run([sys.executable, script, *args], capture_output=True, text=True,
                               timeout=120, cwd=Path(__file__).parents[1])
            code, err = r.returncode, r.stderr
        else:
            main = importlib.import_module(script.removesuffix(".py")).main
            capfd.readouterr()
            with pytest.raises(SystemExit) as stop:
                plumbing.run_main(lambda: main(args))
            code, err = stop.value.code, capfd.readouterr().err
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and msg in lines[0], (args, err[-500:])
        assert lines[0].startswith("error: ") and "weights_only" not in err  # no unpickling advice
    return check
