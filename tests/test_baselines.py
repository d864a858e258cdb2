"""Tests for torchmap.evaluation.baselines: each baseline against a hand-computed case."""

import math

import pytest
import torch

from torchmap.evaluation.baselines import (
    OCTOMAP_DEFAULTS,
    clamped_updates,
    forgetting_weights,
    fremen_fit,
    fremen_periods,
    fremen_predict,
    imac_rates,
    logit,
    observed_states,
    octomap_states,
    predict_forgetting,
    predict_fremen,
    predict_from_states,
    predict_imac,
    ray_events,
)
from torchmap.readers.carmen import LaserScans, carmen_beam_angles
from torchmap.readers.steps import window_indices
from torchmap.sensing.scan_evidence import build_window_grids, lidar_beam_model
from torchmap.model.grid import Grid

L_HIT, L_MISS = math.log(0.7 / 0.3), math.log(0.4 / 0.6)
L_MIN, L_MAX = math.log(0.12 / 0.88), math.log(0.97 / 0.03)


# --------------------------------------------------------------------------------------
# OctoMap
# --------------------------------------------------------------------------------------
def test_octomap_defaults_are_the_published_ones():
    assert OCTOMAP_DEFAULTS == {"p_hit": 0.7, "p_miss": 0.4, "clamp_min": 0.12, "clamp_max": 0.97}
    assert logit(0.97) == pytest.approx(3.4760986898, abs=1e-9)
    assert logit(0.12) == pytest.approx(-1.9924301646, abs=1e-9)


def test_clamped_updates_hand_sequence_reaches_both_bounds():
    # One cell: 5 hits climb 0.847 each and stop at logit(0.97) = 3.476 after the 5th
    # (4 x 0.847 = 3.389, the 5th would give 4.236); then 15 misses of -0.405 walk down
    # (3.476 - 13 x 0.405 = -1.795, the 14th reaches logit(0.12) = -1.992) and stay there;
    # a last hit gives -1.992 + 0.847.
    deltas = [L_HIT] * 5 + [L_MISS] * 15 + [L_HIT]
    x, trace = 0.0, []
    for d in deltas:  # the hand computation
        x = min(max(x + d, L_MIN), L_MAX)
        trace.append(x)
    assert trace[3] == pytest.approx(4 * L_HIT, abs=1e-12) and trace[4] == pytest.approx(L_MAX, abs=1e-12)
    assert trace[17] == pytest.approx(L_MAX + 13 * L_MISS, abs=1e-12) and trace[17] > L_MIN
    assert trace[18] == pytest.approx(L_MIN, abs=1e-12) and trace[19] == pytest.approx(L_MIN, abs=1e-12)
    assert trace[20] == pytest.approx(L_MIN + L_HIT, abs=1e-12)
    # Interleave a second cell (plain misses, never clamped) to check per-cell ordering.
    cell = torch.tensor([0, 1] * len(deltas))
    delta = torch.tensor([v for d in deltas for v in (d, L_MISS)], dtype=torch.float64)
    out = clamped_updates(torch.zeros(2, dtype=torch.float64), cell, delta, L_MIN, L_MAX)
    assert float(out[0]) == pytest.approx(trace[-1], abs=1e-12)
    assert float(out[1]) == pytest.approx(L_MIN, abs=1e-12)  # 21 misses reach the lower bound
    # Order matters once clamped: misses first, then hits, ends elsewhere.
    rev = clamped_updates(torch.zeros(1, dtype=torch.float64), torch.zeros(3, dtype=torch.int64),
                          torch.tensor([L_MISS] * 2 + [L_HIT], dtype=torch.float64), -0.5, 10.0)
    assert float(rev) == pytest.approx(-0.5 + L_HIT, abs=1e-12)


def _corridor_scans(n_scans: int, wall: float):
    """A laser at (0.5, 0.5) heading +x, 3 beams (-90, 0, +90 deg), every beam hitting ``wall`` m."""
    return LaserScans(t=torch.arange(n_scans, dtype=torch.float64), pose=torch.tensor([[0.5, 0.5, 0.0]] * n_scans),
                      ranges=torch.full((n_scans, 3), wall, dtype=torch.float64), angles=carmen_beam_angles(3),
                      max_reading=50.0)


