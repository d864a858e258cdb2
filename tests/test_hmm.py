"""forward_backward against brute-force enumeration and against hmmlearn's lattices."""

import itertools
import math

import numpy as np
import pytest
import torch

from torchmap.model.hmm import (
    baum_welch_update,
    forward_backward,
    forward_filter,
    log_emission_from_log_odds,
    log_likelihood,
    log_transition_from_logits,
)


def random_problem(gen, batch, T):
    log_odds = torch.randn(*batch, T, generator=gen) * 4.0
    log_odds[..., ::3] = 0.0  # unobserved loops
    logit11 = torch.randn(*batch, generator=gen) * 2.0
    logit22 = torch.randn(*batch, generator=gen) * 2.0
    rho = torch.rand(*batch, generator=gen) * 0.9 + 0.05
    log_init = torch.stack([rho.log(), (1 - rho).log()], dim=-1)
    return log_emission_from_log_odds(log_odds), log_transition_from_logits(logit11, logit22), log_init


def brute_force(log_e, log_A, log_init):
    """Enumerate all 2^T state paths of one chain (independent of the recursions)."""
    e, A, p0 = log_e.exp().numpy(), log_A.exp().numpy(), log_init.exp().numpy()
    T = e.shape[0]
    total = 0.0
    gamma = np.zeros((T, 2))
    xi = np.zeros((2, 2))
    for path in itertools.product((0, 1), repeat=T):
        p = p0[path[0]] * e[0, path[0]]
        for t in range(1, T):
            p *= A[path[t - 1], path[t]] * e[t, path[t]]
        total += p
        for t in range(T):
            gamma[t, path[t]] += p
        for t in range(T - 1):
            xi[path[t], path[t + 1]] += p
    return gamma / total, xi / total, np.log(total)


