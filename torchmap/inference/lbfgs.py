"""``torch.optim.LBFGS`` on one tensor, without ``torch.optim.Optimizer``'s set-up.

:class:`LBFGS` runs torch's own ``LBFGS.step`` (the same two-loop recursion and strong-Wolfe
line search, operation for operation, so the same iterates to the last bit) on a single
parameter tensor. What it leaves out is ``Optimizer.__init__`` and ``Optimizer.zero_grad``:
they are wrapped in ``torch._disable_dynamo``, whose first call imports ``torch._dynamo``
(1.75 s of CPU time on this project's machine, once per process), and a parameter-group,
hook and profiler machinery that one tensor does not need, and the copy by which torch
concatenates the gradients of its parameters (one tensor's gradient is its own flat view).
What it adds: the curvature pairs torch stores are moved into buffers the optimiser reuses
(the same values), so that a long run's history does not fragment the heap.
Every LBFGS in torchmap (the map solver, the em M-step, the pose alignment, the follower fit)
is this one.
"""

from __future__ import annotations

from collections import OrderedDict, defaultdict

import torch

__all__ = ["LBFGS"]


class LBFGS(torch.optim.LBFGS):
    """``torch.optim.LBFGS([param], ...)`` for one tensor; the same ``step(closure)`` and ``state``.

    Args:
        param: the tensor optimised in place (``requires_grad``), any shape
        lr, max_iter, max_eval, tolerance_grad, tolerance_change, history_size, line_search_fn:
            as ``torch.optim.LBFGS`` (``max_eval`` None = ``max_iter * 5 // 4``)
    Attributes:
        state: ``{param: {...}}`` as torch's (``n_iter``, ``func_evals``, ``prev_flat_grad``, ...)
    Raises:
        ValueError: ``param`` is not a tensor, or a negative ``lr``.
    """

    def __init__(self, param: torch.Tensor, lr: float = 1.0, max_iter: int = 20, max_eval: int | None = None,
                 tolerance_grad: float = 1e-7, tolerance_change: float = 1e-9, history_size: int = 100,
                 line_search_fn: str | None = None) -> None:
        # torch.optim.Optimizer.__init__ replaced by the state its LBFGS.step reads
        if not isinstance(param, torch.Tensor):
            raise ValueError(f"param must be one torch.Tensor, got {type(param).__name__}")
        if not 0.0 <= lr:
            raise ValueError(f"lr must be >= 0, got {lr!r}")
        if max_eval is None:
            max_eval = max_iter * 5 // 4
        self.defaults = {"lr": lr, "max_iter": max_iter, "max_eval": max_eval, "tolerance_grad": tolerance_grad,
                         "tolerance_change": tolerance_change, "history_size": history_size,
                         "line_search_fn": line_search_fn}
        self.state = defaultdict(dict)
        self.param_groups = [{"params": [param], **self.defaults}]
        self._params = self.param_groups[0]["params"]
        self._numel_cache = None
        # read by Optimizer.profile_hook_step when torch has wrapped LBFGS.step with it
        self._optimizer_step_pre_hooks = OrderedDict()
        self._optimizer_step_post_hooks = OrderedDict()

    def _gather_flat_grad(self) -> torch.Tensor:
        """The gradient as a flat view, not torch's concatenated copy: with one parameter the
        values are the same; torch's step only reads it and clones what it keeps (the line
        search's brackets, ``prev_flat_grad``), and every closure in torchmap drops the old
        gradient (``zero_grad()``) before ``backward`` makes a new one."""
        p = self._params[0]
        g = p.grad
        if g is None or g.is_sparse or torch.is_complex(g) or not g.is_contiguous():
            return super()._gather_flat_grad()
        return g.view(-1)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Drop the parameter's gradient (``set_to_none=False``: zero it in place)."""
        for p in self._params:
            if p.grad is None:
                continue
            if set_to_none:
                p.grad = None
            else:
                p.grad.detach_().zero_()

    def step(self, closure):
        """torch's ``LBFGS.step(closure)``; then the curvature pair it stored, if any, is moved
        into a kept buffer (:meth:`_keep_pairs`)."""
        loss = super().step(closure)
        self._keep_pairs()
        return loss

    def _keep_pairs(self) -> None:
        """Move the (y, s) pairs torch stored in this step into buffers this optimiser reuses.

        torch stores each pair as two fresh tensors and frees the oldest pair when the history
        is full: at 10^6 cells two 26 MB blocks that live ``history_size`` iterations are
        allocated among each iteration's temporaries, and the heap fragments around them.
        Here each new pair is copied (exact) into buffers freed by the pairs torch dropped, so
        the history's blocks are allocated once; the fresh tensors die with the iteration's
        other temporaries. The two-loop recursion reads the same values.
        """
        st = self.state.get(self._params[0])
        if not st or not st.get("old_dirs"):
            return
        pool = self.__dict__.setdefault("_pair_buffers", [])
        lists = (st["old_dirs"], st["old_stps"])
        kept = {id(b) for b in pool}
        in_use = {id(t) for lst in lists for t in lst}
        if in_use <= kept:
            return  # no new pair this step
        free = [b for b in pool if id(b) not in in_use]
        for lst in lists:
            for i, new in enumerate(lst):
                if id(new) in kept:
                    continue
                if free and free[-1].shape == new.shape and free[-1].dtype == new.dtype:
                    buf = free.pop()
                else:
                    buf = torch.empty_like(new)
                    pool.append(buf)
                buf.copy_(new)
                lst[i] = buf