def test_octomap_states_hand_case_clamps_the_hit_cell():
    grid = Grid(origin=(-5.0, -5.0), resolution=1.0, shape=(10, 10))
    model = lidar_beam_model(max_range=8.0)
    scans = _corridor_scans(6, 2.0)  # 6 scans, one per window
    states = octomap_states(scans, window_indices(scans.t, 1.0), grid, model)
    i, j = (int(v) for v in grid.ij_of(torch.tensor([2.5, 0.5])))  # the 0-deg beam's hit cell
    hits = [min((k + 1) * L_HIT, L_MAX) for k in range(6)]
    torch.testing.assert_close(states[:, i, j], torch.tensor(hits, dtype=torch.float64), rtol=0, atol=1e-12)
    # The start cell is crossed by all 3 beams of every scan: 3 misses per scan, clamped below.
    i0, j0 = (int(v) for v in grid.ij_of(torch.tensor([0.5, 0.5])))
    expect, x = [], 0.0
    for _ in range(6):
        for _ in range(3):
            x = max(x + L_MISS, L_MIN)
        expect.append(x)
    torch.testing.assert_close(states[:, i0, j0], torch.tensor(expect, dtype=torch.float64), rtol=0, atol=1e-12)
    p = predict_from_states(states)
    assert float(p[0, i, j]) == 0.5 and float(p[1, i, j]) == pytest.approx(0.7, abs=1e-12)
    # insertPointCloud mode: one update per (scan, cell): the start cell gets one miss per scan.
    s2 = octomap_states(scans, window_indices(scans.t, 1.0), grid, model, mode="scan")
    assert float(s2[0, i0, j0]) == pytest.approx(L_MISS, abs=1e-12)


def test_ray_events_sum_to_the_window_grids(seed):
    g = torch.Generator().manual_seed(seed)
    n, B = 10, 7
    pose = torch.cat([torch.rand(n, 2, generator=g, dtype=torch.float64) * 2.0 - 1.0,
                      torch.rand(n, 1, generator=g, dtype=torch.float64) * 6.0], dim=1)
    ranges = torch.rand(n, B, generator=g, dtype=torch.float64) * 4.0 + 0.2
    ranges[0, 0] = 50.0  # a no-return beam
    scans = LaserScans(t=torch.arange(n, dtype=torch.float64), pose=pose, ranges=ranges,
                       angles=carmen_beam_angles(B), max_reading=50.0)
    grid = Grid.covering(-5.0, -5.0, 5.0, 5.0, 0.25)
    model = lidar_beam_model(max_range=3.0)
    for rule in ("end", "entry"):
        L, _ = build_window_grids(scans, [torch.arange(n)], grid, model, hit_rule=rule)
        cell, is_hit, scan = ray_events(grid, pose, ranges, scans.angles, model, hit_rule=rule)
        assert bool((scan.diff() >= 0).all())  # ordered by scan
        d = torch.where(is_hit, torch.tensor(model.log_odds_hit), torch.tensor(model.log_odds_pass))
        summed = torch.zeros(grid.n_cells, dtype=torch.float64).index_add_(0, cell, d).view(grid.shape)
        torch.testing.assert_close(summed, L[0], rtol=0, atol=1e-10)
        # Without bounds the clamped update is the plain sum.
        free = clamped_updates(torch.zeros(grid.n_cells, dtype=torch.float64), cell, d, -1e9, 1e9)
        torch.testing.assert_close(free.view(grid.shape), L[0], rtol=0, atol=1e-10)


# --------------------------------------------------------------------------------------
# IMAC
# --------------------------------------------------------------------------------------
def test_imac_counts_and_rates_by_hand():
    # One cell: o = F F O O F - O  (- = unobserved): transitions F->F, F->O, O->O, O->F; the
    # pairs around the gap are not consecutive observations and do not count.
    L = torch.tensor([-3.0, -3.0, 3.0, 3.0, -3.0, 0.0, 3.0], dtype=torch.float64).reshape(7, 1, 1)
    o = observed_states(L, 2.0)
    assert o.reshape(-1).tolist() == [0, 0, 1, 1, 0, -1, 1]
    le, lx, c = imac_rates(o, prior_entry=(1.0, 2.0), prior_exit=(0.5, 0.5))
    assert [int(c[k]) for k in ("fo", "ff", "of", "oo")] == [1, 1, 1, 1]
    assert float(le) == pytest.approx((1 + 1) / (2 + 3), abs=1e-15)
    assert float(lx) == pytest.approx((1 + 0.5) / (2 + 1), abs=1e-15)


def test_predict_imac_one_step_by_hand():
    L = torch.tensor([-3.0, 4.0, 0.0], dtype=torch.float64).reshape(3, 1, 1)
    p = predict_imac(L, threshold=2.0, prior_entry=(1.0, 1.0), prior_exit=(1.0, 1.0)).reshape(-1)
    sig = lambda x: 1.0 / (1.0 + math.exp(-x))  # noqa: E731
    # t = 0: 1/2. After step 0 (free, no transition yet): rates 1/2, 1/2 -> p = 1/2 whatever the belief.
    assert float(p[0]) == 0.5 and float(p[1]) == pytest.approx(0.5, abs=1e-15)
    # After step 1: transition F -> O counted: lam_e = 2/3, lam_x = 1/2; belief sigmoid(logit 1/2 + 4).
    b = sig(4.0)
    assert float(p[2]) == pytest.approx(b * 0.5 + (1 - b) * 2 / 3, abs=1e-14)


