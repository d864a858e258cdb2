"""Tests of torchmap.sensing.beam: traversal against dense sampling and an exact rational reference,
the inverse sensor model's range rules, and the scan geometry against hand-computed poses."""

import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from torchmap.sensing.beam import BeamModel, ScanLayout, beam_segments, sensor_poses, traverse
from torchmap.model.grid import Grid


# --------------------------------------------------------------------------------------
# Oracles
# --------------------------------------------------------------------------------------
def _dense_cells(grid, s, e, spacing):
    """Consecutive-unique (i, j) cells of points sampled every <= spacing along s->e, in- and
    out-of-grid alike (numpy, float64)."""
    length = float(np.hypot(*(e - s)))
    n = max(1, math.ceil(length / spacing))
    t = np.arange(n + 1) / n
    p = s[None, :] + t[:, None] * (e - s)[None, :]
    j = np.floor((p[:, 0] - grid.origin[0]) / grid.resolution).astype(np.int64)
    i = np.floor((p[:, 1] - grid.origin[1]) / grid.resolution).astype(np.int64)
    ij = np.stack([i, j], 1)
    change = np.ones(len(ij), bool)
    change[1:] = (ij[1:] != ij[:-1]).any(1)
    return [tuple(c) for c in ij[change]]


def _inside(grid, c):
    return 0 <= c[0] < grid.H and 0 <= c[1] < grid.W


def _matches_dense(grid, ours, dense):
    """Does our in-grid cell list equal the dense-sampled one, up to near-corner passes?

    Where the samples jump diagonally (the segment passed within one sample spacing of a
    cell corner) both edge neighbours are legitimate, so ours must hold exactly one of them
    there, or none if the one it chose lies outside the grid. Elsewhere: same cells, same order.
    """
    k = 0  # position in ours
    n_diag = 0
    W = grid.W
    flat = lambda c: c[0] * W + c[1]  # noqa: E731
    for a_idx, a in enumerate(dense):
        if _inside(grid, a):
            if k >= len(ours) or ours[k] != flat(a):
                return False, n_diag
            k += 1
        if a_idx + 1 < len(dense):
            b = dense[a_idx + 1]
            di, dj = b[0] - a[0], b[1] - a[1]
            assert abs(di) <= 1 and abs(dj) <= 1, "sampling too coarse"
            if di != 0 and dj != 0:
                n_diag += 1
                cands = [c for c in ((a[0], b[1]), (b[0], a[1])) if _inside(grid, c)]
                if k < len(ours) and ours[k] in [flat(c) for c in cands]:
                    k += 1
                elif len(cands) == 2:
                    return False, n_diag
    return k == len(ours), n_diag


def _exact_traverse(grid, s, e):
    """Exact rational-arithmetic traversal with the x-first corner rule (Fractions)."""
    x0, y0 = Fraction(grid.origin[0]), Fraction(grid.origin[1])
    r = Fraction(grid.resolution)
    gs = [(Fraction(s[0]) - x0) / r, (Fraction(s[1]) - y0) / r]
    ge = [(Fraction(e[0]) - x0) / r, (Fraction(e[1]) - y0) / r]
    c = [math.floor(gs[0]), math.floor(gs[1])]  # (j, i)
    c1 = [math.floor(ge[0]), math.floor(ge[1])]
    events = []
    for axis in (0, 1):
        step = (c1[axis] > c[axis]) - (c1[axis] < c[axis])
        for k in range(1, abs(c1[axis] - c[axis]) + 1):
            line = c[axis] + k if step > 0 else c[axis] - k + 1
            t = (line - gs[axis]) / (ge[axis] - gs[axis])
            events.append((t, axis, step))  # axis 0 (x) sorts before axis 1 (y) on ties
    events.sort()
    out = [tuple(c)]
    for _, axis, step in events:
        c[axis] += step
        out.append(tuple(c))
    return [i * grid.W + j for (j, i) in out if 0 <= i < grid.H and 0 <= j < grid.W]


def _rows(cells, counts):
    return [cells[b, : counts[b]].tolist() for b in range(cells.shape[0])]


