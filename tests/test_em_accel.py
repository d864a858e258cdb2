"""Tests of the "em" solver's SQUAREM acceleration (torchmap/inference/solvers/em.py, options["accelerate"]).

Oracles: the "map" solver run to tight convergence (the same log posterior F maximised directly
by LBFGS), the monitor's history (F must never decrease: an ObjectiveDecreaseWarning is an
error here), and an uninterrupted run (a resumed run must repeat it exactly). float64, explicit
seeds, one thread.
"""

import warnings

import pytest
import torch

from reference_problems import make_reference_problem
from test_emission import simulate
from torchmap.inference.fit import fit_map
from torchmap.inference.monitor import ObjectiveDecreaseWarning

MEANS = dict(mean_a11=0.5, mean_a22=0.5)


def _max_diff(a, b) -> float:
    """Max |a11 - a11'| and |a22 - a22'| (probabilities) over the observed cells."""
    obs = b.observed
    return max(float((a.a11 - b.a11)[obs].abs().max()), float((a.a22 - b.a22)[obs].abs().max()))


def _assert_monotone(dm, label):
    h = torch.tensor(dm.history["em"]["history"], dtype=torch.float64)
    steps = h[1:] - h[:-1]
    assert bool((steps >= -1e-10 * h[:-1].abs()).all()), f"{label}: F fell by {-float(steps.min()):.3e}"
    assert dm.history["em"]["n_wrong_way"] == 0, label


def _counts_problem(seed, side=5, T=30):
    """side x side chains with Poisson(4) readings per step and Bernoulli hits: test_emission's
    ``simulate`` (the same draws), as (evidence, grid)."""
    ev, grid, *_ = simulate(seed, side=side, T=T)
    return ev, grid


# --------------------------------------------------------------------------------------
# With its defaults, em lands on map's optimum
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("H,T,seed", [(12, 50, 2), (10, 50, 3)])
def test_default_em_lands_within_0_01_of_the_map_optimum(H, T, seed):
    """make_reference_problem(12, 12, T=50, seed=2) is test_estimate's sparse-cells problem.

    This test fails with options={"accelerate": "none"} (plain EM) at the same default
    max_iter = 200 (checked): plain EM stops there, not converged, 0.016 (seed 2) and 0.031
    (seed 3) away from map's a11 / a22. SQUAREM converges (tol 1e-10) in 32 / 39 cycles and
    lands within 8.8e-5 / 2.6e-5 (measured; the em solver's docstring has the runs)."""
    pr = make_reference_problem(H, H, T=T, seed=seed)
    kw = pr.fit_kwargs()
    mp = fit_map(pr.log_odds, pr.grid, solver="map", max_iter=5000, tol=1e-12, **kw)
    assert mp.meta["converged"], f"seed {seed}: map did not converge"
    with warnings.catch_warnings():
        warnings.simplefilter("error", ObjectiveDecreaseWarning)
        em = fit_map(pr.log_odds, pr.grid, solver="em", **kw)  # the defaults: squarem, 200, 1e-10
    d = _max_diff(em, mp)
    print(f"seed {seed}: {em.meta['iterations']} cycles, {em.meta['em_evaluations']} EM evaluations, max diff {d:.2e}")
    assert em.meta["accelerate"] == "squarem" and em.meta["converged"], f"seed {seed}: em did not converge"
    assert d < 0.01, f"seed {seed}: em's a11/a22 are {d:.4f} from map's"
    f_em, f_map = em.history["em"]["history"][-1], mp.history["map"]["history"][-1]
    assert abs(f_em - f_map) <= 1e-7 * abs(f_map), (f_em, f_map)
    _assert_monotone(em, f"seed {seed}")
    # each cycle: 2 EM evaluations, plus the stabilising one when it extrapolated
    cycles = em.meta["iterations"] - 1
    assert 2 * cycles < em.meta["em_evaluations"] <= 3 * cycles


# --------------------------------------------------------------------------------------
# Monotone
# --------------------------------------------------------------------------------------
def test_monotone_with_a_learned_emission():
    seed = 21
    ev, grid = _counts_problem(seed)
    opts = {"prior_occ": (3.0, 2.0), "prior_free": (1.5, 20.0), "init": (0.6, 0.02)}  # informative Beta priors
    with warnings.catch_warnings():
        warnings.simplefilter("error", ObjectiveDecreaseWarning)
        dm = fit_map(ev, grid, solver="em", emission="learned", emission_options=opts, **MEANS)
    _assert_monotone(dm, f"seed {seed}")
    assert dm.meta["converged"], f"seed {seed}"
    n = dm.meta["iterations"]
    assert n >= 5 and dm.meta["em_evaluations"] > 2 * (n - 1)  # it extrapolated
    # one rate history entry per cycle (the accepted rates), after the initial one
    assert len(dm.meta["emission"]["history"]) == n
    # and it is the plain EM optimum: plain EM run far longer reaches the same rates and F
    plain = fit_map(ev, grid, solver="em", emission="learned", emission_options=opts, max_iter=2000, tol=1e-13,
                    options={"accelerate": "none"}, **MEANS)
    f_acc, f_plain = dm.history["em"]["history"][-1], plain.history["em"]["history"][-1]
    assert abs(f_acc - f_plain) <= 1e-8 * abs(f_plain), (f_acc, f_plain)
    for k in ("q_occ", "q_free"):
        assert abs(dm.meta["emission"][k][0] - plain.meta["emission"][k][0]) < 1e-4, k


