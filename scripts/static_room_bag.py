"""Write a static recorded scene: a ROS 1 bag of a simulated 2-D lidar in a room where nothing moves.

A 12 m x 8 m room with two wall stubs and five boxes (torchmap.sim.lidar.static_room); the
robot drives an ellipse through it for ``--duration`` seconds (a loop a minute); the laser
(240 beams over 240 degrees, range_max 5 m, 2 cm range noise, 2 % no-returns and 2 % invalid
readings on surfaces within range) reports every no-return as its range_max, as many drivers
do. Writes ``BAG`` (/scan, /odom, /tf, /tf_static; ground-truth poses) and ``BAG_truth.npz``
beside it (the wall segments, a wall mask at 0.25 m, the true poses: torchmap.sim.lidar.write_truth).

Usage::

    python scripts/static_room_bag.py [--out runs/static_room/static_room.bag] [--duration 180] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from torchmap.sim.lidar import simulate_lidar, write_ros1_bag, write_truth


def truth_path(bag: Path) -> Path:
    """Where the truth of ``bag`` is written: ``<bag stem>_truth.npz`` beside it."""
    return bag.with_name(bag.stem + "_truth.npz")


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/static_room/static_room.bag"), help="the .bag to write")
    ap.add_argument("--duration", type=float, default=180.0, help="seconds of driving")
    ap.add_argument("--scan-rate", type=float, default=10.0, help="scans per second")
    ap.add_argument("--beams", type=int, default=240, help="beams per scan")
    ap.add_argument("--fov-deg", type=float, default=240.0, help="field of view [deg]")
    ap.add_argument("--range-max", type=float, default=5.0, help="the laser's range_max [m]")
    ap.add_argument("--noise", type=float, default=0.02, help="range noise sd [m]")
    ap.add_argument("--no-return", type=float, default=0.02, help="share of rays on a surface read as no-return")
    ap.add_argument("--dropout", type=float, default=0.02, help="share of rays read as NaN")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.out.suffix != ".bag":
        ap.error("--out must name a .bag file")
    if args.out.exists():
        args.out.unlink()
    run = simulate_lidar(duration=args.duration, scan_rate=args.scan_rate, n_beams=args.beams,
                         fov=math.radians(args.fov_deg), range_max=args.range_max, noise_sd=args.noise,
                         no_return=args.no_return, dropout=args.dropout, seed=args.seed)
    bag = write_ros1_bag(run, args.out)
    truth = write_truth(run, truth_path(bag))
    print(f"{bag}: {run.ranges.shape[0]} scans of {run.ranges.shape[1]} beams over {args.duration:g} s; truth {truth}")
    return bag


if __name__ == "__main__":
    main()
