"""torchmap.inference.lbfgs.LBFGS: torch.optim.LBFGS's iterates bit for bit, without torch._dynamo."""

import subprocess
import sys

import pytest
import torch

from torchmap.inference.lbfgs import LBFGS


def _rosenbrock(x):
    """Sum of the 2-D Rosenbrock function over consecutive pairs; x (n,)."""
    return (100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2).sum()


def _run(make, x0, steps, **kw):
    x = x0.clone().requires_grad_(True)
    opt = make(x, **kw)
    values = []

    def closure():
        opt.zero_grad()
        f = _rosenbrock(x)
        f.backward()
        return f

    for _ in range(steps):
        values.append(float(opt.step(closure).detach()))
    return x.detach(), values, opt.state[x]


@pytest.mark.parametrize("kw", [dict(max_iter=1, max_eval=30, history_size=30, line_search_fn="strong_wolfe",
                                     tolerance_grad=1e-12, tolerance_change=1e-15),
                                dict(max_iter=40, history_size=5, line_search_fn="strong_wolfe"),
                                dict(max_iter=15, lr=0.01)])
def test_same_iterates_and_state_as_torch(kw):
    x0 = torch.linspace(-1.5, 1.2, 12, dtype=torch.float64)
    ours = _run(lambda x, **k: LBFGS(x, lr=k.pop("lr", 1.0), **k), x0, 6, **dict(kw))
    theirs = _run(lambda x, **k: torch.optim.LBFGS([x], lr=k.pop("lr", 1.0), **k), x0, 6, **dict(kw))
    torch.testing.assert_close(ours[0], theirs[0], rtol=0.0, atol=0.0)
    assert ours[1] == theirs[1]
    assert ours[2]["n_iter"] == theirs[2]["n_iter"] and ours[2]["func_evals"] == theirs[2]["func_evals"]
    torch.testing.assert_close(ours[2]["prev_flat_grad"], theirs[2]["prev_flat_grad"], rtol=0.0, atol=0.0)
    assert float(_rosenbrock(ours[0])) < float(_rosenbrock(x0))


def test_same_iterates_when_the_closure_hands_back_a_cached_gradient():
    """The map solver's closure sets .grad to a cached tensor on a repeated point; the flat
    gradient is a view of .grad (no copy), so the iterates must not depend on that sharing."""
    x0 = torch.linspace(-1.5, 1.2, 12, dtype=torch.float64)
    kw = dict(max_iter=1, max_eval=30, history_size=30, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
              tolerance_change=1e-15)
    out = []
    for make in (lambda x: LBFGS(x, **kw), lambda x: torch.optim.LBFGS([x], **kw)):
        x = x0.clone().requires_grad_(True)
        opt = make(x)
        cache = {}

        def closure():
            if cache and torch.equal(x.detach(), cache["x"]):
                x.grad = cache["grad"]
                return cache["loss"]
            opt.zero_grad()
            f = _rosenbrock(x)
            f.backward()
            cache.update(x=x.detach().clone(), loss=f.detach(), grad=x.grad)
            return f

        for _ in range(8):
            opt.step(closure)
            closure()  # the solver's monitor reads F and the gradient at the new point
        out.append(x.detach().clone())
    torch.testing.assert_close(out[0], out[1], rtol=0.0, atol=0.0)
    x = torch.ones(4, dtype=torch.float64, requires_grad=True)
    (x * x).sum().backward()
    assert LBFGS(x)._gather_flat_grad().data_ptr() == x.grad.data_ptr()  # a view, not a copy


def test_zero_grad_and_bad_arguments():
    x = torch.ones(3, dtype=torch.float64, requires_grad=True)
    opt = LBFGS(x)
    (x * x).sum().backward()
    opt.zero_grad(set_to_none=False)
    assert x.grad is not None and float(x.grad.abs().max()) == 0.0
    opt.zero_grad()
    assert x.grad is None
    with pytest.raises(ValueError, match="param"):
        LBFGS([x])
    with pytest.raises(ValueError, match="lr"):
        LBFGS(x, lr=-1.0)


def test_a_step_does_not_import_torch_dynamo():
    code = ("import sys, torch\n"
            "from torchmap.inference.lbfgs import LBFGS\n"
            "x = torch.zeros(4, dtype=torch.float64, requires_grad=True)\n"
            "opt = LBFGS(x, max_iter=5, line_search_fn='strong_wolfe')\n"
            "def closure():\n"
            "    opt.zero_grad()\n"
            "    f = ((x - 1.0) ** 2).sum()\n"
            "    f.backward()\n"
            "    return f\n"
            "opt.step(closure)\n"
            "assert float((x - 1.0).abs().max()) < 1e-9\n"
            "print('torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("max_iter", [1, 4])
def test_kept_pair_buffers_give_torch_iterates_and_are_reused(max_iter):
    """The curvature pairs are copied into reused buffers after each step: the iterates stay
    torch's bit for bit while the history wraps many times, and the buffers stop growing at
    two per pair kept."""
    x0 = torch.linspace(-1.5, 1.2, 12, dtype=torch.float64)
    kw = dict(max_iter=max_iter, max_eval=30 * max_iter, history_size=3, line_search_fn="strong_wolfe",
              tolerance_grad=1e-14, tolerance_change=1e-16)
    ours = _run(lambda x, **k: LBFGS(x, **k), x0, 25, **kw)
    theirs = _run(lambda x, **k: torch.optim.LBFGS([x], **k), x0, 25, **kw)
    torch.testing.assert_close(ours[0], theirs[0], rtol=0.0, atol=0.0)
    assert ours[1] == theirs[1]
    assert ours[2]["n_iter"] == theirs[2]["n_iter"] > 3 * 3  # the history wrapped
    for key in ("old_dirs", "old_stps"):
        assert len(ours[2][key]) == 3
        for a, b in zip(ours[2][key], theirs[2][key]):
            torch.testing.assert_close(a, b, rtol=0.0, atol=0.0)
    x = torch.zeros(12, dtype=torch.float64, requires_grad=True)
    opt = LBFGS(x, **kw)

    def closure():
        opt.zero_grad()
        f = _rosenbrock(x)
        f.backward()
        return f

    for _ in range(25):
        opt.step(closure)
    pool = {id(b) for b in opt._pair_buffers}
    assert len(pool) <= 2 * 3 + 2 * max_iter  # at most one step's new pairs beyond the history
    assert all(id(t) in pool for key in ("old_dirs", "old_stps") for t in opt.state[x][key])