# --------------------------------------------------------------------------------------
# FreMEn
# --------------------------------------------------------------------------------------
def test_fremen_recovers_a_pure_sinusoid():
    # s(t) = 0.5 + 0.4 cos(2 pi t / 6 + 0.7) sampled at t = 0..23 (4 whole periods of 6 steps):
    # on the candidate grid (24 / 4 = 6), so one component reproduces it exactly.
    T, period, phase = 24, 6.0, 0.7
    t = torch.arange(T, dtype=torch.float64)
    s = 0.5 + 0.4 * torch.cos(2 * math.pi * t / period + phase)
    periods, note = fremen_periods(T)
    assert 6.0 in periods and note is None
    # fremen_fit takes binary observations; feed the probabilities through a float path:
    # a fractional "state" is what FreMEn's update accumulates, so fit by hand-built arrays.
    obs = torch.ones(T, 1, dtype=torch.int8)  # all observed
    model = fremen_fit(obs, periods, order=1)  # constant signal: no component
    assert float(model["amp"].abs().max()) == pytest.approx(0.0, abs=1e-12)
    from torchmap.evaluation import baselines

    m = baselines._fremen_fit_values(s.reshape(T, 1), torch.ones(T, 1, dtype=torch.bool), periods, order=1)
    assert float(m["alpha0"]) == pytest.approx(0.5, abs=1e-12)
    assert float(m["amp"][0]) == pytest.approx(0.4, abs=1e-12)
    assert float(m["omega"][0]) == pytest.approx(2 * math.pi / period, abs=1e-12)
    assert float(m["phase"][0]) == pytest.approx(phase, abs=1e-12)
    for tt in (24.0, 30.5, 100.0):  # extrapolates the cycle
        want = 0.5 + 0.4 * math.cos(2 * math.pi * tt / period + phase)
        assert float(fremen_predict(m, tt)) == pytest.approx(want, abs=1e-12)


def test_fremen_binary_square_wave_and_the_few_periods_note():
    # A door open 3 steps, closed 3 steps: the strongest component has period 6.
    T = 24
    L = torch.tensor([3.0 if (t // 3) % 2 == 0 else -3.0 for t in range(T)], dtype=torch.float64).reshape(T, 1, 1)
    p, note = predict_fremen(L, periods_from=T, order=1, prior=0.0, p_floor=0.0)
    assert note is None
    m = fremen_fit(observed_states(L, 2.0), fremen_periods(T)[0], order=1)
    assert float(2 * math.pi / m["omega"][0]) == pytest.approx(6.0, abs=1e-12)
    # Square wave of amplitude 1/2: fundamental amplitude (4 / pi) (1/2) ... sampled: 2/3 exactly
    # for 3-on/3-off (the DFT bin of a 6-sample square wave).
    assert float(m["amp"][0]) == pytest.approx(2.0 / 3.0, abs=1e-12)
    assert fremen_periods(3)[1] is not None and "mean" in fremen_periods(3)[1]
    assert fremen_periods(5)[1] is not None and "only 2 candidate periods" in fremen_periods(5)[1]
    assert fremen_periods(5)[0] == [5.0, 2.5]


# --------------------------------------------------------------------------------------
# Forgetting
# --------------------------------------------------------------------------------------
def test_forgetting_weights_and_predictions_by_hand():
    torch.testing.assert_close(forgetting_weights(4, 0.5), torch.tensor([0.125, 0.25, 0.5, 1.0], dtype=torch.float64),
                               rtol=0, atol=0)
    L = torch.tensor([2.0, -1.0, 4.0, 0.5], dtype=torch.float64).reshape(4, 1, 1)
    p = predict_forgetting(L, 0.5).reshape(-1)
    want = [0.0, 2.0, 0.5 * 2.0 - 1.0, 0.25 * 2.0 - 0.5 + 4.0]
    torch.testing.assert_close(p, torch.sigmoid(torch.tensor(want, dtype=torch.float64)), rtol=0, atol=1e-15)
    # lam = 1 is the static grid.
    torch.testing.assert_close(predict_forgetting(L, 1.0).reshape(-1),
                               torch.sigmoid(torch.tensor([0.0, 2.0, 1.0, 5.0], dtype=torch.float64)), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="lam"):
        predict_forgetting(L, 0.0)
