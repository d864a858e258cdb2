"""Tests of torchmap.sensing.step_evidence: a hand-computed scene, the pose mixture against a brute-force
cell-by-cell reference (segment-box intersection, no traversal code), exactness at zero
covariance, and the documented handling of bad input."""

import math

import numpy as np
import pytest
import torch

from torchmap.sensing.beam import BeamModel, ScanLayout
from torchmap.model.grid import Grid
from torchmap.sensing.step_evidence import loop_log_odds, pose_point_set, stack_loops
from torchmap.poses.sigma import MerweSigmaPoints

PASS = math.log(0.008 / 0.992)  # log-odds of a passed cell, paper's values
HIT = math.log(0.998 / 0.002)  # log-odds of the hit cell


# --------------------------------------------------------------------------------------
# Hand-made scene
# --------------------------------------------------------------------------------------
def test_hand_made_scene_equals_hand_computed_log_odds():
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(4, 6))  # rows y in [0,4), cols x in [0,6)
    model = BeamModel(min_range=0.5, max_range=4.0)
    # Beam 0 along the sensor heading, beam 1 at +90 degrees (left).
    layout = ScanLayout(beam_angles=torch.tensor([0.0, math.pi / 2]), mounts=torch.zeros(3))
    poses = torch.tensor([[0.5, 0.5, 0.0], [5.5, 0.5, math.pi], [2.5, 2.5, 0.0]])
    ranges = torch.tensor(
        [
            [3.0, 9.0],  # A: hit at (3.5, 0.5) -> cell (0,3); no return up the column x = 0.5
            [2.0, float("nan")],  # B: facing -x, hit at (3.5, 0.5) -> cell (0,3) again; NaN dropped
            [1.0, 0.2],  # C: hit at (3.5, 2.5) -> cell (2,3); 0.2 < min_range dropped
        ]
    )
    L, stats = loop_log_odds(grid, poses, None, ranges, layout.beam_angles, layout.mounts, model)
    expected = torch.zeros(4, 6)
    expected[0, 0] = 2 * PASS  # passed by A's two beams
    expected[0, 1] = expected[0, 2] = PASS  # A beam 0
    expected[0, 3] = 2 * HIT  # hit by A and by B
    expected[0, 4] = expected[0, 5] = PASS  # B beam 0
    expected[1, 0] = expected[2, 0] = expected[3, 0] = PASS  # A beam 1 (free, leaves the grid at y = 4)
    expected[2, 2] = PASS  # C's start cell
    expected[2, 3] = HIT
    torch.testing.assert_close(L, expected, rtol=1e-13, atol=1e-13)
    assert L.dtype == torch.float64 and L.shape == (4, 6)
    assert (L[expected == 0] == 0).all()  # unobserved: exactly 0
    obs = torch.zeros(4, 6, dtype=torch.int64)
    obs[0, 0] = obs[0, 3] = 2
    obs[expected != 0] = torch.where(obs[expected != 0] == 0, 1, obs[expected != 0])
    torch.testing.assert_close(stats["observations"], obs, rtol=0, atol=0)
    assert {k: stats[k] for k in ("readings", "valid", "hits", "no_return", "nan", "negative", "below_min")} == {
        "readings": 6, "valid": 4, "hits": 3, "no_return": 1, "nan": 1, "negative": 0, "below_min": 1,
    }


def test_ir_pair_with_forward_offset_equals_brute_force():
    # The paper's layout: two IR sensors at +-30 degrees, here 2 cells ahead of the centre.
    # Robot at (3.5, 3.5) facing +x: both sensors sit at (5.5, 3.5).
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(10, 10))
    layout = ScanLayout.ir_pair(angle=math.pi / 6, offset=(2.0, 0.0))
    model = BeamModel(min_range=0.1, max_range=9.0)
    pose = torch.tensor([[3.5, 3.5, 0.0]])
    ranges = torch.tensor([[2.8, 50.0]])
    L, stats = loop_log_odds(grid, pose, None, ranges, layout.beam_angles, layout.mounts, model)
    ref = _brute_force_log_odds(grid, pose[:, None, :], torch.ones(1, 1), ranges, layout.beam_angles,
                                layout.mounts, model)
    torch.testing.assert_close(L, ref, rtol=1e-12, atol=1e-12)
    # Left beam ends at (5.5 + 2.8 cos 30, 3.5 + 1.4) = (7.92, 4.9): cell (4, 7) is the hit.
    assert math.isclose(float(L[4, 7]), HIT, rel_tol=1e-12)
    assert math.isclose(float(L[3, 5]), 2 * PASS, rel_tol=1e-12)  # both beams start in (3, 5)
    assert stats["hits"] == 1 and stats["no_return"] == 1


# --------------------------------------------------------------------------------------
# Pose mixture
# --------------------------------------------------------------------------------------
def _segment_meets_cell(s, e, x0, y0, r):
    """Does the segment s->e pass through the interior of the box [x0, x0+r] x [y0, y0+r]?
    Liang-Barsky clipping; the exact-boundary cases have probability zero in these tests."""
    t0, t1 = 0.0, 1.0
    d = e - s
    for p, q in ((-d[0], s[0] - x0), (d[0], x0 + r - s[0]), (-d[1], s[1] - y0), (d[1], y0 + r - s[1])):
        if p == 0.0:
            if q < 0.0:
                return False
        else:
            t = q / p
            if p < 0.0:
                t0 = max(t0, t)
            else:
                t1 = min(t1, t)
    return t0 < t1 or (t0 == t1 == 0.0)


