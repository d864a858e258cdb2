"""The compiled forward-backward (torchmap.model.native) against the torch recursions and enumeration."""

import itertools
import math

import pytest
import torch

from torchmap.model import hmm, native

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


def _enumerate(le, la, li):
    """Brute force over all 2^T state paths of one chain: (log p(y), p(occupied at t) (T,), xi (2, 2))."""
    T = le.shape[0]
    Z = torch.zeros((), dtype=torch.float64)
    post = torch.zeros(T, dtype=torch.float64)
    trans = torch.zeros(2, 2, dtype=torch.float64)
    for path in itertools.product((0, 1), repeat=T):
        lp = li[path[0]] + sum(la[path[i - 1], path[i]] for i in range(1, T)) + sum(le[i, path[i]] for i in range(T))
        w = lp.exp()
        Z += w
        post += w * torch.tensor([1.0 if s == 0 else 0.0 for s in path], dtype=torch.float64)
        for i in range(1, T):
            trans[path[i - 1], path[i]] += w
    return Z.log(), post / Z, trans / Z


def test_native_against_enumeration_of_all_paths():
    seed = 4
    le, la, li = _problem(seed, 3, 6)
    le = le / 50.0  # moderate evidence so every path matters
    gam, xi, ll = native.forward_backward(le, la, li, True)
    for c in range(3):
        log_z, post, trans = _enumerate(le[c], la[c], li[c])
        torch.testing.assert_close(ll[c], log_z, rtol=0.0, atol=1e-12)
        torch.testing.assert_close(gam[c], post, rtol=0.0, atol=1e-12)
        torch.testing.assert_close(xi[c], trans, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("seed, N, T", [(5, 2000, 100), (13, 9, 3000), (21, 3001, 40)])
def test_float32_kernel_against_the_float64_kernel(seed, N, T):
    """float32 pairs run in float32 arithmetic (float64 sums): against the float64 kernel on the
    same (float32) numbers. Measured worst cases over these seeds: gamma 5e-7, xi 8e-7
    relative, log-likelihood 9e-8 relative; T = 3000 with |L| up to 2000 passes the float32
    range many times over (the per-step power-of-two rescaling)."""
    le, la, li = _problem(seed, N, T, torch.float32)
    gam, xi, ll = native.forward_backward(le, la, li, True)
    assert gam.dtype == xi.dtype == ll.dtype == torch.float32
    g64, x64, l64 = native.forward_backward(le.double(), la.double(), li.double(), True)
    torch.testing.assert_close(gam.double(), g64, rtol=0.0, atol=3e-6, msg=f"seed {seed}")
    torch.testing.assert_close(xi.double(), x64, rtol=3e-6, atol=3e-6, msg=f"seed {seed}")
    torch.testing.assert_close(ll.double(), l64, rtol=1e-6, atol=1e-5, msg=f"seed {seed}")
    g0, x0, l0 = native.forward_backward(le, la, li, False)
    torch.testing.assert_close(g0[:, 0], gam[:, 0], rtol=0.0, atol=0.0)
    torch.testing.assert_close(x0, xi, rtol=0.0, atol=0.0)
    # the float32 torch recursions (log space) are the less accurate of the two float32 passes
    err_torch = float((hmm._forward_backward(le, la, li, True)[0][..., 0].double() - g64).abs().max())
    assert float((gam.double() - g64).abs().max()) < err_torch


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("T", [1, 2, 15, 16, 17, 33, 400])
def test_renormalising_every_k_steps_matches_the_log_space_recursions(dtype, T):
    """A block renormalises its messages every K steps, K from its smallest transition
    probability. Blocks of 16 cells share one transition scale here, from a fair coin (the
    longest K) to near-deterministic chains (|logit| 300: every step; exactly 0 for one block),
    and T runs across the 8- and 16-step tiles of the transposed reads and their tails. The
    reference is the float64 log-space torch recursion; float32 against it within the float32
    pass's own round-off (the float32 test above)."""
    g = torch.Generator().manual_seed(31)
    scales = [0.0, 0.5, 2.0, 5.0, 10.0, 30.0, 300.0]
    N = 16 * (len(scales) + 1)
    L = torch.randn(N, T, generator=g, dtype=torch.float64) * 3.0
    L[torch.rand(N, T, generator=g, dtype=torch.float64) < 0.3] = 0.0
    # |L| up to ~1000, but not in the last two blocks, whose transitions are 0 (or exp(-300), 0 in
    # float32): there a strong free reading after a certain occupied one would make a path of
    # probability 0 in the ratios (exp(-1000) underflows), which the log-space recursion keeps
    L[: -32 : 5] *= 40.0
    le = hmm.log_emission_from_log_odds(L)
    s = torch.tensor(scales + [0.0], dtype=torch.float64).repeat_interleave(16)
    sign = torch.where(torch.rand(N, 2, generator=g, dtype=torch.float64) < 0.5, -1.0, 1.0).double()
    la = hmm.log_transition_from_logits(s * sign[:, 0], s * sign[:, 1])
    la[-16:, 0, 1] = -math.inf  # the last block: occupied never frees (a zero transition)
    la[-16:, 0, 0] = 0.0
    li = torch.log(torch.full((N, 2), 0.5, dtype=torch.float64))
    ref = hmm._forward_backward(le, la, li, True)
    gam, xi, ll = native.forward_backward(le.to(dtype), la.to(dtype), li.to(dtype), True)
    if dtype == torch.float64:
        torch.testing.assert_close(gam, ref[0][..., 0], rtol=0.0, atol=1e-11)
        torch.testing.assert_close(xi, ref[1], rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(ll, ref[2], rtol=1e-12, atol=1e-8)
    else:
        g64, x64, l64 = native.forward_backward(le.to(dtype).double(), la.to(dtype).double(),
                                                li.to(dtype).double(), True)
        torch.testing.assert_close(gam.double(), g64, rtol=0.0, atol=3e-6)
        torch.testing.assert_close(xi.double(), x64, rtol=3e-6, atol=3e-6)
        torch.testing.assert_close(ll.double(), l64, rtol=1e-6, atol=1e-5)
    fb = hmm.forward_backward(hmm.scale_emission(le.to(dtype)), la.to(dtype), li.to(dtype))  # the ratio path
    torch.testing.assert_close(fb.gamma[..., 0], gam, rtol=0.0, atol=1e-11 if dtype == torch.float64 else 3e-6)


def test_float32_kernel_against_enumeration_of_all_paths():
    seed = 4
    le, la, li = _problem(seed, 5, 6, torch.float32)  # five cells: a padded block of 16
    le = le / 50.0
    gam, xi, ll = native.forward_backward(le, la, li, True)
    for c in range(5):
        log_z, post, trans = _enumerate(le[c].double(), la[c].double(), li[c].double())
        torch.testing.assert_close(ll[c].double(), log_z, rtol=0.0, atol=2e-6)
        torch.testing.assert_close(gam[c].double(), post, rtol=0.0, atol=1e-6)
        torch.testing.assert_close(xi[c].double(), trans, rtol=2e-6, atol=1e-6)


def test_float32_ratios_with_float32_transitions_run_in_float32():
    seed = 22
    le, la, li = _problem(seed, 101, 60)
    se = hmm.scale_emission(le)
    fb32 = hmm.forward_backward(hmm.ScaledEmission(se.ratio.float(), se.log_scale), la.float(), li.float())
    assert fb32.gamma.dtype == torch.float32
    fb64 = hmm.forward_backward(hmm.ScaledEmission(se.ratio.float().double(), se.log_scale), la.float().double(),
                                li.float().double())
    torch.testing.assert_close(fb32.gamma.double(), fb64.gamma, rtol=0.0, atol=3e-6)
    torch.testing.assert_close(fb32.xi.double(), fb64.xi, rtol=3e-6, atol=3e-6)
    torch.testing.assert_close(fb32.log_likelihood.double(), fb64.log_likelihood, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_nan_in_the_pairs_is_an_error(dtype):
    le, la, li = _problem(23, 21, 7, dtype)  # a full block and a padded one in either precision
    for cell in (0, 20):
        bad = le.clone()
        bad[cell, 3, 1] = math.nan
        with pytest.raises(ValueError, match="NaN"):
            hmm.forward_backward(bad, la, li)
    both = le.clone()
    both[5, 2] = -math.inf
    with pytest.raises(ValueError, match="both states are impossible"):
        hmm.forward_backward(both, la, li)
    # 37 steps: steps 0-31 are read in transposed tiles, 32-36 one value at a time
    le, la, li = _problem(24, 21, 37, dtype)
    for cell, step in ((0, 3), (20, 3), (7, 35)):
        bad = le.clone()
        bad[cell, step, 0] = math.nan
        with pytest.raises(ValueError, match="NaN"):
            hmm.forward_backward(bad, la, li)
        both = le.clone()
        both[cell, step] = -math.inf
        with pytest.raises(ValueError, match="both states are impossible"):
            hmm.forward_backward(both, la, li)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_pairs_with_an_impossible_state(dtype):
    le = torch.log(torch.full((3, 5, 2), 0.5, dtype=torch.float64))
    le[0, 2, 0] = -math.inf  # cell 0: free at t = 2
    le[1, 3, 1] = -math.inf  # cell 1: occupied at t = 3
    la = hmm.log_transition_from_logits(torch.tensor([1.0, -0.5, 0.2], dtype=torch.float64),
                                        torch.tensor([0.3, 2.0, -1.0], dtype=torch.float64))
    li = torch.log(torch.full((3, 2), 0.5, dtype=torch.float64))
    fb = hmm.forward_backward(le.to(dtype), la.to(dtype), li.to(dtype))
    assert float(fb.gamma[0, 2, 0]) == 0.0 and float(fb.gamma[1, 3, 0]) == 1.0
    ref = hmm._forward_backward(le, la, li, True)
    tol = 1e-14 if dtype == torch.float64 else 1e-6
    torch.testing.assert_close(fb.gamma.double(), ref[0], rtol=0.0, atol=tol)
    torch.testing.assert_close(fb.log_likelihood.double(), ref[2], rtol=0.0, atol=tol)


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


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_disabled_kernel_falls_back(monkeypatch, dtype):
    le, la, li = _problem(7, 20, 8, dtype)
    fast = hmm.forward_backward(le, la, li)
    monkeypatch.setitem(native._state, "lib", None)
    monkeypatch.setitem(native._state, "why", "disabled in this test")
    assert not native.available()
    fb = hmm.forward_backward(le, la, li)  # the torch path
    ref = hmm._forward_backward(le, la, li, True)
    torch.testing.assert_close(fb.gamma, ref[0], rtol=0.0, atol=0.0)
    # and the two agree (float32: the torch recursions' own round-off, measured 4e-7 here)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(fb.gamma, fast.gamma, rtol=0.0, atol=tol)
    torch.testing.assert_close(fb.xi, fast.xi, rtol=tol, atol=tol)
    with pytest.raises(ValueError, match="NaN"):
        bad = le.clone()
        bad[0, 0, 0] = math.nan
        hmm.forward_backward(bad, la, li)
    with pytest.raises(RuntimeError, match="not available"):
        native.forward_backward(le, la, li, True)


# --- scaled emissions (hmm.ScaledEmission): the kernel's own input ---------------------------

@pytest.mark.parametrize("N", [1, 3, 4, 7, 501])  # not multiples of four: the padded last block
def test_scaled_kernel_equals_the_log_space_recursions(N):
    seed = 11
    le, la, li = _problem(seed, N, 29)
    ref = hmm._forward_backward(le, la, li, True)  # the torch recursions, log space
    fb = hmm.forward_backward(hmm.scale_emission(le), la, li)
    torch.testing.assert_close(fb.gamma, ref[0], rtol=0.0, atol=1e-12, msg=f"seed {seed}")
    torch.testing.assert_close(fb.xi, ref[1], rtol=1e-10, atol=1e-12, msg=f"seed {seed}")
    torch.testing.assert_close(fb.log_likelihood, ref[2], rtol=1e-13, atol=1e-9, msg=f"seed {seed}")
    g0 = hmm.forward_backward(hmm.scale_emission(le), la, li, full_gamma=False).gamma
    torch.testing.assert_close(g0[..., 0, :], fb.gamma[..., 0, :], rtol=0.0, atol=0.0)


def test_scaled_kernel_against_enumeration_of_all_paths():
    seed = 12
    le, la, li = _problem(seed, 5, 6)
    le = le / 50.0
    fb = hmm.forward_backward(hmm.scale_emission(le), la, li)
    for c in range(5):  # five cells: one full block of four and a padded one
        log_z, post, trans = _enumerate(le[c], la[c], li[c])
        torch.testing.assert_close(fb.log_likelihood[c], log_z, rtol=0.0, atol=1e-12)
        torch.testing.assert_close(fb.gamma[c, :, 0], post, rtol=0.0, atol=1e-12)
        torch.testing.assert_close(fb.xi[c], trans, rtol=1e-12, atol=1e-14)


def test_scaled_kernel_rescales_long_chains_without_underflow():
    # 3000 steps of strong evidence: the unnormalised messages pass 2^-300 many times over
    seed = 13
    le, la, li = _problem(seed, 9, 3000)
    ref = hmm._forward_backward(le, la, li, True)
    se = hmm.scale_emission(le)
    # the kernel's messages carry p(y) / exp(log_scale): every cell is rescaled at least 4 times
    assert float((ref[2] - se.log_scale).max()) < -4 * 300 * math.log(2.0)
    fb = hmm.forward_backward(se, la, li)
    torch.testing.assert_close(fb.gamma, ref[0], rtol=0.0, atol=1e-10)
    torch.testing.assert_close(fb.xi, ref[1], rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(fb.log_likelihood, ref[2], rtol=1e-12, atol=1e-8)


def test_an_impossible_state_keeps_its_sign():
    # e_occ = -inf (ratio -0.0) and e_free = -inf (ratio +0.0) force the state of that step
    le = torch.log(torch.full((2, 5, 2), 0.5, dtype=torch.float64))
    le[0, 2, 0] = -math.inf  # cell 0: free at t = 2
    le[1, 3, 1] = -math.inf  # cell 1: occupied at t = 3
    se = hmm.scale_emission(le)
    assert bool(torch.signbit(se.ratio[0, 2])) and float(se.ratio[0, 2]) == 0.0
    assert not bool(torch.signbit(se.ratio[1, 3])) and float(se.ratio[1, 3]) == 0.0
    la = hmm.log_transition_from_logits(torch.tensor([1.0, -0.5], dtype=torch.float64), torch.tensor([0.3, 2.0], dtype=torch.float64))
    li = torch.log(torch.full((2, 2), 0.5, dtype=torch.float64))
    fb = hmm.forward_backward(se, la, li)
    assert float(fb.gamma[0, 2, 0]) == 0.0 and float(fb.gamma[1, 3, 0]) == 1.0
    ref = hmm._forward_backward(le, la, li, True)
    torch.testing.assert_close(fb.gamma, ref[0], rtol=0.0, atol=1e-14)
    torch.testing.assert_close(fb.log_likelihood, ref[2], rtol=0.0, atol=1e-14)
    with pytest.raises(ValueError, match="both states are impossible"):
        hmm.scale_emission(torch.full((1, 2, 2), -math.inf, dtype=torch.float64))


def test_float32_ratios_are_the_likelihood_of_rounded_emissions():
    seed = 14
    le, la, li = _problem(seed, 300, 50)
    se32 = hmm.scale_emission(le, dtype=torch.float32)
    assert se32.ratio.dtype == torch.float32
    fb = hmm.forward_backward(se32, la, li)
    # the exact answer for the emissions the float32 ratios stand for
    r = se32.ratio.double()
    neg = torch.signbit(r)
    pairs = torch.stack([torch.where(neg, torch.log(-r), 0.0), torch.where(neg, 0.0, torch.log(r))], -1)
    ref = hmm._forward_backward(pairs, la, li, True)
    torch.testing.assert_close(fb.gamma, ref[0], rtol=0.0, atol=1e-12)
    torch.testing.assert_close(fb.log_likelihood, ref[2] + se32.log_scale, rtol=1e-13, atol=1e-9)
    # and within float32 rounding of the float64 emissions
    exact = hmm._forward_backward(le, la, li, True)
    assert float((fb.gamma - exact[0]).abs().max()) < 1e-6


def test_scaled_log_likelihood_gradient_equals_the_pairs():
    seed = 15
    le, la, li = _problem(seed, 40, 12)
    l11 = torch.randn(40, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)).requires_grad_(True)
    l22 = (l11.detach() * 0.5 + 1.0).requires_grad_(True)
    grads = []
    for em in (le, hmm.scale_emission(le)):
        ll = hmm.log_likelihood(em, hmm.log_transition_from_logits(l11, l22), li).sum()
        g = torch.autograd.grad(ll, (l11, l22))
        grads.append((ll.detach(), g))
    torch.testing.assert_close(grads[1][0], grads[0][0], rtol=1e-13, atol=1e-9)
    for a, b in zip(grads[1][1], grads[0][1]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_scaled_torch_fallback_equals_the_kernel(monkeypatch):
    le, la, li = _problem(16, 33, 10)
    se = hmm.scale_emission(le)
    fast = hmm.forward_backward(se, la, li)
    monkeypatch.setitem(native._state, "lib", None)
    monkeypatch.setitem(native._state, "why", "disabled in this test")
    slow = hmm.forward_backward(se, la, li)
    torch.testing.assert_close(slow.gamma, fast.gamma, rtol=0.0, atol=1e-12)
    torch.testing.assert_close(slow.xi, fast.xi, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(slow.log_likelihood, fast.log_likelihood, rtol=1e-13, atol=1e-9)


def test_scale_log_odds_matches_the_pairs_and_the_hit_rate_model():
    from torchmap.model.emission import LearnedHitRate

    g = torch.Generator().manual_seed(17)
    L = torch.randn(70, 20, generator=g, dtype=torch.float64) * 4
    L[torch.rand(70, 20, generator=g) < 0.4] = 0.0
    a = hmm.scale_log_odds(L)
    b = hmm.scale_emission(hmm.log_emission_from_log_odds(L))
    torch.testing.assert_close(a.ratio, b.ratio, rtol=1e-15, atol=0.0)
    torch.testing.assert_close(a.log_scale, b.log_scale, rtol=1e-14, atol=1e-13)
    hits = torch.poisson(torch.full((70, 20), 0.7, dtype=torch.float64), generator=g)
    passes = torch.poisson(torch.full((70, 20), 1.3, dtype=torch.float64), generator=g)
    model = LearnedHitRate(hits, passes, torch.arange(70) % 3, init=(0.6, 0.05))
    s1 = model.scaled()
    s2 = hmm.scale_emission(model.log_emission())
    torch.testing.assert_close(s1.ratio, s2.ratio, rtol=1e-12, atol=1e-300)
    torch.testing.assert_close(s1.log_scale, s2.log_scale, rtol=1e-13, atol=1e-11)
    model.set_rates(torch.tensor([[0.7, 0.02]] * 3, dtype=torch.float64))  # the cache follows the rates
    torch.testing.assert_close(model.scaled().ratio, hmm.scale_emission(model.log_emission()).ratio, rtol=1e-12, atol=1e-300)
    with pytest.raises(ValueError, match="NaN"):
        hmm.scale_log_odds(torch.tensor([[0.0, math.nan]]))


def test_the_kernel_is_built_from_its_package_file_and_cached_by_its_text(tmp_path, monkeypatch):
    """forward_backward.c is what gets compiled; the cached library is named by a hash of its
    text, so a changed source is built anew (and the unchanged one reused)."""
    from pathlib import Path

    source = native._source()
    assert source == (Path(native.__file__).parent / native.SOURCE_FILE).read_text(encoding="utf-8")
    assert "torchmap_fb_pairs_f64" in source and "torchmap_fb_r64_s64" in source and "torchmap_scale_f64" in source
    changed = source + "\n/* a comment is a change */\n"
    assert native._library_path(changed) != native._library_path(source)
    monkeypatch.setenv("TORCHMAP_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_state", {})
    monkeypatch.setattr(native, "_source", lambda: changed)
    assert native._build() is not None, native._state.get("why")
    assert [p.name for p in tmp_path.glob("*.so")] == [native._library_path(changed).name]
    monkeypatch.setattr(native, "_source", lambda: source)
    assert native._build() is not None
    assert sorted(p.name for p in tmp_path.glob("*.so")) == sorted(
        {native._library_path(changed).name, native._library_path(source).name})


@pytest.mark.parametrize("level", [0, 1])
def test_the_avx2_and_baseline_blocks_match_the_kernel_in_use(tmp_path, level):
    """The kernel picks AVX-512, AVX2 + FMA or the baseline code at run time, so a test machine
    runs only one of them. The others, built with the level fixed (``-DTM_LEVEL``), against the
    loaded kernel on cells and steps that leave partial blocks and partial tiles: float64
    within round-off (the baseline has no fused multiply-add), float32 within its own."""
    import ctypes
    import shutil

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    src = tmp_path / "fb.c"
    src.write_text(native._source())
    lib_path = tmp_path / f"fb{level}.so"
    native.compile_library(cc, src, lib_path, (f"TM_LEVEL={level}",))
    lib = ctypes.CDLL(str(lib_path))
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 3e-6)):
        le, la, li = _problem(41, 37, 29, dtype)
        ref = native.forward_backward(le, la, li, True, both_states=True)
        N, T = le.shape[:2]
        gam = torch.empty(N, T, 2, dtype=dtype)
        xi = torch.empty(N, 2, 2, dtype=dtype)
        ll = torch.empty(N, dtype=dtype)
        fn = getattr(lib, "torchmap_fb_pairs_f64" if dtype == torch.float64 else "torchmap_fb_pairs_f32")
        fn.restype = ctypes.c_int64
        ptr = [ctypes.c_void_p(t.data_ptr()) for t in (le.contiguous(), la.contiguous(), li.contiguous(), gam, xi, ll)]
        assert fn(*ptr, ctypes.c_int64(N), ctypes.c_int64(T), ctypes.c_int(2), ctypes.c_int(1)) == 0
        torch.testing.assert_close(gam, ref[0], rtol=0.0, atol=tol, msg=f"level {level} {dtype}")
        torch.testing.assert_close(xi, ref[1], rtol=tol, atol=tol, msg=f"level {level} {dtype}")
        torch.testing.assert_close(ll, ref[2], rtol=tol, atol=tol * 10, msg=f"level {level} {dtype}")