# --------------------------------------------------------------------------------------
# traverse
# --------------------------------------------------------------------------------------
def test_traverse_matches_dense_sampling_on_random_segments():
    rng = np.random.default_rng(1234)
    grid = Grid(origin=(-1.3, 0.7), resolution=0.37, shape=(9, 12))
    B = 2000
    lo = np.array([grid.origin[0] - 1.0, grid.origin[1] - 1.0])
    hi = np.array([grid.extent[1] + 1.0, grid.extent[3] + 1.0])
    s = lo + (hi - lo) * rng.random((B, 2))
    # Mostly short segments (cheap to sample densely), some long ones that cross the grid.
    length = np.where(rng.random(B) < 0.7, 3.0 * rng.random(B), 8.0 * rng.random(B))
    ang = rng.uniform(-math.pi, math.pi, B)
    e = s + length[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    # Axis-parallel segments (dx = 0 or dy = 0 exactly).
    e[:100, 0] = s[:100, 0]
    e[100:200, 1] = s[100:200, 1]
    cells, counts = traverse(grid, torch.from_numpy(s), torch.from_numpy(e))
    assert cells.dtype == torch.int64 and counts.dtype == torch.int64
    assert cells.shape == (B, int(counts.max()))
    rows = _rows(cells, counts)
    spacing = grid.resolution / 1000
    n_diag_total = 0
    for b in range(B):
        dense = _dense_cells(grid, s[b], e[b], spacing)
        ok, n_diag = _matches_dense(grid, rows[b], dense)
        n_diag_total += n_diag
        assert ok, f"segment {b}: {s[b]} -> {e[b]}: ours {rows[b]}, dense {dense}"
        # padding
        assert (cells[b, counts[b] :] == -1).all()
    assert counts.sum() > 2 * B and (counts > 10).sum() > 50  # real traversals, some long
    print(f"near-corner passes accepted either way: {n_diag_total}")


def test_traverse_equals_exact_rational_reference_on_lattice_segments():
    # Endpoints on a quarter-cell lattice: many segments run along grid lines or through
    # corners exactly, where only the documented x-first rule is right.
    rng = np.random.default_rng(99)
    grid = Grid(origin=(-2.0, 1.0), resolution=0.5, shape=(6, 7))
    B = 1500
    s = rng.integers(-6, 34, (B, 2)) * 0.125 + np.array([-2.5, 0.5])
    e = rng.integers(-6, 34, (B, 2)) * 0.125 + np.array([-2.5, 0.5])
    e[:200] = s[:200] + rng.integers(-4, 5, (200, 1)) * 0.5  # exact diagonals through corners
    cells, counts = traverse(grid, torch.from_numpy(s), torch.from_numpy(e))
    rows = _rows(cells, counts)
    for b in range(B):
        assert rows[b] == _exact_traverse(grid, s[b], e[b]), f"segment {b}: {s[b]} -> {e[b]}"


def test_traverse_hand_made_cases():
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(4, 5))  # H = 4 rows, W = 5 columns
    W = grid.W
    f = lambda i, j: i * W + j  # noqa: E731
    cases = [
        # along the grid line y = 1: the row above it (floor convention)
        ((0.5, 1.0), (3.5, 1.0), [f(1, 0), f(1, 1), f(1, 2), f(1, 3)]),
        # along x = 2, downwards
        ((2.0, 3.5), (2.0, 0.2), [f(3, 2), f(2, 2), f(1, 2), f(0, 2)]),
        # through corners (1, 1) and (2, 2): x first at each corner
        ((0.5, 0.5), (2.5, 2.5), [f(0, 0), f(0, 1), f(1, 1), f(1, 2), f(2, 2)]),
        # up-left through the corner (2, 1): x first -> (row 0, col 1), then (row 1, col 1)
        ((2.5, 0.5), (1.5, 1.5), [f(0, 2), f(0, 1), f(1, 1)]),
        # down-left through corner (2, 2)
        ((2.5, 2.5), (1.5, 1.5), [f(2, 2), f(2, 1), f(1, 1)]),
        # zero length: one cell
        ((3.3, 2.7), (3.3, 2.7), [f(2, 3)]),
        # starts outside, crosses the grid, leaves
        ((-3.0, 0.5), (8.0, 0.5), [f(0, j) for j in range(5)]),
        # starts inside, leaves
        ((4.5, 3.5), (4.5, 9.0), [f(3, 4)]),
        # fully outside
        ((-1.0, -1.0), (-5.0, 3.0), []),
        # ends exactly on the grid's outer edge x = 5: cell column 5 is outside
        ((3.5, 0.5), (5.0, 0.5), [f(0, 3), f(0, 4)]),
        # starts on a line, moving away from it: the start cell (right of the line) first
        ((3.0, 0.5), (1.5, 0.5), [f(0, 3), f(0, 2), f(0, 1)]),
    ]
    s = torch.tensor([c[0] for c in cases], dtype=torch.float64)
    e = torch.tensor([c[1] for c in cases], dtype=torch.float64)
    cells, counts = traverse(grid, s, e)
    assert _rows(cells, counts) == [c[2] for c in cases]
    torch.testing.assert_close(counts, torch.tensor([len(c[2]) for c in cases]), rtol=0, atol=0)