def _brute_force_log_odds(grid, points, weights, ranges, angles, mounts, model):
    """Cell-by-cell, reading-by-reading, point-by-point reference (plain Python loops).

    Returns L (H, W); the number of readings touching each cell is left in
    ``_brute_force_log_odds.last_obs``."""
    H, W = grid.shape
    r = grid.resolution
    L = np.zeros((H, W))
    obs = np.zeros((H, W), dtype=np.int64)
    P, B = ranges.shape
    for p in range(P):
        for b in range(B):
            z = float(ranges[p, b])
            if not (z >= model.min_range):  # NaN, negative, too short
                continue
            hit = z < model.max_range
            length = z if hit else model.max_range
            rays = []
            for k in range(points.shape[1]):
                w = float(weights[p, k])
                if w == 0.0:
                    continue
                x, y, phi = (float(v) for v in points[p, k])
                mx, my, ma = (float(v) for v in mounts[b])
                sx = x + math.cos(phi) * mx - math.sin(phi) * my
                sy = y + math.sin(phi) * mx + math.cos(phi) * my
                a = phi + ma + float(angles[b])
                s = np.array([sx, sy])
                e = s + length * np.array([math.cos(a), math.sin(a)])
                rays.append((w, s, e))
            for i in range(H):
                for j in range(W):
                    cx, cy = grid.origin[0] + j * r, grid.origin[1] + i * r
                    p_occ = p_free = 0.0
                    touched = False
                    for w, s, e in rays:
                        end_here = (math.floor((e[0] - grid.origin[0]) / r) == j
                                    and math.floor((e[1] - grid.origin[1]) / r) == i)
                        if hit and end_here:
                            p_occ += w * model.p_occ_hit
                            p_free += w * model.p_free_hit
                            touched = True
                        elif end_here or _segment_meets_cell(s, e, cx, cy, r):
                            p_occ += w * model.p_occ_pass
                            p_free += w * model.p_free_pass
                            touched = True
                        else:
                            p_occ += w * 0.5
                            p_free += w * 0.5
                    assert 0.0 <= p_occ <= 1.0 and 0.0 <= p_free <= 1.0
                    L[i, j] += math.log(p_occ) - math.log(p_free)
                    obs[i, j] += touched
    _brute_force_log_odds.last_obs = torch.from_numpy(obs)
    return torch.from_numpy(L)


def _small_case(seed):
    g = torch.Generator().manual_seed(seed)
    grid = Grid(origin=(-0.3, 0.2), resolution=0.5, shape=(9, 11))
    P, B = 4, 3
    mean = torch.stack([
        -0.3 + 5.5 * torch.rand(P, generator=g, dtype=torch.float64),
        0.2 + 4.5 * torch.rand(P, generator=g, dtype=torch.float64),
        math.pi * (2 * torch.rand(P, generator=g, dtype=torch.float64) - 1),
    ], 1)
    A = 0.3 * torch.randn(P, 3, 3, generator=g, dtype=torch.float64)
    cov = A @ A.transpose(1, 2) * torch.tensor([0.2, 0.2, 0.05]).sqrt()[:, None] * torch.tensor(
        [0.2, 0.2, 0.05]).sqrt()[None, :]
    ranges = 0.3 + 3.0 * torch.rand(P, B, generator=g, dtype=torch.float64)
    ranges[0, 0] = 10.0  # a no-return beam
    angles = torch.tensor([-0.7, 0.0, 0.9])
    mounts = torch.tensor([[0.2, 0.1, 0.1], [0.2, 0.0, 0.0], [0.2, -0.1, -0.1]])
    model = BeamModel(min_range=0.25, max_range=2.5)
    return grid, mean, cov, ranges, angles, mounts, model


