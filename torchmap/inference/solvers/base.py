"""What every solver receives and returns, and the pieces the solvers share.

A solver is a :class:`Solver` object: its settings (iteration cap, tolerance, starting a and
its own options, each with its default written once, in its class) and its hooks into the
set-up (``prepare`` the evidence, ``prior_kind``, ``requires_prior``). ``fit_map``
(torchmap.inference.fit) turns its arguments into a :class:`Problem` (the emission model over
the observed cells, the prior, the mean logits, the solver's settings, the callback and a state
to resume from) and calls ``solver.solve(problem)``, which returns a :class:`Solution` (the
logits at the cells the solver estimated, rho of the observed cells, the history). The GRF
solvers ("em", "map", "paper") maximise the log posterior of eq 62's parameters,

    F(l11, l22, rho) = sum_c log p(O_c | a_c, rho_c) - U(l11) / 2 - U(l22) / 2      (+ const)

(:func:`map_objective`), over whitened parameters w with l = mu + K^(1/2) w, so U = |w|^2.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable, ClassVar

import torch
from torch.nn.functional import logsigmoid
from tqdm.auto import tqdm

from torchmap.inference.monitor import ConvergenceMonitor
from torchmap.model import hmm
from torchmap.model.dynmap import DynamicMap
from torchmap.model.grid import Grid
from torchmap.prior.kernel import OUKernel

__all__ = ["Solver", "Problem", "Solution", "MAX_LOGIT", "map_objective"]

# Logits are kept within +-MAX_LOGIT where a closed form would give +-inf (a count that is
# exactly zero): |l| = 40 means a within 4e-18 of 0 or 1, below float64 resolution near 1.
MAX_LOGIT = 40.0


# --------------------------------------------------------------------------------------
# The problem every solver receives, and what it returns
# --------------------------------------------------------------------------------------
@dataclass
class Problem:
    """Everything a solver needs, set up and checked by ``fit_map``; n_obs observed cells."""

    grid: Grid
    emission: object  # torchmap.model.emission model over the observed cells (log_emission() -> (n_obs, T, 2))
    obs_cells: torch.Tensor  # (n_obs,) int64 flat indices of the observed cells
    mean_logit: torch.Tensor  # (2,) prior mean logits of a11, a22
    init_logit: float  # logit(init_a)
    kernel: OUKernel
    prior: object | None  # LogitPrior, None for "independent"
    obs_pos: torch.Tensor | None  # (n_obs,) positions of the observed cells in prior.cells
    max_iter: int  # the solver's iteration cap (Solver.max_iter)
    tol: float  # the solver's relative tolerance (Solver.tol)
    progress: bool | str
    callback: Callable | None
    state: dict | None
    options: dict  # the solver's own settings (Solver.options(), every key present)
    dtype: torch.dtype
    device: torch.device
    warm: DynamicMap | None = None  # a previous map to start from (fresh monitor)


@dataclass
class Solution:
    """What a solver returns; ``fit_map`` assembles the DynamicMap from it."""

    logit: torch.Tensor  # (2, n_cov) estimated logits at ``cells``
    cells: torch.Tensor  # (n_cov,) flat indices
    rho_obs: torch.Tensor  # (n_obs,) p(m_0 = occupied) of the observed cells
    history: dict
    iterations: int
    converged: bool
    predict_rest: bool = True  # False: cells not covered get the prior mean (no GP step)
    variance: torch.Tensor | None = None  # (n_cov,) logit variance at ``cells`` (default 0)
    extra: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------
# The solver object: settings and hooks; one subclass per solver module
# --------------------------------------------------------------------------------------
_GENERIC = ("max_iter", "tol", "init_a")


@dataclass(frozen=True)
class Solver:
    """A solver of the Markov-chain field: its settings and its hooks into ``fit_map``'s set-up.

    Subclasses (one per module of :mod:`torchmap.inference.solvers`) set ``name``, their own
    defaults of ``max_iter`` / ``tol``, their option fields and :meth:`solve`; what is special
    to one solver (the paper's fake observations, its dense prior, no prior at all) is a hook
    here that the subclass overrides, never a case in the generic set-up.

    Args:
        max_iter: iteration cap, an integer >= 1 (each solver's own default)
        tol: relative change of the objective that counts as converged, finite >= 0
        init_a: starting a11 = a22, a probability in (0, 1) (the paper: 0.5)
    Raises:
        ValueError: a setting out of range, naming it.
    """

    name: ClassVar[str] = ""
    #: False: the solver fits no spatial prior (``fit_map`` builds none; ``meta["prior"]`` None).
    requires_prior: ClassVar[bool] = True
    #: True: it takes ``state=`` (resume from a callback state) and ``warm_start=``.
    resumable: ClassVar[bool] = False

    max_iter: int = 100
    tol: float = 0.0
    init_a: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {self.max_iter!r}")
        if isinstance(self.tol, bool) or not isinstance(self.tol, (int, float)) or not (self.tol >= 0 and math.isfinite(self.tol)):
            raise ValueError(f"tol must be a finite number >= 0, got {self.tol!r}")
        try:
            init_a = float(self.init_a)
        except (TypeError, ValueError):
            init_a = math.nan
        if not (0.0 < init_a < 1.0):
            raise ValueError(f"init_a must be a probability in (0, 1), got {self.init_a!r}")
        object.__setattr__(self, "init_a", init_a)

    @classmethod
    def option_names(cls) -> tuple[str, ...]:
        """The solver's own settings (``options`` keys), beyond max_iter, tol and init_a."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.name not in _GENERIC)

    def options(self) -> dict:
        """The solver's own settings as a dict (``meta["options"]``, ``Problem.options``)."""
        return {k: getattr(self, k) for k in self.option_names()}

    def replace(self, *, options: dict | None = None, **settings) -> "Solver":
        """A copy with ``settings`` (max_iter, tol, init_a; None = keep) and ``options`` changed.

        Raises:
            ValueError: an unknown option key (naming the solver and the known keys), a bad value.
        """
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be None or a dict, got {type(options).__name__}")
        opts = dict(options or {})
        unknown = set(opts) - set(self.option_names())
        if unknown:
            raise ValueError(f"options: unknown key(s) {sorted(unknown)} for solver {self.name!r}; "
                             f"known: {sorted(self.option_names())}")
        changes = {k: v for k, v in settings.items() if v is not None}
        bad = set(changes) - set(_GENERIC)
        if bad:
            raise ValueError(f"unknown solver setting(s) {sorted(bad)}; known: {list(_GENERIC)}")
        return dataclasses.replace(self, **changes, **opts) if changes or opts else self

    # --- hooks into fit_map's set-up ------------------------------------------------------
    def prior_kind(self, kind: str) -> str:
        """The prior this solver fits for the registry name ``kind`` (default: ``kind`` itself).

        Raises:
            ValueError: a prior the solver cannot work with.
        """
        return kind

    def prepare(self, log_odds: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """The (T, H, W) log-odds this solver fits, and entries for ``meta`` (default: as given, none)."""
        return log_odds, {}

    def solve(self, problem: "Problem") -> "Solution":
        raise NotImplementedError(f"{type(self).__name__}.solve")


def log_rho_from_gamma(gamma: torch.Tensor) -> torch.Tensor:
    """(n, 2) log rho = log gamma(0) (eq 62), renormalised: gamma can exceed 1 by round-off."""
    lg = torch.log(gamma[:, 0, :])
    return lg - torch.logsumexp(lg, dim=-1, keepdim=True)


def log_initial(log_rho_occ: torch.Tensor, log_rho_free: torch.Tensor) -> torch.Tensor:
    """(n, 2) log initial-state probabilities from their two (n,) columns (0 = occupied)."""
    return torch.stack([log_rho_occ, log_rho_free], dim=-1)  # (n, 2)


def progress_bar(problem: Problem, total: int, desc: str):
    """A tqdm bar named by the solver, after the caller's stage label when ``progress`` is one."""
    if not problem.progress:
        return None

    label = problem.progress if isinstance(problem.progress, str) else None
    return tqdm(total=total, desc=f"{label} ({desc})" if label else desc, leave=False)


def roundoff(p: Problem) -> float:
    """Relative round-off of the objective in the problem's dtype (the monitors' ``roundoff_rtol``)."""
    return 1e-9 if p.dtype == torch.float64 else 1e-4


# --------------------------------------------------------------------------------------
# The objective (shared by "em", "map" and the tests)
# --------------------------------------------------------------------------------------
_TRIM: list = []


def release_freed_memory() -> None:
    """Give the pages of freed heap memory back to the OS (glibc ``malloc_trim``; else a no-op).

    glibc serves parameter-sized temporaries (5-22 MB at 10^6 cells) from its heap once its
    dynamic mmap threshold has grown past them, and keeps their pages after they are freed,
    so the resident set of a long LBFGS run grows with fragments. Measured at 10^6 cells x
    100 loops, 31 map-solver iterations: 4.42 GiB resident without trimming, 3.34 GiB with one
    trim per iteration (the LBFGS history is 1.3 GB of it), in the same time (79 against
    81 s); serving them by mmap instead (``MALLOC_MMAP_THRESHOLD_``) took 150 s.
    """
    if not _TRIM:
        fn = None
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            fn = getattr(libc, "malloc_trim", None)
            if fn is not None:
                fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
        except OSError:
            fn = None
        _TRIM.append(fn)
    if _TRIM[0] is not None:
        _TRIM[0](0)


def scaled_emission(emission) -> hmm.ScaledEmission:
    """The emission model's ``scaled()`` form, or one built from its ``log_emission()``."""
    scaled = getattr(emission, "scaled", None)
    return scaled() if scaled is not None else hmm.scale_emission(emission.log_emission())


def map_objective(
    log_emission: torch.Tensor,
    logit_a11: torch.Tensor,
    logit_a22: torch.Tensor,
    logit_rho: torch.Tensor,
    w: torch.Tensor,
) -> torch.Tensor:
    """Log posterior F up to a constant: sum_c log p(O_c | a_c, rho_c) - |w|^2 / 2.

    Differentiable (forward algorithm only, ``hmm.log_likelihood``).

    Args:
        log_emission: (n, T, 2) log emissions of the observed cells, or their
            ``hmm.ScaledEmission``
        logit_a11, logit_a22: (n,) logits at the observed cells (= mean + K^(1/2) w there)
        logit_rho: (n,) logit of p(m_0 = occupied)
        w: (2, n_w) whitened parameters of both fields
    Returns:
        0-d tensor; the dropped constant is -n_w log(2 pi) - log|K| (it does not depend on w).
    """
    log_a = hmm.log_transition_from_logits(logit_a11, logit_a22)
    log_init = log_initial(logsigmoid(logit_rho), logsigmoid(-logit_rho))
    return hmm.log_likelihood(log_emission, log_a, log_init).sum() - 0.5 * (w * w).sum()


# --------------------------------------------------------------------------------------
# Helpers shared by the GRF solvers
# --------------------------------------------------------------------------------------
def field_logits(p: Problem, w: torch.Tensor) -> torch.Tensor:
    """(2, n_points) logits of both fields at the prior's points: mean + K^(1/2) w."""
    return p.mean_logit[:, None] + p.prior.to_logit(w)


#: A warm start's own whitened parameters are reused when they reproduce its logits to this
#: (absolute, in logit units): the same prior and prior mean as the fit that made them.
WARM_WHITENED_ATOL = 1e-9


def initial_w(p: Problem) -> torch.Tensor:
    """(2, prior.n) whitened starting parameters: the prior mean's (or ``init_a``'s), or a warm
    start's: its own whitened parameters when it carries them for this prior
    (``DynamicMap.whitened``, checked to reproduce its logits), else its logits whitened."""
    n_points = p.prior.cells.shape[0]
    target = torch.full((2, n_points), p.init_logit, dtype=p.dtype, device=p.device) - p.mean_logit[:, None]
    if p.warm is not None:
        cells = torch.as_tensor(p.prior.cells, device=p.device)
        warm = torch.stack([p.warm.logit_a11.reshape(-1), p.warm.logit_a22.reshape(-1)]).to(p.device, p.dtype)
        target = warm[:, cells] - p.mean_logit[:, None]
        own = getattr(p.warm, "whitened", None)
        if own is not None and tuple(own.shape) == (2, p.prior.n):
            own = own.detach().to(p.device, p.dtype)
            with torch.no_grad():
                if bool(torch.allclose(p.prior.to_logit(own), target, rtol=0.0, atol=WARM_WHITENED_ATOL)):
                    return own.clone()
    whiten = getattr(p.prior, "whiten", None)
    if whiten is None:
        return torch.zeros(2, p.prior.n, dtype=p.dtype, device=p.device)
    return whiten(target).detach().clone()


def warm_log_rho(p: Problem) -> torch.Tensor | None:
    """(n_obs, 2) log rho from the warm-start map, or None."""
    if p.warm is None:
        return None
    rho = p.warm.rho.reshape(-1).to(p.device, p.dtype)[p.obs_cells].clamp(1e-300, 1.0)
    return torch.stack([torch.log(rho), torch.log1p(-rho).clamp_min(-1e300)], dim=-1)


def check_state(p: Problem, solver: str, n_rho: int) -> tuple[torch.Tensor, torch.Tensor, ConvergenceMonitor] | None:
    """(w, log_rho (n, 2), monitor) from a checkpoint, or None when not resuming."""
    s = p.state
    if s is None:
        return None
    if not isinstance(s, dict) or s.get("solver") != solver:
        raise ValueError(f"state must be a dict saved by solver {solver!r} (state['solver'])")
    w = torch.as_tensor(s["w"], dtype=p.dtype, device=p.device)
    rho = torch.as_tensor(s["rho"], dtype=p.dtype, device=p.device)
    if w.shape != (2, p.prior.n):
        raise ValueError(f"state['w'] must have shape (2, {p.prior.n}), got {tuple(w.shape)}")
    if rho.shape != (n_rho,):
        raise ValueError(f"state['rho'] must have shape ({n_rho},), got {tuple(rho.shape)}")
    if "log_rho" in s:
        log_rho = torch.as_tensor(s["log_rho"], dtype=p.dtype, device=p.device)
        if log_rho.shape != (n_rho, 2):
            raise ValueError(f"state['log_rho'] must have shape ({n_rho}, 2), got {tuple(log_rho.shape)}")
    else:
        log_rho = torch.log(torch.stack([rho, 1.0 - rho], dim=-1))
    if isinstance(s.get("emission"), dict) and p.emission.learned:
        if s["emission"].get("name") != p.emission.state()["name"]:
            raise ValueError(f"state['emission'] is a {s['emission'].get('name')!r} model, the fit uses {p.emission.state()['name']!r}")
        p.emission.load_state(s["emission"])
    return w.clone(), log_rho.clone(), ConvergenceMonitor.from_dict(s["history"])


def checkpoint_state(solver: str, w: torch.Tensor, log_rho: torch.Tensor, monitor: ConvergenceMonitor, emission) -> dict:
    """Checkpoint: plain tensors and lists (torch.save-, npz- and, via .tolist(), JSON-able)."""
    return {
        "solver": solver,
        "iteration": monitor.iter,
        "w": w.detach().cpu().clone(),
        "rho": torch.exp(log_rho[:, 0]).detach().cpu().clone(),
        "log_rho": log_rho.detach().cpu().clone(),  # exact resume (rho alone loses ulps)
        "history": monitor.to_dict(),
        "emission": emission.state(),
    }
