"""Tests of torchmap.sensing.forward_model and torchmap.inference.forward_sweeps (the forward beam model).

Oracles that share no code with the module: numerical integration of the reading density,
brute-force enumeration of every joint state of a short ray (the mean-field messages are
conditional expectations of the exact log-likelihood; the mean-field bound lies below the
exact log marginal likelihood of a small two-step problem, enumerated over all 2^6 paths, and
equals it when the cells decouple), a hand-made 1-D corridor with a known wall and known range
noise (the learned noise within its sampling error, the hits in front of the wall given to the
wall), and small 2-D scenes: a static one seen from jittered poses comes out static, a box that
switches every step comes out high dynamic with free neighbours.
"""

import itertools
import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

from torchmap.model import hmm
from torchmap.model.dynmap import FREE, HIGH_DYNAMIC, LOW_DYNAMIC, OCCUPIED
from torchmap.inference.fit import fit_map
from torchmap.model.evidence import Evidence
from torchmap.inference.forward_sweeps import ForwardSweeps
from torchmap.sensing.forward_model import (ForwardParams, Rays, log_reading_density, ray_messages, trace_rays,
                                    update_parameters)
from torchmap.model.grid import Grid

MEANS = dict(mean_a11=0.5, mean_a22=0.5)


def one_ray(d0, d1, reading, *, step=0, no_return=False, cells=None, max_range=20.0):
    d0 = torch.as_tensor(d0, dtype=torch.float64)
    n = d0.numel()
    return Rays(step=torch.tensor([step]), reading=torch.tensor([float(reading)], dtype=torch.float64),
                no_return=torch.tensor([no_return]), offsets=torch.tensor([0, n]),
                cell=torch.arange(n) if cells is None else torch.as_tensor(cells),
                d0=d0, d1=torch.as_tensor(d1, dtype=torch.float64), max_range=max_range)


# --------------------------------------------------------------------------------------
# The reading density
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("r,d0,d1,sigma", [(3.3, 3.0, 4.0, 0.4), (2.0, 3.0, 4.0, 0.3), (9.0, 3.0, 4.0, 0.5),
                                           (3.5, 3.0, 3.0 + 1e-12, 0.2)])
def test_chord_density_is_the_uniform_normal_convolution(r, d0, d1, sigma):
    # the density of U(d0, d1) + N(0, sigma^2) at r, by quadrature
    if d1 - d0 < 1e-9:
        want = stats.norm.pdf(r, d0, sigma)
    else:
        want = integrate.quad(lambda x: stats.norm.pdf(r - x, 0.0, sigma), d0, d1, epsabs=1e-14)[0] / (d1 - d0)
    got = math.exp(float(log_reading_density(torch.tensor(r), torch.tensor(d0), torch.tensor(d1), sigma, "chord")))
    assert got == pytest.approx(want, rel=1e-9, abs=1e-300)


def test_entry_density_is_normal_and_tails_stay_finite():
    r = torch.tensor([5.0, 5.0 + 40.0])
    got = log_reading_density(r, torch.tensor(5.0), torch.tensor(6.0), torch.tensor(0.5), "entry")
    torch.testing.assert_close(got, torch.tensor(stats.norm.logpdf(r.numpy(), 5.0, 0.5)), rtol=1e-12, atol=1e-12)
    far = log_reading_density(torch.tensor(60.0), torch.tensor(3.0), torch.tensor(4.0), 0.3, "chord")
    assert torch.isfinite(far) and far < -1e4


# --------------------------------------------------------------------------------------
# Messages against brute-force enumeration
# --------------------------------------------------------------------------------------
def exact_log_p(r, m, d0, d1, p: ForwardParams, surface, max_range=20.0):  # noqa: PLR0913
    """log p(r | joint state m) of one finite reading, written out from the model's definition."""
    f = [math.exp(float(log_reading_density(torch.tensor(r), torch.tensor(a), torch.tensor(b),
                                            p.noise_sd(torch.tensor(r)), surface))) for a, b in zip(d0, d1)]
    q = [p.q_occ if occ else p.q_free for occ in m]
    total, transmit = 0.0, 1.0
    for j in range(len(m)):
        total += transmit * q[j] * f[j]
        transmit *= 1.0 - q[j]
    return math.log(p.eps / max_range + (1.0 - p.eps) * total)


