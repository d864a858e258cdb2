"""Benchmarks of the estimator, every figure a ratio to a baseline measured in the same run.

    python benchmarks/bench.py [--quick] [--json FILE]

Sections:

1. ``estep``: E-step throughput (cell-loops per second) of ``hmm.forward_backward``, each figure
   divided by its floor measured in the same run: a warm copy (``dst.copy_(src)`` into a tensor
   allocated and touched beforehand) of the input it reads, i.e. reading and writing it once.
   On log-emission pairs in float64 and float32, on ``hmm.ScaledEmission`` ratios (what a fit
   reads at every evaluation; built once per emission model) in both, with every gamma (against
   a fresh copy, since that output is fresh memory too), and building the scaled emissions. Also
   the torch recursions, and a per-cell Python loop over hmmlearn's compiled lattice code
   (``hmmlearn._hmmc.forward_log / backward_log / compute_log_xi_sum``) on a subset of the same
   data, whose expected transition counts are checked to agree. Best of several interleaved calls.
2. ``solvers``: time and iterations for ``fit_map`` solvers "em" (dense), "map" (dense) and "em"
   with the FFT prior to reach the log posterior that ``solver="paper"`` reaches (within 1e-6
   relative), on a paper-sized synthetic problem (about 7,000 cells, 100 loops). The paper
   solver runs with ``fake_n = 0`` so that all solvers maximise the same function of the same
   data (the fake 'unknown' observations change the data).
   ``dense_vs_fft``: dense against FFT at 10^4 cells, the same EM iterations each: the whole
   ``fit_map`` time (predictive variance included) and without the variance, the relative
   difference of the objectives, and the FFT prior's local-kriging variance against the dense
   eq 67 relative to sigma_f^2.
3. ``scaling``: wall time and peak resident memory (VmHWM of a fresh subprocess per size,
   since tracemalloc does not see torch's allocations) of ``fit_map(solver="em",
   prior="fft")`` as N grows at T = 100 loops (``--quick``: 50); ratios to the smallest size.
4. ``pipeline``: stage timings of a whole ``python -m torchmap.fit`` run of the paper config (``--quick``:
   10 loops, no figures, one alignment round) and the fit's share of the total.
5. ``em``: the "em" solver against "map" on the same problem (dense prior, 32 x 32 cells x 100 loops;
   ``--quick``: 16 x 16 x 50), both with their defaults, timed in the same run after one warm-up
   fit of each (the first fit of a process imports torch._dynamo and sympy, about 1.5 s each); also
   "em" with the L-BFGS-by-autograd M-step (``options={"precondition": False}``, what other
   priors use) and how far the three optima are apart.
6. ``whiten``: the FFT prior's linear algebra at 300 x 300 cells (``--quick``: 64 x 64), each
   against its baseline in the same run: the conjugate-gradient solve with K that whitens a cold
   start (a constant field in both rows), plain and preconditioned by the torus inverse
   (``FFTGRFPrior.inverse_matvec_approx``), in iterations and time, and how far the two
   solutions are apart; ``to_logit`` forward and backward with its adjoint as the backward
   against autograd through ``rfft2`` / ``irfft2``.

Synthetic problems are drawn from the model itself: a GRF of logits (sampled matrix-free with
``FFTGRFPrior``), one Markov chain per cell, noisy log-odds +-(2..6) with the uneven coverage of
``tests/reference_problems.py`` (dense, sparse, rare and never-observed regions).

A script, not a module of the package: the tests and the measurement scripts import its
synthetic problems with this folder on ``sys.path`` (``import bench``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

from torchmap.cli import fit as fit_cli
from torchmap.config import load_config
from torchmap.inference.fit import fit_map
from torchmap.model import hmm, native
from torchmap.model.grid import Grid
from torchmap.prior.fft import FFTGRFPrior, conjugate_gradient
from torchmap.prior.kernel import OUKernel

__all__ = ["main", "synthetic_problem", "coverage_pattern", "bench_estep", "bench_solvers", "bench_scaling", "bench_pipeline",
           "bench_em", "bench_whiten"]

#: Relative tolerance for "reached the same objective".
OBJECTIVE_RTOL = 1e-6


def coverage_pattern(H: int, W: int) -> torch.Tensor:
    """(H, W) per-loop observation probability of the synthetic problems: dense on the left
    (0.9), sparse (0.12), rare (0.04), never on the right quarter, and an interior hole in the
    dense block (never observed but surrounded by observed cells)."""
    cov = torch.zeros(H, W, dtype=torch.float64)
    c1, c2, c3 = int(0.35 * W), int(0.55 * W), int(0.75 * W)
    cov[:, :c1] = 0.9
    cov[:, c1:c2] = 0.12
    cov[:, c2:c3] = 0.04
    r0, r1 = int(0.4 * H), int(0.6 * H)
    cov[r0:r1, 1 : max(2, c1 - 2)] = 0.0
    return cov  # columns c3.. are never observed


def synthetic_problem(
    H: int,
    W: int,
    T: int,
    *,
    seed: int = 0,
    lengthscale: float = 3.0,
    variance: float = 2.0,
    mean_a11: float = 0.8,
    mean_a22: float = 0.9,
    flip: float = 0.05,
) -> tuple[Grid, torch.Tensor, dict]:
    """A problem drawn from the model, at any size (the GRF is sampled by FFT, not Cholesky).

    Args:
        H, W: grid shape (unit cells)
        T: loops
        seed: torch generator seed
        lengthscale, variance, mean_a11, mean_a22: the prior the fields are drawn from
        flip: probability that an observation's sign is wrong
    Returns:
        (grid, log_odds (T, H, W) float64, fit keywords of the generating prior)
    """
    g = torch.Generator().manual_seed(seed)
    grid = Grid((0.0, 0.0), 1.0, (H, W))
    n = H * W
    mu = torch.tensor([math.log(mean_a11 / (1 - mean_a11)), math.log(mean_a22 / (1 - mean_a22))], dtype=torch.float64)
    prior = FFTGRFPrior(grid, OUKernel(lengthscale, variance), mu[:, None], variance_samples=0)
    logits = prior.to_logit(torch.randn(2, prior.n, generator=g, dtype=torch.float64))  # (2, n)
    a11, a22 = torch.sigmoid(logits[0]), torch.sigmoid(logits[1])
    occ = torch.rand(n, generator=g, dtype=torch.float64) < (1 - a22) / (2 - a11 - a22)  # stationary start
    cov = coverage_pattern(H, W).reshape(-1)
    log_odds = torch.empty(T, n, dtype=torch.float64)
    for t in range(T):  # loop over time, vectorised over cells
        if t > 0:
            keep = torch.rand(n, generator=g, dtype=torch.float64) < torch.where(occ, a11, a22)
            occ = torch.where(keep, occ, ~occ)
        seen = torch.rand(n, generator=g, dtype=torch.float64) < cov
        mag = 2.0 + 4.0 * torch.rand(n, generator=g, dtype=torch.float64)
        wrong = torch.rand(n, generator=g, dtype=torch.float64) < flip
        sign = torch.where(occ ^ wrong, 1.0, -1.0).to(torch.float64)
        log_odds[t] = torch.where(seen, sign * mag, torch.zeros_like(mag))
    kw = {"lengthscale": lengthscale, "variance": variance, "mean_a11": mean_a11, "mean_a22": mean_a22}
    return grid, log_odds.reshape(T, H, W), kw


# --------------------------------------------------------------------------------------
# 1. E-step throughput
# --------------------------------------------------------------------------------------
def _race(calls: dict, repeats: int) -> tuple[dict, dict]:
    """Each call of ``calls`` (name -> function) ``repeats`` times, interleaved (one of each per
    round, so that a load change on a shared machine hits all alike); the least wall time of
    each: one noisy call is not a measurement. Returns (times [s], last results)."""
    times = {k: math.inf for k in calls}
    out = {}
    for _ in range(repeats):
        for k, f in calls.items():
            t0 = time.perf_counter()
            out[k] = f()
            times[k] = min(times[k], time.perf_counter() - t0)
    return times, out


def _warm_copy(src: torch.Tensor):
    """``dst.copy_(src)`` into a tensor allocated (and touched) beforehand: reading and writing
    the input once, the memory-bound floor of a pass over it."""
    dst = torch.empty_like(src)
    dst.copy_(src)  # touch the pages before any timed copy
    return lambda: dst.copy_(src)


#: The floors the E-step figures are divided by (name -> what it is).
ESTEP_FLOORS = {
    "copy_pairs_f64": "warm copy of the (n, T, 2) float64 log-emission pairs",
    "copy_pairs_f32": "warm copy of the (n, T, 2) float32 log-emission pairs",
    "copy_ratio_f64": "warm copy of the (n, T) float64 ratios",
    "copy_ratio_f32": "warm copy of the (n, T) float32 ratios",
    "clone_pairs_f64": "fresh copy (clone, new pages) of the float64 pairs",
}


def bench_estep(n_cells: int, T: int, n_baseline: int, *, seed: int = 0, repeats: int = 5) -> dict:
    """forward_backward on n_cells chains, each figure over its floor measured in the same run.

    Figures (best of ``repeats`` interleaved calls; the torch recursions and the hmmlearn loop
    once): ``hmm.forward_backward`` on log-emission pairs (float64, float32; gamma at t = 0 as a
    fit's M-step needs, and float64 with every gamma, whose fresh (n, T, 2) output is compared
    with a fresh copy), on ``hmm.ScaledEmission`` ratios (float64, float32: what a fit reads at
    every evaluation), building the scaled emissions, the torch recursions, and a per-cell
    Python loop over hmmlearn's compiled lattice code on n_baseline cells (whose expected
    transition counts are checked to agree).
    """
    try:
        from hmmlearn import _hmmc
    except ImportError:  # hmmlearn is a test extra: pip install -e ".[test]"
        return {"skipped": 'the baseline needs hmmlearn (pip install -e ".[test]")'}

    gen = torch.Generator().manual_seed(seed)
    H = max(1, int(math.sqrt(n_cells)))
    W = max(1, n_cells // H)
    grid, log_odds, _ = synthetic_problem(H, W, T, seed=seed)
    L = log_odds.reshape(T, -1).T.contiguous()  # (n, T)
    n = L.shape[0]
    log_em = hmm.log_emission_from_log_odds(L)  # (n, T, 2)
    l11 = 3.0 * torch.randn(n, generator=gen, dtype=torch.float64)
    l22 = 3.0 * torch.randn(n, generator=gen, dtype=torch.float64)
    log_a = hmm.log_transition_from_logits(l11, l22)  # (n, 2, 2)
    log_rho = torch.full((n, 2), math.log(0.5), dtype=torch.float64)
    em32, a32, rho32 = log_em.float(), log_a.float(), log_rho.float()
    scaled = hmm.scale_emission(log_em)
    scaled32 = hmm.ScaledEmission(scaled.ratio.float(), scaled.log_scale)

    hmm.forward_backward(log_em[:16], log_a[:16], log_rho[:16], full_gamma=False)  # warm-up (builds the kernel)
    fb = hmm.forward_backward
    times, out = _race({
        "copy_pairs_f64": _warm_copy(log_em), "copy_pairs_f32": _warm_copy(em32),
        "copy_ratio_f64": _warm_copy(scaled.ratio), "copy_ratio_f32": _warm_copy(scaled32.ratio),
        "clone_pairs_f64": log_em.clone,
        "pairs_f64": lambda: fb(log_em, log_a, log_rho, full_gamma=False),
        "pairs_f32": lambda: fb(em32, a32, rho32, full_gamma=False),
        "pairs_f64_full_gamma": lambda: fb(log_em, log_a, log_rho, full_gamma=True),
        "scaled_f64": lambda: fb(scaled, log_a, log_rho, full_gamma=False),
        "scaled_f32": lambda: fb(scaled32, a32, rho32, full_gamma=False),
        "scale_emission": lambda: hmm.scale_emission(log_em),
    }, repeats)
    t_rec, ref = _race({"torch": lambda: hmm._forward_backward(log_em, log_a, log_rho, False)}, 1)
    t_rec, ref = t_rec["torch"], ref["torch"]

    k = min(n_baseline, n)
    em_np, a_np = log_em[:k].numpy(), np.exp(log_a[:k].numpy())
    start = np.array([0.5, 0.5])
    xi_ref = np.empty((k, 2, 2))
    t0 = time.perf_counter()
    for c in range(k):  # the baseline: hmmlearn's per-sequence loop, one cell at a time
        frame = np.ascontiguousarray(em_np[c])
        _, fwd = _hmmc.forward_log(start, a_np[c], frame)
        bwd = _hmmc.backward_log(start, a_np[c], frame)
        xi_ref[c] = np.exp(_hmmc.compute_log_xi_sum(fwd, a_np[c], bwd, frame))
    t_ref = time.perf_counter() - t0

    # figure -> (what it is, its floor): every ratio below is time / floor time, same run
    figures = {
        "pairs_f64": ("forward_backward, float64 log-emission pairs", "copy_pairs_f64"),
        "pairs_f32": ("forward_backward, float32 log-emission pairs", "copy_pairs_f32"),
        "pairs_f64_full_gamma": ("forward_backward, float64 pairs, every gamma (a fresh (n, T, 2) output)",
                                 "clone_pairs_f64"),
        "scaled_f64": ("forward_backward, float64 ScaledEmission (what a fit reads)", "copy_ratio_f64"),
        "scaled_f32": ("forward_backward, float32 ScaledEmission", "copy_ratio_f32"),
        "scale_emission": ("building the float64 ScaledEmission from the pairs", "copy_pairs_f64"),
    }
    rows = {name: {"what": what, "time_s": times[name], "cell_loops_per_s": n * T / times[name], "floor": floor,
                   "time_over_floor": times[name] / times[floor]}
            for name, (what, floor) in figures.items()}
    fb64, fb32 = out["pairs_f64"], out["pairs_f32"]
    ours, base = n * T / times["pairs_f64"], k * T / t_ref
    return {
        "cells": n, "T": T, "baseline_cells": k, "repeats": repeats, "native": native.status(),
        "floors": {name: {"what": ESTEP_FLOORS[name], "time_s": times[name]} for name in ESTEP_FLOORS},
        "rows": rows,
        "torch_recursions_s": t_rec, "hmmlearn_s": t_ref,
        # the compiled pass against the torch recursions and hmmlearn (cell-loops/s ratios)
        "pairs_f64_vs_torch_recursions": t_rec / times["pairs_f64"],
        "hmmlearn_cell_loops_per_s": base, "speedup_vs_hmmlearn": ours / base,
        "max_abs_xi_difference": float(np.abs(fb64.xi[:k].numpy() - xi_ref).max()),
        "max_abs_xi_difference_native_vs_torch": float((fb64.xi - ref[1]).abs().max()),
        "max_abs_xi_difference_scaled_vs_torch": float((out["scaled_f64"].xi - ref[1]).abs().max()),
        "max_abs_xi_difference_f32_vs_f64": float((fb32.xi.double() - fb64.xi).abs().max()),
        "max_abs_gamma0_difference_f32_vs_f64": float((fb32.gamma.double() - fb64.gamma).abs().max()),
        "max_abs_loglik_difference_f32_vs_f64": float((fb32.log_likelihood.double() - fb64.log_likelihood).abs().max()),
    }


# --------------------------------------------------------------------------------------
# 2. Solvers to the same objective
# --------------------------------------------------------------------------------------
class _TargetReached(Exception):
    """Raised from the fit callback to stop a run once it has reached the target objective."""


def _timed_fit(log_odds, grid, kw, *, stop_at: float | None = None, **fit_kw) -> dict:
    """fit_map with a callback that timestamps every iteration's objective.

    With ``stop_at``, the run is cut as soon as its objective is within OBJECTIVE_RTOL of it
    (then ``map`` is None and ``history`` is the timestamped objectives).
    """
    stamps: list[tuple[float, float]] = []
    t0 = time.perf_counter()
    thresh = None if stop_at is None else stop_at - OBJECTIVE_RTOL * abs(stop_at)

    def cb(state):
        hist = state["history"]["history"] if isinstance(state.get("history"), dict) else None
        if hist:
            stamps.append((time.perf_counter() - t0, float(hist[-1])))
            if thresh is not None and stamps[-1][1] >= thresh:
                raise _TargetReached

    try:
        m = fit_map(log_odds, grid, callback=cb, **kw, **fit_kw)
    except _TargetReached:
        total = time.perf_counter() - t0
        return {"map": None, "total_s": total, "stamps": stamps, "history": [v for _, v in stamps],
                "iterations": len(stamps)}
    total = time.perf_counter() - t0
    solver = fit_kw.get("solver", "em")
    history = [float(v) for v in m.history[solver]["history"]]
    return {"map": m, "total_s": total, "stamps": stamps, "history": history, "iterations": m.meta["iterations"]}


def _time_to_reach(run: dict, target: float) -> tuple[float | None, int | None]:
    """First (time [s], iteration) at which the run's objective is within OBJECTIVE_RTOL of target."""
    thresh = target - OBJECTIVE_RTOL * abs(target)
    for i, (t, v) in enumerate(run["stamps"]):
        if v >= thresh:
            return t, i + 1
    if run["history"] and run["history"][-1] >= thresh:  # reached only at the final report
        return run["total_s"], len(run["history"])
    return None, None


