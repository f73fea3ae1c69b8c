"""Suite-wide settings.

Tests use small tensors, for which intra-op threading costs more than it saves (and on a
2-core CI machine the thread pools of torch and BLAS fight each other), so the suite runs
torch on one thread. Tests that start subprocesses pass their own thread settings.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

torch.set_num_threads(1)
