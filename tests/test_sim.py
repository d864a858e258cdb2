"""Tests of torchmap.sim: geometry against hand cases and brute force, the switching rule,
truth labels on a hand-made world, loop closure at the mark, the IR chain, determinism."""

import math
import time

import numpy as np
import pytest
import torch
from matplotlib.path import Path as MplPath

from torchmap.model.grid import Grid
from torchmap.sensing.irsensor import SharpIR, adc_u16_to_volts
from torchmap.poses.motion import diff_drive_step, rollout
from torchmap.sim import (
    PAPER_WORLD,
    SimParams,
    Track,
    World,
    WorldObject,
    ir_adc,
    ir_voltage_std,
    simulate,
)
from torchmap.sim.geometry import (
    points_in_circles,
    points_in_polygons,
    ray_circle_hits,
    ray_segment_hits,
)

LSB = 3.3 / 4096  # one 12-bit ADC step [V]


def _small_world_dict(**object_overrides):
    """A 40 x 30 cm world: a rounded-rectangle track, a box outside, a circle inside."""
    box = {"id": 1, "shape": "polygon", "vertices": [[12.0, 2.0], [20.0, 2.0], [20.0, 5.0], [12.0, 5.0]],
           "period": 1, "start_present": True}
    box.update(object_overrides)
    return {
        "world": {"name": "small", "unit": "cm"},
        "grid": {"origin": [0.0, 0.0], "resolution": 1.0, "shape": [30, 40]},
        "track": {"waypoints": [[35.0, 11.0], [5.0, 11.0], [5.0, 24.0], [35.0, 24.0]],
                  "corner_radius": 5.0, "mark": [20.0, 11.0]},
        "objects": [box, {"id": 2, "shape": "circle", "center": [15.0, 19.0], "radius": 2.0, "period": 0}],
    }


# --- geometry: hand cases ------------------------------------------------------------------
def test_ray_segment_hand_cases():
    o = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    d = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [3.0, 4.0], [1.0, 0.0], [0.8, 0.6]])
    a = np.array([[3.0, -1.0], [2.0, 0.0]])  # a vertical segment at x = 3, a horizontal one on y = 0
    b = np.array([[3.0, 4.0], [5.0, 0.0]])
    t = ray_segment_hits(o, d, a, b)
    inf = math.inf
    expected = np.array([
        [3.0, inf],  # straight at the vertical segment; collinear with the horizontal: no crossing
        [inf, inf],  # both behind
        [inf, inf],  # upwards: misses both
        [1.0, inf],  # unnormalised direction (3, 4): reaches the end point (3, 4) at t = 1
        [2.0, inf],  # from (1, 1) along +x: x = 3 after 2
        [3.75, inf],  # unit direction (0.8, 0.6): x = 3 after 3.75 cm, at y = 2.25
    ])
    torch.testing.assert_close(torch.from_numpy(t), torch.from_numpy(expected), rtol=0, atol=1e-12)


def test_ray_circle_hand_cases():
    o = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    d = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    c = np.array([[5.0, 0.0], [5.0, 2.0]])
    r = np.array([2.0, 2.0])
    t = ray_circle_hits(o, d, c, r)
    inf = math.inf
    expected = np.array([
        [3.0, 5.0],  # entry of the first; tangent to the second at (5, 0)
        [inf, inf],
        [3.0, 5.0],
        [2.0, 0.0],  # from the first's centre: its exit; on the second's boundary: t = 0
        [inf, inf],  # behind both
    ])
    torch.testing.assert_close(torch.from_numpy(t), torch.from_numpy(expected), rtol=0, atol=1e-12)


def test_points_in_polygons_matches_matplotlib(seed):
    rng = np.random.default_rng(seed)
    concave = np.array([[0, 0], [6, 0], [6, 2], [2, 2], [2, 5], [0, 5]], dtype=float)  # an L
    tri = np.array([[3, 3], [7, 3], [5, 6.5]], dtype=float)  # overlaps nothing of the L's inside
    a = np.vstack([concave, tri])
    b = np.vstack([np.roll(concave, -1, axis=0), np.roll(tri, -1, axis=0)])
    seg_poly = np.array([0] * 6 + [1] * 3)
    pts = rng.uniform(-1, 8, size=(4000, 2))
    got = points_in_polygons(pts, a, b, seg_poly, 2)
    for k, poly in enumerate((concave, tri)):
        ref = MplPath(poly).contains_points(pts)
        np.testing.assert_array_equal(got[:, k], ref)
    inside_circle = points_in_circles(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.1]]), np.zeros((1, 2)), np.array([5.0]))
    np.testing.assert_array_equal(inside_circle[:, 0], [True, True, False])


