"""Tests of torchmap.model.emission and fit_map(emission=...): learned hit rates against data drawn
from the model (within stated sampling standard errors), the closed-form M-step against a
numerical maximiser (scipy), the paper's rates, counts_fixed, the solvers' monotone objective,
EM and MAP at one optimum, resume, and bad input.

Model (emission.py): state 0 = occupied, 1 = free; a cell of class k in state s turns each of
its n_t readings into a hit with probability q_{k,s}; hits h_t ~ Binomial(n_t, q_{k,s_t}).

Standard error of a learned rate. With the state paths known, the complete-data MLE of
q_s is H_s / N_s (H_s hits among the N_s readings taken while a chain of the class was in
state s); given the paths it is a binomial proportion, so SE_s = sqrt(q_s (1 - q_s) / N_s).
The learned q uses inferred states, whose extra (missing-information) variance is small here
because 4 readings a step separate the states well: we check |q - q_true| < 4 SE and, for the
part due to inferring the states, |q - q_complete_data| < 2 SE (measured: < 1.3 SE over 12
simulated data sets, < 1.0 SE for the seeds used here)."""

import math
import warnings
from fractions import Fraction

import numpy as np
import pytest
import torch
from scipy import optimize, stats
from torch.nn.functional import logsigmoid

from torchmap.model import hmm
from torchmap.model.emission import EMISSIONS, FixedLogOdds, LearnedHitRate, paper_hit_rates
from torchmap.inference.fit import fit_map
from torchmap.model.evidence import Evidence
from torchmap.model.grid import Grid
from torchmap.inference.monitor import ObjectiveDecreaseWarning

torch.set_num_threads(1)

HIT = math.log(0.998 / 0.002)  # the paper's per-hit log-odds
PASS = math.log(0.008 / 0.992)  # the paper's per-pass log-odds
MEANS = dict(mean_a11=0.5, mean_a22=0.5)


# --------------------------------------------------------------------------------------
# Data drawn from the model
# --------------------------------------------------------------------------------------
def simulate(seed, side=10, T=40, a11=0.8, a22=0.9, q_occ=0.7, q_free=0.05, readings=("poisson", 4.0)):
    """side x side independent two-state chains (stationary start), T steps each.

    q_occ / q_free: floats or (side, side) per-cell rates. readings: ("poisson", mean) or
    ("fixed", n) readings per cell and step. Returns (evidence, grid, states (n, T) int64,
    readings N (n, T), hits h (n, T)); the evidence's log-odds are the paper's h HIT + m PASS."""
    g = torch.Generator().manual_seed(seed)
    n = side * side
    p_occ = (1 - a22) / ((1 - a11) + (1 - a22))
    s = torch.empty(n, T, dtype=torch.int64)
    s[:, 0] = (torch.rand(n, generator=g, dtype=torch.float64) >= p_occ).long()
    stay = torch.tensor([a11, a22], dtype=torch.float64)
    for t in range(1, T):
        u = torch.rand(n, generator=g, dtype=torch.float64)
        s[:, t] = torch.where(u < stay[s[:, t - 1]], s[:, t - 1], 1 - s[:, t - 1])
    kind, value = readings
    if kind == "poisson":
        N = torch.poisson(torch.full((n, T), float(value), dtype=torch.float64), generator=g)
    else:
        N = torch.full((n, T), float(value), dtype=torch.float64)
    qo = torch.as_tensor(q_occ, dtype=torch.float64).expand(side, side).reshape(n, 1)
    qf = torch.as_tensor(q_free, dtype=torch.float64).expand(side, side).reshape(n, 1)
    q = torch.where(s == 0, qo, qf)
    h = torch.binomial(N, q, generator=g)
    m = N - h
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(side, side))
    steps = lambda x: x.T.reshape(T, side, side).contiguous()  # noqa: E731
    ev = Evidence(grid, steps(h * HIT + m * PASS), steps(h), steps(m), {"source": f"simulate({seed})"})
    return ev, grid, s, N, h


def _complete_data(states, N, h, cells=None):
    """(q_cd (2,), N_s (2,)) from the true state paths: hits / readings per state."""
    if cells is not None:
        states, N, h = states[cells], N[cells], h[cells]
    out_q, out_n = [], []
    for st in (0, 1):
        sel = (states == st).double()
        n_s = float((N * sel).sum())
        out_q.append(float((h * sel).sum()) / n_s)
        out_n.append(n_s)
    return out_q, out_n


