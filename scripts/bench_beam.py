"""Time the per-loop grid builder on the paper's IR experiment and on lidar-sized scan sets.

Usage: python scripts/bench_beam.py [--repeats 3] [--scans 400]
(on a shared machine set OMP_NUM_THREADS=1: oversubscribed intra-op threads cost 10-50x)

Synthetic inputs of the right sizes (poses along a closed track, random ranges); prints the
best wall time of a few repeats and the peak traced entries. CPU, float64.
"""

from __future__ import annotations

import argparse
import math
import resource
import time

import torch

from torchmap.sensing.beam import BeamModel, ScanLayout, traverse
from torchmap.model.grid import Grid
from torchmap.sensing.step_evidence import loop_log_odds


def _best(fn, repeats):
    best = math.inf
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def paper_loop(repeats: int, pose_points) -> None:
    """~300 poses on an oval track in a 100 x 70 cm area, 1 cm cells, two IR beams at +-30 deg."""
    g = torch.Generator().manual_seed(0)
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(70, 100))  # [cm]
    P = 300
    s = torch.linspace(0, 2 * math.pi, P, dtype=torch.float64)
    mean = torch.stack([50 + 35 * torch.cos(-s), 35 + 22 * torch.sin(-s), -s - math.pi / 2], 1)
    # Pose uncertainty growing to mid-loop, like the smoothed loop of Figure 11.
    sd = 0.2 + 1.5 * torch.sin(s / 2)
    cov = torch.diag_embed(torch.stack([sd**2, sd**2, (0.02 * sd) ** 2], 1))
    ranges = 4.0 + 22.0 * torch.rand(P, 2, generator=g, dtype=torch.float64)  # some beyond 20 cm
    layout = ScanLayout.ir_pair(angle=math.pi / 6)
    model = BeamModel()  # paper values, 4 .. 20 cm
    t, (L, st) = _best(
        lambda: loop_log_odds(grid, mean, cov, ranges, layout.beam_angles, layout.mounts, model,
                              pose_points=pose_points), repeats)
    print(f"paper loop: P={P} poses x 2 beams, pose_points={pose_points!r} ({st['rays']} rays), "
          f"grid {grid.shape} @ 1 cm: {t * 1e3:.1f} ms  (observed cells {int((st['observations'] > 0).sum())}, "
          f"mixed p in [{st['mixed_p_min']:.4f}, {st['mixed_p_max']:.4f}])")


def lidar(repeats: int, n_scans: int, pose_cov: bool) -> None:
    """n_scans x 180 beams, 0.1 m cells on a 100 x 100 m grid, 50 m max range."""
    g = torch.Generator().manual_seed(1)
    grid = Grid(origin=(0.0, 0.0), resolution=0.1, shape=(1000, 1000))  # [m]
    s = torch.linspace(0, 4 * math.pi, n_scans, dtype=torch.float64)
    mean = torch.stack([50 + 30 * torch.cos(s), 50 + 30 * torch.sin(s), s + math.pi / 2], 1)
    # Corridor-like ranges: mostly short returns, 10 % no-return (>= 50 m).
    ranges = 0.5 + 15.0 * torch.rand(n_scans, 180, generator=g, dtype=torch.float64) ** 2
    ranges[torch.rand(n_scans, 180, generator=g) < 0.1] = 50.0
    layout = ScanLayout.fan(180, math.pi, endpoint=False)
    model = BeamModel(p_occ_hit=0.9, p_free_hit=0.1, p_occ_pass=0.3, p_free_pass=0.7, min_range=0.1, max_range=50.0)
    cov = torch.diag(torch.tensor([0.01, 0.01, 1e-4])).expand(n_scans, 3, 3) if pose_cov else None
    points = "merwe1" if pose_cov else "mean"
    t, (L, st) = _best(
        lambda: loop_log_odds(grid, mean, cov, ranges, layout.beam_angles, layout.mounts, model,
                              pose_points=points), repeats)
    print(f"lidar: {n_scans} scans x 180 beams, pose_points={points!r} ({st['rays']} rays, {st['entries']} "
          f"(reading, cell) pairs), grid {grid.shape} @ 0.1 m, 50 m max: {t:.2f} s")


def traverse_only(repeats: int) -> None:
    g = torch.Generator().manual_seed(2)
    grid = Grid(origin=(0.0, 0.0), resolution=0.1, shape=(1000, 1000))
    B = 5000  # one call, no chunking: (B, ~2000) work arrays
    s = 100 * torch.rand(B, 2, generator=g, dtype=torch.float64)
    e = 100 * torch.rand(B, 2, generator=g, dtype=torch.float64)
    t, (cells, counts) = _best(lambda: traverse(grid, s, e), repeats)
    print(f"traverse: {B} random segments across a 1000 x 1000 grid, {int(counts.sum())} cells: {t:.2f} s "
          f"({t / counts.sum().item() * 1e9:.0f} ns per cell)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scans", type=int, default=400)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    paper_loop(args.repeats, "merwe1")
    paper_loop(args.repeats, "mean")
    traverse_only(args.repeats)
    lidar(1, args.scans, pose_cov=False)
    lidar(1, args.scans, pose_cov=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    print(f"peak resident memory of this process: {peak:.0f} MiB")


if __name__ == "__main__":
    main()
