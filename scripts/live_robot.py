"""The live map of the simulated robot against the batch fit of the same run, per world.

    python scripts/live_robot.py [--worlds paper hall ...] [--loops 100] [--no-align] [--emission E]
                                 [--finish batch|refit] [--out runs/live_robot]

For each world (torchmap/configs/worlds/<name>.toml) this runs, in one process, on the default
config (configs/paper.toml) with that world:

* the live command's robot path (``torchmap.cli.live.replay_loops``: loops as their marks arrive,
  each aligned to the current map, or at its smoothed poses with ``--no-align``, a warm refit after
  every loop; at the end every loop mapped again as the batch command maps them, or one full
  refit with ``--finish refit``), and
* the batch run (``torchmap.pipeline.run.run``: the default forward beam model, three alignment
  rounds over all loops),

and prints per world: the update time per loop (wall and the process's CPU time, median and
90th percentile over the loops after the 10th, or all of them on a shorter run), the end's
time, precision / recall per class on the identifiable cells of the live map at its last loop
(before the end), of the live command's final map (after the end) and of the batch map, the
share of identifiable cells called dynamic, and the share of identifiable cells on which each
live map and the batch map give the same class. A Markdown table at the
end; everything in ``OUT/live_robot.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from torchmap.cli.live import map_scores, replay_loops
from torchmap.config import load_config
from torchmap.model.dynmap import DynamicMap
from torchmap.pipeline.run import run as batch_run
from torchmap.sources.sim import simulate

ROOT = Path(__file__).resolve().parent.parent
WORLDS = ROOT / "torchmap" / "configs" / "worlds"
CLASSES = ("free", "occupied", "low_dynamic", "high_dynamic")


def _pr(block: dict) -> dict:
    return {c: (block["precision"].get(c), block["recall"].get(c)) for c in CLASSES}


def _quantile(xs, q):
    return float(np.quantile(np.asarray(xs, dtype=np.float64), q)) if xs else float("nan")


def run_world(name: str, args) -> dict:
    out = Path(args.out) / name
    sets = [f"sim.world={json.dumps(str(WORLDS / (name + '.toml')))}", f"run.loops={args.loops}", "run.progress=false"]
    cfg_live = load_config(None, [*sets, f"run.out={json.dumps(str(out / 'live'))}"])
    torch.set_num_threads(cfg_live.run.threads or torch.get_num_threads())
    start = time.perf_counter()
    maps = []  # (step, map, evidence) after every loop, and once more after the end

    def keep(step, mapper):
        maps.append((step, mapper.map, mapper.evidence()))

    feed = replay_loops(cfg_live, align=args.align, emission=args.emission, finish=args.finish, on_step=keep,
                        log=lambda line: None)
    live_s = time.perf_counter() - start
    lines = [json.loads(x) for x in (out / "live" / "steps.jsonl").read_text().splitlines()]
    loops = [x for x in lines if "step" in x]
    later = [x for x in loops if x["step"] > 10] or loops
    end_s = [x for x in lines if x.get("final")][0]["end_s"]  # the end of the input
    # what the loops' updates and the end leave: each loop's files (map.npz, the ROS pair, live.png)
    write_s = (live_s - end_s - sum(x["seconds"] for x in loops)) / max(len(loops), 1)

    cfg_batch = load_config(None, [*sets, f"run.out={json.dumps(str(out / 'batch'))}"])
    start = time.perf_counter()
    report = batch_run(cfg_batch)
    batch_s = time.perf_counter() - start

    batch_map = DynamicMap.load(out / "batch" / "map.npz")
    _, sim_run = simulate(cfg_live)  # the same seed: the run the live map was fed
    result = {
        "world": name, "loops": len(loops), "align": bool(args.align), "emission": feed.emission,
        "finish": args.finish,
        "update_wall_s": {"median": statistics.median(x["seconds"] for x in later), "p90": _quantile([x["seconds"] for x in later], 0.9)},
        "update_cpu_s": {"median": statistics.median(x["cpu_s"] for x in later), "p90": _quantile([x["cpu_s"] for x in later], 0.9)},
        "live_total_s": live_s, "end_s": end_s, "write_per_loop_s": write_s, "batch_total_s": batch_s,
        "batch": {"pr": _pr(report["identifiable"]), "dynamic_share": report["identifiable"]["dynamic_share"],
                  "accuracy": report["identifiable"]["accuracy"]},
    }
    # the live map at its last loop, and after the end; class agreement with the batch map on the
    # cells identifiable from that map's evidence and observed by both
    for kind, (_, live_map, evidence) in (("last_loop", maps[-2]), ("final", maps[-1])):
        scores, ident = map_scores(live_map, evidence, sim_run.truth, cfg_live)
        both = ident & live_map.observed & batch_map.observed
        block = scores["identifiable"]
        result[kind] = {"pr": _pr(block), "dynamic_share": block["dynamic_share"], "accuracy": block["accuracy"],
                        "agreement_identifiable": float((live_map.classify() == batch_map.classify())[both]
                                                        .to(torch.float64).mean()),
                        "agreement_cells": int(both.sum())}
    print(json.dumps(result), flush=True)
    return result


def _cell(pr) -> str:
    p, r = pr
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    return f"{f(p)} / {f(r)}"


def markdown(results: list[dict]) -> str:
    head = ("| world | map | free | occupied | low dyn. | high dyn. | called dyn. | time | agree |\n"
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = []
    for r in results:
        for kind, label in (("last_loop", "live, last loop"), ("final", f"live, after the end ({r['finish']})"),
                            ("batch", "batch")):
            m = r[kind]
            t = {"last_loop": f"{r['update_wall_s']['median']:.2f} s / loop ({r['update_cpu_s']['median']:.2f} s CPU)"
                              f" + {r['write_per_loop_s']:.2f} s files",
                 "final": f"end {r['end_s']:.0f} s", "batch": f"{r['batch_total_s']:.0f} s"}[kind]
            agree = f"{100 * m['agreement_identifiable']:.1f} %" if kind != "batch" else ""
            rows.append(f"| {r['world']} | {label} | " + " | ".join(_cell(m["pr"][c]) for c in CLASSES)
                        + f" | {100 * m['dynamic_share']:.1f} % | {t} | {agree} |")
    return head + "\n" + "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", nargs="+", default=["paper"], help="world names in torchmap/configs/worlds")
    ap.add_argument("--loops", type=int, default=100)
    ap.add_argument("--no-align", dest="align", action="store_false",
                    help="keep each live loop at its smoothed poses (the live command's --no-align)")
    ap.add_argument("--emission", choices=("learned", "paper", "forward"), default=None,
                    help="the live map's emission (the live command's --emission; default learned)")
    ap.add_argument("--finish", choices=("batch", "refit"), default="batch",
                    help="the end of the live input (the live command's --finish; default batch)")
    ap.add_argument("--out", default="runs/live_robot")
    args = ap.parse_args(argv)
    missing = [w for w in args.worlds if not (WORLDS / f"{w}.toml").is_file()]
    if missing:
        ap.error(f"no world file for {missing} in {WORLDS}")
    results = [run_world(w, args) for w in args.worlds]
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "live_robot.json").write_text(json.dumps(results, indent=1))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
