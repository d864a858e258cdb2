"""Convergence monitor: records an objective per iteration and decides when to stop.

Modelled on hmmlearn's ``ConvergenceMonitor``: the solver calls ``report(value)`` once per
iteration; the monitor keeps the history (saved with the map and plotted), says when the
relative change has fallen below ``tol``, and warns when an ascent method's objective goes
*down* by more than round-off, which for EM means a bug (EM's log posterior never decreases
when each M-step is an ascent step).
"""

from __future__ import annotations

import math
import warnings

__all__ = ["ConvergenceMonitor", "ObjectiveDecreaseWarning"]


class ObjectiveDecreaseWarning(RuntimeWarning):
    """An ascent method's objective went down by more than round-off."""


class ConvergenceMonitor:
    """Objective history and stopping rule of one iterative run.

    Converged means: at least two values were reported and the last relative change
    ``|v_k - v_{k-1}| / max(|v_{k-1}|, 1e-300)`` is below ``tol``, and, when ``gtol`` is set,
    the gradient size reported with the last value is at most ``gtol`` (a slow plateau of the
    objective alone does not count as converged). ``stop`` is true when the
    run converged or reached ``max_iter`` reports.

    Args:
        tol: relative-change tolerance, >= 0 (0 means "never converge by tolerance").
        max_iter: maximum number of reports (iterations), >= 1.
        increasing: True for an ascent method (objective should never go down); False for
            a descent method (objective should never go up).
        name: what the objective is, for messages and ``to_dict`` (e.g. "log_posterior").
        roundoff_rtol: a move against the expected direction smaller than
            ``roundoff_rtol * max(1, |v_{k-1}|)`` is treated as round-off and not warned
            about (1e-9 suits float64 sums over ~10^4 cells; use ~1e-4 for float32).
        gtol: None (the relative change decides alone) or a bound on the ``grad_norm`` that
            ``report`` receives (the solver says which norm; "map" reports the RMS gradient).
    """

    def __init__(
        self,
        tol: float = 1e-8,
        max_iter: int = 100,
        increasing: bool = True,
        name: str = "objective",
        roundoff_rtol: float = 1e-9,
        gtol: float | None = None,
    ) -> None:
        if not (isinstance(tol, (int, float)) and tol >= 0 and math.isfinite(tol)):
            raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
        if not (isinstance(max_iter, int) and max_iter >= 1):
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        if not (isinstance(roundoff_rtol, (int, float)) and roundoff_rtol >= 0):
            raise ValueError(f"roundoff_rtol must be a number >= 0, got {roundoff_rtol!r}")
        if gtol is not None and not (isinstance(gtol, (int, float)) and gtol >= 0 and math.isfinite(gtol)):
            raise ValueError(f"gtol must be None or a finite number >= 0, got {gtol!r}")
        self.tol = float(tol)
        self.gtol = None if gtol is None else float(gtol)
        self.max_iter = int(max_iter)
        self.increasing = bool(increasing)
        self.name = str(name)
        self.roundoff_rtol = float(roundoff_rtol)
        self.reset()

    def reset(self) -> None:
        """Start a new run: clear the history and re-arm the (once per run) warning."""
        self.history: list[float] = []
        self.grad_norms: list[float] = []  # |gradient|_2 per report, where the solver gives it
        self.converged: bool = False
        self.n_wrong_way: int = 0  # moves against the expected direction beyond round-off
        self.max_wrong_way: float = 0.0  # largest such move (absolute size)
        self._warned = False

    @property
    def iter(self) -> int:
        """Number of values reported so far."""
        return len(self.history)

    @property
    def stop(self) -> bool:
        """True when the run converged or used up ``max_iter`` reports."""
        return self.converged or self.iter >= self.max_iter

    def report(self, value: float, grad_norm: float | None = None) -> bool:
        """Record one iteration's objective.

        Args:
            value: the objective after this iteration (a finite float or 0-d tensor).
            grad_norm: the size of the objective's gradient there (kept in ``grad_norms``;
                needed for convergence when ``gtol`` is set).
        Returns:
            ``self.converged`` after recording ``value``.
        Raises:
            ValueError: if ``value`` is not finite.
        """
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"value must be a finite number, got {value!r} at iteration {self.iter}")
        if self.history:
            prev = self.history[-1]
            change = value - prev
            wrong_way = -change if self.increasing else change
            if wrong_way > self.roundoff_rtol * max(1.0, abs(prev)):
                self.n_wrong_way += 1
                self.max_wrong_way = max(self.max_wrong_way, wrong_way)
                if not self._warned:
                    self._warned = True
                    direction = "decreased" if self.increasing else "increased"
                    warnings.warn(
                        f"{self.name} {direction} by {wrong_way:.6g} (from {prev:.12g} to "
                        f"{value:.12g}) at iteration {self.iter}; an "
                        f"{'ascent' if self.increasing else 'descent'} method should never do "
                        "that (warned once per run)",
                        ObjectiveDecreaseWarning,
                        stacklevel=2,
                    )
            self.converged = abs(change) < self.tol * max(abs(prev), 1e-300) and (
                self.gtol is None or (grad_norm is not None and float(grad_norm) <= self.gtol)
            )
        self.history.append(value)
        if grad_norm is not None:
            self.grad_norms.append(float(grad_norm))
        return self.converged

    def to_dict(self) -> dict:
        """JSON-able summary: settings, history and flags."""
        return {
            "name": self.name,
            "tol": self.tol,
            "gtol": self.gtol,
            "max_iter": self.max_iter,
            "increasing": self.increasing,
            "roundoff_rtol": self.roundoff_rtol,
            "history": list(self.history),
            "grad_norms": list(self.grad_norms),
            "iter": self.iter,
            "converged": self.converged,
            "n_wrong_way": self.n_wrong_way,
            "max_wrong_way": self.max_wrong_way,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "ConvergenceMonitor":
        """Rebuild a monitor (to resume a run) from ``to_dict``'s output."""
        m = cls(
            tol=d["tol"],
            max_iter=d["max_iter"],
            increasing=d["increasing"],
            name=d["name"],
            roundoff_rtol=d.get("roundoff_rtol", 1e-9),
            gtol=d.get("gtol"),
        )
        m.history = [float(v) for v in d["history"]]
        m.grad_norms = [float(v) for v in d.get("grad_norms", [])]
        m.converged = bool(d["converged"])
        m.n_wrong_way = int(d.get("n_wrong_way", 0))
        m.max_wrong_way = float(d.get("max_wrong_way", 0.0))
        m._warned = m.n_wrong_way > 0
        return m

    def __repr__(self) -> str:
        last = self.history[-1] if self.history else None
        return (
            f"ConvergenceMonitor(name={self.name!r}, iter={self.iter}/{self.max_iter}, "
            f"last={last!r}, converged={self.converged})"
        )