def bench_solvers(H: int, W: int, T: int, *, paper_max_iter: int, seed: int = 0) -> dict:
    """Time/iterations of em, map (dense) and em, map (FFT) to the paper solver's objective.

    Each run stops once it reaches the paper objective (max_iter caps it otherwise).
    """
    grid, log_odds, kw = synthetic_problem(H, W, T, seed=seed)
    out: dict = {"cells": H * W, "T": T, "observed_cells": int((log_odds != 0).any(0).sum())}
    paper = _timed_fit(log_odds, grid, kw, solver="paper", prior="dense", max_iter=paper_max_iter,
                       options={"fake_n": 0})
    target = paper["history"][-1]
    out["paper"] = {"time_s": paper["total_s"], "iterations": paper["iterations"], "objective": target}
    for name, fit_kw in [("em_dense", {"solver": "em", "prior": "dense"}),
                         ("map_dense", {"solver": "map", "prior": "dense"}),
                         ("em_fft", {"solver": "em", "prior": "fft"}),
                         ("map_fft", {"solver": "map", "prior": "fft"})]:  # the CLI's default
        run = _timed_fit(log_odds, grid, kw, stop_at=target, **fit_kw)
        t_hit, it_hit = _time_to_reach(run, target)
        out[name] = {
            "time_to_paper_objective_s": t_hit, "iterations_to_paper_objective": it_hit,
            "speedup_vs_paper": (paper["total_s"] / t_hit) if t_hit else None,
            "time_s": run["total_s"], "iterations": run["iterations"],
            "last_objective": run["history"][-1],
            "last_minus_paper_relative": (run["history"][-1] - target) / abs(target),
        }
    return out