# --------------------------------------------------------------------------------------
# Resume
# --------------------------------------------------------------------------------------
class _Interrupt(Exception):
    pass


def _interrupted(fit, after):
    """Run ``fit(callback)`` and stop it by raising from the callback after ``after`` iterations."""
    states = []

    def cb(s):
        states.append(s)
        if len(states) == after:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        fit(cb)
    return states[-1]


def _small():
    """test_estimate's small problem (36 cells, all observed; SQUAREM converges in 7 cycles)."""
    pr = make_reference_problem(6, 6, T=40, seed=1, coverage=torch.full((6, 6), 0.7), variance=1.0, mean_a11=0.7,
                                mean_a22=0.8)
    return pr.log_odds, pr.grid, pr.fit_kwargs()


def _learned():
    ev, grid = _counts_problem(22)
    return ev, grid, dict(emission="learned", **MEANS)


@pytest.mark.parametrize("problem", [_small, _learned], ids=["paper-emission", "learned-emission"])
def test_interrupted_and_resumed_equals_an_uninterrupted_run(problem):
    data, grid, kw = problem()
    kw = dict(solver="em", **kw)
    state = _interrupted(lambda cb: fit_map(data, grid, callback=cb, **kw), after=4)
    assert state["iteration"] == 4 and state["accel"]["method"] == "squarem"
    assert state["accel"]["step_max"] > 1.0  # the step control had adapted: resuming must restore it
    resumed = fit_map(data, grid, state=state, **kw)
    straight = fit_map(data, grid, **kw)
    torch.testing.assert_close(torch.tensor(resumed.history["em"]["history"]),
                               torch.tensor(straight.history["em"]["history"]), rtol=1e-12, atol=0.0)
    torch.testing.assert_close(resumed.logit_a11, straight.logit_a11, rtol=0.0, atol=1e-10)
    torch.testing.assert_close(resumed.logit_a22, straight.logit_a22, rtol=0.0, atol=1e-10)
    torch.testing.assert_close(resumed.rho, straight.rho, rtol=0.0, atol=1e-10)
    for k in ("iterations", "converged", "em_evaluations", "e_steps", "squarem_rejected", "squarem_step_max"):
        assert resumed.meta[k] == straight.meta[k], k
    if "emission" in kw:
        assert resumed.meta["emission"]["history"] == straight.meta["emission"]["history"]


def test_states_without_the_step_control_still_resume():
    """An older state (no "accel") or a plain-EM one resumes with a fresh step control; the run
    still reaches the same optimum."""
    data, grid, kw = _small()
    straight = fit_map(data, grid, solver="em", **kw)
    old = dict(_interrupted(lambda cb: fit_map(data, grid, solver="em", callback=cb, **kw), after=3))
    del old["accel"]
    plain = _interrupted(lambda cb: fit_map(data, grid, solver="em", callback=cb, options={"accelerate": "none"}, **kw),
                         after=3)
    assert plain["accel"]["method"] == "none"
    for label, state in (("no accel", old), ("from plain EM", plain)):
        with warnings.catch_warnings():
            warnings.simplefilter("error", ObjectiveDecreaseWarning)
            dm = fit_map(data, grid, solver="em", state=state, **kw)
        assert dm.meta["converged"], label
        assert _max_diff(dm, straight) < 1e-3, label
        _assert_monotone(dm, label)
    bad = dict(_interrupted(lambda cb: fit_map(data, grid, solver="em", callback=cb, **kw), after=2))
    bad["accel"] = dict(bad["accel"], step_max=0.5)
    with pytest.raises(ValueError, match="step_max"):
        fit_map(data, grid, solver="em", state=bad, **kw)


# --------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------
def test_accelerate_none_is_plain_em_and_bad_values_are_refused():
    data, grid, kw = _small()
    plain = fit_map(data, grid, solver="em", max_iter=6, tol=0.0, options={"accelerate": "none"}, **kw)
    # one EM evaluation per iteration after the first report, one E-step per report
    assert plain.meta["accelerate"] == "none" and plain.meta["iterations"] == 6
    assert plain.meta["em_evaluations"] == 5 and plain.meta["e_steps"] == 6
    with pytest.raises(ValueError, match="accelerate"):
        fit_map(data, grid, solver="em", options={"accelerate": "anderson"}, **kw)
