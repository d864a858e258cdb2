"""Map the static recorded scene with the shipped ROS bag config and say how static the map is.

Runs ``python -m torchmap.fit --config configs/rosbag.toml --set input.path=BAG --set
input.window="auto"`` on the bag of ``scripts/static_room_bag.py`` (written first when it is
missing), then prints, from the run's map.npz and report.json:

* the share of observed cells called free / occupied / low dynamic / high dynamic / unknown
  (nothing moves, so every dynamic call is wrong);
* the share of wall cells called occupied, for three sets of wall cells: from the evidence
  alone, the cells hit and never passed through (raw counts over all steps) and the cells that
  read occupied in every step that saw them (the step's log-odds > 0); and the observed cells
  of the truth mask (cells a wall or box segment passes through, torchmap.sim.lidar.truth_mask);
* the held-out AUC / log-loss / Brier of every model of the report (the GRF-HMM against the
  static grid, which a static scene favours);
* the steps "auto" chose and the lidar input lines of report.md.

Usage::

    python scripts/static_room_eval.py [--bag runs/static_room/static_room.bag] [--out runs/static_room/fit]
        [--set section.key=value ...] [--no-fit]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

from static_room_bag import main as write_bag, truth_path  # noqa: E402

from torchmap.model.dynmap import CLASS_NAMES, OCCUPIED  # noqa: E402
from torchmap.model.grid import Grid  # noqa: E402
from torchmap.sim.lidar import truth_mask  # noqa: E402


def shares(labels: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Share of the cells in ``mask`` per class of ``labels`` (CLASS_NAMES order)."""
    n = int(mask.sum())
    return {name: (float((labels[mask] == k).sum()) / n if n else float("nan")) for k, name in enumerate(CLASS_NAMES)}


def evaluate(out: Path, truth_file: Path) -> dict:
    """The numbers this script prints, from a finished run in ``out``."""
    with np.load(out / "map.npz", allow_pickle=False) as z:
        labels, observed = z["labels"], z["observed"]
        hits, passes = z["hit_counts"], z["pass_counts"]
        counts_free, counts_occ = z["counts_free"], z["counts_occ"]
        grid = Grid.from_dict(json.loads(str(z["grid"])))
    with np.load(truth_file, allow_pickle=False) as t:
        segments = t["segments"]
    truth = truth_mask(segments, grid)
    report = json.loads((out / "report.json").read_text())
    walls_data = (hits > 0) & (passes == 0)
    walls_steps = (counts_occ > 0) & (counts_free == 0)
    walls_truth = truth & observed
    return {
        "observed": int(observed.sum()),
        "observed_shares": shares(labels, observed),
        "walls_data": int(walls_data.sum()), "walls_data_shares": shares(labels, walls_data),
        "walls_steps": int(walls_steps.sum()), "walls_steps_shares": shares(labels, walls_steps),
        "walls_truth": int(walls_truth.sum()), "truth_cells": int(truth.sum()),
        "walls_truth_shares": shares(labels, walls_truth),
        "occupied_walls_truth": float((labels[walls_truth] == OCCUPIED).mean()) if walls_truth.any() else float("nan"),
        "heldout": report.get("heldout"), "lidar_input": report.get("lidar_input"),
        "iterations": report.get("iterations"), "fit_seconds": report.get("timings", {}).get("fit"),
    }


def print_results(r: dict) -> None:
    li = r["lidar_input"] or {}
    for note in li.get("notes", []):
        print(note)
    pct = lambda d: ", ".join(f"{k} {100 * v:.1f} %" for k, v in d.items())  # noqa: E731
    sh = r["observed_shares"]
    print(f"observed cells: {r['observed']}: {pct(sh)}")
    print(f"observed cells called low or high dynamic: {100 * (sh['low dynamic'] + sh['high dynamic']):.1f} % "
          f"(low {100 * sh['low dynamic']:.1f} %, high {100 * sh['high dynamic']:.1f} %)")
    for key, what in (("walls_data", "hit and never passed"), ("walls_steps", "read occupied in every step that saw them")):
        n, sh_w = r[key], r[key + "_shares"]
        occ = f"{100 * sh_w['occupied']:.1f} % ({pct(sh_w)})" if n else "- (none)"
        print(f"wall cells {what}: {n}, called occupied {occ}")
    print(f"wall cells of the truth mask, observed: {r['walls_truth']} of {r['truth_cells']}, called occupied "
          f"{100 * r['occupied_walls_truth']:.1f} % ({pct(r['walls_truth_shares'])})")
    if r["heldout"]:
        print("held-out (model: AUC / log-loss / Brier / n):")
        for name, h in r["heldout"].items():
            print(f"  {name}: {h['auc']:.4f} / {h['logloss']:.4f} / {h['brier']:.4f} / {h['n']}")
    it = r["iterations"] or {}
    print(f"fit: {it.get('total')} iterations, converged {it.get('converged')}, T = {it.get('T')}, "
          f"{r['fit_seconds']:.1f} s")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bag", type=Path, default=Path("runs/static_room/static_room.bag"))
    ap.add_argument("--out", type=Path, default=Path("runs/static_room/fit"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more overrides for the fit")
    ap.add_argument("--no-fit", action="store_true", help="evaluate the run already in --out")
    args = ap.parse_args(argv)
    if not args.bag.exists():
        write_bag(["--out", str(args.bag)])
    if not args.no_fit:
        cmd = [sys.executable, "-m", "torchmap.fit", "--config", str(ROOT / "configs" / "rosbag.toml"),
               "--set", f"input.path={json.dumps(str(args.bag.resolve()))}", "--set", 'input.window="auto"',
               "--out", str(args.out)]
        for item in args.set:
            cmd += ["--set", item]
        print("$ " + " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
    r = evaluate(args.out, truth_path(args.bag))
    print_results(r)
    return r


if __name__ == "__main__":
    main()