def test_traverse_far_outside_is_cheap_and_empty():
    grid = Grid(origin=(0.0, 0.0), resolution=0.01, shape=(70, 100))
    s = torch.tensor([[1e6, -1e6], [-1e5, 0.3], [0.5, 0.35]], dtype=torch.float64)
    e = torch.tensor([[1e6 + 3.0, -1e6 + 1.0], [1e5, 0.3], [0.5, 0.35]], dtype=torch.float64)
    cells, counts = traverse(grid, s, e)
    assert counts.tolist() == [0, 100, 1]
    assert cells.shape == (3, 100)
    assert cells[1].tolist() == [30 * 100 + j for j in range(100)]


def test_traverse_first_and_last_cells_agree_with_grid_cell_of():
    g = torch.Generator().manual_seed(5)
    grid = Grid(origin=(0.1, -0.2), resolution=0.1, shape=(20, 30))
    s = torch.rand(500, 2, generator=g, dtype=torch.float64) * torch.tensor([3.0, 2.0]) + torch.tensor([0.1, -0.2])
    e = torch.rand(500, 2, generator=g, dtype=torch.float64) * torch.tensor([3.0, 2.0]) + torch.tensor([0.1, -0.2])
    cells, counts = traverse(grid, s, e)
    torch.testing.assert_close(cells[:, 0], grid.cell_of(s), rtol=0, atol=0)
    torch.testing.assert_close(cells.gather(1, (counts - 1)[:, None])[:, 0], grid.cell_of(e), rtol=0, atol=0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_traverse_rejects_nan_and_inf(bad):
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(3, 3))
    s = torch.tensor([[0.5, 0.5], [bad, 0.5]])
    e = torch.tensor([[1.5, 0.5], [1.5, 0.5]])
    with pytest.raises(ValueError, match="start"):
        traverse(grid, s, e)
    with pytest.raises(ValueError, match="end"):
        traverse(grid, e, s)
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        traverse(grid, s[:, :1], e[:, :1])


# --------------------------------------------------------------------------------------
# BeamModel
# --------------------------------------------------------------------------------------
def test_beam_model_range_rules_and_counts():
    m = BeamModel()  # paper: 4 .. 20 cm
    z = torch.tensor([10.0, 4.0, 3.999, 20.0, 25.0, float("inf"), float("nan"), -1.0, -float("inf"), 0.0, 19.99])
    r = m.readings(z)
    torch.testing.assert_close(
        r.length, torch.tensor([10.0, 4.0, 0.0, 20.0, 20.0, 20.0, 0.0, 0.0, 0.0, 0.0, 19.99]), rtol=0, atol=0
    )
    assert r.hit.tolist() == [True, True, False, False, False, False, False, False, False, False, True]
    assert r.valid.tolist() == [True, True, False, True, True, True, False, False, False, False, True]
    assert r.counts == {
        "readings": 11, "valid": 6, "hits": 3, "no_return": 3, "nan": 1, "negative": 2, "below_min": 2,
    }
    assert math.isclose(m.log_odds_hit, math.log(0.998 / 0.002), rel_tol=1e-14)
    assert math.isclose(m.log_odds_pass, math.log(0.008 / 0.992), rel_tol=1e-14)


