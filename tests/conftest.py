"""One intra-op thread per test process: the models here are tiny, and two OpenMP threads on a 2-core
machine that is busy with anything else spin-wait and run the tests several times slower."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # inherited by the scripts the tests start

import torch  # noqa: E402

torch.set_num_threads(1)
