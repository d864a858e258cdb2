"""Shared test set-up: float64 by default, explicit seeds printed on failure."""

import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

# benchmarks/bench.py (``python benchmarks/bench.py``) is a script, not a package module: its
# synthetic problems are imported by the tests as ``bench``.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


# The tests run many small tensor operations, for which intra-op threads only add
# spin-wait overhead (up to 100x on a loaded 2-core machine); one thread keeps them fast.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # Again before every test: an in-process CLI run (run.threads) may have changed it.
    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _float64_default():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.fixture
def seed(request):
    """A fixed seed per test (printed, so a failure can be replayed)."""
    s = 20221214 + zlib.crc32(request.node.name.encode()) % 1000  # stable across runs
    print(f"seed = {s}")
    torch.manual_seed(s)
    np.random.seed(s % (2**32))
    return s
