"""Fit a 10^6-cell, 100-loop synthetic problem and print time and peak memory (issue 6 target).

EM with the matrix-free FFT prior, a fixed number of EM iterations, no predictive variance
(``variance_samples=0``: the pathwise variance costs more than the fit at this size). Peak
memory is this process's own VmHWM. Usage: ``python scripts/fit_million.py [side] [iterations]``.
"""

import sys
import time

import torch

torch.set_num_threads(1)

from torchmap.bench import synthetic_problem  # noqa: E402
from torchmap.estimate import fit_map  # noqa: E402
from torchmap.fftprior import FFTGRFPrior  # noqa: E402
from torchmap.grf import OUKernel  # noqa: E402

side = int(sys.argv[1]) if len(sys.argv) > 1 else 1000
iters = int(sys.argv[2]) if len(sys.argv) > 2 else 10
t0 = time.perf_counter()
grid, log_odds, kw = synthetic_problem(side, side, 100, seed=0)
t_problem = time.perf_counter() - t0
prior = FFTGRFPrior(grid, OUKernel(kw.get("lengthscale", 3.0), kw.get("variance", 25.0)), 0.0, variance_samples=0)
t0 = time.perf_counter()
m = fit_map(log_odds, grid, solver="em", prior=prior, max_iter=iters, tol=0.0, **kw)
t_fit = time.perf_counter() - t0
hwm_kib = [int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:")][0]
print(f"cells {grid.n_cells}, loops {log_odds.shape[0]}, observed {int(m.observed.sum())}, EM iterations {m.meta['iterations']}")
print(f"problem generation {t_problem:.1f} s; fit_map {t_fit:.1f} s ({m.meta['timings']}); peak RSS {hwm_kib / 2**20:.2f} GiB")
