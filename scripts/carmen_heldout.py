"""Held-out prediction on the shipped CARMEN lidar logs: static grid vs per-cell HMM vs GRF-HMM.

Runs every log end to end (read -> 120 s windows -> per-window log-odds grids -> fit on the
first half of the windows -> forward-filtered one-step predictions of the second half) and
prints the held-out table and the timings. Writes ``heldout_<log>.json`` and
``heldout_<log>.png`` (per-window log-loss) to ``--out``.

Usage::

    python scripts/carmen_heldout.py [--out runs/carmen] [--resolution 0.2] [--window 120] ...

``python -m torchmap.fit --config configs/carmen.toml --set input.path=LOG`` runs the same
evaluation and writes the full map outputs; this script is for comparing variants quickly.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from torchmap.readers.carmen import read_carmen
from torchmap.readers.steps import step_indices
from torchmap.sensing.scan_evidence import build_window_grids, grid_for_scans, lidar_beam_model
from torchmap.evaluation.heldout import MODELS, heldout_evaluation
from torchmap.pipeline.figures import plot_heldout_logloss

sys.path.insert(0, str(Path(__file__).resolve().parent))
from carmen_benchmark import DATA, resolve_logs  # noqa: E402  (the benchmark's log lookup: names, files, folders)

LOGS = ("aces", "fhw")


def run_log(path: Path, args) -> dict:
    t_start = time.perf_counter()
    scans, counts = read_carmen(path)
    t_read = time.perf_counter() - t_start
    model = lidar_beam_model(
        p_occ_hit=args.p_occ_hit,
        p_free_hit=args.p_free_hit,
        p_occ_pass=args.p_occ_pass,
        p_free_pass=args.p_free_pass,
        min_range=args.min_range,
        max_range=args.max_range,
    )
    grid = grid_for_scans(scans, resolution=args.resolution, margin=args.max_range)
    windows, step_info = step_indices(scans, step=args.step, window=args.window, scans_per_step=args.scans_per_step)
    if step_info["message"]:
        print(step_info["message"], flush=True)
    t0 = time.perf_counter()
    L, stats = build_window_grids(scans, windows, grid, model, beam_step=args.beam_step)
    t_grids = time.perf_counter() - t0
    print(f"{path.name}: {scans.n_scans} scans, {len(windows)} windows, grid {grid.shape}, "
          f"grids built in {t_grids:.1f} s; fitting ...", flush=True)
    n_train = max(1, int(len(windows) * args.train_fraction))
    fit_kwargs = {"lengthscale": args.lengthscale, "variance": args.variance, "mean_a11": args.mean_a11,
                  "mean_a22": args.mean_a22, "max_iter": args.max_iter or None, "tol": args.tol}
    grf_options = {"mstep_max_iter": args.mstep_max_iter} if args.grf_solver == "em" else None
    model_kwargs = {"independent": {"max_iter": args.independent_max_iter or None}}
    res = heldout_evaluation(L, grid, n_train=n_train, threshold=args.threshold, eps=args.eps,
                             fit_kwargs=fit_kwargs, grf_options=grf_options, grf_solver=args.grf_solver,
                             model_kwargs=model_kwargs, predictor=args.predictor)
    t_total = time.perf_counter() - t_start
    res.pop("maps")
    res.update(
        log=path.name,
        counts=counts,
        grid=grid.to_dict(),
        scans_per_window=stats["n_scans"],
        timing_seconds={"read": t_read, "grids": t_grids, **{f"fit_{k}": v for k, v in res["fit_seconds"].items()},
                        "total": t_total},
    )
    return res


def main(argv=None) -> int:
    """Run the logs found; returns 1 when a requested log was not found (the found ones still run)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--logs", nargs="*", default=list(LOGS), metavar="LOG",
                   help="log names (looked up in --data), files or folders of logs (default: aces and fhw)")
    p.add_argument("--data", nargs="*", type=Path, default=[DATA], metavar="DIR",
                   help="folders a log name is looked up in as NAME-corrected.log.gz (default: the repository's "
                        "data/carmen/, which holds fhw)")
    p.add_argument("--out", default="runs/carmen_heldout")
    p.add_argument("--window", type=float, default=120.0, help="window length [s]")
    p.add_argument("--step", default="auto", choices=("auto", "time", "scans", "passes"), help="how steps are cut")
    p.add_argument("--scans-per-step", type=int, default=40)
    p.add_argument("--resolution", type=float, default=0.25, help="cell side [m]")
    p.add_argument("--max-range", type=float, default=15.0, help="modelling max range [m]")
    p.add_argument("--min-range", type=float, default=0.05, help="min valid reading [m]")
    p.add_argument("--p-occ-hit", type=float, default=0.7)
    p.add_argument("--p-free-hit", type=float, default=0.3)
    p.add_argument("--p-occ-pass", type=float, default=0.4)
    p.add_argument("--p-free-pass", type=float, default=0.6)
    p.add_argument("--beam-step", type=int, default=1)
    p.add_argument("--train-fraction", type=float, default=0.5)
    p.add_argument("--threshold", type=float, default=2.0, help="|L_t| above which a cell is a confident label")
    p.add_argument("--eps", type=float, default=1e-6)
    p.add_argument("--lengthscale", type=float, default=1.0, help="GRF OU length-scale [m]")
    p.add_argument("--variance", type=float, default=25.0, help="GRF variance [logit^2]")
    p.add_argument("--max-iter", type=int, default=150, help="iteration cap of the GRF fit (0: fit_map's default)")
    p.add_argument("--independent-max-iter", type=int, default=0, help="EM iterations of the per-cell HMM (0: fit_map's default, 200)")
    p.add_argument("--grf-solver", choices=("em", "map"), default="map")
    p.add_argument("--predictor", choices=("hmm", "bma"), default="bma", help="one-step filter or its average with the static grid")
    p.add_argument("--mean-a11", type=float, default=0.5, help="GRF prior mean of a11")
    p.add_argument("--mean-a22", type=float, default=0.5, help="GRF prior mean of a22")
    p.add_argument("--mstep-max-iter", type=int, default=20, help="LBFGS iterations per GRF M-step")
    p.add_argument("--tol", type=float, default=1e-8, help="relative tolerance of the GRF fit (the CLI's fit.map_tol)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's default; 1 is fastest on a loaded machine)")
    args = p.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    torch.set_default_dtype(torch.float64)
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    paths, missing = resolve_logs(args.logs, args.data)
    if missing:
        print(f"carmen_heldout: not found, not run: {', '.join(m.split(':')[0] for m in missing)}", file=sys.stderr,
              flush=True)
    rows = []
    for log in paths:
        res = run_log(Path(log), args)
        stem = Path(log).name.split(".")[0]
        (out / f"heldout_{stem}.json").write_text(json.dumps(res, indent=2))
        fig, ax = plt.subplots(figsize=(6, 3.5))
        plot_heldout_logloss(ax, res["per_window"], title=stem)
        fig.tight_layout()
        fig.savefig(out / f"heldout_{stem}.png", dpi=120)
        plt.close(fig)
        rows.append((stem, res))

    print(f"window {args.window:g} s, resolution {args.resolution:g} m, max range {args.max_range:g} m, "
          f"threshold |L| > {args.threshold:g}, eps {args.eps:g}, GRF lengthscale {args.lengthscale:g} m")
    print(f"{'log':<8} {'model':<12} {'AUC':>7} {'logloss':>9} {'Brier':>8} {'n':>8}")
    for stem, res in rows:
        for m in MODELS:
            h = res["heldout"][m]
            print(f"{stem:<8} {m:<12} {h['auc']:7.4f} {h['logloss']:9.4f} {h['brier']:8.4f} {h['n']:8d}")
    print()
    for stem, res in rows:
        pr, ts = res["protocol"], res["timing_seconds"]
        print(f"{stem}: {pr['n_windows']} windows, fitted on {pr['n_train']}, grid {tuple(res['grid']['shape'])}; "
              f"times [s]: read {ts['read']:.1f}, grids {ts['grids']:.1f}, independent {ts['fit_independent']:.1f}, "
              f"grf {ts['fit_grf']:.1f}, total {ts['total']:.1f}")
    if missing:
        print("carmen_heldout: requested but not found, not run:\n" + "".join(f"  {line}\n" for line in missing)
              + "  (give a folder with --data DIR, or files with --logs)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