def _fit_only(dynmap) -> float:
    """Seconds of a fit's prior set-up and optimisation, without its predictive-variance step."""
    t = dynmap.meta["timings"]
    return t["setup_s"] + t["solve_s"]


def bench_dense_vs_fft(H: int, W: int, T: int, *, n_iter: int, seed: int = 0) -> dict:
    """Dense against FFT prior, both ``fit_map(solver="em")`` for the same ``n_iter`` EM iterations.

    Same iteration count, so the time ratio is the cost ratio (setup + per-iteration + the
    predictive variance of the unobserved cells: eq 67 in closed form for dense, local kriging
    for FFT, whose gap to eq 67 is reported relative to sigma_f^2). The
    objectives differ before convergence because the FFT start also puts the unobserved cells
    at ``init_a`` (a larger |w|^2 than their conditional mean); the difference is reported
    and shrinks to 0 at the joint optimum (tests/test_fft.py checks equality there).
    """
    grid, log_odds, kw = synthetic_problem(H, W, T, seed=seed + 1)
    dense = _timed_fit(log_odds, grid, kw, solver="em", prior="dense", max_iter=n_iter, tol=0.0)
    fft = _timed_fit(log_odds, grid, kw, solver="em", prior="fft", max_iter=n_iter, tol=0.0)
    fd, ff = dense["history"][-1], fft["history"][-1]
    obs = dense["map"].observed
    # The dense map's variance of the unobserved cells is eq 67 itself (kernel.predict on every
    # observed cell); the FFT prior's is its local-kriging upper bound (variance.LOCAL_VARIANCE_ATOL).
    gap = ((fft["map"].logit_variance[0] - dense["map"].logit_variance[0]) / kw["variance"])[~obs]
    return {
        "cells": H * W, "observed_cells": int(obs.sum()), "T": T, "iterations": n_iter,
        # whole fit_map calls, predictive variance included
        "dense_time_s": dense["total_s"], "fft_time_s": fft["total_s"], "fft_speedup": dense["total_s"] / fft["total_s"],
        # without the last step (predictive variance: dense eq 67 vs the FFT prior's local
        # kriging), i.e. the prior set-up plus the optimisation itself
        "fft_speedup_fit_only": _fit_only(dense["map"]) / _fit_only(fft["map"]),
        "dense_variance_s": dense["map"].meta["timings"]["assemble_s"],
        "fft_variance_s": fft["map"].meta["timings"]["assemble_s"],
        "fft_variance_share_of_fit": fft["map"].meta["timings"]["assemble_s"] / fft["total_s"],
        "fft_minus_dense_variance_max_over_sigma2": float(gap.max()),
        "fft_minus_dense_variance_min_over_sigma2": float(gap.min()),
        "dense_objective": fd, "fft_objective": ff, "objective_relative_difference": (ff - fd) / abs(fd),
        "max_abs_logit_a11_difference_observed": float((dense["map"].logit_a11 - fft["map"].logit_a11)[obs].abs().max()),
    }


