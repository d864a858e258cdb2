"""The solvers of the Markov-chain field and their registry ``SOLVERS`` (paper Sections 3-4).

Each solver is a :class:`~torchmap.inference.solvers.base.Solver` subclass (its settings, each
default written once, and its hooks into the set-up) with its ``solve(problem) -> Solution``
function, in a module of its own; ``torchmap.inference.fit.fit_map`` builds the
:class:`~torchmap.inference.solvers.base.Problem` and calls ``solver.solve``. A new solver is one
module plus one entry below.

- ``"em"`` (:mod:`.em`, :class:`EMSolver`): EM, E-step forward-backward, M-step LBFGS on whitened w (eqs 55-62).
- ``"map"`` (:mod:`.map`, :class:`MapSolver`): the same log posterior maximised directly by LBFGS.
- ``"paper"`` (:mod:`.paper`, :class:`PaperSolver`): the paper's projected gradient line search
  (Sections 4.1, 6.4), with its fake unknown observations and its dense prior.
- ``"independent"`` (:mod:`.independent`, :class:`IndependentSolver`): per-cell Baum-Welch
  without prior (eqs 18-19).

Imports go one way: ``inference.fit -> inference.solvers -> prior``.
"""

from __future__ import annotations

from torchmap.inference.solvers.base import MAX_LOGIT, Problem, Solution, Solver, map_objective
from torchmap.inference.solvers.em import EMSolver
from torchmap.inference.solvers.independent import IndependentSolver
from torchmap.inference.solvers.map import MapSolver
from torchmap.inference.solvers.paper import PaperSolver, fake_unknown_mask

__all__ = ["SOLVERS", "Solver", "EMSolver", "MapSolver", "PaperSolver", "IndependentSolver", "Problem", "Solution",
           "MAX_LOGIT", "map_objective", "fake_unknown_mask", "make_solver"]

#: name -> Solver class. ``fit_map(..., solver=name)`` is ``solver=SOLVERS[name]()``.
SOLVERS: dict[str, type[Solver]] = {
    "em": EMSolver,
    "map": MapSolver,
    "paper": PaperSolver,
    "independent": IndependentSolver,
}


def make_solver(solver="map", *, max_iter: int | None = None, tol: float | None = None, init_a: float | None = None,
                options: dict | None = None) -> Solver:
    """A Solver object from a name of ``SOLVERS`` or a Solver, with the keyword shortcuts applied.

    Args:
        solver: a :class:`Solver` object or a key of ``SOLVERS`` (its defaults)
        max_iter, tol, init_a: replace the solver's setting when not None
        options: replace the solver's own settings (keys of ``type(solver).option_names()``)
    Raises:
        ValueError: an unknown name or option key, or a bad value (naming it).
    """
    if isinstance(solver, str):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {sorted(SOLVERS)} or a Solver object, got {solver!r}")
        cls = SOLVERS[solver]
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be None or a dict, got {type(options).__name__}")
        opts = dict(options or {})
        unknown = set(opts) - set(cls.option_names())
        if unknown:
            raise ValueError(f"options: unknown key(s) {sorted(unknown)} for solver {solver!r}; "
                             f"known: {sorted(cls.option_names())}")
        settings = {k: v for k, v in (("max_iter", max_iter), ("tol", tol), ("init_a", init_a)) if v is not None}
        return cls(**settings, **opts)
    if not isinstance(solver, Solver):
        raise ValueError(f"solver must be one of {sorted(SOLVERS)} or a Solver object, got {solver!r}")
    return solver.replace(max_iter=max_iter, tol=tol, init_a=init_a, options=options)