def _check_rates(seed, label, q_hat, q_true, q_cd, n_s):
    for st, name in ((0, "q_occ"), (1, "q_free")):
        se = math.sqrt(q_true[st] * (1 - q_true[st]) / n_s[st])
        z_true = (q_hat[st] - q_true[st]) / se
        z_cd = (q_hat[st] - q_cd[st]) / se
        msg = (f"seed {seed}, {label}: {name} = {q_hat[st]:.5f}, true {q_true[st]}, complete-data {q_cd[st]:.5f}, "
               f"SE {se:.5f} (N = {n_s[st]:.0f}): z = {z_true:.2f}, z_cd = {z_cd:.2f}")
        print(msg)
        assert abs(z_true) < 4.0, msg
        assert abs(z_cd) < 2.0, msg


def _rates(dm, k=0):
    e = dm.meta["emission"]
    return [e["q_occ"][k], e["q_free"][k]]


def _objective(dm):
    (solver,) = [k for k in ("em", "map", "independent") if k in dm.history]
    return dm.history[solver]["history"][-1]


# --------------------------------------------------------------------------------------
# Learned rates recover the truth
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("readings", [("poisson", 4.0), ("fixed", 4)])
@pytest.mark.parametrize("seed", [7, 8])
def test_learned_rates_recover_the_truth_independent(seed, readings):
    ev, grid, s, N, h = simulate(seed, readings=readings)
    dm = fit_map(ev, grid, solver="independent", emission="learned", **MEANS)
    q_cd, n_s = _complete_data(s, N, h)
    _check_rates(seed, f"independent, {readings}", _rates(dm), [0.7, 0.05], q_cd, n_s)
    assert dm.meta["converged"] and dm.meta["emission"]["name"] == "learned"


@pytest.mark.parametrize("solver,max_iter", [("em", 30), ("map", 100)])
def test_learned_rates_recover_the_truth_grf_solvers(solver, max_iter):
    # Iteration caps keep the test fast; the rates have settled by then (measured: the
    # rates at the cap and at convergence differ by < 0.1 SE).
    seed = 9
    ev, grid, s, N, h = simulate(seed)
    dm = fit_map(ev, grid, solver=solver, emission="learned", max_iter=max_iter, **MEANS)
    q_cd, n_s = _complete_data(s, N, h)
    _check_rates(seed, solver, _rates(dm), [0.7, 0.05], q_cd, n_s)
    # the chains' parameters come out near the truth too (a loose check: GRF-pooled)
    assert abs(float(dm.a11.median()) - 0.8) < 0.06 and abs(float(dm.a22.median()) - 0.9) < 0.04, (
        f"seed {seed}: a11 median {float(dm.a11.median()):.3f}, a22 median {float(dm.a22.median()):.3f}")