# --------------------------------------------------------------------------------------
# 3. Scaling in N: one subprocess per size (peak RSS is per process)
# --------------------------------------------------------------------------------------
_CHILD = r"""
import json, resource, sys, time, torch
torch.set_num_threads({threads})
sys.path.insert(0, {bench_dir!r})
from bench import synthetic_problem
from torchmap.inference.fit import fit_map
grid, lo, kw = synthetic_problem({H}, {W}, {T}, seed={seed})
t0 = time.perf_counter()
m = fit_map(lo, grid, solver="em", prior="fft", max_iter={max_iter}, **kw)
dt = time.perf_counter() - t0
# VmHWM is this process's own peak RSS since exec; ru_maxrss would also count the parent's
# peak, inherited through fork.
try:
    hwm = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
except (OSError, IndexError):
    hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"fit_s": dt, "iterations": m.meta["iterations"], "converged": m.meta["converged"],
    "timings": m.meta["timings"], "maxrss_kib": hwm}}))
"""


def bench_scaling(sizes: list[int], T: int, *, max_iter: int | None, seed: int = 0, timeout_s: float = 1800) -> dict:
    """fit_map(em, fft) time and peak RSS per grid size, each in a fresh interpreter."""
    rows = []
    for n in sizes:
        H = int(round(math.sqrt(n)))
        W = int(round(n / H))
        code = _CHILD.format(H=H, W=W, T=T, seed=seed, max_iter=repr(max_iter), threads=torch.get_num_threads(),
                             bench_dir=os.path.dirname(os.path.abspath(__file__)))
        t0 = time.perf_counter()
        try:
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            rows.append({"cells": H * W, "error": f"timed out after {timeout_s:.0f} s"})
            continue
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            rows.append({"cells": H * W, "error": proc.stderr.strip().splitlines()[-1] if proc.stderr else "failed"})
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        r.update({"cells": H * W, "T": T, "process_wall_s": wall, "peak_rss_gib": r["maxrss_kib"] / 2**20})
        rows.append(r)
    ok = [r for r in rows if "error" not in r]
    if ok:
        base = ok[0]
        for r in ok:
            r["time_ratio_to_smallest"] = r["fit_s"] / base["fit_s"]
            r["cells_ratio_to_smallest"] = r["cells"] / base["cells"]
            r["rss_ratio_to_smallest"] = r["maxrss_kib"] / base["maxrss_kib"]
    return {"rows": rows}


