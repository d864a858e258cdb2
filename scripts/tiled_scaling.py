"""Untiled against tiled fits as the map grows: wall time, peak memory, speed-up with workers.

For each map size (a synthetic problem of ``benchmarks/bench.py``'s ``synthetic_problem``, T
loops) the script runs, each in a fresh interpreter (so that peak memory is per run: VmHWM, as
``benchmarks/bench.py`` measures it):

- ``untiled``: ``fit_map`` on the whole map, 1 torch thread (and, with ``--untiled-threads 2``,
  2 threads: what the second core gives without tiles);
- ``tiled``: ``fit_tiled(client=None)``, the tiles one after the other in that process;
- ``dask N``: ``fit_tiled`` on ``torchmap.inference.tiles.local_client(N)`` (a ``LocalCluster`` of N
  worker processes, one thread each, started without Dask's ``MALLOC_TRIM_THRESHOLD_``;
  ``--malloc-trim`` keeps it); the time excludes the cluster's start-up (reported apart), and
  the peak memory is the client's and each worker's own VmHWM.

Every fit is ``solver``/``prior`` with a fixed number of iterations (``--max-iter``), so that the
work per iteration is what is compared; the FFT prior is built without its pathwise predictive
variance (``variance_samples=0``), which at 10^5 cells costs several times the fit (about 210 s
against 30 s for 5 EM iterations here). The last column is the largest logit difference
between the tiled and the untiled maps at observed cells at least ``overlap`` from every seam.
Both fits stop at the same iteration count, far from converged, so this is the optimiser's
path on two domains, not the tiling error of converged fits (that is tests/test_tiles.py's);
never-observed cells, which only the M-step's prior coupling moves, differ more.

Usage: ``python scripts/tiled_scaling.py [--sizes 10000 100000 400000] [--T 100] [--max-iter 3]``
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time


def _vmhwm_kib() -> int:
    try:
        return [int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:")][0]
    except (OSError, IndexError):  # not Linux
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _fft_prior_no_variance(grid, cells, kernel, dtype, device):
    """PRIORS-style builder: the FFT prior without pathwise variance (pickled to the workers)."""
    from torchmap.prior.fft import FFTGRFPrior

    return FFTGRFPrior(grid, kernel, 0.0, variance_samples=0, dtype=dtype, device=device)


def _child(a) -> None:
    import numpy as np
    import torch

    torch.set_num_threads(a.threads)
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))
    from bench import synthetic_problem
    from torchmap.inference.fit import fit_map
    from torchmap.inference.tiles import fit_tiled

    H = int(round(math.sqrt(a.n)))
    W = int(round(a.n / H))
    grid, lo, kw = synthetic_problem(H, W, a.T, seed=a.seed)
    fit = dict(solver=a.solver, max_iter=a.max_iter, emission="paper", **kw)
    prior = _fft_prior_no_variance if a.prior == "fft" else a.prior
    tile = (math.ceil(H / a.tiles_per_side), math.ceil(W / a.tiles_per_side))
    out = {"H": H, "W": W}
    if a.child == "untiled":
        from torchmap.prior.kernel import OUKernel

        p = _fft_prior_no_variance(grid, None, OUKernel(kw["lengthscale"], kw["variance"]), torch.float64, None) if a.prior == "fft" else a.prior
        t0 = time.perf_counter()
        m = fit_map(lo, grid, prior=p, **fit)
        out["fit_s"] = time.perf_counter() - t0
    elif a.child == "tiled":
        t0 = time.perf_counter()
        m = fit_tiled(lo, grid, tile_shape=tile, prior=prior, **fit)
        out["fit_s"] = time.perf_counter() - t0
    else:
        from torchmap.inference.tiles import local_client

        t0 = time.perf_counter()
        client = local_client(a.workers[0], processes=True, threads_per_worker=1)
        if a.malloc_trim:  # Dask's default environment of its worker processes, for comparison
            client.close()
            client.cluster.close()
            from distributed import Client, LocalCluster

            client = Client(LocalCluster(n_workers=a.workers[0], threads_per_worker=1, processes=True, dashboard_address=None))
        client.run(lambda: __import__("torchmap.inference.fit") and None)  # workers import torch before the clock starts
        out["start_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        m = fit_tiled(lo, grid, tile_shape=tile, prior=prior, client=client, **fit)
        out["fit_s"] = time.perf_counter() - t0
        out["worker_hwm_kib"] = sorted(client.run(_vmhwm_kib).values())
        out["workers_used"] = len({(r["host"], r["pid"]) for r in m.meta["tiled"]["tiles"]})
        cluster = client.cluster
        client.close()
        cluster.close()
    if a.child != "untiled":
        out["n_tiles"] = m.meta["tiled"]["n_tiles"]
        out["overlap"] = m.meta["tiled"]["overlap"][0]
        out["tiles_s"] = m.meta["timings"]["tiles_s"]
    out["iterations"] = m.meta["iterations"]
    out["hwm_kib"] = _vmhwm_kib()
    np.savez(a.save, logit_a11=m.logit_a11.numpy(), logit_a22=m.logit_a22.numpy(), observed=m.observed.numpy())
    print("RESULT " + json.dumps(out))


def _run_child(args: list[str], timeout: float) -> dict:
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, os.path.abspath(__file__), *args], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    lines = [line for line in p.stdout.splitlines() if line.startswith("RESULT ")]
    if p.returncode != 0 or not lines:
        return {"error": (p.stderr or p.stdout).strip().splitlines()[-1:] or [f"exit {p.returncode}"]}
    r = json.loads(lines[-1][len("RESULT "):])
    r["process_s"] = time.perf_counter() - t0
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 400_000])
    ap.add_argument("--T", type=int, default=100)
    ap.add_argument("--max-iter", type=int, default=3)
    ap.add_argument("--solver", default="em")
    ap.add_argument("--prior", default="fft", help='"fft" (without pathwise variance) or another PRIORS name')
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--tiles-per-side", type=int, default=2)
    ap.add_argument("--untiled-threads", type=int, nargs="+", default=[1])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=900.0, help="per run [s]")
    ap.add_argument("--malloc-trim", action="store_true",
                    help="dask runs with Dask's default MALLOC_TRIM_THRESHOLD_=65536 in the workers (local_client unsets it)")
    ap.add_argument("--json", help="also write the rows here")
    # child mode
    ap.add_argument("--child", choices=["untiled", "tiled", "dask"], help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--save", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        _child(a)
        return 0

    import numpy as np

    from torchmap.model.grid import Grid
    from torchmap.inference.tiles import border_distance, plan_tiles

    common = (["--malloc-trim"] if a.malloc_trim else []) + ["--T", str(a.T), "--max-iter", str(a.max_iter), "--solver", a.solver, "--prior", a.prior,
              "--tiles-per-side", str(a.tiles_per_side), "--seed", str(a.seed)]
    print(f"# tiled scaling: T = {a.T}, {a.solver} / {a.prior} (no pathwise variance), {a.max_iter} iterations, "
          f"{a.tiles_per_side} x {a.tiles_per_side} tiles, one torch thread per process unless said; {os.cpu_count()} CPUs")
    print("| cells | run | fit [s] | x untiled 1 thread | peak [MiB] (client; workers) | tiles | overlap | max dlogit, observed, far from seams (all cells) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in a.sizes:
            runs = [(f"untiled {t} thread{'s' if t > 1 else ''}", ["--child", "untiled", "--threads", str(t)]) for t in a.untiled_threads]
            runs.append(("tiled, client=None", ["--child", "tiled"]))
            runs += [(f"dask {w} worker{'s' if w > 1 else ''}", ["--child", "dask", "--workers", str(w)]) for w in a.workers]
            base, ref = None, None
            for name, extra in runs:
                save = os.path.join(tmp, f"{n}_{len(rows)}.npz")
                r = _run_child(["--n", str(n), "--save", save, *common, *extra], a.timeout)
                r.update({"cells": n, "run": name})
                rows.append(r)
                if "error" in r:
                    print(f"| {n} | {name} | failed: {r['error']} | | | | | |", flush=True)
                    continue
                if name == "untiled 1 thread":
                    base, ref = r["fit_s"], np.load(save)
                diff = ""
                if ref is not None and "overlap" in r:
                    z = np.load(save)
                    grid = Grid((0.0, 0.0), 1.0, (r["H"], r["W"]))
                    tile = (math.ceil(r["H"] / a.tiles_per_side), math.ceil(r["W"] / a.tiles_per_side))
                    far = (border_distance(plan_tiles(grid, tile, r["overlap"]), grid.shape) >= r["overlap"]) & ref["observed"]
                    d = np.maximum(np.abs(z["logit_a11"] - ref["logit_a11"]), np.abs(z["logit_a22"] - ref["logit_a22"]))
                    r["max_dlogit_far"] = float(d[far].max()) if far.any() else None
                    r["max_dlogit"] = float(d.max())
                    diff = f"{r['max_dlogit_far']:.1e} (all {r['max_dlogit']:.1e})" if far.any() else f"(all {r['max_dlogit']:.1e})"
                ratio = f"{r['fit_s'] / base:.2f}" if base else ""
                mem = f"{r['hwm_kib'] / 1024:.0f}"
                if "worker_hwm_kib" in r:
                    mem += "; " + ", ".join(f"{k / 1024:.0f}" for k in r["worker_hwm_kib"])
                fit_s = f"{r['fit_s']:.1f}" + (f" (+{r['start_s']:.1f} start)" if "start_s" in r else "")
                print(f"| {n} | {name} | {fit_s} | {ratio} | {mem} | {r.get('n_tiles', 1)} | {r.get('overlap', '')} | {diff} |", flush=True)
            by = {r["run"]: r for r in rows if r["cells"] == n and "error" not in r}
            d1, d2 = by.get("dask 1 worker"), by.get("dask 2 workers")
            if d1 and d2:
                print(f"|  | speed-up dask 2 / 1 workers: {d1['fit_s'] / d2['fit_s']:.2f} |  |  |  |  |  |  |", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
