"""Tests of torchmap.inference.monitor.ConvergenceMonitor."""

import json
import warnings

import pytest

from torchmap.inference.monitor import ConvergenceMonitor, ObjectiveDecreaseWarning


def test_converges_on_relative_change():
    m = ConvergenceMonitor(tol=1e-3, max_iter=10)
    assert not m.report(-100.0)  # one value: no change yet
    assert not m.report(-50.0)  # relative change 0.5
    assert not m.report(-49.0)  # 1 / 50 = 0.02
    assert m.report(-48.99)  # 0.01 / 49 ~ 2e-4 < 1e-3
    assert m.converged and m.stop
    assert m.iter == 4
    assert m.history == [-100.0, -50.0, -49.0, -48.99]


def test_relative_change_exactly_tol_is_not_converged():
    # change / |prev| == tol exactly (powers of two: no rounding) -> not converged (strict <)
    m = ConvergenceMonitor(tol=0.25, max_iter=10)
    m.report(4.0)
    assert not m.report(5.0)  # 1 / 4 == 0.25
    assert m.report(5.5)  # 0.5 / 5 = 0.1


def test_stop_at_max_iter_without_convergence():
    m = ConvergenceMonitor(tol=0.0, max_iter=3)
    for v in (1.0, 2.0, 3.0):
        m.report(v)
    assert not m.converged
    assert m.stop


def test_warns_once_with_the_size_of_the_drop():
    m = ConvergenceMonitor(tol=1e-12, max_iter=10, increasing=True, name="log_posterior")
    m.report(-10.0)
    with pytest.warns(ObjectiveDecreaseWarning, match=r"decreased by 0\.5"):
        m.report(-10.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m.report(-11.0)  # second drop in the same run: counted, not warned again
    assert m.n_wrong_way == 2
    assert m.max_wrong_way == pytest.approx(0.5, rel=0, abs=1e-15)
    m.reset()
    m.report(1.0)
    with pytest.warns(ObjectiveDecreaseWarning):
        m.report(0.0)  # a new run warns again


def test_roundoff_drop_is_not_warned():
    m = ConvergenceMonitor(tol=0.0, max_iter=10, roundoff_rtol=1e-9)
    m.report(-1e4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m.report(-1e4 - 1e-7)  # 1e-11 relative: round-off
    assert m.n_wrong_way == 0


def test_descent_method_warns_on_increase():
    m = ConvergenceMonitor(tol=1e-9, max_iter=5, increasing=False)
    m.report(3.0)
    m.report(2.0)
    with pytest.warns(ObjectiveDecreaseWarning, match="increased by 1"):
        m.report(3.0)


def test_to_dict_is_json_and_round_trips():
    m = ConvergenceMonitor(tol=1e-4, max_iter=7, name="q")
    for v in (-3.0, -2.0, -2.5):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m.report(v)
    d = json.loads(json.dumps(m.to_dict()))
    m2 = ConvergenceMonitor.from_dict(d)
    assert m2.history == m.history and m2.iter == 3 and m2.name == "q"
    assert m2.n_wrong_way == 1 and m2.max_iter == 7 and m2.tol == 1e-4


@pytest.mark.parametrize(
    "kwargs, match",
    [({"tol": -1.0}, "tol"), ({"max_iter": 0}, "max_iter"), ({"max_iter": 2.5}, "max_iter"),
     ({"roundoff_rtol": -1}, "roundoff_rtol")],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ConvergenceMonitor(**kwargs)


def test_non_finite_value_rejected():
    m = ConvergenceMonitor()
    with pytest.raises(ValueError, match="value"):
        m.report(float("nan"))


def test_gtol_needs_a_small_gradient_as_well_as_a_flat_objective():
    m = ConvergenceMonitor(tol=1e-6, max_iter=10, gtol=1e-3)
    m.report(-10.0, grad_norm=1.0)
    assert not m.report(-10.0, grad_norm=2e-3)  # flat objective, gradient still too large
    assert m.report(-10.0, grad_norm=1e-3)
    assert m.grad_norms == [1.0, 2e-3, 1e-3]
    assert not ConvergenceMonitor(tol=1e-6, gtol=1e-3).report(-1.0) and not _two(gtol=1e-3, grad=None)
    m2 = ConvergenceMonitor.from_dict(json.loads(json.dumps(m.to_dict())))
    assert m2.gtol == 1e-3 and m2.grad_norms == m.grad_norms and m2.converged
    with pytest.raises(ValueError, match="gtol"):
        ConvergenceMonitor(gtol=-1.0)


def _two(gtol, grad):
    """Converged after two equal values reported with ``grad`` (None: no gradient given)?"""
    m = ConvergenceMonitor(tol=1e-6, gtol=gtol)
    m.report(-1.0, grad_norm=grad)
    return m.report(-1.0, grad_norm=grad)
