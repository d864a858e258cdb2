"""Ablation of the pieces that find the objects: each piece on and off, on every world.

Runs ``torchmap.pipeline.run.run`` (the default command's pipeline) once per (world, variant) and prints
precision and recall per class on the "identifiable" cells (free / occupied / low / high
dynamic), the share of them called dynamic (on the static world: the false alarm rate), the
identifiable and observed-space accuracy, and the wall time, as a Markdown table (the tables of
docs/results.md are this script's output). A variant is a list of config overrides on top of
the default config; ``--variants`` picks some by name, ``--set`` adds overrides to all.

Usage:
    python scripts/ablation.py                      # every world, every variant
    python scripts/ablation.py --worlds paper --variants default paper_emission
    python scripts/ablation.py --json runs/ablation.json --md runs/ablation.md

Each run writes nothing but its report under --out (default runs/ablation/<world>/<variant>).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from torchmap.config import load_config
from torchmap.pipeline.run import run

WORLDS_DIR = Path(__file__).resolve().parent.parent / "torchmap" / "configs" / "worlds"

#: name -> (description, overrides on top of the default config). The default config is the
#: first row; every other row changes one piece back to what the paper did (or to an
#: alternative docs/design.md describes), or adds one.
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "default": ("the default command", []),
    "paper_emission": ("paper's fixed emission (summed log-odds)", ['emission.model="paper"']),
    "end_rule": ('hit in the end cell (sensor.hit_rule="end")', ['sensor.hit_rule="end"']),
    "no_align": ("no map-based pose alignment (smoother poses)", ["align.range_sd=[]"]),
    "merwe1": ("beam mixture over the pose (pose.pose_points=\"merwe1\")", ['pose.pose_points="merwe1"']),
    "closing_sample": ("closing mark sample counted in both loops", ["sensor.use_closing_sample=true"]),
    "fixed_mark_q": ("the paper's fixed mark noise Q", ['pose.mark_model="fixed"']),
    "paper_all": ("all of the above back to the paper", ['emission.model="paper"', 'sensor.hit_rule="end"',
                                                         "align.range_sd=[]", 'pose.pose_points="merwe1"',
                                                         "sensor.use_closing_sample=true", 'pose.mark_model="fixed"']),
    "oracle_poses": ("diagnostic: the simulator's true poses, no alignment", ["pose.oracle_poses=true"]),
    "forward": ("forward beam model (emission.model=\"forward\")", ['emission.model="forward"']),
    "counts": ("per-cell hit / pass counts (emission.model=\"learned\")", ['emission.model="learned"']),
    "margin": ("counts with DUFOMap's margin rule: no pass within 1 cm before a reading", [
        'emission.model="learned"', "sensor.pass_margin=1.0"]),
    "no_prior": ("no GRF prior: per-cell Baum-Welch (fit.solver=\"independent\")", ['fit.solver="independent"']),
    "short_prior": ("a GRF of length-scale 1 cell instead of 3 (prior.lengthscale=1)", ["prior.lengthscale=1.0"]),
    "table2": ("Table 2 on the point estimates (classify.rule=\"table2\")", ['classify.rule="table2"']),
    "no_gauge": ("alignment without the mean-correction gauge (align.gauge=\"none\")", ['align.gauge="none"']),
    "forward_oracle": ("forward model with the simulator's true poses", ['emission.model="forward"',
                                                                          "pose.oracle_poses=true"]),
}

CLASSES = ("free", "occupied", "low_dynamic", "high_dynamic")


def run_one(world: Path, overrides: list[str], out: Path, loops: int | None) -> dict:
    sets = [f"sim.world={json.dumps(str(world))}", f"run.out={json.dumps(str(out))}", "run.figures=false",
            "run.progress=false", "run.threads=1"] + overrides
    if loops is not None:
        sets.append(f"run.loops={loops}")
    cfg = load_config(None, sets)
    t0 = time.perf_counter()
    report = run(cfg)
    wall = time.perf_counter() - t0
    ident, obs = report.get("identifiable", {}), report["observed"]
    row = {"recall": {c: ident.get("recall", {}).get(c) for c in CLASSES},
           "precision": {c: ident.get("precision", {}).get(c) for c in CLASSES},
           "f1": {c: ident.get("f1", {}).get(c) for c in CLASSES},
           "identifiable_accuracy": ident.get("accuracy"), "observed_accuracy": obs["accuracy"],
           "dynamic_share": ident.get("dynamic_share"), "true_dynamic_share": ident.get("true_dynamic_share"),
           "wall_s": wall}
    unmixed = report.get("identifiable_unmixed") or {}
    row["unmixed"] = {"precision": unmixed.get("precision"), "recall": unmixed.get("recall")}
    emission = report.get("extra", {}).get("emission") or {}
    if "q_occ" in emission:
        row["q_occ"], row["q_free"] = emission["q_occ"], emission["q_free"]
    return row


def _fmt(v) -> str:
    return "n/a" if v is None or v != v else f"{v:.3f}"


def markdown(results: dict) -> str:
    """One row per (world, variant): precision / recall per class on identifiable cells, the share
    called dynamic, identifiable and observed accuracy, wall time."""
    head = " | ".join(f"{c} P / R" for c in ("free", "occ.", "low dyn.", "high dyn."))
    lines = [f"| world | variant | {head} | called dyn. | ident. acc. | observed acc. | wall [s] |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for world, rows in results.items():
        for name, r in rows.items():
            rec, prec = r["recall"], r.get("precision", {})
            cells = " | ".join(f"{_fmt(prec.get(c))} / {_fmt(rec[c])}" for c in CLASSES)
            lines.append(f"| {world} | {name} | {cells} | {_fmt(r.get('dynamic_share'))} | "
                         f"{_fmt(r['identifiable_accuracy'])} | {_fmt(r['observed_accuracy'])} | {r['wall_s']:.0f} |")
    lines += ["", "The same on the identifiable cells that no object face crosses ('identifiable_unmixed'):", "",
              f"| world | variant | {head} |", "| --- | --- | --- | --- | --- | --- |"]
    for world, rows in results.items():
        for name, r in rows.items():
            u = r.get("unmixed") or {}
            prec, rec = u.get("precision") or {}, u.get("recall") or {}
            lines.append(f"| {world} | {name} | " + " | ".join(f"{_fmt(prec.get(c))} / {_fmt(rec.get(c))}" for c in CLASSES) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worlds", nargs="*", default=None, help="world names in torchmap/configs/worlds (default: all)")
    p.add_argument("--variants", nargs="*", default=None, help=f"variant names (default: all of {list(VARIANTS)})")
    p.add_argument("--set", dest="extra", action="append", default=[], help="override for every run (repeatable)")
    p.add_argument("--loops", type=int, default=None, help="run.loops for every run (default: the config's 100)")
    p.add_argument("--out", default="runs/ablation", help="output root")
    p.add_argument("--json", default=None, help="write the results as JSON")
    p.add_argument("--md", default=None, help="write the Markdown table")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    worlds = sorted(WORLDS_DIR.glob("*.toml")) if not args.worlds else [WORLDS_DIR / f"{w}.toml" for w in args.worlds]
    names = list(VARIANTS) if args.variants is None else args.variants
    for n in names:
        if n not in VARIANTS:
            p.error(f"unknown variant {n!r}; known: {list(VARIANTS)}")
    for w in worlds:
        if not w.is_file():
            p.error(f"no world file {w}")
    results: dict = {}
    for w in worlds:
        results[w.stem] = {}
        for n in names:
            row = run_one(w, VARIANTS[n][1] + args.extra, Path(args.out) / w.stem / n, args.loops)
            results[w.stem][n] = row
            rec, prec = row["recall"], row["precision"]
            print(f"{w.stem:>12s} {n:>16s}: " + " ".join(f"{c[:4]} {_fmt(prec[c])}/{_fmt(rec[c])}" for c in CLASSES)
                  + f" dyn {_fmt(row['dynamic_share'])} ident {_fmt(row['identifiable_accuracy'])}"
                  f" obs {_fmt(row['observed_accuracy'])} ({row['wall_s']:.0f} s)", flush=True)
    table = markdown(results)
    print(table)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(table)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"variants": {n: VARIANTS[n] for n in names}, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