# --------------------------------------------------------------------------------------
# 4. Share of the fit in a whole pipeline run
# --------------------------------------------------------------------------------------
def bench_pipeline(quick: bool) -> dict:
    """Stage timings of a whole ``python -m torchmap.fit`` run of the paper config (quick: 10
    loops, no figures, one alignment round) and the fit's share of the total."""

    overrides = ["run.progress=false"] + (["run.loops=10", "run.figures=false", "align.range_sd=[1.5]"] if quick else [])
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config(None, overrides + [f"run.out={json.dumps(tmp)}"])
        report = fit_cli.run(cfg)
    t = report["timings"]
    return {
        "config": "paper" + (" (10 loops, no figures, one alignment round)" if quick else ""),
        "total [s]": t["total"],
        "fit [s]": t["fit"],
        "poses_and_grids [s]": t.get("poses_and_grids"),
        "fit share of total": t["fit"] / t["total"],
    }


# --------------------------------------------------------------------------------------
# 5. em against map on one problem
# --------------------------------------------------------------------------------------
def bench_em(H: int, W: int, T: int, *, seed: int = 0, autograd: bool = True) -> dict:
    """Wall time of ``fit_map(solver="em")`` as a ratio to ``solver="map"``, dense prior, defaults.

    One warm-up fit of each solver (two iterations) comes first, so that neither pays the
    process's one-time imports. With ``autograd``, also "em" with ``precondition=False`` (its
    M-step by L-BFGS through autograd, as for the FFT prior). Objectives are the last log
    posteriors; the differences of a11 / a22 (probabilities) are over the observed cells.
    """
    grid, log_odds, kw = synthetic_problem(H, W, T, seed=seed)
    for solver in ("em", "map"):  # warm-up
        fit_map(log_odds, grid, solver=solver, prior="dense", max_iter=2, **kw)
    runs = {"map": {"solver": "map"}, "em": {"solver": "em"}}
    if autograd:
        runs["em_autograd"] = {"solver": "em", "options": {"precondition": False}}
    fits, out = {}, {"cells": H * W, "T": T}
    for name, fit_kw in runs.items():
        t0 = time.perf_counter()
        m = fit_map(log_odds, grid, prior="dense", **fit_kw, **kw)
        fits[name] = m
        row = {"time_s": time.perf_counter() - t0, "iterations": m.meta["iterations"], "converged": m.meta["converged"],
               "objective": float(m.history[fit_kw["solver"]]["history"][-1])}
        if fit_kw["solver"] == "em":
            row.update({k: m.meta.get(k) for k in ("em_evaluations", "e_steps", "mstep_iterations",
                                                   "mstep_preconditioner_builds")})
        out[name] = row
    obs = fits["map"].observed
    out["observed_cells"] = int(obs.sum())

    def max_diff(a, b) -> float:
        return max(float((a.a11 - b.a11)[obs].abs().max()), float((a.a22 - b.a22)[obs].abs().max()))

    f_map = out["map"]["objective"]
    out["em_time_over_map"] = out["em"]["time_s"] / out["map"]["time_s"]
    out["em_minus_map_objective_relative"] = (out["em"]["objective"] - f_map) / abs(f_map)
    out["em_vs_map_max_abs_a_difference"] = max_diff(fits["em"], fits["map"])
    if autograd:
        out["em_autograd_time_over_map"] = out["em_autograd"]["time_s"] / out["map"]["time_s"]
        out["em_autograd_time_over_em"] = out["em_autograd"]["time_s"] / out["em"]["time_s"]
        out["em_minus_em_autograd_objective_relative"] = ((out["em"]["objective"] - out["em_autograd"]["objective"])
                                                          / abs(out["em_autograd"]["objective"]))
        out["em_vs_em_autograd_max_abs_a_difference"] = max_diff(fits["em"], fits["em_autograd"])
    return out


