"""Fit a large synthetic problem (10^6 cells x 100 loops by default) and print time and peak memory.

The target: ``fit_map`` with its defaults (solver "map", its default iteration cap and
stopping rule) on 10^6 cells x 100 loops in under 5 minutes and 4 GiB. The prior is the
matrix-free FFT prior ("fft"); its predictive variance is left out here (``variance_samples=0``)
and measured by ``python benchmarks/bench.py --sections dense_vs_fft``. Peak memory is this
process's own VmHWM; one torch thread.

Usage: ``python scripts/fit_million.py [side] [--solver map] [--max-iter N] [--dtype float64]
[--history K] [--threads N]`` (``--max-iter`` / ``--history`` unset: the solver's defaults;
``--history`` is the map solver's LBFGS ``history_size``; ``--threads``: torch and kernel threads,
default 1).
"""

import argparse
import sys
import time
from pathlib import Path

import torch

from torchmap.inference.fit import fit_map
from torchmap.prior.fft import FFTGRFPrior
from torchmap.prior.kernel import OUKernel

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench import synthetic_problem  # noqa: E402  (benchmarks/bench.py)


def _hwm_gib() -> float:
    return [int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:")][0] / 2**20


ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("side", nargs="?", type=int, default=1000, help="grid side (side x side cells)")
ap.add_argument("--T", type=int, default=100, help="loops")
ap.add_argument("--solver", default="map")
ap.add_argument("--max-iter", type=int, default=None)
ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
ap.add_argument("--history", type=int, default=None, help="map solver: LBFGS history_size")
ap.add_argument("--threads", type=int, default=1)
a = ap.parse_args()
torch.set_num_threads(a.threads)
options = {} if a.history is None else {"history_size": a.history}
dtype = getattr(torch, a.dtype)
t0 = time.perf_counter()
grid, log_odds, kw = synthetic_problem(a.side, a.side, a.T, seed=0)
t_problem = time.perf_counter() - t0
hwm_problem = _hwm_gib()
prior = FFTGRFPrior(grid, OUKernel(kw.get("lengthscale", 3.0), kw.get("variance", 25.0)), 0.0, variance_samples=0,
                    dtype=dtype)
t0 = time.perf_counter()
m = fit_map(log_odds, grid, solver=a.solver, prior=prior, max_iter=a.max_iter, dtype=dtype, options=options, **kw)
t_fit = time.perf_counter() - t0
h = next(iter(m.history.values()))
g = h.get("grad_norms") or [float("nan")]
print(f"cells {grid.n_cells}, loops {log_odds.shape[0]}, observed {int(m.observed.sum())}, solver {a.solver}, "
      f"{a.dtype}, {a.threads} thread(s), history {a.history or 'default'}, iterations {m.meta['iterations']}, converged {m.meta['converged']}, final RMS gradient {g[-1]:.3g}")
print(f"problem generation {t_problem:.1f} s (peak {hwm_problem:.2f} GiB); fit_map {t_fit:.1f} s "
      f"({ {k: round(v, 1) for k, v in m.meta['timings'].items()} }); peak RSS {_hwm_gib():.2f} GiB")