@pytest.mark.parametrize(
    "kwargs",
    [{"p_occ_hit": 1.0}, {"p_free_pass": 0.0}, {"p_occ_pass": -0.1}, {"min_range": -1.0},
     {"min_range": 5.0, "max_range": 5.0}, {"max_range": float("inf")}, {"p_free_hit": float("nan")}],
)
def test_beam_model_validation(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        BeamModel(**kwargs)


# --------------------------------------------------------------------------------------
# Scan geometry
# --------------------------------------------------------------------------------------
def test_scan_geometry_against_hand_computed_points():
    # Robot at (1, 2) facing +y; IR pair 2 units forward of the centre at +-30 degrees.
    layout = ScanLayout.ir_pair(angle=math.pi / 6, offset=(2.0, 0.0))
    pose = torch.tensor([[1.0, 2.0, math.pi / 2]])
    sp = sensor_poses(pose, layout.mounts)
    torch.testing.assert_close(
        sp, torch.tensor([[[1.0, 4.0, 2 * math.pi / 3], [1.0, 4.0, math.pi / 3]]]), rtol=0, atol=1e-14
    )
    start, end = beam_segments(pose, layout.mounts, layout.beam_angles, torch.tensor([[10.0, 10.0]]))
    torch.testing.assert_close(start, torch.tensor([[[1.0, 4.0], [1.0, 4.0]]]), rtol=0, atol=1e-14)
    c = 10 * math.cos(math.pi / 6)
    torch.testing.assert_close(
        end, torch.tensor([[[1.0 - 5.0, 4.0 + c], [1.0 + 5.0, 4.0 + c]]]), rtol=0, atol=1e-13
    )
    # The same beams described as one centre-mounted sensor with beam angles +-30 degrees
    # (plus the forward offset): same end points. Two descriptions, one code path.
    other = ScanLayout(beam_angles=torch.tensor([math.pi / 6, -math.pi / 6]), mounts=torch.tensor([2.0, 0.0, 0.0]))
    _, end2 = beam_segments(pose, other.mounts, other.beam_angles, torch.tensor([[10.0, 10.0]]))
    torch.testing.assert_close(end2, end, rtol=0, atol=1e-13)


def test_fan_layout_like_carmen():
    lay = ScanLayout.fan(181, math.pi)
    torch.testing.assert_close(lay.beam_angles[[0, 90, 180]], torch.tensor([-math.pi / 2, 0.0, math.pi / 2]),
                               rtol=0, atol=1e-15)
    lay = ScanLayout.fan(180, math.pi, endpoint=False)
    torch.testing.assert_close(lay.beam_angles[1] - lay.beam_angles[0], torch.tensor(math.pi / 180),
                               rtol=1e-12, atol=0)
    assert lay.mounts.shape == (180, 3)
    with pytest.raises(ValueError, match="mounts"):
        ScanLayout(beam_angles=torch.zeros(3), mounts=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="n_beams"):
        ScanLayout.fan(0)


# --------------------------------------------------------------------------------------
# traverse_entries (entry parameter of every traversal slot)
# --------------------------------------------------------------------------------------
from torchmap.sensing.beam import traverse_entries, traverse_steps  # noqa: E402


def _dense_first_samples(grid, s, e, n):
    """First sample index k (of t_k = k / n, k = 0..n) that falls in each in-grid cell.

    The oracle of the entry parameter: the segment enters a cell at some t in
    ((k - 1) / n, k / n] where k is the cell's first sample (k = 0: the start cell, t = 0)."""
    t = np.arange(n + 1) / n
    p = s[None, :] + t[:, None] * (e - s)[None, :]
    j = np.floor((p[:, 0] - grid.origin[0]) / grid.resolution).astype(np.int64)
    i = np.floor((p[:, 1] - grid.origin[1]) / grid.resolution).astype(np.int64)
    inside = (i >= 0) & (i < grid.H) & (j >= 0) & (j < grid.W)
    flat = np.where(inside, i * grid.W + j, -1)
    first = {}
    for k in np.flatnonzero(inside & np.concatenate([[True], flat[1:] != flat[:-1]])):
        first.setdefault(int(flat[k]), int(k))
    return first


def test_traverse_entries_match_dense_sampling_on_random_segments():
    seed = 4321
    rng = np.random.default_rng(seed)
    grid = Grid(origin=(-1.3, 0.7), resolution=0.37, shape=(9, 12))
    r = grid.resolution
    B = 1500
    # Starts up to 4 cells outside the grid (the traversal clamps far-outside cells).
    lo = np.array([grid.origin[0] - 4 * r, grid.origin[1] - 4 * r])
    hi = np.array([grid.extent[1] + 4 * r, grid.extent[3] + 4 * r])
    s = lo + (hi - lo) * rng.random((B, 2))
    length = np.where(rng.random(B) < 0.6, 3.0 * rng.random(B), 7.0 * rng.random(B))
    ang = rng.uniform(-math.pi, math.pi, B)
    e = s + length[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    e[:60, 0] = s[:60, 0]  # vertical (dx = 0 exactly)
    e[60:120, 1] = s[60:120, 1]  # horizontal (dy = 0 exactly)
    s[120:150] = np.array([grid.origin[0] - 30 * r, grid.origin[1]]) + rng.random((30, 2)) * [r, grid.H * r]
    e[120:150] = s[120:150] + np.array([40 * r, 0.0]) + rng.normal(0, 2 * r, (30, 2))  # far outside, crossing
    st, en = torch.from_numpy(s), torch.from_numpy(e)
    flat, n_events, entry = traverse_entries(grid, st, en)
    flat_s, n_s = traverse_steps(grid, st, en)
    assert torch.equal(flat, flat_s) and torch.equal(n_events, n_s), f"seed {seed}: slots differ from traverse_steps"
    assert entry.dtype == torch.float64 and entry.shape == flat.shape
    n_missed = n_checked = 0
    for b in range(B):
        ne = int(n_events[b])
        ent = entry[b].numpy()
        gs = (s[b] - np.array(grid.origin)) / r
        near = (gs[0] >= -1.0) and (gs[0] < grid.W + 1.0) and (gs[1] >= -1.0) and (gs[1] < grid.H + 1.0)
        # slot 0 is entered at 0 unless the start was clamped (then where it enters the clamped cell)
        assert (ent[0] == 0.0 if near else 0.0 <= ent[0] <= 1.0) and np.isinf(ent[ne + 1 :]).all(), f"seed {seed}, segment {b}"
        assert np.all(np.diff(ent[: ne + 1]) >= 0) and ent[ne] <= 1.0, f"seed {seed}, segment {b}: {ent[: ne + 1]}"
        seg_len = float(np.hypot(*(e[b] - s[b])))
        n = max(1, math.ceil(seg_len / (r * 1e-3)))  # samples every <= 1e-3 cells
        dt = 1.0 / n
        first = _dense_first_samples(grid, s[b], e[b], n)
        slots = {int(flat[b, k]): k for k in range(ne + 1) if int(flat[b, k]) >= 0}
        assert len(slots) == sum(int(flat[b, k]) >= 0 for k in range(ne + 1)), f"seed {seed}, segment {b}: repeated cell"
        for cell, k in first.items():
            assert cell in slots, f"seed {seed}, segment {b}: {s[b]} -> {e[b]}: sampled cell {cell} not traversed"
            t_entry = float(ent[slots[cell]])
            assert (k - 1) * dt - 1e-12 < t_entry <= k * dt + 1e-12, (
                f"seed {seed}, segment {b}: cell {cell} entry {t_entry}, first sample at {k * dt} (step {dt})")
            n_checked += 1
        for cell, k in slots.items():  # traversed but never sampled: only a sliver of a cell
            if cell not in first:
                chord = (float(ent[k + 1]) if k < ne else 1.0) - float(ent[k])
                assert chord < dt, f"seed {seed}, segment {b}: cell {cell} has chord {chord} >= {dt} but no sample"
                n_missed += 1
    assert n_checked > 3000, f"seed {seed}: only {n_checked} entries checked"
    assert n_missed <= 5, f"seed {seed}: {n_missed} cells missed by the samples"
    print(f"seed {seed}: {n_checked} entries within one sampling step, {n_missed} sliver cells")


def test_traverse_entries_hand_made_exact_cases():
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(4, 5))
    W = grid.W
    f = lambda i, j: i * W + j  # noqa: E731
    cases = [
        # horizontal: crosses x = 1, 2, 3 at t = 0.5/3, 1.5/3, 2.5/3
        ((0.5, 1.5), (3.5, 1.5), [f(1, 0), f(1, 1), f(1, 2), f(1, 3)], [0.0, 1 / 6, 1 / 2, 5 / 6]),
        # diagonal through corners (1, 1), (2, 2): x-first cells have zero length (same entry twice)
        ((0.5, 0.5), (2.5, 2.5), [f(0, 0), f(0, 1), f(1, 1), f(1, 2), f(2, 2)], [0.0, 0.25, 0.25, 0.75, 0.75]),
        # starts 3 cells left of the grid (clamped to the cell just outside, entered at x = -1);
        # the first in-grid cell is entered at x = 0
        ((-3.0, 0.5), (2.0, 0.5), [-1, f(0, 0), f(0, 1), f(0, 2)], [0.4, 0.6, 0.8, 1.0]),
        # vertical downwards from above the grid (clamped cell entered at y = 5)
        ((2.5, 6.0), (2.5, 1.5), [-1, f(3, 2), f(2, 2), f(1, 2)], [1 / 4.5, 2 / 4.5, 3 / 4.5, 4 / 4.5]),
        # ends on a grid line: the end cell is entered at t = 1
        ((3.5, 0.5), (4.0, 0.5), [f(0, 3), f(0, 4)], [0.0, 1.0]),
    ]
    s = torch.tensor([c[0] for c in cases], dtype=torch.float64)
    e = torch.tensor([c[1] for c in cases], dtype=torch.float64)
    flat, n_events, entry = traverse_entries(grid, s, e)
    for b, (_, _, cells, ent) in enumerate(cases):
        ne = int(n_events[b])
        assert flat[b, : ne + 1].tolist() == cells, f"case {b}: {flat[b].tolist()}"
        torch.testing.assert_close(entry[b, : ne + 1], torch.tensor(ent), rtol=0, atol=1e-15, msg=f"case {b}")
        assert bool(torch.isinf(entry[b, ne + 1 :]).all())


def test_compose_poses_equals_homogeneous_matrix_product():
    """a (+) b against 3 x 3 homogeneous transforms (numpy), for random poses in every quadrant."""
    from torchmap.sensing.beam import compose_poses

    rng = np.random.default_rng(5)
    a = rng.uniform([-5, -5, -4], [5, 5, 4], size=(50, 3))
    b = rng.uniform([-2, -2, -4], [2, 2, 4], size=(50, 3))

    def hom(p):
        c, s = math.cos(p[2]), math.sin(p[2])
        return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])

    got = compose_poses(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    for k in range(50):
        T = hom(a[k]) @ hom(b[k])
        np.testing.assert_allclose(got[k, :2], T[:2, 2], rtol=0, atol=1e-12)
        np.testing.assert_allclose([math.cos(got[k, 2]), math.sin(got[k, 2])], [T[0, 0], T[1, 0]], rtol=0, atol=1e-12)
        assert got[k, 2] == pytest.approx(a[k, 2] + b[k, 2], abs=1e-15)  # heading not wrapped