def bench_whiten(side: int, *, lengthscale: float = 3.0, tol: float = 1e-10, repeats: int = 3) -> dict:
    """The FFT prior's CG solve and ``to_logit`` gradient, each against its baseline (module docstring).

    Args:
        side: the grid is side x side cells of size 1; lengthscale: the OU kernel's, in cells
        tol: the CG's relative residual; repeats: best of this many for the ``to_logit`` timings
    """
    grid = Grid((0.0, 0.0), 1.0, (side, side))
    prior = FFTGRFPrior(grid, OUKernel(lengthscale, 25.0), 0.0, variance_samples=0)
    b = torch.full((2, grid.n_cells), 2.0, dtype=torch.float64)  # a cold start's constant rows
    out = {"cells": grid.n_cells, "torus": list(prior.torus_shape), "lengthscale": lengthscale, "tol": tol}
    sols = {}
    for name, pre in (("plain", None), ("preconditioned", prior.inverse_matvec_approx)):
        t0 = time.perf_counter()
        res = conjugate_gradient(prior.cov_matvec, b, tol=tol, precondition=pre)
        out[name] = {"time_s": time.perf_counter() - t0, "iterations": res.iterations,
                     "relative_residual": float(res.relative_residual.max())}
        sols[name] = res.solution
    out["cg_time_ratio"] = out["plain"]["time_s"] / out["preconditioned"]["time_s"]
    out["solution_max_relative_difference"] = float(
        (sols["plain"] - sols["preconditioned"]).abs().max() / sols["plain"].abs().max())

    w = torch.randn(2, prior.n, dtype=torch.float64, generator=torch.Generator().manual_seed(0), requires_grad=True)
    g = torch.randn(2, grid.n_cells, dtype=torch.float64, generator=torch.Generator().manual_seed(1))

    def autograd_ffts(w_):  # the same operator, differentiated by autograd through the FFTs
        z = w_.reshape(2, *prior.torus_shape)
        return prior._restrict(prior._apply_spectrum(z, prior._sqrt_lam))

    best, grads = {}, {}
    for _ in range(repeats):
        for name, f in (("autograd", autograd_ffts), ("adjoint", prior.to_logit)):
            t0 = time.perf_counter()
            (grads[name],) = torch.autograd.grad(f(w), w, g)
            best[name] = min(best.get(name, math.inf), time.perf_counter() - t0)
    out["to_logit_autograd_s"], out["to_logit_adjoint_s"] = best["autograd"], best["adjoint"]
    out["to_logit_time_ratio"] = best["autograd"] / best["adjoint"]
    out["to_logit_grad_max_abs_difference"] = float((grads["autograd"] - grads["adjoint"]).abs().max())
    return out


def _report_whiten(r: dict) -> None:
    if "skipped" in r:
        _print_table("FFT prior: whitening and to_logit", [("skipped", r["skipped"])])
        return
    rows = [("problem", f"{r['cells']} cells, torus {r['torus'][0]} x {r['torus'][1]}, OU length-scale "
                        f"{r['lengthscale']:g} cells, CG tol {r['tol']:g}, constant right-hand sides")]
    for k in ("plain", "preconditioned"):
        x = r[k]
        rows.append((f"CG {k}: time [s] / iterations / residual", f"{x['time_s']:.4g} / {x['iterations']} / "
                                                                  f"{x['relative_residual']:.2g}"))
    rows += [("CG plain time / preconditioned time (ratio)", r["cg_time_ratio"]),
             ("max |u plain - u preconditioned| / max |u plain|", r["solution_max_relative_difference"]),
             ("to_logit forward + backward: autograd / adjoint [s]",
              f"{r['to_logit_autograd_s']:.4g} / {r['to_logit_adjoint_s']:.4g}"),
             ("to_logit autograd time / adjoint time (ratio)", r["to_logit_time_ratio"]),
             ("max |gradient difference|", r["to_logit_grad_max_abs_difference"])]
    _print_table("FFT prior: whitening and to_logit, each against its baseline in the same run (ratios)", rows)


