"""One intra-op thread per test process: the models here are tiny, and two OpenMP threads on a
2-core machine that is busy with anything else spin-wait and run the tests several times slower."""
import os

if not os.environ.get("OMP_NUM_THREADS", "").isdigit():
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the scripts the tests start

import torch  # noqa: E402

torch.set_num_threads(1)
