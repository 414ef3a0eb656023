"""Training tests run torch on one CPU thread (``MLSBRN_TEST_THREADS`` overrides): on a shared or
xdist-parallel machine, several OpenMP threads per process spin against each other and run 3-4x slower."""

import os

import torch

torch.set_num_threads(int(os.environ.get("MLSBRN_TEST_THREADS", "1")))