def brute_messages(r, mu, d0, d1, p, surface):
    """E over the other cells (independent, p(occupied) = mu) of log p(r | m_c = s, m_-c), per cell and state."""
    K = len(mu)
    out = np.zeros((K, 2))
    for c in range(K):
        for s, occ in ((0, True), (1, False)):
            for m in itertools.product([True, False], repeat=K):
                if m[c] != occ:
                    continue
                w = np.prod([mu[i] if m[i] else 1.0 - mu[i] for i in range(K) if i != c])
                out[c, s] += w * exact_log_p(r, m, d0, d1, p, surface)
    return out


@pytest.mark.parametrize("surface", ["entry", "chord"])
@pytest.mark.parametrize("reading", [1.3, 1.97, 1.55])
def test_window_messages_equal_enumeration(seed, surface, reading):
    # a reading in cell 1 of a 5-cell ray: the window (from the cell before the reading's) holds
    # every cell, and the messages are exact expectations
    mu = torch.rand(5).tolist()
    d0 = [0.0, 1.0, 2.0, 3.0, 4.0]
    d1 = [1.0, 2.0, 3.0, 4.0, 5.0]
    p = ForwardParams(q_occ=0.6, q_free=0.05, sigma=0.4, sigma_rel=0.05, eps=0.02)
    msg = ray_messages(one_ray(d0, d1, reading), torch.tensor([mu]), p, window=5, reach=50.0, surface=surface,
                       min_responsibility=0.0)
    want = brute_messages(reading, mu, d0, d1, p, surface)
    torch.testing.assert_close(msg.e_occ, torch.tensor(want[:, 0]), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(msg.e_free, torch.tensor(want[:, 1]), rtol=1e-10, atol=1e-10)
    # the data term is E over all cells of the exact log-likelihood
    exp_ll = sum(np.prod([mu[i] if m[i] else 1 - mu[i] for i in range(5)]) * exact_log_p(reading, m, d0, d1, p, surface)
                 for m in itertools.product([True, False], repeat=5))
    assert msg.expected_loglik == pytest.approx(exp_ll, rel=1e-10)


def test_prefix_cells_are_exact_without_junk(seed):
    # cells far before the reading enter through their expected log transmission: exact when
    # eps -> 0 (log p is then their sum of log(1 - q) plus the window's term)
    mu = torch.rand(8).tolist()
    d0 = [float(k) for k in range(8)]
    d1 = [float(k + 1) for k in range(8)]
    p = ForwardParams(q_occ=0.6, q_free=0.05, sigma=0.2, eps=1e-12)
    msg = ray_messages(one_ray(d0, d1, 6.4), torch.tensor([mu]), p, window=3, reach=5.0, surface="entry",
                       min_responsibility=0.0)
    want = brute_messages(6.4, mu, d0, d1, p, "entry")
    # cells 5, 6, 7 form the window (within 5 sigma of the reading); 0-4 the prefix (their
    # densities at the reading are below 1e-30)
    torch.testing.assert_close(msg.e_occ, torch.tensor(want[:, 0]), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(msg.e_free, torch.tensor(want[:, 1]), rtol=1e-9, atol=1e-9)
    # with a 3-sigma band cell 7 is not observed by the reading (its entry is 3 sigma past it)
    narrow = ray_messages(one_ray(d0, d1, 6.4), torch.tensor([mu]), p, window=3, reach=3.0, surface="entry")
    assert not bool(narrow.seen[7]) and bool(narrow.seen[:7].all())


def test_no_return_is_a_pass_through_every_cell():
    p = ForwardParams(q_occ=0.7, q_free=0.02, sigma=0.3, eps=0.01)
    msg = ray_messages(one_ray([0.0, 1.0, 2.0], [1.0, 2.0, 3.0], 3.0, no_return=True), torch.full((1, 3), 0.3), p)
    torch.testing.assert_close(msg.e_occ, torch.full((3,), math.log(0.3)), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(msg.e_free, torch.full((3,), math.log(0.98)), rtol=1e-12, atol=1e-12)
    assert bool(msg.seen.all())


@pytest.mark.parametrize("surface", ["entry", "chord"])
def test_a_reading_just_short_of_a_face_is_the_face_s(surface):
    # cell 3 is a face that is there (mu = 1); a reading 0.1 short of it lands in cell 2 (free)
    p = ForwardParams(q_occ=0.5, q_free=1e-6, sigma=0.3, eps=1e-3)
    mu = torch.tensor([[0.01, 0.01, 0.01, 1.0 - 1e-9, 0.5]])
    msg = ray_messages(one_ray([0.0, 1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 4.0, 5.0], 2.9), mu, p, surface=surface)
    L = msg.e_occ - msg.e_free
    # the per-cell counts would read that hit as log(q_occ / q_free) = 13.1 for cell 2
    if surface == "entry":
        # cell 2 is entered 3 sigma before the reading: the reading passed it, on its way to the face
        assert float(L[2]) == pytest.approx(math.log(0.5 / (1 - 1e-6)), abs=0.05)
    else:
        # a surface anywhere in cell 2 explains the reading better than the face's tail: a few to one
        assert 0.0 < float(L[2]) < 1.5, float(L[2])
    assert float(L[3]) > 1.0


# --------------------------------------------------------------------------------------
# The mean-field bound against the exact likelihood of a small problem
# --------------------------------------------------------------------------------------
def exact_log_marginal(rays, a11, a22, rho, p, surface, T, K):
    """log p(all readings) by enumerating every joint path of K cells over T steps."""
    total = -math.inf
    finite = ~rays.no_return
    for path in itertools.product([True, False], repeat=K * T):
        occ = np.array(path).reshape(K, T)
        lp = 0.0
        for c in range(K):
            lp += math.log(rho[c] if occ[c, 0] else 1 - rho[c])
            for t in range(1, T):
                a, b = occ[c, t - 1], occ[c, t]
                stay = a11[c] if a else a22[c]
                lp += math.log(stay if a == b else 1 - stay)
        for k in range(rays.n_rays):
            lo, hi = int(rays.offsets[k]), int(rays.offsets[k + 1])
            cells = rays.cell[lo:hi].tolist()
            t = int(rays.step[k])
            m = [bool(occ[c, t]) for c in cells]
            assert bool(finite[k])
            lp += exact_log_p(float(rays.reading[k]), m, rays.d0[lo:hi].tolist(), rays.d1[lo:hi].tolist(), p, surface,
                              rays.max_range)
        total = float(np.logaddexp(total, lp))
    return total


def mean_field_bound(rays, a11, a22, rho, p, surface, T, K, iterations=30):
    """Coordinate ascent of the structured mean-field bound; its value at the end."""
    l11 = torch.logit(torch.tensor(a11))
    l22 = torch.logit(torch.tensor(a22))
    log_a = hmm.log_transition_from_logits(l11, l22)
    r = torch.tensor(rho)
    log_init = torch.stack([torch.log(r), torch.log1p(-r)], dim=-1)
    occ = torch.full((T, K), 0.5)
    for _ in range(iterations):
        msg = ray_messages(rays, occ, p, window=5, reach=50.0, surface=surface, min_responsibility=0.0)
        e = torch.stack([msg.e_occ.reshape(T, K).T, msg.e_free.reshape(T, K).T], dim=-1)  # (K, T, 2)
        fb = hmm.forward_backward(e, log_a, log_init)
        occ = fb.gamma[..., 0].T.contiguous()
    # bound(q) = sum_c [log Z_c(e) - E_q sum_t e] + E_q log p(R | m), q the chains' posteriors under e
    msg = ray_messages(rays, occ, p, window=5, reach=50.0, surface=surface, min_responsibility=0.0)
    chain = float(fb.log_likelihood.sum() - (fb.gamma * e).sum())
    return chain + msg.expected_loglik


def two_step_problem(readings, cells_per_ray):
    """Rays of T = 2 steps over K = 3 cells: reading k of step t crosses ``cells_per_ray[k]``."""
    steps, rs, offs, cells, d0, d1 = [], [], [0], [], [], []
    for (t, r), cs in zip(readings, cells_per_ray):
        steps.append(t)
        rs.append(r)
        for j, c in enumerate(cs):
            cells.append(c)
            d0.append(float(j))
            d1.append(float(j + 1))
        offs.append(len(cells))
    return Rays(step=torch.tensor(steps), reading=torch.tensor(rs, dtype=torch.float64),
                no_return=torch.zeros(len(rs), dtype=torch.bool), offsets=torch.tensor(offs),
                cell=torch.tensor(cells), d0=torch.tensor(d0), d1=torch.tensor(d1), max_range=5.0)


@pytest.mark.parametrize("surface", ["entry", "chord"])
def test_mean_field_bound_lies_below_the_exact_likelihood(surface):
    # a 3-cell ray read twice in each of two steps: the cells are coupled through every reading
    rays = two_step_problem([(0, 1.1), (0, 2.2), (1, 0.9), (1, 2.6)], [[0, 1, 2]] * 4)
    a11, a22, rho = [0.8, 0.6, 0.9], [0.7, 0.9, 0.5], [0.3, 0.5, 0.6]
    p = ForwardParams(q_occ=0.7, q_free=0.1, sigma=0.35, eps=0.05)
    exact = exact_log_marginal(rays, a11, a22, rho, p, surface, T=2, K=3)
    bound = mean_field_bound(rays, a11, a22, rho, p, surface, T=2, K=3)
    print(f"exact {exact:.6f}, bound {bound:.6f}")
    assert bound <= exact + 1e-9
    assert bound > exact - 1.0  # and not a vacuous bound


def test_mean_field_bound_is_exact_when_cells_decouple():
    # every ray crosses one cell only: no reading couples two cells, the bound is the likelihood
    rays = two_step_problem([(0, 0.4), (0, 0.7), (1, 0.2), (0, 0.5), (1, 0.3)], [[0], [1], [1], [2], [2]])
    a11, a22, rho = [0.8, 0.6, 0.9], [0.7, 0.9, 0.5], [0.3, 0.5, 0.6]
    p = ForwardParams(q_occ=0.7, q_free=0.1, sigma=0.35, eps=0.05)
    exact = exact_log_marginal(rays, a11, a22, rho, p, "entry", T=2, K=3)
    bound = mean_field_bound(rays, a11, a22, rho, p, "entry", T=2, K=3)
    assert bound == pytest.approx(exact, abs=1e-9)


# --------------------------------------------------------------------------------------
# A 1-D corridor with a known wall and known range noise
# --------------------------------------------------------------------------------------
def corridor(seed, *, T=20, per_step=40, wall=10.0, sd=0.3, junk=0.0):
    """Rays along +x from x = 0.2 in a 1 x 20 grid; the wall's face at x = ``wall`` (cell 10)."""
    g = torch.Generator().manual_seed(seed)
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(1, 20))
    R = T * per_step
    r = wall - 0.2 + sd * torch.randn(R, generator=g)
    n_junk = int(junk * R)
    r[:n_junk] = 1.0 + 8.0 * torch.rand(n_junk, generator=g)
    sensor = torch.tensor([[0.2, 0.5, 0.0]]).expand(R, 3)
    step = torch.arange(R) // per_step
    rays = trace_rays(grid, sensor, torch.zeros(R), r, torch.zeros(R, dtype=torch.bool), step, max_range=19.0)
    return grid, rays, r


def counts_evidence(grid, rays, T):
    """The hard per-cell evidence of the entry rule (hit = cell whose entry is nearest the reading)."""
    N = grid.n_cells
    hits = torch.zeros(T * N)
    passes = torch.zeros(T * N)
    for k in range(rays.n_rays):
        lo, hi = int(rays.offsets[k]), int(rays.offsets[k + 1])
        d0 = rays.d0[lo:hi]
        j = int((d0 - rays.reading[k]).abs().argmin())
        key = int(rays.step[k]) * N + rays.cell[lo:hi]
        hits[key[j]] += 1
        passes[key[:j]] += 1
    shape = (T, *grid.shape)
    h, m = hits.reshape(shape), passes.reshape(shape)
    return Evidence(grid, h * 6.2 - m * 4.8, h, m)


def plain_fit(evidence, *, state_name="", warm=None, max_iter=None, label="", emission="learned", predict_variance=True):
    dm = fit_map(evidence, evidence.grid, solver="map", emission=emission, prior="dense", warm_start=warm,
                 max_iter=max_iter or 150, predict_variance=predict_variance, **MEANS)
    return dm, False


def test_corridor_noise_is_learned_and_short_hits_go_to_the_wall():
    seed, T = 11, 20
    grid, rays, r = corridor(seed, T=T, sd=0.3)
    hard = counts_evidence(grid, rays, T)
    assert float(hard.hits[:, 0, 9].sum()) > 10  # the entry rule gives the front cell some of the wall's readings
    sweeps = ForwardSweeps(grid, ForwardParams(sigma=0.6, eps=0.01), sweeps=4, damping=1.0, window=5, reach=3.0)
    dm, soft, _ = sweeps(plain_fit, hard, rays)
    p = sweeps.params
    # sd of the readings about the wall's face x = 10 (the sensor is at 0.2: range 9.8)
    n = rays.n_rays
    se = 0.3 / math.sqrt(2 * n)
    print(f"sigma {p.sigma:.4f} (sd at 9.8: {float(p.noise_sd(torch.tensor(9.8))):.4f}), SE {se:.4f}")
    assert float(p.noise_sd(torch.tensor(9.8))) == pytest.approx(0.3, abs=4 * se + 0.01)
    occ = sweeps.occupancy.reshape(T, 20)
    assert bool((occ[:, 9] < 0.05).all()), occ[:, 9]
    assert bool((occ[:, 10] > 0.95).all()), occ[:, 10]
    labels = dm.classify()[0]
    assert int(labels[9]) == FREE and int(labels[10]) == OCCUPIED


def test_only_the_last_sweep_fit_takes_the_full_cap_and_the_variance():
    grid, rays, _ = corridor(13, T=8, sd=0.3)
    calls = []

    def fit(evidence, **kw):
        calls.append({k: kw[k] for k in ("max_iter", "predict_variance", "emission")})
        return plain_fit(evidence, **kw)

    sweeps = ForwardSweeps(grid, ForwardParams(sigma=0.6, eps=0.01), sweeps=3, damping=1.0)
    sweeps(fit, counts_evidence(grid, rays, 8), rays, max_iter=40, inner_max_iter=7)
    # the counts fit that gives the first beliefs, then one fit per sweep
    assert [c["max_iter"] for c in calls] == [40, 7, 7, 40]
    assert [c["predict_variance"] for c in calls] == [False, False, False, True]
    assert [c["emission"] for c in calls] == ["learned", "paper", "paper", "paper"]


def test_corridor_junk_share_is_learned():
    seed, T = 12, 20
    grid, rays, r = corridor(seed, T=T, sd=0.3, junk=0.05)
    sweeps = ForwardSweeps(grid, ForwardParams(sigma=0.5, eps=0.01), sweeps=4, damping=1.0)
    dm, soft, _ = sweeps(plain_fit, counts_evidence(grid, rays, T), rays)
    # 5 % junk readings spread over cells 1..9, which every other ray passes. A junk reading and
    # a spurious return from free space (q_free) explain them alike; together they are the 5 %
    msg = ray_messages(rays, sweeps.occupancy, sweeps.params)
    spurious = (msg.stats["junk"] + float(msg.stats["stops"][1])) / rays.n_rays
    se = math.sqrt(0.05 * 0.95 / rays.n_rays)
    print(f"eps {sweeps.params.eps:.4f}, q_free {sweeps.params.q_free:.2e}, spurious share {spurious:.4f}")
    assert spurious == pytest.approx(0.05, abs=4 * se)
    labels = dm.classify()[0]
    assert bool((labels[1:10] == FREE).all()) and int(labels[10]) == OCCUPIED, labels


# --------------------------------------------------------------------------------------
# Small 2-D scenes
# --------------------------------------------------------------------------------------
def scene(seed, *, toggling: bool, T=30, scans=12, beams=36, jitter=0.15):
    """A 24 x 24 room (cells of 1) with a wall block and a 3 x 3 box; readings by exact ray
    casting from random poses in the free middle, mapped at poses jittered by ``jitter``."""
    g = torch.Generator().manual_seed(seed)
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(24, 24))
    walls = [(0.0, 0.0, 24.0, 2.0), (0.0, 22.0, 24.0, 24.0), (0.0, 0.0, 2.0, 24.0), (22.0, 0.0, 24.0, 24.0)]
    box = (15.0, 15.0, 18.0, 18.0)
    present = [(t % 2 == 0) if toggling else True for t in range(T)]
    angles = torch.linspace(-math.pi, math.pi, beams + 1)[:-1]
    sensors, angs, rs, steps = [], [], [], []
    for t in range(T):
        xy = 5.0 + 6.0 * torch.rand(scans, 2, generator=g)
        for k in range(scans):
            x, y = float(xy[k, 0]), float(xy[k, 1])
            for a in angles.tolist():
                dx, dy = math.cos(a), math.sin(a)
                best = 30.0
                for (x0, y0, x1, y1) in walls + ([box] if present[t] else []):
                    # slab intersection of the ray with the rectangle
                    tmin, tmax = -math.inf, math.inf
                    for o, d, lo, hi in ((x, dx, x0, x1), (y, dy, y0, y1)):
                        if abs(d) < 1e-12:
                            if not lo <= o <= hi:
                                tmin, tmax = math.inf, -math.inf
                        else:
                            t0, t1 = (lo - o) / d, (hi - o) / d
                            tmin, tmax = max(tmin, min(t0, t1)), min(tmax, max(t0, t1))
                    if tmax >= max(tmin, 0.0):
                        best = min(best, max(tmin, 0.0))
                sensors.append((x, y, 0.0))
                angs.append(a)
                rs.append(best)
                steps.append(t)
    R = len(rs)
    r = torch.tensor(rs) + 0.05 * torch.randn(R, generator=g)
    sensor = torch.tensor(sensors)
    # each scan mapped at a pose off by a shared jitter (the same error for all its beams)
    scan_err = jitter * torch.randn(T * scans, 2, generator=g)
    sensor[:, :2] += scan_err.repeat_interleave(beams, dim=0)
    no_return = r >= 20.0
    r = torch.where(no_return, torch.full_like(r, 20.0), r)
    rays = trace_rays(grid, sensor, torch.tensor(angs), r, no_return, torch.tensor(steps), max_range=20.0)
    labels = torch.zeros(24, 24, dtype=torch.int64)
    for (x0, y0, x1, y1) in walls:
        labels[int(y0):int(y1), int(x0):int(x1)] = OCCUPIED
    labels[15:18, 15:18] = HIGH_DYNAMIC if toggling else OCCUPIED
    return grid, rays, labels, T


def scene_fit(grid, rays, T):
    hard = counts_evidence(grid, rays, T)
    sweeps = ForwardSweeps(grid, ForwardParams(sigma=0.3, eps=0.01), sweeps=3, damping=0.5)
    dm, soft, _ = sweeps(plain_fit, hard, rays)
    return dm, hard


def test_static_scene_with_pose_jitter_is_static():
    grid, rays, truth, T = scene(21, toggling=False)
    dm, hard = scene_fit(grid, rays, T)
    labels = dm.classify()
    observed = dm.observed
    dynamic = observed & ((labels == LOW_DYNAMIC) | (labels == HIGH_DYNAMIC))
    print(f"dynamic cells: {int(dynamic.sum())} of {int(observed.sum())} observed")
    assert int(dynamic.sum()) == 0
    free_seen = observed & (truth == FREE)
    assert float((labels[free_seen] == FREE).double().mean()) > 0.99


def test_a_box_switching_every_step_is_high_dynamic_and_its_neighbours_free():
    grid, rays, truth, T = scene(22, toggling=True)
    dm, hard = scene_fit(grid, rays, T)
    labels = dm.classify()
    # the box's faces the sensors see (they stay below and left of it): the rest of the box is
    # only ever seen while it is away
    faces = torch.zeros(24, 24, dtype=torch.bool)
    faces[15:18, 15] = faces[15, 15:18] = True
    assert float((labels[faces] == HIGH_DYNAMIC).double().mean()) >= 0.75, labels[14:19, 14:19]
    ring = torch.zeros(24, 24, dtype=torch.bool)
    ring[14:19, 14:19] = True
    ring[15:18, 15:18] = False
    assert float((labels[ring & dm.observed] == FREE).double().mean()) >= 0.9, labels[13:20, 13:20]


def test_update_parameters_keeps_rates_ordered_and_in_range():
    grid, rays, r = corridor(3, T=4, per_step=10)
    msg = ray_messages(rays, torch.full((4, 20), 0.5), ForwardParams())
    p = update_parameters(msg, ForwardParams(), resolution=1.0)
    assert 0.0 < p.q_free < p.q_occ < 1.0 and 0.0 < p.eps <= 0.5 and p.sigma > 0
    with pytest.raises(ValueError, match="q_free < q_occ"):
        ForwardParams(q_occ=0.1, q_free=0.2)
    with pytest.raises(ValueError, match="sweeps"):
        ForwardSweeps(grid, ForwardParams(), sweeps=0)
