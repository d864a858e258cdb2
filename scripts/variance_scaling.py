"""Time and peak memory of the FFT prior's predictive variance (eq 67) as the map grows.

For each size the script builds, in a fresh interpreter (peak memory per run: VmHWM, as
``benchmarks/bench.py`` measures it), the observed mask that its ``synthetic_problem``
would give after T loops (each cell observed at least once with probability
1 - (1 - coverage)^T, ``bench.coverage_pattern``: dense, sparse and rare bands, an interior hole
and never-observed right-hand columns) and the ``FFTGRFPrior`` of the grid, then times
``prior.variance.local_posterior_variance`` (the default ``predictive_variance``) and, with
``--pathwise-up-to N``, the pathwise Monte Carlo estimate (64 samples, as the old default) at the
sizes up to N, in the same process.

Usage: ``python scripts/variance_scaling.py [--sizes 10000 100000 1000000] [--T 100]
[--threads 1] [--pathwise-up-to 10000]``
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

_CHILD = r"""
import json, math, sys, time, torch
torch.set_num_threads({threads})
sys.path.insert(0, {bench_dir!r})
from bench import coverage_pattern
from torchmap.prior.fft import FFTGRFPrior
from torchmap.prior.kernel import OUKernel
from torchmap.prior.variance import local_posterior_variance, sample_posterior_variance
from torchmap.model.grid import Grid
H, W, T = {H}, {W}, {T}
g = torch.Generator().manual_seed({seed})
observed = torch.rand(H, W, generator=g, dtype=torch.float64) < 1 - (1 - coverage_pattern(H, W)) ** T
grid = Grid((0.0, 0.0), 1.0, (H, W))
t0 = time.perf_counter()
prior = FFTGRFPrior(grid, OUKernel({lengthscale}, {variance}), 0.0)
t_prior = time.perf_counter() - t0
t0 = time.perf_counter()
res = local_posterior_variance(prior, observed)
t_local = time.perf_counter() - t0
out = {{"cells": H * W, "observed": int(observed.sum()), "unobserved": int((~observed).sum()),
       "prior_s": t_prior, "local_s": t_local, "n_local": res.n_local, "n_band": res.n_band, "n_far": res.n_far,
       "max_neighbors": res.max_neighbors, "far_bound_over_sigma2": res.far_bound / {variance},
       "atol_over_sigma2": res.atol / {variance}}}
if {pathwise}:
    t0 = time.perf_counter()
    pw = sample_posterior_variance(prior, observed, n_samples=64, batch_size=64,
                                   generator=torch.Generator().manual_seed(0))
    out["pathwise_s"] = time.perf_counter() - t0
    out["pathwise_cg_iterations"] = pw.cg_iterations
    unobs = ~observed.reshape(-1)
    # the local value is an upper bound within atol of eq 67; the pathwise one is eq 67 +- its
    # standard error: their gap in standard errors
    z = ((pw.variance - res.variance) / pw.std_error.clamp_min(1e-12))[unobs]
    out["pathwise_minus_local_in_std_errors_mean"] = float(z.mean())
    out["pathwise_relative_std_error_median"] = float((pw.std_error / pw.variance.clamp_min(1e-12))[unobs].median())
hwm = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
out["peak_rss_gib"] = hwm / 2**20
print(json.dumps(out))
"""


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1e6])
    ap.add_argument("--T", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--lengthscale", type=float, default=3.0)
    ap.add_argument("--variance", type=float, default=25.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pathwise-up-to", type=float, default=0, help="also time the pathwise estimate up to this size")
    ap.add_argument("--timeout", type=float, default=3600)
    args = ap.parse_args(argv)
    rows = []
    for n in args.sizes:
        H = int(round(math.sqrt(n)))
        W = int(round(n / H))
        code = _CHILD.format(H=H, W=W, T=args.T, seed=args.seed, threads=args.threads, lengthscale=args.lengthscale,
                             variance=args.variance, pathwise=bool(H * W <= args.pathwise_up_to),
                             bench_dir=str(Path(__file__).resolve().parents[1] / "benchmarks"))
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=args.timeout)
        if proc.returncode != 0:
            row = {"cells": H * W, "error": (proc.stderr.strip().splitlines() or ["failed"])[-1]}
        else:
            row = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


if __name__ == "__main__":
    main()