def _report_em(r: dict) -> None:
    if "skipped" in r:
        _print_table("em vs map", [("skipped", r["skipped"])])
        return
    rows = [("problem", f"{r['cells']} cells ({r['observed_cells']} observed) x {r['T']} loops, dense prior")]
    for k in ("map", "em", "em_autograd"):
        if k in r:
            x = r[k]
            rows.append((f"{k}: time [s] / iterations / converged", f"{x['time_s']:.4g} / {x['iterations']} / {x['converged']}"))
    rows += [("em time / map time (ratio)", r["em_time_over_map"]),
             ("(em - map objective) / |map|", r["em_minus_map_objective_relative"]),
             ("max |a em - a map| observed", r["em_vs_map_max_abs_a_difference"])]
    if "em_autograd" in r:
        rows += [("em_autograd time / map time (ratio)", r["em_autograd_time_over_map"]),
                 ("em_autograd time / em time (ratio)", r["em_autograd_time_over_em"]),
                 ("(em - em_autograd objective) / |em_autograd|", r["em_minus_em_autograd_objective_relative"]),
                 ("max |a em - a em_autograd| observed", r["em_vs_em_autograd_max_abs_a_difference"])]
    _print_table("em vs map, same problem, same run (ratios)", rows)


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------
def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children (the scaling
    section's subprocesses)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _fmt(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def _print_table(title: str, rows: list[tuple[str, object]]) -> None:
    print(f"\n== {title}")
    width = max((len(k) for k, _ in rows), default=0)
    for k, v in rows:
        print(f"  {k:<{width}}  {_fmt(v)}")


def _report(results: dict) -> None:
    e = results["estep"]
    if "skipped" in e:
        _print_table("E-step throughput", [("skipped", e["skipped"])])
    else:
        rows = [(f"floor: {f['what']} [ms]", 1e3 * f["time_s"]) for f in e["floors"].values()]
        for r in e["rows"].values():
            rows.append((f"{r['what']} (cell-loops/s)", r["cell_loops_per_s"]))
            rows.append((f"  / {e['floors'][r['floor']]['what']} (ratio)", r["time_over_floor"]))
        rows += [
            ("torch recursions, float64 pairs (cell-loops/s)", e["cells"] * e["T"] / e["torch_recursions_s"]),
            ("  / compiled pass on the float64 pairs (ratio)", e["pairs_f64_vs_torch_recursions"]),
            (f"hmmlearn per-cell loop, {e['baseline_cells']} cells (cell-loops/s)", e["hmmlearn_cell_loops_per_s"]),
            ("  float64 pairs cell-loops/s / hmmlearn's (ratio)", e["speedup_vs_hmmlearn"]),
            ("max |xi difference| vs hmmlearn", e["max_abs_xi_difference"]),
            ("max |xi difference| compiled vs torch", e["max_abs_xi_difference_native_vs_torch"]),
            ("max |xi difference| scaled vs torch", e["max_abs_xi_difference_scaled_vs_torch"]),
            ("max |xi| / |gamma(0)| / |loglik difference| float32 vs float64",
             f"{e['max_abs_xi_difference_f32_vs_f64']:.3g} / {e['max_abs_gamma0_difference_f32_vs_f64']:.3g}"
             f" / {e['max_abs_loglik_difference_f32_vs_f64']:.3g}"),
            ("kernel", e["native"])]
        _print_table(f"E-step throughput, {e['cells']} cells x {e['T']} loops, best of {e['repeats']}; each figure over its "
                     "floor, measured in the same run", rows)
    s = results["solvers"]
    if "skipped" in s:
        _print_table("solvers", [("skipped", s["skipped"])])
    else:
        rows = [("problem", f"{s['cells']} cells ({s['observed_cells']} observed) x {s['T']} loops"),
                ("paper: time [s] / iterations", f"{s['paper']['time_s']:.4g} / {s['paper']['iterations']}")]
        for k in ("em_dense", "map_dense", "em_fft", "map_fft"):
            r = s[k]
            rows.append((f"{k}: speedup to paper objective", r["speedup_vs_paper"]))
            rows.append((f"{k}: iterations to paper objective", r["iterations_to_paper_objective"]))
            rows.append((f"{k}: last - paper objective (rel)", r["last_minus_paper_relative"]))
        _print_table("solvers to the paper solver's objective (ratios in the same run)", rows)
    d = results["dense_vs_fft"]
    if "skipped" in d:
        _print_table("dense vs FFT prior", [("skipped", d["skipped"])])
    else:
        _print_table(f"dense vs FFT prior, EM, {d['cells']} cells ({d['observed_cells']} observed), {d['iterations']} iterations each", [
            ("FFT speedup, whole fit_map with variance (dense time / FFT time)", d["fft_speedup"]),
            ("dense / FFT time [s]", f"{d['dense_time_s']:.4g} / {d['fft_time_s']:.4g}"),
            ("FFT speedup, set-up + optimisation only", d["fft_speedup_fit_only"]),
            ("predictive variance, dense eq 67 / FFT local [s]", f"{d['dense_variance_s']:.4g} / {d['fft_variance_s']:.4g}"),
            ("FFT variance share of the FFT fit", d.get("fft_variance_share_of_fit")),
            ("(FFT - dense variance) / sigma_f^2, max / min over unobserved",
             f"{d['fft_minus_dense_variance_max_over_sigma2']:.3g} / {d['fft_minus_dense_variance_min_over_sigma2']:.3g}"),
            ("(FFT - dense objective) / |dense|", d["objective_relative_difference"]),
            ("max |logit a11 difference| observed", d["max_abs_logit_a11_difference_observed"])])
    sc = results["scaling"]
    if "skipped" in sc:
        _print_table("scaling", [("skipped", sc["skipped"])])
    else:
        rows = []
        for r in sc["rows"]:
            if "error" in r:
                rows.append((f"N = {r['cells']}", r["error"]))
            else:
                rows.append((f"N = {r['cells']}", f"fit {r['fit_s']:.3g} s ({r['iterations']} it), "
                             f"peak RSS {r['peak_rss_gib']:.3g} GiB; x{r['time_ratio_to_smallest']:.3g} time, "
                             f"x{r['rss_ratio_to_smallest']:.3g} memory for x{r['cells_ratio_to_smallest']:.3g} cells"))
        _print_table("scaling of fit_map(em, fft) at T loops, fresh process per size", rows)
    _print_table("pipeline", [(k, v) for k, v in results["pipeline"].items()])
    if isinstance(results.get("em"), dict) and "skipped" not in results["em"]:
        _report_em(results["em"])
    if isinstance(results.get("whiten"), dict):
        _report_whiten(results["whiten"])
    for name, t in results.get("section_s", {}).items():
        print(f"section {name}: wall {t['wall']:.1f} s, CPU {t['cpu']:.1f} s")
    print(f"\nbenchmark wall time: {results['wall_s']:.1f} s (CPU time, this process and its children: "
          f"{results['cpu_s']:.1f} s; on a shared machine the CPU time is the nearer to a run alone)")


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmarks, print the table and optionally write JSON. Returns the results dict."""
    ap = argparse.ArgumentParser(prog="python benchmarks/bench.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, about a minute of one core in all")
    ap.add_argument("--json", metavar="FILE", help="write the results as JSON")
    ap.add_argument("--sections", default="estep,solvers,dense_vs_fft,scaling,pipeline,em,whiten",
                    help="comma-separated subset of estep,solvers,dense_vs_fft,scaling,pipeline,em,whiten")
    ap.add_argument("--sizes", default=None, help="comma-separated cell counts for the scaling section")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--paper-max-iter", type=int, default=None,
                    help="iterations of the paper solver (default: quick 30, full 800 as the paper)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch intra-op threads (default: torch's); 1 avoids oversubscription on a shared machine")
    args = ap.parse_args(argv)
    if args.threads is not None:
        if args.threads < 1:
            ap.error("--threads must be >= 1")
        torch.set_num_threads(args.threads)
    sections = {s.strip() for s in args.sections.split(",") if s.strip()}
    unknown = sections - {"estep", "solvers", "dense_vs_fft", "scaling", "pipeline", "em", "whiten"}
    if unknown:
        ap.error(f"--sections: unknown {sorted(unknown)}")
    if args.sizes is not None:
        try:
            sizes = [int(float(s)) for s in args.sizes.split(",")]
        except ValueError:
            ap.error("--sizes must be comma-separated integers, e.g. 1000,10000")
    else:
        sizes = [1_000, 4_000] if args.quick else [1_000, 10_000, 100_000, 1_000_000]

    t0, cpu0 = time.perf_counter(), _cpu_s()

    skipped = {"skipped": "not requested (--sections)"}
    results: dict = {
        "command": "python benchmarks/bench.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
                    "threads": torch.get_num_threads(), "cpus": os.cpu_count()},
        "quick": args.quick,
    }
    q = args.quick
    # section -> the call that runs it (--quick: sizes for about a minute on one core in all)
    runs = {
        "estep": lambda: bench_estep(5_000 if q else 100_000, 100, 200 if q else 1000, seed=args.seed,
                                     repeats=3 if q else 5),
        "solvers": lambda: (bench_solvers(10, 12, 50, paper_max_iter=args.paper_max_iter or 30, seed=args.seed) if q
                            else bench_solvers(70, 100, 100, paper_max_iter=args.paper_max_iter or 800, seed=args.seed)),
        "dense_vs_fft": lambda: bench_dense_vs_fft(*((30, 40, 50) if q else (100, 100, 100)), n_iter=3 if q else 5,
                                                   seed=args.seed),
        # EM iterations per size are capped (quick 2, full 10): the figure is time per iteration
        # x cap, and the cap is printed with each row.
        "scaling": lambda: bench_scaling(sizes, 50 if q else 100, max_iter=2 if q else 10, seed=args.seed),
        "pipeline": lambda: bench_pipeline(q),
        "em": lambda: bench_em(*((16, 16, 50) if q else (32, 32, 100)), seed=args.seed),
        "whiten": lambda: bench_whiten(64 if q else 300),
    }
    results["section_s"] = {}
    for name, call in runs.items():
        if name not in sections:
            results[name] = skipped
            continue
        s0, c0 = time.perf_counter(), _cpu_s()
        results[name] = call()
        results["section_s"][name] = {"wall": time.perf_counter() - s0, "cpu": _cpu_s() - c0}
    results["cpu_s"] = _cpu_s() - cpu0
    results["wall_s"] = time.perf_counter() - t0
    _report(results)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2, default=str)
        print(f"wrote {args.json}")
    return results


if __name__ == "__main__":
    main()