def test_cast_respects_presence_and_picks_nearest():
    objs = [WorldObject(id=7, shape="polygon", vertices=((10, -1), (12, -1), (12, 1), (10, 1))),
            WorldObject(id=8, shape="circle", center=(20.0, 0.0), radius=1.0)]
    track = Track([[30, 5], [-5, 5], [-5, 15], [30, 15]], 2.0, [10.0, 5.0])
    w = World(objs, track)
    o = np.zeros((4, 2))
    d = np.tile([1.0, 0.0], (4, 1))
    present = np.array([[True, True], [False, True], [False, False], [True, False]])
    dist, hit = w.cast(o, d, present)
    torch.testing.assert_close(torch.from_numpy(dist), torch.tensor([10.0, 19.0, math.inf, 10.0]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(hit, [0, 1, -1, 0])


def test_cast_matches_brute_force_ray_marching():
    """Distances from the simulator's IR rays against marching along them in 0.01 cm steps."""
    seed = 20221214  # fixed: a ray grazing a corner within one step would fool the marcher
    world = World.paper()
    run = simulate(world, loops=2, seed=seed)
    rng = np.random.default_rng(seed)
    n, s = run.truth.ranges.shape
    pick = rng.choice(n, size=80, replace=False)
    mounts = np.asarray(run.params.ir_mounts)
    pose = run.truth.poses[pick]  # (P, 3) sensors at the centre with the default mounts
    ang = pose[:, 2:3] + mounts[:, 2]  # (P, S)
    step = 0.01
    t = np.arange(1, int(22 / step)) * step  # marching up to 22 cm
    pts = pose[:, None, None, :2] + t[None, None, :, None] * np.stack([np.cos(ang), np.sin(ang)], -1)[:, :, None, :]
    loop = run.truth.loop_index[pick]
    pres = run.truth.presence[loop]  # (P, K)
    inside = world.inside(pts.reshape(-1, 2)).reshape(len(pick), s, len(t), -1) & pres[:, None, None, :]
    any_in = inside.any(-1)  # (P, S, steps)
    first = np.where(any_in.any(-1), t[np.argmax(any_in, axis=-1)], np.inf)
    got = run.truth.ranges[pick]
    near = np.isfinite(first)
    assert near.sum() > 10, "the sample should contain rays that hit objects within 22 cm"
    clear = ~((got > 21.9) & (got < 22.1))  # leave out rays ending at the marching limit
    np.testing.assert_array_equal((got < 22)[clear], near[clear])
    torch.testing.assert_close(torch.from_numpy(first[near]), torch.from_numpy(got[near]), rtol=0, atol=step)


# --- world: switching, truth, file ---------------------------------------------------------
def test_switching_schedule_by_rule():
    t = np.arange(12)
    cases = {
        (1, True): "TFTFTFTFTFTF",
        (2, True): "TTFFTTFFTTFF",
        (5, False): "FFFFFTTTTTFF",
        (10, True): "TTTTTTTTTTFF",
        (0, False): "FFFFFFFFFFFF",
        (0, True): "TTTTTTTTTTTT",
    }
    for (p, start), pattern in cases.items():
        obj = WorldObject(id=1, shape="circle", center=(0.0, 0.0), radius=1.0, period=p, start_present=start)
        np.testing.assert_array_equal(obj.present(t), [c == "T" for c in pattern], err_msg=f"p={p} start={start}")


def test_truth_labels_and_occupancy_on_hand_world():
    """A 4 x 6 grid of 1 cm cells; a static box, a p=2 box overlapping it, a p=20 circle."""
    objs = [
        WorldObject(id=1, shape="polygon", vertices=((0.2, 0.2), (2.8, 0.2), (2.8, 1.8), (0.2, 1.8)), period=0),
        WorldObject(id=2, shape="polygon", vertices=((1.2, 1.2), (3.8, 1.2), (3.8, 2.8), (1.2, 2.8)), period=2,
                    start_present=False),
        WorldObject(id=3, shape="circle", center=(5.0, 3.0), radius=0.8, period=20),
    ]
    track = Track([[30, 5], [-5, 5], [-5, 15], [30, 15]], 2.0, [10.0, 5.0])
    w = World(objs, track)
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(4, 6))
    # Centres at (j + 0.5, i + 0.5). Row i = 0 is the bottom row (y = 0.5).
    expected = torch.tensor([
        [1, 1, 1, 0, 0, 0],  # y = 0.5: box 1 covers x = 0.5, 1.5, 2.5
        [1, 3, 3, 3, 0, 0],  # y = 1.5: box 1 and box 2 overlap at x = 1.5, 2.5 -> high dynamic wins
        [0, 3, 3, 3, 2, 2],  # y = 2.5: box 2; the circle covers (4.5, 2.5) and (5.5, 2.5) (distance 0.707)
        [0, 0, 0, 0, 2, 2],  # y = 3.5: the circle covers (4.5, 3.5) and (5.5, 3.5)
    ], dtype=torch.int64)
    torch.testing.assert_close(w.labels(grid), expected, rtol=0, atol=0)
    occ = w.occupancy(grid, 4)
    assert occ.shape == (4, 4, 6) and occ.dtype == torch.bool
    box2 = (expected == 3)
    static = torch.tensor([[1, 1, 1, 0, 0, 0], [1, 1, 1, 0, 0, 0], [0] * 6, [0] * 6], dtype=torch.bool)
    circle = expected == 2
    for t, box2_present in enumerate([False, False, True, True]):
        torch.testing.assert_close(occ[t], static | (box2 & box2_present) | circle, rtol=0, atol=0)


def test_labelled_area_matches_closed_form_areas():
    """At 0.2 cm the cells inside each object add up to its area (shoelace, pi r^2)."""
    world = World.paper()
    grid = Grid(origin=(0.0, 0.0), resolution=0.2, shape=(350, 450))
    member = world._cell_membership(grid)  # (M, K)
    for k, o in enumerate(world.objects):
        if o.shape == "polygon":
            v = np.asarray(o.vertices)
            area = 0.5 * abs(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
        else:
            area = math.pi * o.radius**2
        got = member[:, k].sum() * 0.04
        assert abs(got - area) < 0.04 * area, (o.id, got, area)


def test_paper_world_file():
    w = World.from_toml(PAPER_WORLD)
    assert w.ids == list(range(1, 10))
    periods = {o.id: o.period for o in w.objects}
    assert periods == {1: 1, 2: 0, 3: 2, 4: 5, 5: 0, 6: 10, 7: 0, 8: 20, 9: 50}
    classes = dict(zip(w.ids, w.truth_classes().tolist()))
    assert classes == {1: 3, 2: 1, 3: 3, 4: 3, 5: 1, 6: 3, 7: 1, 8: 2, 9: 2}
    assert w.grid == Grid(origin=(0.0, 0.0), resolution=1.0, shape=(70, 90))
    np.testing.assert_array_equal(w.track.mark, [45.0, 25.0])
    assert w.track.mark_heading == -math.pi
    # Object 6 is small and by a corner: no straight part of the track is within 8 cm of it.
    six = w.objects[5]
    assert six.radius <= 2.0
    straight_ends = [(np.array([66.0, 52.0]), np.array([75.0, 43.0]))]  # the top-right corner arc ends
    c = np.asarray(six.center)
    assert all(c[0] > a[0] and c[1] > b[1] for a, b in straight_ends)
    # Round trip through to_dict.
    w2 = World.from_dict(w.to_dict())
    torch.testing.assert_close(w2.labels(w.grid), w.labels(w.grid), rtol=0, atol=0)


@pytest.mark.parametrize(
    "mutate, key",
    [
        (lambda d: d["objects"][0].update(colour="red"), r"objects\[0\]\.colour"),
        (lambda d: d.update(walls=[]), r"walls"),
        (lambda d: d["track"].update(speed=3), r"track\.speed"),
        (lambda d: d["objects"][0].update(period=-1), r"objects\[0\]\.period"),
        (lambda d: d["objects"][1].update(radius=0.0), r"objects\[1\]\.radius"),
        (lambda d: d["objects"][0].update(shape="blob"), r"objects\[0\]\.shape"),
        (lambda d: d["objects"][0].pop("vertices"), r"objects\[0\]\.vertices"),
        (lambda d: d["grid"].update(shape=[30]), r"grid\.shape"),
        (lambda d: d["track"].update(mark=[20.0, 12.0]), r"track\.mark"),
        (lambda d: d["track"].update(waypoints=d["track"]["waypoints"][::-1]), r"clockwise"),
        (lambda d: d["track"].update(mark=[30.0, 11.0]), r"straight track before"),
        (lambda d: d["track"].update(corner_radius=9.0), r"corner_radius"),
    ],
)
def test_world_validation_names_the_key(mutate, key):
    d = _small_world_dict()
    World.from_dict(d)  # the unmodified world is valid
    mutate(d)
    with pytest.raises(ValueError, match=key):
        World.from_dict(d)


# --- the robot on the track ----------------------------------------------------------------
@pytest.fixture(scope="module")
def paper_run():
    return simulate(World.paper(), loops=6, seed=11)


def test_robot_closes_every_loop_at_the_mark(paper_run):
    run, w = paper_run, World.paper()
    s, tr, p = run.samples, run.truth, run.params
    assert s.mark.sum() == p.loops + 1
    assert s.mark[0] and s.mark[-1]
    np.testing.assert_array_equal(np.flatnonzero(s.mark), tr.mark_index)
    # Every mark sample: the head has just crossed the mark line (within one step of travel).
    phi = tr.poses[tr.mark_index, 2]
    head = tr.poses[tr.mark_index, :2] + p.head_offset * np.stack([np.cos(phi), np.sin(phi)], -1)
    along, across = w.track.mark_coordinates(head)
    assert along[0] == pytest.approx(0.0, abs=1e-12)
    assert np.all(along[1:] >= 0.0) and np.all(along[1:] <= p.max_wheel_speed * p.dt)
    assert np.all(np.abs(across) < 1.0)
    # Heading at each mark is close to -pi; it falls by 2 pi per clockwise loop.
    k = np.arange(p.loops + 1)
    torch.testing.assert_close(torch.from_numpy(phi + 2 * math.pi * k), torch.full((p.loops + 1,), -math.pi),
                               rtol=0, atol=0.1)
    # The robot stays on the track and each loop takes about track length / speed.
    assert w.track.distance(tr.poses[:, :2]).max() < 1.0
    loop_time = np.diff(s.t[tr.mark_index])
    torch.testing.assert_close(torch.from_numpy(loop_time), torch.full((p.loops,), w.track.length / p.speed),
                               rtol=0.03, atol=0.0)
    # Loop index per sample: mark samples start their loop, the last one ends loop T-1.
    np.testing.assert_array_equal(tr.loop_index[tr.mark_index], np.minimum(k, p.loops - 1))
    assert np.all(np.diff(tr.loop_index) >= 0)


def test_true_motion_is_the_model_plus_noise_from_R(paper_run):
    run = paper_run
    s, tr, p = run.samples, run.truth, run.params
    ctrl = torch.from_numpy(s.wheel_speed[:-1])  # (K, 2) held from sample k to k+1
    poses = torch.from_numpy(tr.poses)
    # One-step residuals against the motion model: samples of N(0, R).
    pred = diff_drive_step(poses[:-1], ctrl, p.dt, p.wheel_base)  # (K, 3)
    res = (poses[1:] - pred).numpy()
    assert res.shape[0] > 1000
    torch.testing.assert_close(torch.from_numpy(res.var(axis=0)), torch.tensor(p.motion_noise), rtol=0.1, atol=0.0)
    assert np.abs(res.mean(axis=0) / np.sqrt(np.asarray(p.motion_noise) / len(res))).max() < 4.5
    # Without process noise the recorded commands replay the true poses exactly.
    quiet = simulate(World.paper(), loops=1, seed=1, motion_noise=(0.0, 0.0, 0.0))
    replay = rollout(torch.from_numpy(quiet.truth.poses[0]), torch.from_numpy(quiet.samples.wheel_speed[:-1]),
                     p.dt, p.wheel_base)
    torch.testing.assert_close(replay, torch.from_numpy(quiet.truth.poses), rtol=0, atol=1e-9)


def test_deterministic_for_a_seed():
    w = World.from_dict(_small_world_dict())
    a = simulate(w, loops=2, seed=5)
    b = simulate(w, loops=2, seed=5)
    c = simulate(w, loops=2, seed=6)
    assert a.samples.equals(b.samples)
    np.testing.assert_array_equal(a.truth.poses, b.truth.poses)
    assert not np.array_equal(a.truth.poses, c.truth.poses)
    assert not np.array_equal(a.samples.ir_adc, c.samples.ir_adc)


def test_small_world_runs_and_sees_its_objects():
    w = World.from_dict(_small_world_dict())
    start = time.perf_counter()
    run = simulate(w, loops=4, seed=0)
    print(f"small world, 4 loops: {len(run.samples)} samples in {time.perf_counter() - start:.3f} s")
    tr = run.truth
    assert run.samples.mark.sum() == 5
    seen = tr.hit_object[tr.ranges < 20]
    assert set(np.unique(seen).tolist()) == {1, 2}
    # Box 1 switches every loop: it is only hit in the loops where it is present.
    hit_loops = np.unique(tr.loop_index[(tr.hit_object == 1).any(axis=1)])
    np.testing.assert_array_equal(hit_loops, np.flatnonzero(tr.presence[:, 0]))
    occ = tr.occupancy(w.grid)
    assert occ.shape == (4, 30, 40)
    assert occ[0].sum() > occ[1].sum()  # box present in loop 0, absent in loop 1


# --- the IR chain --------------------------------------------------------------------------
def test_noise_free_ir_chain_decodes_to_the_true_distance():
    run = simulate(World.paper(), loops=2, seed=3, ir_noise_volts=0.0, ir_noise_rel=0.0)
    tr, p = run.truth, run.params
    sharp = SharpIR(coef=p.ir_coef, power=p.ir_power)
    volts = adc_u16_to_volts(run.samples.ir_adc)
    d_true = np.minimum(tr.ranges, p.ir_far_distance)
    v_true = sharp.voltage(d_true)
    # The ADC floors to its bin and the decoder returns the bin centre: at most half an LSB.
    assert np.abs(volts - v_true).max() <= LSB / 2 + 1e-12
    d_dec = sharp.distance(volts)
    bound = abs(p.ir_power) * d_true / v_true * (LSB / 2) * 1.01  # |dd/dV| * LSB / 2
    assert np.all(np.abs(d_dec - d_true) <= bound)
    assert np.isfinite(tr.ranges).any() and (tr.ranges < 20).sum() > 50
    assert (tr.hit_object >= 0).sum() == np.isfinite(tr.ranges).sum()


def test_ir_noise_std_monte_carlo(seed):
    rng = np.random.default_rng(seed)
    sharp = SharpIR()
    d = np.repeat([[8.0], [20.0], [30.0]], 40000, axis=1)  # (3, n)
    _, volts = ir_adc(d, rng, noise_volts=0.01, noise_rel=0.02)
    std = ir_voltage_std(d[:, 0], noise_volts=0.01, noise_rel=0.02)
    torch.testing.assert_close(torch.from_numpy(volts.std(axis=1)), torch.from_numpy(std), rtol=0.02, atol=0.0)
    torch.testing.assert_close(torch.from_numpy(volts.mean(axis=1)), torch.from_numpy(sharp.voltage(d[:, 0])),
                               rtol=0.0, atol=1e-3)
    # The distance error grows with distance (the documented ~0.5 cm at 20 cm).
    d_std = std / (sharp.voltage(d[:, 0]) / (abs(sharp.power) * d[:, 0]))
    assert d_std[0] < d_std[1] < d_std[2]
    assert 0.4 < d_std[1] < 0.65
    # Nothing within range reads as the far distance.
    _, v_far = ir_adc(np.array([np.inf]), None, far_distance=40.0)
    torch.testing.assert_close(torch.from_numpy(v_far), torch.from_numpy(sharp.voltage([40.0])), rtol=0, atol=1e-15)


# --- parameters ----------------------------------------------------------------------------
def test_bad_parameters_are_named():
    w = World.from_dict(_small_world_dict())
    with pytest.raises(ValueError, match="loops"):
        simulate(w, loops=0)
    with pytest.raises(ValueError, match="'sped'"):
        simulate(w, sped=3.0)
    with pytest.raises(ValueError, match="motion_noise"):
        simulate(w, motion_noise=(1e-5, 1e-5))
    with pytest.raises(ValueError, match="dt"):
        SimParams(dt=0.0)
    with pytest.raises(ValueError, match="ir_mounts"):
        SimParams(ir_mounts=((0.0, 0.0),))


def test_scalar_step_equals_the_motion_model(seed):
    """The simulator's per-step scalar form against torchmap.poses.motion on random controls."""
    from torchmap.sim.run import _diff_drive_scalar

    rng = np.random.default_rng(seed)
    pose = rng.uniform([-50, -50, -7], [50, 50, 7], size=(200, 3))
    wheel = rng.uniform(-30, 30, size=(200, 2))
    wheel[:20, 1] = wheel[:20, 0]  # straight steps (eq 77)
    wheel[20:40, 1] = wheel[20:40, 0] + 1e-9  # nearly straight
    ref = diff_drive_step(torch.from_numpy(pose), torch.from_numpy(wheel), 0.05, 8.2)
    got = torch.tensor([_diff_drive_scalar(*pp, *ww, 0.05, 8.2) for pp, ww in zip(pose.tolist(), wheel.tolist())])
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)


# --- every shipped world -------------------------------------------------------------------
WORLD_FILES = sorted(PAPER_WORLD.parent.glob("*.toml"))


@pytest.mark.parametrize("path", WORLD_FILES, ids=[p.stem for p in WORLD_FILES])
def test_every_world_file_runs_and_every_object_is_seen(path):
    """Each world in configs/worlds/: it loads, its grid holds every object, the robot keeps to
    the track (within 2 cm) for 3 loops, and every object is hit by an IR beam within the
    paper's 20 cm range in every loop in which it is present (and never while absent). Objects
    absent from loops 0-2 (slow periods starting absent) are checked in a second run of the
    same world with every start state flipped."""
    max_range = 20.0  # [cm] the paper's IR range (configs/paper.toml sensor.max_range)
    world = World.from_toml(path)
    assert world.n_objects > 0 and world.grid is not None
    g = world.grid
    x0, y0 = g.origin
    x1, y1 = x0 + g.shape[1] * g.resolution, y0 + g.shape[0] * g.resolution
    for o in world.objects:
        if o.shape == "circle":
            lo, hi = np.asarray(o.center) - o.radius, np.asarray(o.center) + o.radius
        else:
            lo, hi = np.min(o.vertices, axis=0), np.max(o.vertices, axis=0)
        assert x0 <= lo[0] and hi[0] <= x1 and y0 <= lo[1] and hi[1] <= y1, f"object {o.id} leaves the grid"
    assert not world.inside(world.track.points).any(), "an object covers the track"
    flipped = World([WorldObject(id=o.id, shape=o.shape, period=o.period, start_present=not o.start_present,
                                 vertices=o.vertices, center=o.center, radius=o.radius) for o in world.objects],
                    world.track, grid=world.grid, high_dynamic_max_period=world.high_dynamic_max_period)
    ever_present = np.zeros(world.n_objects, dtype=bool)
    for w in (world, flipped):
        tr = simulate(w, loops=3, seed=0).truth
        assert world.track.distance(tr.poses[:, :2]).max() < 2.0, "the robot left the track"
        for k, o in enumerate(w.objects):
            hit = ((tr.hit_object == o.id) & (tr.ranges < max_range)).any(axis=1)  # (N,) either sensor
            loops_hit = np.unique(tr.loop_index[hit])
            present = np.flatnonzero(tr.presence[:, k])
            np.testing.assert_array_equal(loops_hit, present, err_msg=f"{path.name}: object {o.id} (hit loops vs present loops)")
            ever_present[k] |= present.size > 0
    assert ever_present.all()


@pytest.mark.parametrize("path", [p for p in WORLD_FILES if p != PAPER_WORLD], ids=lambda p: p.stem)
def test_world_truth_classes_agree_with_table2(path):
    """A chain switching every p loops has a11 = a22 = 1 - 1/p; Table 2 calls both > 0.85 low
    dynamic. Our worlds (not the paper's replica, whose classes are the paper's) label a period
    high dynamic exactly when 1 - 1/p < 0.85, and avoid periods 6-10 where that is too close
    to call."""
    world = World.from_toml(path)
    for o, code in zip(world.objects, world.truth_classes()):
        if o.period == 0:
            continue
        assert not 6 <= o.period <= 10, f"object {o.id}: period {o.period} is too close to Table 2's 0.85"
        assert (code == 3) == (1.0 - 1.0 / o.period < 0.85), f"object {o.id}: period {o.period}, class {code}"
