"""The solvers of the Markov-chain field and their registry ``SOLVERS`` (paper Sections 3-4).

Each solver is a function ``solver(problem: Problem) -> Solution`` in a module of its own;
``torchmap.inference.fit.fit_map`` builds the :class:`~torchmap.inference.solvers.base.Problem`
and calls ``SOLVERS[name]``. A new solver is one module plus one entry below.

- ``"em"`` (:mod:`.em`): EM, E-step forward-backward, M-step LBFGS on whitened w (eqs 55-62).
- ``"map"`` (:mod:`.map`): the same log posterior maximised directly by LBFGS.
- ``"paper"`` (:mod:`.paper`): the paper's projected gradient line search (Sections 4.1, 6.4).
- ``"independent"`` (:mod:`.independent`): per-cell Baum-Welch without prior (eqs 18-19).

Imports go one way: ``inference.fit -> inference.solvers -> prior``.
"""

from __future__ import annotations

from typing import Callable

from torchmap.inference.solvers.base import MAX_LOGIT, Problem, Solution, map_objective
from torchmap.inference.solvers.em import solve_em
from torchmap.inference.solvers.independent import solve_independent
from torchmap.inference.solvers.map import solve_map
from torchmap.inference.solvers.paper import fake_unknown_mask, solve_paper

__all__ = ["SOLVERS", "Problem", "Solution", "MAX_LOGIT", "map_objective", "fake_unknown_mask"]

#: name -> solver(problem) -> solution. Choose with ``fit_map(..., solver=name)``.
SOLVERS: dict[str, Callable[[Problem], Solution]] = {
    "em": solve_em,
    "map": solve_map,
    "paper": solve_paper,
    "independent": solve_independent,
}
