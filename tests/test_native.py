"""The compiled forward-backward (torchmap.native) against the torch recursions and enumeration."""

import itertools

import pytest
import torch

from torchmap import hmm, native

pytestmark = pytest.mark.skipif(not native.available(), reason=f"compiled kernel unavailable: {native.status()}")


def _problem(seed: int, N: int, T: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    L = torch.randn(N, T, generator=g, dtype=torch.float64) * 3.0
    L[torch.rand(N, T, generator=g) < 0.4] = 0.0  # unobserved steps
    L[: max(1, N // 10)] *= 200.0  # evidence far beyond float32's exp range (|L| up to ~2000)
    le = hmm.log_emission_from_log_odds(L).to(dtype)
    la = hmm.log_transition_from_logits(torch.randn(N, generator=g, dtype=torch.float64) * 5,
                                        torch.randn(N, generator=g, dtype=torch.float64) * 5).to(dtype)
    rho = torch.rand(N, generator=g, dtype=torch.float64)
    li = torch.stack([torch.log(rho), torch.log1p(-rho)], -1).to(dtype)
    return le, la, li


def test_native_equals_the_torch_recursions_in_float64():
    seed = 3
    le, la, li = _problem(seed, 500, 37)
    gam, xi, ll = native.forward_backward(le, la, li, True)
    ref = hmm._forward_backward(le, la, li, True)  # the torch recursions, log space
    torch.testing.assert_close(gam, ref[0][..., 0], rtol=0.0, atol=1e-12, msg=f"seed {seed}")
    torch.testing.assert_close(xi, ref[1], rtol=1e-10, atol=1e-12, msg=f"seed {seed}")
    torch.testing.assert_close(ll, ref[2], rtol=1e-13, atol=1e-9, msg=f"seed {seed}")
    g0, _, _ = native.forward_backward(le, la, li, False)
    torch.testing.assert_close(g0[:, 0], gam[:, 0], rtol=0.0, atol=0.0)


def test_native_against_enumeration_of_all_paths():
    seed = 4
    le, la, li = _problem(seed, 3, 6)
    le = le / 50.0  # moderate evidence so every path matters
    gam, xi, ll = native.forward_backward(le, la, li, True)
    for c in range(3):
        Z = torch.zeros((), dtype=torch.float64)
        post = torch.zeros(6, dtype=torch.float64)
        trans = torch.zeros(2, 2, dtype=torch.float64)
        for path in itertools.product((0, 1), repeat=6):
            lp = li[c, path[0]] + sum(la[c, path[i - 1], path[i]] for i in range(1, 6)) + sum(le[c, i, path[i]] for i in range(6))
            w = lp.exp()
            Z += w
            post += w * torch.tensor([1.0 if s == 0 else 0.0 for s in path], dtype=torch.float64)
            for i in range(1, 6):
                trans[path[i - 1], path[i]] += w
        torch.testing.assert_close(ll[c], Z.log(), rtol=0.0, atol=1e-12)
        torch.testing.assert_close(gam[c], post / Z, rtol=0.0, atol=1e-12)
        torch.testing.assert_close(xi[c], trans / Z, rtol=1e-12, atol=1e-14)


def test_float32_inputs_get_float64_accuracy():
    seed = 5
    le, la, li = _problem(seed, 2000, 100, torch.float32)
    ref = hmm._forward_backward(le.double(), la.double(), li.double(), True)
    gam, xi, ll = native.forward_backward(le, la, li, True)
    assert gam.dtype == torch.float32
    err_native = float((gam.double() - ref[0][..., 0]).abs().max())
    err_torch = float((hmm._forward_backward(le, la, li, True)[0][..., 0].double() - ref[0][..., 0]).abs().max())
    print(f"seed {seed}: gamma error, native {err_native:.2e}, torch float32 {err_torch:.2e}")
    assert err_native <= 1e-6  # float32 output rounding (6e-8) of float64 arithmetic
    assert err_native < err_torch


def test_forward_backward_dispatch_broadcasts_and_keeps_autograd():
    seed = 6
    le, la, li = _problem(seed, 12, 9)
    le = le.reshape(3, 4, 9, 2)
    A = la[0]  # one transition matrix for all cells (broadcast)
    fb = hmm.forward_backward(le, A, li[0])
    ref = hmm._forward_backward(*hmm._check(le, A, li[0]), True)
    torch.testing.assert_close(fb.gamma, ref[0], rtol=0.0, atol=1e-12)
    torch.testing.assert_close(fb.xi, ref[1], rtol=1e-10, atol=1e-12)
    # with an input that requires grad the torch recursions run, and gradients flow
    lr = le.clone().requires_grad_(True)
    out = hmm.forward_backward(lr, A, li[0])
    out.log_likelihood.sum().backward()
    torch.testing.assert_close(lr.grad, out.gamma.detach(), rtol=1e-10, atol=1e-12)  # d log p / d log e = gamma


def test_disabled_kernel_falls_back(monkeypatch):
    monkeypatch.setitem(native._state, "lib", None)
    monkeypatch.setitem(native._state, "why", "disabled in this test")
    assert not native.available()
    le, la, li = _problem(7, 20, 8)
    fb = hmm.forward_backward(le, la, li)  # the torch path
    ref = hmm._forward_backward(le, la, li, True)
    torch.testing.assert_close(fb.gamma, ref[0], rtol=0.0, atol=0.0)
    with pytest.raises(RuntimeError, match="not available"):
        native.forward_backward(le, la, li, True)
