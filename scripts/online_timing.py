"""Time the online mapper against a batch fit of the same evidence, in one process.

    python scripts/online_timing.py [--grids OUT/checkpoint/grids.npz] [--refit-iter 10] [--steps 100]

Evidence: the per-loop grids a default run keeps in ``OUT/checkpoint/grids.npz`` (log_odds, hits,
passes, (T, H, W)), or, without ``--grids``, a synthetic world of the paper's size (70 x 90 cells,
100 steps, random two-state chains with known a11 / a22 and Bernoulli hit / pass counts).
Components: the default config's prior and solver (``pipeline.components.fit_components``) with
the "learned" emission (the default run's "forward" emission is not a fit_map emission).

It prints, all measured here in this process (so the ratios hold on a loaded machine):
the batch ``fit_map`` time; the filter alone per step (``refit_every=None``, parameters fixed at
the batch fit); the filter plus a warm refit of ``refit_iter`` iterations after every step; and
each as a ratio to the batch fit. JSON on the last line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from torchmap.config import load_config
from torchmap.inference.fit import fit_map
from torchmap.inference.online import OnlineMapper
from torchmap.model.evidence import Evidence
from torchmap.model.grid import Grid
from torchmap.pipeline.components import fit_components


def synthetic(T: int = 100, H: int = 70, W: int = 90, seed: int = 0) -> Evidence:
    """Random chains (a11, a22 in (0.6, 0.999)) observed by a third of the cells per step, with hit / pass counts."""
    g = torch.Generator().manual_seed(seed)
    a11 = 0.6 + 0.399 * torch.rand(H, W, generator=g, dtype=torch.float64)
    a22 = 0.6 + 0.399 * torch.rand(H, W, generator=g, dtype=torch.float64)
    occ = torch.rand(H, W, generator=g, dtype=torch.float64) < (1 - a22) / (2 - a11 - a22)
    hits, passes = [], []
    for _ in range(T):
        stay = torch.where(occ, a11, a22)
        occ = torch.where(torch.rand(H, W, generator=g, dtype=torch.float64) < stay, occ, ~occ)
        n = torch.randint(0, 5, (H, W), generator=g).to(torch.float64) * (torch.rand(H, W, generator=g) < 0.33)
        h = torch.distributions.Binomial(n, torch.where(occ, 0.8, 0.05)).sample()
        hits.append(h)
        passes.append(n - h)
    hits, passes = torch.stack(hits), torch.stack(passes)
    return Evidence(Grid((0.0, 0.0), 1.0, (H, W)), 2.0 * hits - 0.5 * passes, hits, passes, meta={"source": "synthetic"})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", help="a run's checkpoint/grids.npz (default: synthetic evidence of the paper's size)")
    ap.add_argument("--refit-iter", type=int, default=10)
    ap.add_argument("--steps", type=int, default=100, help="steps fed (the first N of the evidence)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(None, [])
    if args.grids:
        z = np.load(args.grids)
        L = torch.from_numpy(np.array(z["log_odds"]))
        saved_map = Path(args.grids).resolve().parents[1] / "map.npz"  # OUT/map.npz holds the run's grid
        if saved_map.exists():
            with np.load(saved_map) as m:
                grid = Grid.from_dict(json.loads(str(m["grid"])))
        else:
            grid = Grid((0.0, 0.0), cfg.grid.resolution, tuple(L.shape[1:]))
        ev = Evidence(grid, L, torch.from_numpy(np.array(z["hits"])), torch.from_numpy(np.array(z["passes"])))
    else:
        ev = synthetic()
    ev = ev.steps(slice(0, args.steps))
    emission, prior, solver = fit_components(cfg, emission="learned")

    t0 = time.perf_counter()
    batch = fit_map(ev, ev.grid, emission=emission, prior=prior, solver=solver)
    t_batch = time.perf_counter() - t0

    filt = OnlineMapper(ev.grid, emission=emission, prior=prior, solver=solver, refit_every=None, warm_start=batch)
    t0 = time.perf_counter()
    for t in range(ev.T):
        filt.predict_next()
        filt.update(ev.steps(slice(t, t + 1)))
    t_filter = (time.perf_counter() - t0) / ev.T

    online = OnlineMapper(ev.grid, emission=emission, prior=prior, solver=solver, refit_every=1,
                          refit_iter=args.refit_iter)
    per_step = []
    for t in range(ev.T):
        t0 = time.perf_counter()
        online.predict_next()
        online.update(ev.steps(slice(t, t + 1)))
        per_step.append(time.perf_counter() - t0)
    last10 = per_step[-10:]
    fit_timings = online.map.meta["timings"]  # the last refit's fit_map: setup (prior, emission), solve, assemble
    t0 = time.perf_counter()
    online._refilter()  # what the last refit spent filtering the stored steps again
    t_refilter = time.perf_counter() - t0
    obs = batch.observed
    agree = float((online.map.classify()[obs] == batch.classify()[obs]).double().mean())
    out = {
        "evidence": "grids.npz" if args.grids else "synthetic", "shape": list(ev.grid.shape), "T": ev.T,
        "n_observed": int(obs.sum()), "prior": batch.meta["prior"], "solver": batch.meta["solver"],
        "batch_iterations": batch.meta["iterations"], "refit_iter": args.refit_iter,
        "batch_fit_s": t_batch, "filter_per_step_s": t_filter, "filter_ratio_to_batch": t_filter / t_batch,
        "online_mean_per_step_s": sum(per_step) / len(per_step), "online_last10_mean_s": sum(last10) / len(last10),
        "online_max_step_s": max(per_step),
        "online_mean_ratio_to_batch": sum(per_step) / len(per_step) / t_batch,
        "online_last10_ratio_to_batch": sum(last10) / len(last10) / t_batch,
        "last_refit_setup_s": fit_timings["setup_s"], "last_refit_solve_s": fit_timings["solve_s"],
        "last_refit_assemble_s": fit_timings["assemble_s"], "last_refit_iterations": online.map.meta["iterations"],
        "refilter_s": t_refilter,
        "class_agreement_online_vs_batch_observed": agree, "threads": args.threads,
    }
    for k, v in out.items():
        print(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