@pytest.mark.parametrize("T", [1, 2, 5, 10])
def test_forward_backward_equals_brute_force_enumeration(T):
    gen = torch.Generator().manual_seed(100 + T)
    log_e, log_A, log_init = random_problem(gen, (4,), T)
    fb = forward_backward(log_e, log_A, log_init)
    for c in range(4):
        gamma, xi, ll = brute_force(log_e[c], log_A[c], log_init[c])
        torch.testing.assert_close(fb.gamma[c], torch.from_numpy(gamma), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(fb.xi[c], torch.from_numpy(xi), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(fb.log_likelihood[c], torch.tensor(ll), rtol=1e-10, atol=1e-12)


def test_forward_backward_equals_hmmlearn_lattices():
    hmmc = pytest.importorskip("hmmlearn._hmmc")
    gen = torch.Generator().manual_seed(7)
    log_e, log_A, log_init = random_problem(gen, (6,), 40)
    fb = forward_backward(log_e, log_A, log_init)
    for c in range(6):
        start = log_init[c].exp().numpy().copy()
        trans = log_A[c].exp().numpy().copy()
        frame = np.ascontiguousarray(log_e[c].numpy())
        ll, fwd = hmmc.forward_log(start, trans, frame)
        bwd = hmmc.backward_log(start, trans, frame)
        log_xi_sum = hmmc.compute_log_xi_sum(fwd, trans, bwd, frame)
        gamma = np.exp(fwd + bwd - ll)
        torch.testing.assert_close(fb.log_likelihood[c], torch.tensor(ll), rtol=1e-12, atol=1e-10)
        torch.testing.assert_close(fb.gamma[c], torch.from_numpy(gamma), rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(fb.xi[c], torch.from_numpy(np.exp(log_xi_sum)), rtol=1e-9, atol=1e-12)
        # the filter is the normalised forward lattice
        filt = fwd - np.logaddexp(fwd[:, :1], fwd[:, 1:])
        torch.testing.assert_close(forward_filter(log_e[c], log_A[c], log_init[c]), torch.from_numpy(filt), rtol=1e-10, atol=1e-10)


def test_batching_float32_and_extreme_log_odds():
    gen = torch.Generator().manual_seed(3)
    log_e, log_A, log_init = random_problem(gen, (3, 5), 12)
    fb = forward_backward(log_e, log_A, log_init)
    flat = forward_backward(log_e.reshape(15, 12, 2), log_A.reshape(15, 2, 2), log_init.reshape(15, 2))
    torch.testing.assert_close(fb.xi.reshape(15, 2, 2), flat.xi, rtol=1e-12, atol=1e-12)
    fb32 = forward_backward(log_e.float(), log_A.float(), log_init.float())
    torch.testing.assert_close(fb32.gamma.double(), fb.gamma, rtol=1e-4, atol=1e-4)
    # 100 hits give L ~ 620: still finite, posterior sums to one, xi counts sum to T - 1
    L = torch.tensor([620.0, -620.0, 0.0, 620.0])
    fbx = forward_backward(log_emission_from_log_odds(L), log_A[0, 0], log_init[0, 0])
    assert torch.isfinite(fbx.log_likelihood)
    torch.testing.assert_close(fbx.gamma.sum(-1), torch.ones(4), rtol=0, atol=1e-12)
    torch.testing.assert_close(fbx.xi.sum(), torch.tensor(3.0), rtol=0, atol=1e-12)


def test_unobserved_loops_change_nothing_but_the_horizon():
    # all L = 0: the posterior is the prior chain's marginal; the likelihood is (1/2)^T
    A = log_transition_from_logits(torch.tensor(1.0), torch.tensor(2.0))
    init = torch.log(torch.tensor([0.3, 0.7]))
    fb = forward_backward(log_emission_from_log_odds(torch.zeros(6)), A, init)
    torch.testing.assert_close(fb.log_likelihood, torch.tensor(6 * np.log(0.5)), rtol=0, atol=1e-12)
    p = init.exp()
    for t in range(6):
        torch.testing.assert_close(fb.gamma[t], p, rtol=0, atol=1e-12)
        p = p @ A.exp()


def test_log_likelihood_gradient_equals_finite_differences():
    gen = torch.Generator().manual_seed(11)
    log_odds = torch.randn(3, 8, generator=gen) * 3
    l11 = torch.randn(3, generator=gen, requires_grad=True)
    l22 = torch.randn(3, generator=gen, requires_grad=True)

    def f(a, b):
        return log_likelihood(log_emission_from_log_odds(log_odds), log_transition_from_logits(a, b),
                              torch.log(torch.tensor([0.5, 0.5]))).sum()

    assert torch.autograd.gradcheck(f, (l11, l22), eps=1e-6, atol=1e-7, rtol=1e-6)


def test_gradient_of_loglik_equals_expected_counts_identity():
    # d log p / d logit(a11) = xi_00 (1 - a11) - xi_01 a11 (Fisher's identity, EM's Q gradient)
    gen = torch.Generator().manual_seed(5)
    log_odds = torch.randn(4, 15, generator=gen) * 2
    l11 = torch.randn(4, generator=gen, requires_grad=True)
    l22 = torch.randn(4, generator=gen)
    e = log_emission_from_log_odds(log_odds)
    init = torch.log(torch.tensor([0.4, 0.6]))
    ll = log_likelihood(e, log_transition_from_logits(l11, l22), init).sum()
    (g,) = torch.autograd.grad(ll, l11)
    fb = forward_backward(e, log_transition_from_logits(l11.detach(), l22), init)
    a11 = torch.sigmoid(l11.detach())
    torch.testing.assert_close(g, fb.xi[:, 0, 0] * (1 - a11) - fb.xi[:, 0, 1] * a11, rtol=1e-9, atol=1e-10)


def test_baum_welch_update_is_the_constrained_maximiser():
    gen = torch.Generator().manual_seed(9)
    log_e, log_A, log_init = random_problem(gen, (50,), 20)
    fb = forward_backward(log_e, log_A, log_init)
    a11, a22, rho1 = baum_welch_update(fb)
    torch.testing.assert_close(a11 + fb.xi[:, 0, 1] / fb.xi[:, 0].sum(-1), torch.ones(50), rtol=0, atol=1e-12)
    torch.testing.assert_close(rho1, fb.gamma[:, 0, 0], rtol=0, atol=0)
    # row sums of xi are sum_{t=0}^{T-2} gamma_i(t)
    torch.testing.assert_close(fb.xi.sum(-1), fb.gamma[:, :-1].sum(-2), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "args, match",
    [
        ((torch.zeros(5, 3), torch.zeros(2, 2), torch.zeros(2)), "log_emission"),
        ((torch.zeros(5, 2), torch.zeros(3, 2), torch.zeros(2)), "log_transition"),
        ((torch.zeros(5, 2), torch.zeros(2, 2), torch.zeros(3)), "log_initial"),
        ((torch.full((5, 2), float("nan")), torch.zeros(2, 2), torch.zeros(2)), "NaN"),
    ],
)
def test_bad_shapes_raise_naming_the_argument(args, match):
    with pytest.raises(ValueError, match=match):
        forward_backward(*args)


def test_log_likelihood_analytic_gradient_for_every_input_including_broadcast():
    # the custom backward (gamma, xi from one forward-backward pass) against finite differences
    gen = torch.Generator().manual_seed(13)
    log_e = (torch.randn(3, 7, 2, generator=gen)).requires_grad_(True)
    log_A = torch.randn(3, 2, 2, generator=gen).requires_grad_(True)
    log_p = torch.randn(2, generator=gen).requires_grad_(True)  # broadcast over the 3 chains
    assert torch.autograd.gradcheck(lambda e, a, p: log_likelihood(e, a, p), (log_e, log_A, log_p),
                                    eps=1e-6, atol=1e-7, rtol=1e-6)
    # and the value equals the forward-backward likelihood
    fb = forward_backward(log_e.detach(), log_A.detach(), log_p.detach())
    torch.testing.assert_close(log_likelihood(log_e, log_A, log_p).detach(), fb.log_likelihood, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------------------
# baum_welch_update: every output against brute-force enumeration
# --------------------------------------------------------------------------------------
def _bw_from_brute_force(log_e, log_A, log_init):
    """(a11, a22, rho1) of eqs 18-19/62 from the enumerated posterior, with the 0.5 fallback
    for a state that has no outgoing transition at all in any path of positive probability."""
    gamma, xi, _ = brute_force(log_e, log_A, log_init)
    rows = xi.sum(axis=1)
    a11 = xi[0, 0] / rows[0] if rows[0] > 0 else 0.5
    a22 = xi[1, 1] / rows[1] if rows[1] > 0 else 0.5
    return a11, a22, gamma[0, 0]


@pytest.mark.parametrize("T", [2, 4, 9])
def test_baum_welch_update_a11_a22_rho_equal_brute_force(T):
    gen = torch.Generator().manual_seed(300 + T)
    log_e, log_A, log_init = random_problem(gen, (6,), T)
    a11, a22, rho1 = baum_welch_update(forward_backward(log_e, log_A, log_init))
    for c in range(6):
        e11, e22, er = _bw_from_brute_force(log_e[c], log_A[c], log_init[c])
        # a11 and a22 differ from their complements here, so a swapped entry cannot pass
        assert abs(e22 - 0.5) > 1e-3 and abs(e11 - 0.5) > 1e-3
        torch.testing.assert_close(a11[c], torch.tensor(e11, dtype=torch.float64), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(a22[c], torch.tensor(e22, dtype=torch.float64), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(rho1[c], torch.tensor(er, dtype=torch.float64), rtol=1e-10, atol=1e-12)


def test_baum_welch_update_zero_row_fallback_equals_brute_force():
    """A state with no expected outgoing transition gets 0.5; the other row keeps its ratio.

    Cells (T = 3 unless said): 0 never occupied (occupied emission -inf at every t): row 0 is
    empty, a22 = 1; 1 never free: row 1 empty, a11 = 1; 2 free at t = 0, 1 and free or occupied
    at t = 2 (occupied only at the last step, which has no outgoing transition): row 0 empty,
    a22 = xi_11 / (xi_10 + xi_11) strictly between 0 and 1; 3 T = 1: both rows empty.
    """
    ninf = float("-inf")
    A = log_transition_from_logits(torch.tensor(0.7), torch.tensor(-0.4))
    init = torch.log(torch.tensor([0.35, 0.65]))
    cases = [
        (torch.tensor([[ninf, 0.0]] * 3), (0.5, 1.0)),
        (torch.tensor([[0.0, ninf]] * 3), (1.0, 0.5)),
        (torch.tensor([[ninf, 0.0], [ninf, 0.0], [-0.3, -1.2]]), None),
        (torch.tensor([[-0.2, -1.7]]), (0.5, 0.5)),
    ]
    for k, (log_e, hand) in enumerate(cases):
        a11, a22, rho1 = baum_welch_update(forward_backward(log_e, A, init))
        e11, e22, er = _bw_from_brute_force(log_e, A, init)
        if hand is not None:
            assert (e11, e22) == pytest.approx(hand, abs=1e-15), k
        else:
            assert e11 == 0.5 and 0.05 < e22 < 0.95, k
        torch.testing.assert_close(a11, torch.tensor(e11, dtype=torch.float64), rtol=1e-12, atol=1e-14, msg=f"case {k}")
        torch.testing.assert_close(a22, torch.tensor(e22, dtype=torch.float64), rtol=1e-12, atol=1e-14, msg=f"case {k}")
        torch.testing.assert_close(rho1, torch.tensor(er, dtype=torch.float64), rtol=1e-12, atol=1e-14, msg=f"case {k}")
    # batched: the fallback is chosen per cell, not for the whole batch
    stacked = torch.stack([c[0] for c in cases[:3]])
    a11, a22, _ = baum_welch_update(forward_backward(stacked, A, init))
    torch.testing.assert_close(a11[:2], torch.tensor([0.5, 1.0], dtype=torch.float64), rtol=0, atol=1e-14)
    torch.testing.assert_close(a22[:2], torch.tensor([1.0, 0.5], dtype=torch.float64), rtol=0, atol=1e-14)


def test_leave_one_out_against_enumeration():
    # p(m_t | every observation but y_t), by summing over all 2^T paths (independent oracle).
    import itertools

    from torchmap.model.hmm import leave_one_out

    gen = torch.Generator().manual_seed(11)
    T, n = 6, 3
    le = torch.randn(n, T, 2, dtype=torch.float64, generator=gen)
    A = torch.softmax(torch.randn(n, 2, 2, dtype=torch.float64, generator=gen), -1).log()
    p0 = torch.softmax(torch.randn(n, 2, dtype=torch.float64, generator=gen), -1).log()
    got = leave_one_out(le, A, p0).exp()
    for c in range(n):
        for t in range(T):
            w = torch.zeros(2, dtype=torch.float64)
            for path in itertools.product((0, 1), repeat=T):
                lp = p0[c, path[0]] + sum(A[c, path[i - 1], path[i]] for i in range(1, T))
                lp = lp + sum(le[c, i, path[i]] for i in range(T) if i != t)
                w[path[t]] += lp.exp()
            torch.testing.assert_close(got[c, t], w / w.sum(), rtol=0.0, atol=1e-12)
    # and it does not depend on y_t itself
    le2 = le.clone()
    le2[:, 2] = torch.randn(n, 2, dtype=torch.float64, generator=gen)
    torch.testing.assert_close(leave_one_out(le2, A, p0)[:, 2], leave_one_out(le, A, p0)[:, 2], rtol=0.0, atol=1e-12)


def test_log_emission_pairs_are_occupied_then_free():
    """State 0 is occupied: [..., 0] = log sigmoid(L) = log p(occ | this loop alone, flat prior)."""
    L = torch.tensor([2.0, -3.0, 0.0, 40.0], dtype=torch.float64)
    e = log_emission_from_log_odds(L)
    expected = torch.stack([-torch.log1p(torch.exp(-L)), -torch.log1p(torch.exp(L))], dim=-1)
    torch.testing.assert_close(e, expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(e[:, 0] - e[:, 1], L, rtol=0, atol=1e-12)  # the log-odds, occupied over free
    # one observation of L = 2 with a flat start: p(occupied) = sigmoid(2) = 0.8808
    fb = forward_backward(e[:1, None, :], log_transition_from_logits(torch.tensor(0.0), torch.tensor(0.0)),
                          torch.log(torch.tensor([0.5, 0.5], dtype=torch.float64)))
    assert fb.gamma[0, 0].tolist() == pytest.approx([1 / (1 + math.exp(-2.0)), 1 / (1 + math.exp(2.0))], abs=1e-15)