@pytest.mark.parametrize("seed", [11, 12])
def test_mixture_equals_brute_force_reference(seed):
    grid, mean, cov, ranges, angles, mounts, model = _small_case(seed)
    L, stats = loop_log_odds(grid, mean, cov, ranges, angles, mounts, model, pose_points="merwe1")
    pts, w = pose_point_set(mean, cov, "merwe1")
    ref = _brute_force_log_odds(grid, pts, w, ranges, angles, mounts, model)
    torch.testing.assert_close(L, ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(stats["observations"], _brute_force_log_odds.last_obs, rtol=0, atol=0)
    assert stats["rays"] == 6 * 4 * 3  # centre (weight 0) skipped
    assert 0.0 <= stats["mixed_p_min"] and stats["mixed_p_max"] <= 1.0
    # The mixture is a genuine one: some cells get a probability no single point gives.
    assert not np.isin(np.round(L.numpy(), 9), np.round([0.0, PASS, HIT, 2 * PASS], 9)).all()


def test_sampled_point_set_equals_brute_force_reference():
    grid, mean, cov, ranges, angles, mounts, model = _small_case(13)
    g1 = torch.Generator().manual_seed(7)
    L, stats = loop_log_odds(grid, mean, cov, ranges, angles, mounts, model, pose_points=5, generator=g1)
    pts, w = pose_point_set(mean, cov, 5, generator=torch.Generator().manual_seed(7))
    ref = _brute_force_log_odds(grid, pts, w, ranges, angles, mounts, model)
    torch.testing.assert_close(L, ref, rtol=1e-12, atol=1e-12)
    assert stats["rays"] == 5 * 4 * 3


def test_merwe1_point_set_carries_mean_and_covariance():
    grid, mean, cov, *_ = _small_case(21)
    pts, w = pose_point_set(mean, cov, "merwe1")
    assert pts.shape == (4, 7, 3)
    torch.testing.assert_close(w, torch.tensor([0.0] + [1 / 6] * 6).expand(4, 7), rtol=0, atol=1e-16)
    m = (w[..., None] * pts).sum(1)
    d = pts - mean[:, None, :]
    c = torch.einsum("pk,pki,pkj->pij", w, d, d)
    torch.testing.assert_close(m, mean, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(c, cov, rtol=1e-12, atol=1e-12)
    # Same points as the project's sigma-point object (alpha = 1, beta = 0, kappa = 0).
    torch.testing.assert_close(pts, MerweSigmaPoints(3, 1.0, 0.0, 0.0).points(mean, cov), rtol=0, atol=0)


@pytest.mark.parametrize("pose_points", ["merwe1", 4])
def test_zero_covariance_is_exactly_the_plain_model(pose_points):
    grid, mean, _, ranges, angles, mounts, model = _small_case(31)
    plain, _ = loop_log_odds(grid, mean, None, ranges, angles, mounts, model, pose_points="mean")
    zero, st = loop_log_odds(grid, mean, torch.zeros(4, 3, 3), ranges, angles, mounts, model,
                             pose_points=pose_points, generator=torch.Generator().manual_seed(0))
    assert torch.equal(zero, plain)
    assert st["zero_cov_poses"] == 4 and st["rays"] == 4 * 3
    # Known poses by the brute-force reference too; chunking changes nothing.
    ref = _brute_force_log_odds(grid, mean[:, None, :], torch.ones(4, 1), ranges, angles, mounts, model)
    torch.testing.assert_close(plain, ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(st["observations"], _brute_force_log_odds.last_obs, rtol=0, atol=0)
    chunked, _ = loop_log_odds(grid, mean, None, ranges, angles, mounts, model, max_chunk_entries=10)
    torch.testing.assert_close(chunked, plain, rtol=1e-13, atol=1e-13)


def test_mixed_probabilities_in_unit_interval_and_chunking_invariant():
    # A lidar-like loop with large pose uncertainty.
    g = torch.Generator().manual_seed(41)
    grid = Grid(origin=(0.0, 0.0), resolution=0.1, shape=(60, 80))
    P = 20
    layout = ScanLayout.fan(37, math.pi)
    mean = torch.stack([torch.linspace(1.0, 7.0, P), torch.full((P,), 3.0), torch.linspace(0, 3, P)], 1)
    cov = torch.diag(torch.tensor([0.05, 0.05, 0.02])).expand(P, 3, 3)
    ranges = 0.5 + 6.0 * torch.rand(P, 37, generator=g, dtype=torch.float64)
    model = BeamModel(p_occ_hit=0.9, p_free_hit=0.1, p_occ_pass=0.3, p_free_pass=0.7, min_range=0.1, max_range=5.0)
    L, st = loop_log_odds(grid, mean, cov, ranges, layout.beam_angles, layout.mounts, model)
    assert 0.0 <= st["mixed_p_min"] <= st["mixed_p_max"] <= 1.0
    # Per-reading log-ratio bounds: each observation lies between the pass and hit log-odds.
    obs = st["observations"]
    assert (L >= obs * math.log(0.3 / 0.7) - 1e-9).all() and (L <= obs * math.log(0.9 / 0.1) + 1e-9).all()
    assert (L[obs == 0] == 0).all() and (obs > 0).sum() > 500
    L_small, st_small = loop_log_odds(grid, mean, cov, ranges, layout.beam_angles, layout.mounts, model,
                                      max_chunk_entries=500)
    torch.testing.assert_close(L_small, L, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(st_small["observations"], obs, rtol=0, atol=0)


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------
def test_bad_ranges_are_dropped_and_counted():
    grid, mean, cov, ranges, angles, mounts, model = _small_case(51)
    good, _ = loop_log_odds(grid, mean, cov, ranges, angles, mounts, model)
    bad = ranges.clone()
    bad[1, 0], bad[2, 1], bad[3, 2], bad[0, 1] = float("nan"), -1.0, 0.1, -float("inf")
    keep = torch.ones_like(ranges, dtype=torch.bool)
    keep[1, 0] = keep[2, 1] = keep[3, 2] = keep[0, 1] = False
    L, st = loop_log_odds(grid, mean, cov, bad, angles, mounts, model)
    assert (st["nan"], st["negative"], st["below_min"], st["valid"]) == (1, 2, 1, 12 - 4)
    assert torch.isfinite(L).all()
    # Equal to the reference with those readings left out.
    pts, w = pose_point_set(mean, cov)
    dropped = torch.where(keep, ranges, torch.full_like(ranges, float("nan")))
    ref = _brute_force_log_odds(grid, pts, w, dropped, angles, mounts, model)
    torch.testing.assert_close(L, ref, rtol=1e-12, atol=1e-12)
    assert not torch.equal(L, good)


def test_poses_far_outside_the_grid():
    grid, mean, cov, ranges, angles, mounts, model = _small_case(61)
    far = mean + torch.tensor([1e6, -1e6, 0.0])
    L, st = loop_log_odds(grid, far, cov, ranges, angles, mounts, model)
    assert torch.equal(L, torch.zeros(grid.shape, dtype=torch.float64))
    assert st["entries"] == 0 and st["observations"].sum() == 0 and math.isnan(st["mixed_p_min"])


def test_invalid_arguments_raise_value_error():
    grid, mean, cov, ranges, angles, mounts, model = _small_case(71)
    not_psd = cov.clone()
    not_psd[2] = torch.diag(torch.tensor([1.0, -0.5, 0.1]))
    with pytest.raises(ValueError, match="pose_cov"):
        loop_log_odds(grid, mean, not_psd, ranges, angles, mounts, model)
    asym = cov.clone()
    asym[0, 0, 1] += 0.5
    with pytest.raises(ValueError, match="pose_cov"):
        loop_log_odds(grid, mean, asym, ranges, angles, mounts, model)
    nan_pose = mean.clone()
    nan_pose[1, 2] = float("nan")
    with pytest.raises(ValueError, match="pose_mean"):
        loop_log_odds(grid, nan_pose, cov, ranges, angles, mounts, model)
    with pytest.raises(ValueError, match="ranges"):
        loop_log_odds(grid, mean, cov, ranges[:, :2], angles, mounts, model)
    with pytest.raises(ValueError, match="mounts"):
        loop_log_odds(grid, mean, cov, ranges, angles, mounts[:2], model)
    with pytest.raises(ValueError, match="pose_points"):
        loop_log_odds(grid, mean, cov, ranges, angles, mounts, model, pose_points="merwe")
    with pytest.raises(ValueError, match="pose_points"):
        loop_log_odds(grid, mean, cov, ranges, angles, mounts, model, pose_points=0)
    with pytest.raises(ValueError, match="model"):
        loop_log_odds(grid, mean, cov, ranges, angles, mounts, {"max_range": 3})


def test_stack_loops():
    a, b = torch.zeros(3, 4), torch.ones(3, 4)
    out = stack_loops([a, b, a])
    assert out.shape == (3, 3, 4) and out.dtype == torch.float64
    torch.testing.assert_close(out[1], b.double(), rtol=0, atol=0)
    with pytest.raises(ValueError, match="loops"):
        stack_loops([])
    with pytest.raises(ValueError, match="loop 1"):
        stack_loops([a, torch.zeros(4, 3)])


def test_sampled_points_spread_as_their_covariance():
    """n Gaussian pose samples: their mean and spread about the pose mean are the pose's own,
    entry by entry within 5 Monte Carlo standard errors (a wrong square root of the
    covariance, e.g. ``z @ root`` for ``z @ root^T``, gives diag(eigenvalues) instead)."""
    g = torch.Generator().manual_seed(15)
    P, n = 3, 20000
    mean = torch.tensor([[45.0, 25.0, 0.3], [-3.0, 7.5, -2.0], [0.0, 0.0, 3.1]], dtype=torch.float64)
    # strongly correlated covariances with eigenvalues far from 1 [cm^2, cm^2, rad^2]
    A = torch.randn(P, 3, 3, generator=g, dtype=torch.float64)
    scale = torch.tensor([1.5, 0.8, 0.05], dtype=torch.float64)
    cov = scale[:, None] * (A @ A.transpose(1, 2)) * scale[None, :]
    cov = cov.clone()
    cov[2] = cov[2] * 40.0
    pts, w = pose_point_set(mean, cov, n, generator=torch.Generator().manual_seed(5))
    assert pts.shape == (P, n, 3) and pts.dtype == torch.float64
    torch.testing.assert_close(w, torch.full((P, n), 1.0 / n, dtype=torch.float64), rtol=0, atol=0)
    d = pts - mean[:, None, :]  # (P, n, 3)
    emp_mean = d.mean(dim=1)
    emp_cov = torch.einsum("pki,pkj->pij", d, d) / n  # about the true mean: unbiased for cov
    var = torch.diagonal(cov, dim1=-2, dim2=-1)  # (P, 3)
    se_mean = (var / n).sqrt()
    se_cov = ((var[:, :, None] * var[:, None, :] + cov**2) / n).sqrt()  # sd of one d_i d_j, / sqrt(n)
    assert float((emp_mean.abs() / se_mean).max()) < 5.0
    z = (emp_cov - cov).abs() / se_cov
    assert float(z.max()) < 5.0, float(z.max())
    # the test can see a wrong root: the off-diagonal entries are many standard errors from 0
    off = ~torch.eye(3, dtype=torch.bool).expand(P, 3, 3)
    assert float((cov.abs() / se_cov)[off].max()) > 50.0
    # seeded: the same generator state gives the same points
    again, _ = pose_point_set(mean, cov, n, generator=torch.Generator().manual_seed(5))
    assert torch.equal(again, pts)


def test_merwe1_point_set_carries_a_singular_covariance_exactly():
    """The merwe1 set's weighted mean and covariance equal the input for a rank-1 and a rank-2
    covariance too (the square root falls back from Cholesky to the eigendecomposition)."""
    mean = torch.tensor([[1.0, 2.0, 0.5], [-4.0, 0.25, -1.0]], dtype=torch.float64)
    u = torch.tensor([0.6, -0.3, 0.05], dtype=torch.float64)
    v = torch.tensor([0.1, 0.4, -0.02], dtype=torch.float64)
    cov = torch.stack([torch.outer(u, u), torch.outer(u, u) + 2.0 * torch.outer(v, v)])
    pts, w = pose_point_set(mean, cov, "merwe1")
    m = (w[..., None] * pts).sum(1)
    d = pts - mean[:, None, :]
    c = torch.einsum("pk,pki,pkj->pij", w, d, d)
    torch.testing.assert_close(m, mean, rtol=0, atol=1e-14)
    torch.testing.assert_close(c, cov, rtol=0, atol=1e-14)


# --------------------------------------------------------------------------------------
# loop_evidence: hits and passes per cell, both hit rules, pose mixtures
# --------------------------------------------------------------------------------------
from torchmap.sensing.step_evidence import loop_evidence  # noqa: E402


def _clip(gs, ge, j, i):
    """Parameter interval (t0, t1) of the segment gs->ge (grid units) inside the unit box
    [j, j+1] x [i, i+1] (Liang-Barsky), or None when it meets the box in less than a point
    interval of positive length."""
    t0, t1 = 0.0, 1.0
    d = (ge[0] - gs[0], ge[1] - gs[1])
    for p, q in ((-d[0], gs[0] - j), (d[0], j + 1 - gs[0]), (-d[1], gs[1] - i), (d[1], i + 1 - gs[1])):
        if p == 0.0:
            if q < 0.0:
                return None
        else:
            t = q / p
            if p < 0.0:
                t0 = max(t0, t)
            else:
                t1 = min(t1, t)
    return (t0, t1) if t0 < t1 else None


def _ray_cells(grid, s, e):
    """Every cell, inside the grid or not, that the segment s->e (world) passes through, as
    (entry parameter, i, j) sorted by entry: box-by-box clipping, no traversal code."""
    gs = ((s[0] - grid.origin[0]) / grid.resolution, (s[1] - grid.origin[1]) / grid.resolution)
    ge = ((e[0] - grid.origin[0]) / grid.resolution, (e[1] - grid.origin[1]) / grid.resolution)
    out = []
    for i in range(math.floor(min(gs[1], ge[1])), math.floor(max(gs[1], ge[1])) + 1):
        for j in range(math.floor(min(gs[0], ge[0])), math.floor(max(gs[0], ge[0])) + 1):
            c = _clip(gs, ge, j, i)
            if c is not None:
                out.append((c[0], i, j))
    out.sort()
    return out, (math.floor(ge[1]), math.floor(ge[0]))


def _reference_evidence(grid, points, weights, ranges, angles, mounts, model, hit_rule):
    """Reading-by-reading, point-by-point reference of loop_evidence (plain Python).

    Per ray: the cells it crosses (exact box clipping), the hit cell by the rule ("end": the
    cell of the end point; "entry": the cell whose entry distance is nearest the reading,
    looking 1.5 cells past it, out-of-grid cells included), passed = the cells before the hit
    (all of them for a no-return beam). Returns hits, passes, log_odds (the mixture of the
    module docstring: points that did not observe a cell count 0.5 / 0.5), observations, and
    per reading the in-grid hit weight and passed weight."""
    H, W = grid.shape
    r = grid.resolution
    hits, passes, L = np.zeros((H, W)), np.zeros((H, W)), np.zeros((H, W))
    obs = np.zeros((H, W), dtype=np.int64)
    per_reading = {}
    P, B = ranges.shape
    for p in range(P):
        for b in range(B):
            z = float(ranges[p, b])
            if not (z >= model.min_range):  # NaN, negative, too short
                continue
            hit = z < model.max_range
            length = z if hit else model.max_range
            reach = length + (1.5 * r if (hit and hit_rule == "entry") else 0.0)
            mix = {}  # (i, j) -> [weight, weight * p_occ, weight * p_free]
            h_w = m_w = 0.0
            for k in range(points.shape[1]):
                w = float(weights[p, k])
                if w == 0.0:
                    continue
                x, y, phi = (float(v) for v in points[p, k])
                mx, my, ma = (float(v) for v in mounts[b])
                s = (x + math.cos(phi) * mx - math.sin(phi) * my, y + math.sin(phi) * mx + math.cos(phi) * my)
                a = phi + ma + float(angles[b])
                e = (s[0] + reach * math.cos(a), s[1] + reach * math.sin(a))
                cells, end_cell = _ray_cells(grid, s, e)
                assert (cells[-1][1], cells[-1][2]) == end_cell  # the oracle's own sanity
                if not hit:
                    n_hit = len(cells)  # past the last cell: everything is passed
                elif hit_rule == "end":
                    n_hit = len(cells) - 1
                else:
                    n_hit = min(range(len(cells)), key=lambda n: abs(cells[n][0] * reach - z))
                for n, (_, i, j) in enumerate(cells[: n_hit + 1]):
                    if not (0 <= i < H and 0 <= j < W):
                        continue
                    is_hit = n == n_hit
                    (hits if is_hit else passes)[i, j] += w
                    h_w += w * is_hit
                    m_w += w * (not is_hit)
                    acc = mix.setdefault((i, j), [0.0, 0.0, 0.0])
                    acc[0] += w
                    acc[1] += w * (model.p_occ_hit if is_hit else model.p_occ_pass)
                    acc[2] += w * (model.p_free_hit if is_hit else model.p_free_pass)
            for (i, j), (sw, so, sf) in mix.items():
                rest = 0.5 * max(0.0, 1.0 - sw)
                L[i, j] += math.log(so + rest) - math.log(sf + rest)
                obs[i, j] += 1
            per_reading[(p, b)] = (h_w, m_w)
    t = torch.from_numpy
    return t(hits), t(passes), t(L), t(obs), per_reading


def _evidence_case(seed, P=8):
    """Poses inside a small grid (sensors inside too), readings of every kind."""
    g = torch.Generator().manual_seed(seed)
    grid = Grid(origin=(-0.3, 0.2), resolution=0.5, shape=(9, 11))
    mean = torch.stack([
        0.7 + 3.5 * torch.rand(P, generator=g, dtype=torch.float64),
        1.2 + 2.5 * torch.rand(P, generator=g, dtype=torch.float64),
        math.pi * (2 * torch.rand(P, generator=g, dtype=torch.float64) - 1),
    ], 1)
    A = torch.randn(P, 3, 3, generator=g, dtype=torch.float64) * torch.tensor([0.15, 0.15, 0.06])[:, None]
    cov = A @ A.transpose(1, 2)
    ranges = 0.3 + 2.6 * torch.rand(P, 3, generator=g, dtype=torch.float64)
    ranges[0, 0] = float("inf")  # no return
    ranges[1, 1] = float("nan")
    ranges[2, 2] = 0.1  # below min_range
    angles = torch.tensor([-0.7, 0.0, 0.9])
    mounts = torch.tensor([[0.2, 0.1, 0.1], [0.2, 0.0, 0.0], [0.2, -0.1, -0.1]])
    model = BeamModel(min_range=0.25, max_range=2.5)
    return grid, mean, cov, ranges, angles, mounts, model


@pytest.mark.parametrize("hit_rule", ["end", "entry"])
@pytest.mark.parametrize("seed", [101, 102, 103])
def test_loop_evidence_known_poses_equal_box_clipping_reference(hit_rule, seed):
    grid, mean, _, ranges, angles, mounts, model = _evidence_case(seed)
    ev = loop_evidence(grid, mean, None, ranges, angles, mounts, model, hit_rule=hit_rule)
    hits, passes, L, obs, _ = _reference_evidence(grid, mean[:, None, :], torch.ones(len(mean), 1), ranges, angles,
                                                  mounts, model, hit_rule)
    msg = f"seed {seed}, hit_rule {hit_rule}"
    assert ev.hits.shape == ev.passes.shape == ev.log_odds.shape == grid.shape and ev.hits.dtype == torch.float64
    torch.testing.assert_close(ev.hits, hits, rtol=0, atol=0, msg=msg)  # integer counts: exact
    torch.testing.assert_close(ev.passes, passes, rtol=0, atol=0, msg=msg)
    torch.testing.assert_close(ev.stats["observations"], obs, rtol=0, atol=0, msg=msg)
    # Known poses: the paper's log-odds are n_pass lo_pass + n_hit lo_hit, whatever the rule.
    torch.testing.assert_close(ev.log_odds, passes * model.log_odds_pass + hits * model.log_odds_hit,
                               rtol=1e-12, atol=1e-12, msg=msg)
    torch.testing.assert_close(ev.log_odds, L, rtol=1e-12, atol=1e-12, msg=msg)
    assert ev.stats["hit_rule"] == hit_rule and ev.stats["valid"] == 8 * 3 - 2
    assert float(hits.sum()) >= 15 and float(passes.sum()) > 40, msg  # a real scene
    # Chunking changes nothing.
    small = loop_evidence(grid, mean, None, ranges, angles, mounts, model, hit_rule=hit_rule, max_chunk_entries=7)
    assert torch.equal(small.hits, ev.hits) and torch.equal(small.passes, ev.passes), msg
    # the wrapper returns the same log-odds
    L2, st2 = loop_log_odds(grid, mean, None, ranges, angles, mounts, model, hit_rule=hit_rule)
    assert torch.equal(L2, ev.log_odds) and st2["hit_rule"] == hit_rule


def test_hit_rules_differ_where_they_should():
    """A beam along a row ends 0.2 cells into cell 3: "end" hits cell 3 (holding the end
    point), "entry" hits cell 3 too (its entry is 0.2 cells from the reading, cell 4's is 0.8);
    ending 0.7 cells in, "entry" hits cell 4 (its entry is 0.3 away) and passes cell 3."""
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(1, 8))
    model = BeamModel(min_range=0.1, max_range=7.0)
    pose = torch.tensor([[0.5, 0.5, 0.0], [0.5, 0.5, 0.0]])
    ranges = torch.tensor([[2.7], [3.2]])  # ends at x = 3.2 and 3.7
    for z, hit_end, hit_entry in ((2.7, 3, 3), (3.2, 3, 4)):
        ends = loop_evidence(grid, pose[:1], None, torch.tensor([[z]]), torch.zeros(1), torch.zeros(3), model)
        entry = loop_evidence(grid, pose[:1], None, torch.tensor([[z]]), torch.zeros(1), torch.zeros(3), model,
                              hit_rule="entry")
        assert ends.hits[0].tolist() == [float(j == hit_end) for j in range(8)], z
        assert ends.passes[0].tolist() == [float(j < hit_end) for j in range(8)], z
        assert entry.hits[0].tolist() == [float(j == hit_entry) for j in range(8)], z
        assert entry.passes[0].tolist() == [float(j < hit_entry) for j in range(8)], z
    both = loop_evidence(grid, pose, None, ranges, torch.zeros(1), torch.zeros(3), model, hit_rule="entry")
    assert both.hits[0].tolist() == [0, 0, 0, 1, 1, 0, 0, 0] and both.passes[0].tolist() == [2, 2, 2, 1, 0, 0, 0, 0]


@pytest.mark.parametrize("hit_rule", ["end", "entry"])
@pytest.mark.parametrize("pose_points", ["merwe1", 5, "mean"])
def test_loop_evidence_pose_points_are_weight_sums_of_plain_evidence(hit_rule, pose_points):
    seed = 211
    grid, mean, cov, ranges, angles, mounts, model = _evidence_case(seed, P=5)
    ev = loop_evidence(grid, mean, cov, ranges, angles, mounts, model, pose_points=pose_points, hit_rule=hit_rule,
                       generator=torch.Generator().manual_seed(3))
    pts, w = pose_point_set(mean, cov, pose_points, generator=torch.Generator().manual_seed(3))
    msg = f"seed {seed}, pose_points {pose_points!r}, hit_rule {hit_rule}"
    # (a) weight-sums of plain (known-pose) evidence, computed point by point
    H_ref = torch.zeros(grid.shape)
    M_ref = torch.zeros(grid.shape)
    for p in range(len(mean)):
        for k in range(pts.shape[1]):
            one = loop_evidence(grid, pts[p : p + 1, k], None, ranges[p : p + 1], angles, mounts, model,
                                hit_rule=hit_rule)
            H_ref += w[p, k] * one.hits
            M_ref += w[p, k] * one.passes
    torch.testing.assert_close(ev.hits, H_ref, rtol=1e-13, atol=1e-13, msg=msg)
    torch.testing.assert_close(ev.passes, M_ref, rtol=1e-13, atol=1e-13, msg=msg)
    # (b) the box-clipping reference, mixture log-odds and observation counts included
    hits, passes, L, obs, per_reading = _reference_evidence(grid, pts, w, ranges, angles, mounts, model, hit_rule)
    torch.testing.assert_close(ev.hits, hits, rtol=1e-13, atol=1e-13, msg=msg)
    torch.testing.assert_close(ev.passes, passes, rtol=1e-13, atol=1e-13, msg=msg)
    torch.testing.assert_close(ev.log_odds, L, rtol=1e-12, atol=1e-12, msg=msg)
    torch.testing.assert_close(ev.stats["observations"], obs, rtol=0, atol=0, msg=msg)
    if pose_points != "mean":  # a genuine mixture: fractional counts somewhere
        assert bool(((ev.hits % 1) != 0).any()), msg
    # (c) weight is conserved reading by reading: the hit weight of a reading is the weight
    # of its rays whose hit cell is in the grid (1 here, all hits land inside), its pass
    # weight that of its passed in-grid cells
    n_full = 0
    for (p, b), (h_w, m_w) in per_reading.items():
        only = torch.full_like(ranges, float("nan"))
        only[p, b] = ranges[p, b]
        one = loop_evidence(grid, mean, cov, only, angles, mounts, model, pose_points=pose_points,
                            hit_rule=hit_rule, generator=torch.Generator().manual_seed(3))
        hit_reading = bool(ranges[p, b] < model.max_range)
        assert math.isclose(float(one.hits.sum()), h_w, rel_tol=1e-13, abs_tol=1e-13), (msg, p, b)
        assert math.isclose(float(one.passes.sum()), m_w, rel_tol=1e-13, abs_tol=1e-13), (msg, p, b)
        if hit_reading:
            n_full += math.isclose(h_w, 1.0, rel_tol=1e-13)
        else:
            assert h_w == 0.0, (msg, p, b)
    assert n_full >= 8, f"{msg}: only {n_full} hit readings with all their weight in the grid"


def test_loop_evidence_log_odds_of_the_end_rule_unchanged():
    """The "end" rule's log-odds are the paper's: the old mixture reference of this file
    (_brute_force_log_odds) with pose points, and n_pass lo_pass + n_hit lo_hit with known poses."""
    for seed in (301, 302):
        grid, mean, cov, ranges, angles, mounts, model = _evidence_case(seed, P=5)
        ev = loop_evidence(grid, mean, cov, ranges, angles, mounts, model)
        pts, w = pose_point_set(mean, cov, "merwe1")
        ref = _brute_force_log_odds(grid, pts, w, ranges, angles, mounts, model)
        torch.testing.assert_close(ev.log_odds, ref, rtol=1e-12, atol=1e-12, msg=f"seed {seed}")
        known = loop_evidence(grid, mean, None, ranges, angles, mounts, model)
        n_hit, n_pass = known.hits, known.passes
        torch.testing.assert_close(known.log_odds, n_pass * PASS + n_hit * HIT, rtol=1e-12, atol=1e-12,
                                   msg=f"seed {seed}")
        assert bool((n_hit == n_hit.round()).all() and (n_pass == n_pass.round()).all())


def test_loop_evidence_end_rule_sensor_outside_the_grid_equals_reference():
    seed = 401
    grid, mean, _, ranges, angles, mounts, model = _evidence_case(seed)
    far = mean - torch.tensor([2.0, 0.0, 0.0])  # 4 cells left: several sensors outside the grid
    ev = loop_evidence(grid, far, None, ranges, angles, mounts, model)
    hits, passes, _, _, _ = _reference_evidence(grid, far[:, None, :], torch.ones(len(far), 1), ranges, angles,
                                                mounts, model, "end")
    torch.testing.assert_close(ev.hits, hits, rtol=0, atol=0, msg=f"seed {seed}")
    torch.testing.assert_close(ev.passes, passes, rtol=0, atol=0, msg=f"seed {seed}")


# A sensor more than a cell outside the grid: the traversal clamps its start cell to the border cell just
# outside, and the "entry" rule must take that cell's entry where the beam crosses its outer line
# (beam.traverse_entries), not at distance 0.
def test_loop_evidence_entry_rule_sensor_outside_the_grid():
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(5, 5))
    model = BeamModel(min_range=0.1, max_range=10.0)
    # Sensor at x = -5.5 looking +x. Reading 4.9 ends at x = -0.6: the cells at x in [-1, 0)
    # (entry distance 4.5) and [0, 1) (entry 5.5) are 0.4 and 0.6 from it, so the obstacle is
    # outside the grid and no in-grid cell is observed (cells after the hit are unobserved).
    for x0, z in ((-5.5, 4.9), (-1.5, 0.9)):
        ev = loop_evidence(grid, torch.tensor([[x0, 2.5, 0.0]]), None, torch.tensor([[z]]), torch.zeros(1),
                           torch.zeros(3), model, hit_rule="entry")
        hits, passes, _, _, _ = _reference_evidence(grid, torch.tensor([[[x0, 2.5, 0.0]]]), torch.ones(1, 1),
                                                    torch.tensor([[z]]), torch.zeros(1), torch.zeros(1, 3), model,
                                                    "entry")
        assert float(hits.sum()) == 0.0 and float(passes.sum()) == 0.0  # the oracle's answer
        assert float(ev.hits.sum()) == 0.0, f"sensor x = {x0}, reading {z}: hits at {ev.hits.nonzero().tolist()}"


@pytest.mark.parametrize("hit_rule", ["end", "entry"])
def test_loop_evidence_sensors_far_outside_the_grid_equal_reference(hit_rule):
    """Sensors 1 to 8 cells outside the grid on one or both axes, beams pointing back in
    (the traversal clamps the outside cells; the "entry" rule must still compare the reading
    with the true entry of the cell just outside)."""
    seed = 402
    g = torch.Generator().manual_seed(seed)
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(6, 7))
    P = 40
    side = torch.randint(0, 4, (P,), generator=g)
    out = 1.0 + 7.0 * torch.rand(P, generator=g, dtype=torch.float64)  # cells outside
    along = torch.rand(P, generator=g, dtype=torch.float64)
    x = torch.where(side == 0, -out, torch.where(side == 1, 7.0 + out, 7.0 * along))
    y = torch.where(side == 2, -out, torch.where(side == 3, 6.0 + out, 6.0 * along))
    corner = torch.rand(P, generator=g) < 0.3  # outside on both axes
    y = torch.where(corner & (side < 2), -out * along, y)
    x = torch.where(corner & (side >= 2), 7.0 + out * along, x)
    aim = torch.atan2(3.0 - y, 3.5 - x) + 0.5 * (2 * torch.rand(P, generator=g, dtype=torch.float64) - 1)
    pose = torch.stack([x, y, aim], 1)
    dist = torch.hypot(3.5 - x, 3.0 - y)
    ranges = (dist * (0.2 + 1.2 * torch.rand(P, generator=g, dtype=torch.float64)))[:, None]
    # Half the readings end within 1.2 cells before the ray enters the grid (found with the
    # oracle's own clipping), where the cell just outside competes with the first cell inside.
    u = torch.rand(P, generator=g, dtype=torch.float64)
    for p in range(0, P, 2):
        s = (float(x[p]), float(y[p]))
        far = (s[0] + 30.0 * math.cos(float(aim[p])), s[1] + 30.0 * math.sin(float(aim[p])))
        inside = [c[0] * 30.0 for c in _ray_cells(grid, s, far)[0] if 0 <= c[1] < 6 and 0 <= c[2] < 7]
        if inside:
            ranges[p, 0] = max(0.2, inside[0] - 1.2 * float(u[p]))
    model = BeamModel(min_range=0.1, max_range=14.0)
    ev = loop_evidence(grid, pose, None, ranges, torch.zeros(1), torch.zeros(3), model, hit_rule=hit_rule)
    hits, passes, _, _, _ = _reference_evidence(grid, pose[:, None, :], torch.ones(P, 1), ranges, torch.zeros(1),
                                                torch.zeros(1, 3), model, hit_rule)
    msg = f"seed {seed}, hit_rule {hit_rule}"
    torch.testing.assert_close(ev.hits, hits, rtol=0, atol=0, msg=msg)
    torch.testing.assert_close(ev.passes, passes, rtol=0, atol=0, msg=msg)
    assert float(hits.sum()) >= 8 and float(passes.sum()) > 30, msg
    # ... and reading by reading (a wrong attribution can hide in the sums)
    for p in range(P):
        one = loop_evidence(grid, pose[p : p + 1], None, ranges[p : p + 1], torch.zeros(1), torch.zeros(3), model,
                            hit_rule=hit_rule)
        h1, m1, _, _, _ = _reference_evidence(grid, pose[p : p + 1, None, :], torch.ones(1, 1), ranges[p : p + 1],
                                              torch.zeros(1), torch.zeros(1, 3), model, hit_rule)
        assert torch.equal(one.hits, h1) and torch.equal(one.passes, m1), f"{msg}, reading {p}: pose {pose[p].tolist()}, z {float(ranges[p])}"


@pytest.mark.parametrize("hit_rule", ["entry", "end"])
def test_pass_margin_keeps_the_last_stretch_before_a_reading_from_testifying(hit_rule):
    # one beam along +x from x = 0.5 in a 1 x 12 row of unit cells, reading 6.9: its end x = 7.4
    # lies in cell 7, whose entry (6.5 along the beam) is also the nearest to the reading
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(1, 12))
    model = BeamModel(min_range=0.1, max_range=11.0)
    pose = torch.tensor([[0.5, 0.5, 0.0]])
    z = torch.tensor([[6.9]])
    base = loop_evidence(grid, pose, None, z, torch.tensor([0.0]), torch.zeros(3), model, pose_points="mean",
                         hit_rule=hit_rule)
    margin = loop_evidence(grid, pose, None, z, torch.tensor([0.0]), torch.zeros(3), model, pose_points="mean",
                           hit_rule=hit_rule, pass_margin=1.5)
    # cells 0..6 passed without the margin; with it only those the beam leaves at least 1.5
    # before 6.9: cell k is left at k + 0.5, so cells 0..4
    assert base.passes[0].tolist()[:8] == [1.0] * 7 + [0.0]
    assert margin.passes[0].tolist()[:8] == [1.0] * 5 + [0.0] * 3
    assert torch.equal(margin.hits, base.hits) and float(base.hits[0, 7]) == 1.0
    # a no-return beam (traced to 11.0 from x = 0.5: all 12 cells) is not shortened
    far = loop_evidence(grid, pose, None, torch.tensor([[20.0]]), torch.tensor([0.0]), torch.zeros(3), model,
                        pose_points="mean", hit_rule=hit_rule, pass_margin=1.5)
    assert float(far.passes[0].sum()) == 12.0
