"""``python -m torchmap.export``: a finished run's map as ROS ``map_server`` files.

The command line of :mod:`torchmap.pipeline.export` (the encodings, the files and map_server's
loading rules are described there): reads ``RUN_DIR/map.npz`` and the run's unit and Table 2
thresholds from its report.json, writes ``PREFIX.pgm`` + ``PREFIX.yaml`` and one pair per extra
layer. A bad argument, an unreadable map or a folder that cannot be written is one line on
stderr and exit status 2; a failed write removes what it created.

Example::

    python -m torchmap.export runs/paper --ros runs/paper/ros/map --layers duration,class
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import zipfile
from pathlib import Path

from torchmap.model.dynmap import ClassThresholds, DynamicMap
from torchmap.pipeline.export import MODES, UNIT_TO_METRES, export_ros, run_unit

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchmap.export",
        description=(
            "Export a finished run's map (RUN_DIR/map.npz) as ROS map_server files: PREFIX.pgm (binary P5, "
            "top row = largest y) and PREFIX.yaml (image, resolution [m/cell], origin [x, y, yaw] of the "
            "lower-left cell corner [m, m, rad], negate 0, thresholds, mode). The image is the stationary "
            "occupancy G1 = (1 - a22) / (2 - a11 - a22) (eq 6)."
        ),
        epilog=(
            "Encodings (negate 0, map_server reads occ = (255 - pixel) / 255): trinary: 0 occupied "
            "(G1 > occupied_thresh), 254 free (G1 < free_thresh), 205 unknown; scale: round(255 (1 - G1)), "
            "unknown 205 (read as nearly free: a PGM has no alpha channel); raw: round(100 G1), unknown 255 "
            "(int8 -1). Layers, each a PREFIX_<layer>.pgm/.yaml pair in raw mode: duration: "
            "round(254 log10(E(d)) / log10(DURATION_MAX)) clipped to 0..254, 255 unknown; class: Table 2 "
            "codes 0 free, 1 occupied, 2 low dynamic, 3 high dynamic, 4 unknown, 255 not written."
        ),
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory written by python -m torchmap.fit (holds map.npz)")
    p.add_argument("--ros", metavar="PREFIX", required=True,
                   help="output path without extension: writes PREFIX.pgm and PREFIX.yaml (and PREFIX_<layer>.*)")
    p.add_argument("--mode", choices=MODES, default="trinary",
                   help="occupancy encoding and the YAML's mode (default: trinary)")
    p.add_argument("--occupied-thresh", type=float, default=0.65, metavar="P",
                   help="occupancy probability above which a cell is occupied (default: 0.65)")
    p.add_argument("--free-thresh", type=float, default=0.196, metavar="P",
                   help="occupancy probability below which a cell is free (default: 0.196)")
    p.add_argument("--layers", default="", metavar="LIST",
                   help="comma-separated extra layers among: duration (expected duration, eq 4), class (Table 2)")
    p.add_argument("--duration-max", type=float, default=1000.0, metavar="LOOPS",
                   help="expected duration [loops] of the duration layer's brightest pixel 254 (default: 1000)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--unknown-unobserved", dest="predicted_unobserved", action="store_false",
                       help="write never-observed cells as unknown (the default)")
    group.add_argument("--predicted-unobserved", dest="predicted_unobserved", action="store_true",
                       help="write the GP prediction (eqs 66-72) at never-observed cells instead of unknown")
    p.set_defaults(predicted_unobserved=False)
    p.add_argument("--unit", choices=sorted(UNIT_TO_METRES), default=None,
                   help="grid unit, if the run's report.json does not state it (config input.unit)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m torchmap.export``; returns the exit status (2 on a bad argument)."""
    args = _parser().parse_args(argv)
    run_dir = Path(args.run_dir)
    map_path = run_dir / "map.npz"
    if not map_path.is_file():
        print(f"torchmap.export: {map_path} does not exist", file=sys.stderr)
        return 2
    prefix = Path(args.ros)
    for q in prefix.parents:  # the nearest existing folder on the prefix's path must be a folder
        if q.exists():
            if not q.is_dir():
                print(f"torchmap.export: --ros {args.ros!r}: {str(q)!r} is a file, not a directory", file=sys.stderr)
                return 2
            break
    try:
        dynmap = DynamicMap.load(map_path)
        unit = args.unit or run_unit(run_dir, dynmap)
    except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as err:
        print(f"torchmap.export: {str(map_path)!r} is not a readable torchmap map ({err})", file=sys.stderr)
        return 2
    if unit is None:
        print("torchmap.export: the run states no unit (report.json config.input.unit); pass --unit", file=sys.stderr)
        return 2
    layers = [s.strip() for s in args.layers.split(",") if s.strip()]
    thresholds = None
    report = run_dir / "report.json"
    if report.is_file() and "class" in layers:
        cls_cfg = json.loads(report.read_text()).get("config", {}).get("classify")
        thresholds = ClassThresholds(**cls_cfg) if cls_cfg else None  # the run's own Table 2 thresholds
    # What this export may write, and the topmost folder it would create, so that a failed
    # write removes exactly what it made (earlier files of the same prefix are left alone).
    stems = [prefix, *(prefix.with_name(f"{prefix.name}_{layer}") for layer in layers)]
    targets = [s.with_name(s.name + ext) for s in stems for ext in (".pgm", ".yaml")]
    new_files = [t for t in targets if not os.path.lexists(t)]
    root = None
    for q in prefix.absolute().parents:
        if os.path.lexists(q):
            break
        root = q
    try:
        written = export_ros(dynmap, args.ros, unit=unit, mode=args.mode, occupied_thresh=args.occupied_thresh,
                             free_thresh=args.free_thresh, layers=layers,
                             predicted_unobserved=args.predicted_unobserved, duration_max=args.duration_max,
                             thresholds=thresholds)
    except ValueError as err:
        print(f"torchmap.export: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # e.g. --ros /proc/x/map, a read-only or full disk
        for t in new_files:
            with contextlib.suppress(OSError):
                t.unlink()
        if root is not None:
            shutil.rmtree(root, ignore_errors=True)
        print(f"torchmap.export: --ros {args.ros!r}: cannot write: {err.strerror or err}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