def test_two_emission_classes_are_learned_separately():
    seed = 10
    side = 10
    classes = torch.zeros(side, side, dtype=torch.int64)
    classes[:, side // 2 :] = 1
    q_occ = torch.where(classes == 0, 0.7, 0.55)
    q_free = torch.where(classes == 0, 0.05, 0.02)
    ev, grid, s, N, h = simulate(seed, T=60, q_occ=q_occ, q_free=q_free)
    dm = fit_map(ev, grid, solver="independent", emission="learned", emission_options={"classes": classes}, **MEANS)
    assert dm.meta["emission"]["n_classes"] == 2
    flat = classes.reshape(-1)
    for k, truth in ((0, [0.7, 0.05]), (1, [0.55, 0.02])):
        q_cd, n_s = _complete_data(s, N, h, cells=flat == k)
        _check_rates(seed, f"class {k}", _rates(dm, k), truth, q_cd, n_s)


# --------------------------------------------------------------------------------------
# The objective never decreases
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("solver,max_iter,options", [("independent", 200, {}), ("em", 40, {}), ("map", 120, {}),
                                                     ("map", 120, {"keep_curvature": False})])
def test_objective_history_never_decreases(solver, max_iter, options):
    seed = 11
    ev, grid, *_ = simulate(seed, side=4, T=30)
    opts = {"prior_occ": (3.0, 2.0), "prior_free": (1.5, 20.0), "init": (0.6, 0.02)}  # informative Beta priors
    with warnings.catch_warnings():
        warnings.simplefilter("error", ObjectiveDecreaseWarning)
        dm = fit_map(ev, grid, solver=solver, emission="learned", emission_options=opts, max_iter=max_iter,
                     options=options, **MEANS)
    hist = np.array(dm.history[solver]["history"])
    steps = np.diff(hist)
    print(f"seed {seed}, {solver}: {len(hist)} values, smallest step {steps.min():.3e}")
    assert len(hist) >= 10
    assert steps.min() >= -1e-10 * abs(hist[-1]), f"seed {seed}, {solver}: objective fell by {-steps.min():.3e}"
    assert dm.history[solver]["n_wrong_way"] == 0
    assert len(dm.meta["emission"]["history"]) > 2  # the rates were updated


# --------------------------------------------------------------------------------------
# EM and MAP: one optimum
# --------------------------------------------------------------------------------------
def _em_optimum(seed):
    ev, grid, *_ = simulate(seed, side=3, T=30)
    em = fit_map(ev, grid, solver="em", emission="learned", max_iter=500, **MEANS)
    assert em.meta["converged"], f"seed {seed}: EM did not converge"
    return ev, grid, em


def test_em_optimum_is_a_fixed_point_of_both_blocks_and_map_agrees_there():
    """EM with the learned emission converges (measured: 13 iterations). At its optimum
    (1) the closed-form emission update leaves the rates where they are (measured change
    1.5e-7, EM's tol stops it while the rates still creep; tolerance 1e-6, 1e-4 SE), and (2) MAP's LBFGS with the emission held at those rates reaches the same
    log posterior (measured: within 6e-9 absolute = 1.5e-11 relative) and the same a11 / a22
    logits (measured: within 2e-4); tolerances 1e-10 relative and 2e-3 logit."""
    seed = 12
    ev, grid, em = _em_optimum(seed)
    q = _rates(em)
    # (1) one more emission M-step from EM's own posterior
    obs = em.observed.reshape(-1)
    T = ev.T
    hits = ev.hits.reshape(T, -1)[:, obs].T
    passes = ev.passes.reshape(T, -1)[:, obs].T
    model = LearnedHitRate(hits, passes, init=tuple(q))
    log_a = hmm.log_transition_from_logits(em.logit_a11.reshape(-1)[obs], em.logit_a22.reshape(-1)[obs])
    rho = em.rho.reshape(-1)[obs]
    log_init = torch.stack([torch.log(rho), torch.log1p(-rho)], -1)
    fb = hmm.forward_backward(model.log_emission(), log_a, log_init)
    model.update(fb.gamma[..., 0])
    change = float((model.q[0] - torch.tensor(q)).abs().max())
    assert change < 1e-6, f"seed {seed}: the rates moved by {change:.3e} at EM's optimum"
    # (2) MAP with the rates fixed at EM's
    mp = fit_map(ev, grid, solver="map", emission="counts_fixed", emission_options={"init": tuple(q)}, max_iter=1000,
                 tol=1e-12, **MEANS)  # run to the optimum (the default stops at 150 iterations / 1e-8)
    f_em, f_map = _objective(em), _objective(mp)
    print(f"seed {seed}: F_em = {f_em:.12f}, F_map = {f_map:.12f}, rate change {change:.2e}")
    assert abs(f_map - f_em) <= 1e-10 * abs(f_em), f"seed {seed}: F_em {f_em!r} vs F_map {f_map!r}"
    torch.testing.assert_close(mp.logit_a11, em.logit_a11, rtol=0, atol=2e-3, msg=f"seed {seed}")
    torch.testing.assert_close(mp.logit_a22, em.logit_a22, rtol=0, atol=2e-3, msg=f"seed {seed}")


@pytest.mark.parametrize("keep_curvature", [True, False])  # LBFGS's pairs kept across emission updates, or restarted
def test_map_with_learned_emission_reaches_the_em_optimum(keep_curvature):
    seed = 12
    ev, grid, em = _em_optimum(seed)
    mp = fit_map(ev, grid, solver="map", emission="learned", max_iter=300, options={"keep_curvature": keep_curvature},
                 **MEANS)
    f_em, f_map = _objective(em), _objective(mp)
    assert abs(f_map - f_em) <= 1e-6 * abs(f_em), f"seed {seed}: F_em {f_em!r}, F_map {f_map!r}"
    torch.testing.assert_close(mp.logit_a11, em.logit_a11, rtol=0, atol=1e-2)


def test_map_converged_flag_means_the_learned_rates_are_at_their_optimum():
    seed = 12
    ev, grid, em = _em_optimum(seed)
    mp = fit_map(ev, grid, solver="map", emission="learned", max_iter=400, options={"emission_every": 100}, **MEANS)
    if mp.meta["converged"]:
        assert len(mp.meta["emission"]["history"]) > 1, "converged without a single emission update"
        assert abs(_objective(mp) - _objective(em)) <= 1e-6 * abs(_objective(em)), (
            f"seed {seed}: converged at F = {_objective(mp)!r}, EM's optimum {_objective(em)!r}")


# --------------------------------------------------------------------------------------
# The closed-form M-step, the likelihood and the prior
# --------------------------------------------------------------------------------------
def test_update_equals_numerical_maximiser_of_expected_log_posterior():
    seed = 13
    g = torch.Generator().manual_seed(seed)
    n, T = 9, 6
    hits = torch.poisson(torch.full((n, T), 1.2), generator=g) * torch.rand(n, T, generator=g)  # pose-weighted
    passes = torch.poisson(torch.full((n, T), 2.5), generator=g) * torch.rand(n, T, generator=g)
    classes = torch.tensor([0, 0, 1, 1, 1, 0, 1, 2, 2])
    hits[classes == 2] = 0.0  # class 2: no reading at all
    passes[classes == 2] = 0.0
    gamma = torch.rand(n, T, generator=g)
    prior_occ, prior_free = (2.5, 1.5), (1.2, 30.0)
    model = LearnedHitRate(hits, passes, classes, init=(0.6, 0.1), prior_occ=prior_occ, prior_free=prior_free)
    model.update(gamma)
    got = model.q.numpy()

    def neg_q(q, k, st):
        """-(expected complete-data log-likelihood + Beta log prior) in q_{k, st}, written out."""
        w = (gamma if st == 0 else 1 - gamma)[classes == k].numpy()
        h, m = hits[classes == k].numpy(), passes[classes == k].numpy()
        a, b = (prior_occ, prior_free)[st]
        return -(np.sum(w * (h * np.log(q) + m * np.log1p(-q))) + (a - 1) * np.log(q) + (b - 1) * np.log1p(-q))

    for k in range(3):
        for st in range(2):
            res = optimize.minimize_scalar(neg_q, bounds=(1e-9, 1 - 1e-9), args=(k, st), method="bounded",
                                           options={"xatol": 1e-13, "maxiter": 2000})
            assert res.success
            assert abs(got[k, st] - res.x) < 1e-8, f"seed {seed}: class {k}, state {st}: {got[k, st]} vs {res.x}"
            # and no nearby value does better
            for d in (1e-6, -1e-6):
                assert neg_q(got[k, st], k, st) <= neg_q(got[k, st] + d, k, st)
    # class 2 saw nothing: its rates are the prior modes (a - 1) / (a + b - 2)
    assert math.isclose(got[2, 0], 1.5 / 2.0, rel_tol=1e-13) and math.isclose(got[2, 1], 0.2 / 29.2, rel_tol=1e-13)
    # a class without readings under a flat prior keeps its rates
    flat = LearnedHitRate(hits, passes, classes, init=(0.6, 0.1))
    flat.update(gamma)
    assert flat.q[2].tolist() == [0.6, 0.1]
    assert len(flat.history) == 2 and flat.history[0] == [[0.6, 0.1]] * 3


def test_log_emission_is_the_binomial_likelihood_and_log_prior_the_beta_density():
    seed = 14
    g = torch.Generator().manual_seed(seed)
    n, T = 5, 4
    N = torch.poisson(torch.full((n, T), 3.0), generator=g)
    h = torch.binomial(N, torch.full((n, T), 0.4), generator=g)
    q = (0.73, 0.04)
    model = LearnedHitRate(h, N - h, init=q, fixed=True)
    le = model.log_emission()
    assert le.shape == (n, T, 2)
    for st in range(2):  # binomial log pmf up to log C(n, h), which does not depend on the state
        ref = stats.binom.logpmf(h.numpy(), N.numpy(), q[st]) - np.log(stats.binom.pmf(h.numpy(), N.numpy(), 0.5)) \
            + N.numpy() * np.log(0.5)
        np.testing.assert_allclose(le[..., st].numpy(), ref, rtol=1e-12, atol=1e-12, err_msg=f"seed {seed}")
    # the log prior differs between two rate pairs as the Beta log densities do
    a = LearnedHitRate(h, N - h, init=(0.6, 0.1), prior_occ=(3.0, 2.0), prior_free=(1.5, 20.0))
    b = LearnedHitRate(h, N - h, init=(0.8, 0.02), prior_occ=(3.0, 2.0), prior_free=(1.5, 20.0))
    ref = (stats.beta.logpdf(0.6, 3, 2) + stats.beta.logpdf(0.1, 1.5, 20)) - (
        stats.beta.logpdf(0.8, 3, 2) + stats.beta.logpdf(0.02, 1.5, 20))
    assert math.isclose(float(a.log_prior() - b.log_prior()), ref, rel_tol=1e-12)
    assert float(LearnedHitRate(h, N - h).log_prior()) == 0.0  # flat
    # fixed: update is a no-op
    model.update(torch.rand(n, T, generator=g))
    assert model.q.tolist() == [[0.73, 0.04]] and model.state()["name"] == "counts_fixed"


def test_fixed_log_odds_is_the_papers_normalised_pair():
    L = torch.tensor([[0.0, 6.21, -4.82, 1.39], [-20.0, 30.0, 0.5, 0.0]])
    em = FixedLogOdds(L)
    le = em.log_emission()
    torch.testing.assert_close(le[..., 0], logsigmoid(L), rtol=0, atol=1e-15)
    torch.testing.assert_close(le[..., 1], logsigmoid(-L), rtol=0, atol=1e-15)
    em.update(torch.rand(2, 4))
    assert torch.equal(em.log_emission(), le) and float(em.log_prior()) == 0.0 and em.state() == {"name": "paper"}
    assert not em.learned and set(EMISSIONS) == {"paper", "learned", "counts_fixed"}


def test_paper_hit_rates_reproduce_the_papers_log_odds():
    q_o, q_f = paper_hit_rates()
    assert math.isclose(math.log(q_o / q_f), HIT, rel_tol=1e-14)
    assert math.isclose(math.log((1 - q_o) / (1 - q_f)), PASS, rel_tol=1e-14)
    # the documented values (paper_hit_rates' docstring says 0.99194; the solution is 0.991952)
    assert abs(q_o - 0.99195) < 5e-6 and abs(q_f - 0.00199) < 5e-6, (q_o, q_f)
    # exact rational solution of the two equations, from the same float inputs
    po, pf, mo, mf = (Fraction(x) for x in (0.998, 0.002, 0.008, 0.992))
    r_hit, r_pass = po / pf, mo / mf
    qf_exact = (1 - r_pass) / (r_hit - r_pass)
    assert math.isclose(q_f, float(qf_exact), rel_tol=1e-15) and math.isclose(q_o, float(r_hit * qf_exact), rel_tol=1e-15)
    # the lidar model of configs/carmen.toml
    q_o, q_f = paper_hit_rates(0.7, 0.3, 0.4, 0.6)
    assert math.isclose(math.log(q_o / q_f), math.log(0.7 / 0.3), rel_tol=1e-14)
    assert math.isclose(math.log((1 - q_o) / (1 - q_f)), math.log(0.4 / 0.6), rel_tol=1e-14)
    with pytest.raises(ValueError, match="hit favour occupied"):
        paper_hit_rates(0.3, 0.7, 0.4, 0.6)
    # per-step log-odds of the emission at the paper's rates = the paper's h HIT + m PASS
    g = torch.Generator().manual_seed(15)
    h = torch.poisson(torch.full((6, 5), 1.0), generator=g)
    m = torch.poisson(torch.full((6, 5), 3.0), generator=g) * 0.5
    le = LearnedHitRate(h, m, init=paper_hit_rates(), fixed=True).log_emission()
    torch.testing.assert_close(le[..., 0] - le[..., 1], h * HIT + m * PASS, rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("solver,atol", [("independent", 1e-10), ("em", 1e-5), ("map", 1e-9)])
def test_counts_fixed_keeps_its_rates_and_at_the_papers_rates_is_the_paper(solver, atol):
    """With the rates fixed at paper_hit_rates() the emission has the paper's per-step log-odds,
    so the posteriors, and every EM step, are the paper emission's (the two differ only by a
    per-step constant in the likelihood): same logits after the same number of iterations
    (tol = 0). Measured max logit differences after 15 iterations: independent 2e-13, map 3e-12,
    em 2.7e-6 (round-off in xi changes where an M-step's inner LBFGS stops: 1.3e-7 with plain
    EM, options={"accelerate": "none"}; SQUAREM, the default, extrapolates that difference
    along the directions in which F is flat)."""
    seed = 16
    ev, grid, *_ = simulate(seed, side=4, T=30)
    kw = dict(solver=solver, max_iter=15, tol=0.0, **MEANS)
    fixed = fit_map(ev, grid, emission="counts_fixed", emission_options={"init": paper_hit_rates()}, **kw)
    paper = fit_map(ev, grid, emission="paper", **kw)
    e = fixed.meta["emission"]
    assert e["name"] == "counts_fixed" and (e["q_occ"][0], e["q_free"][0]) == paper_hit_rates()
    assert len(e["history"]) == 1
    torch.testing.assert_close(fixed.logit_a11, paper.logit_a11, rtol=0, atol=atol, msg=f"seed {seed}")
    torch.testing.assert_close(fixed.logit_a22, paper.logit_a22, rtol=0, atol=atol, msg=f"seed {seed}")
    torch.testing.assert_close(fixed.rho, paper.rho, rtol=0, atol=1e-10, msg=f"seed {seed}")
    other = fit_map(ev, grid, emission="counts_fixed", emission_options={"init": (0.6, 0.03)}, **kw)
    assert (other.meta["emission"]["q_occ"], other.meta["emission"]["q_free"]) == ([0.6], [0.03])


# --------------------------------------------------------------------------------------
# Resume
# --------------------------------------------------------------------------------------
def test_em_resume_with_learned_emission_equals_an_uninterrupted_run():
    seed = 17
    ev, grid, *_ = simulate(seed, side=4, T=20)
    kw = dict(solver="em", emission="learned", tol=0.0, **MEANS)
    states = []
    fit_map(ev, grid, max_iter=4, callback=states.append, **kw)
    straight = fit_map(ev, grid, max_iter=8, **kw)
    for s in (states[0], states[-1]):
        resumed = fit_map(ev, grid, max_iter=8, state=s, **kw)
        assert resumed.history["em"]["history"] == straight.history["em"]["history"], f"seed {seed}"
        assert torch.equal(resumed.logit_a11, straight.logit_a11) and torch.equal(resumed.logit_a22, straight.logit_a22)
        assert torch.equal(resumed.rho, straight.rho)
        assert _rates(resumed) == _rates(straight), f"seed {seed}: {_rates(resumed)} vs {_rates(straight)}"
    assert states[0]["emission"]["q_occ"] != states[-1]["emission"]["q_occ"]  # the rates moved in between
    # a state of another emission model is refused
    bad = dict(states[-1])
    bad["emission"] = {"name": "paper"}
    with pytest.raises(ValueError, match="emission"):
        fit_map(ev, grid, max_iter=8, state=bad, **kw)


def test_callback_states_are_snapshots_of_the_emission_history():
    seed = 18
    ev, grid, *_ = simulate(seed, side=4, T=20)
    kw = dict(solver="em", emission="learned", tol=0.0, **MEANS)
    states = []
    fit_map(ev, grid, max_iter=4, callback=states.append, **kw)
    # callback k follows k + 1 emission updates: initial rates + k + 1 entries
    assert [len(s["emission"]["history"]) for s in states] == [2, 3, 4]
    resumed = fit_map(ev, grid, max_iter=8, state=states[0], **kw)
    straight = fit_map(ev, grid, max_iter=8, **kw)
    assert resumed.meta["emission"]["history"] == straight.meta["emission"]["history"]


def test_map_resume_restores_the_learned_rates():
    seed = 19
    ev, grid, *_ = simulate(seed, side=3, T=20)
    kw = dict(solver="map", emission="learned", tol=0.0, **MEANS)
    states = []
    fit_map(ev, grid, max_iter=14, callback=states.append, **kw)
    s = states[-1]
    assert len(s["emission"]["history"]) >= 2 and s["emission"]["q_occ"] != [0.5]  # updated at iteration 10
    # Two more LBFGS iterations: fewer than emission_every, so no emission update happens and the
    # rates are the state's exactly (without load_state they would be the initial (0.5, 0.01)).
    resumed = fit_map(ev, grid, max_iter=s["iteration"] + 2, state=s, **kw)
    assert _rates(resumed) == [s["emission"]["q_occ"][0], s["emission"]["q_free"][0]], f"seed {seed}"
    h = resumed.history["map"]["history"]
    assert h[: len(s["history"]["history"])] == s["history"]["history"] and h[-1] >= h[-3]


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------
def test_fit_map_refuses_bad_emission_input():
    ev, grid, *_ = simulate(20, side=3, T=5)
    with pytest.raises(ValueError, match='emission "learned" needs evidence with hits and passes'):
        fit_map(ev.log_odds, grid, emission="learned")
    with pytest.raises(ValueError, match='emission "counts_fixed" needs evidence with hits and passes'):
        fit_map(Evidence(grid, ev.log_odds), grid, emission="counts_fixed")
    with pytest.raises(ValueError, match=r"emission_options\['classes'\] must be an \(H, W\) = \(3, 3\)"):
        fit_map(ev, grid, emission="learned", emission_options={"classes": torch.zeros(3, 4, dtype=torch.int64)})
    with pytest.raises(ValueError, match=r"emission_options\['classes'\]"):
        fit_map(ev, grid, emission="learned", emission_options={"classes": torch.zeros(9, dtype=torch.int64)})
    with pytest.raises(ValueError, match="classes must lie in"):
        fit_map(ev, grid, emission="learned", emission_options={"classes": -torch.ones(3, 3, dtype=torch.int64)})
    with pytest.raises(ValueError, match=r"emission_options: unknown key\(s\) \['prior_hit'\]"):
        fit_map(ev, grid, emission="learned", emission_options={"prior_hit": (2.0, 2.0)})
    with pytest.raises(ValueError, match='the "paper" emission takes none'):
        fit_map(ev, grid, emission="paper", emission_options={"init": (0.6, 0.1)})
    with pytest.raises(ValueError, match='the "paper" solver uses the paper\'s fixed emission'):
        fit_map(ev, grid, solver="paper", emission="learned", max_iter=2)
    with pytest.raises(ValueError, match="emission must be one of"):
        fit_map(ev, grid, emission="bernoulli")
    with pytest.raises(ValueError, match="emission_options must be None or a dict"):
        fit_map(ev, grid, emission="learned", emission_options=[("init", (0.6, 0.1))])
    with pytest.raises(ValueError, match="init must satisfy"):
        fit_map(ev, grid, emission="learned", emission_options={"init": (0.1, 0.6)})
    with pytest.raises(ValueError, match="prior_free must be Beta parameters"):
        fit_map(ev, grid, emission="learned", emission_options={"prior_free": (0.5, 2.0)})
    with pytest.raises(ValueError, match="evidence is on a"):
        fit_map(ev, Grid(origin=(0.0, 0.0), resolution=1.0, shape=(3, 4)), emission="learned")
    with pytest.raises(ValueError, match="at least two loops"):
        fit_map(ev.steps(slice(0, 1)), grid, emission="learned")


def test_learned_hit_rate_refuses_bad_arguments():
    h = torch.ones(4, 3)
    m = torch.ones(4, 3)
    with pytest.raises(ValueError, match=r"hits and passes must both be \(n, T\)"):
        LearnedHitRate(h, m[:, :2])
    with pytest.raises(ValueError, match="finite"):
        LearnedHitRate(h, m * float("nan"))
    with pytest.raises(ValueError, match="counts >= 0"):
        LearnedHitRate(-h, m)
    with pytest.raises(ValueError, match=r"classes must be \(n,\)"):
        LearnedHitRate(h, m, torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"classes must lie in \[0, 2\)"):
        LearnedHitRate(h, m, torch.tensor([0, 1, 2, 0]), n_classes=2)
    for init in ((0.5, 0.5), (1.0, 0.1), (0.5, 0.0)):
        with pytest.raises(ValueError, match="init must satisfy"):
            LearnedHitRate(h, m, init=init)
    with pytest.raises(ValueError, match="prior_occ must be Beta"):
        LearnedHitRate(h, m, prior_occ=(2.0, float("inf")))
    ok = LearnedHitRate(h, m, torch.tensor([0, 2, 2, 0]))
    assert ok.n_classes == 3 and ok.q.shape == (3, 2)
    with pytest.raises(ValueError, match="emission state has 1 classes"):
        ok.load_state(LearnedHitRate(h, m).state())
