"""Mapping while the robot drives: the chains' filtered state step by step, with warm refits.

:class:`OnlineMapper` takes the evidence of one step at a time (an
:class:`~torchmap.model.evidence.Evidence` with T = 1, or (H, W) log-odds with optional hits and
passes) and keeps, for every cell, the normalised forward message of its two-state chain (state
0 = occupied, 1 = free):

    log f_t(j) = log e_t(j) + logsumexp_i [log f_{t-1}(i) + log A(i, j)] - log Z_t,
    log f_0(j) = log e_0(j) + log rho(j) - log Z_0,

so ``f_t(j) = p(m_t = j | y_0..y_t)`` under the current parameters (a11, a22, rho and the
emission's). One step costs O(cells), whatever the number of steps so far. The emission of a
step is the one :func:`~torchmap.inference.fit.fit_map` fits with: the paper's normalised pair
(log sigmoid(L), log sigmoid(-L)) for ``PaperLogOdds``, ``h log q_s + m log(1 - q_s)`` with the
fitted hit rates q of each cell's class for ``LearnedRates``.

Every ``refit_every`` steps (from the second step on, ``fit_map`` needing T >= 2) the parameters
are refitted on the stored evidence (kept in memory, (T, H, W) per layer: every step, or the
last ``capacity`` steps), warm-started from the previous fit (``fit_map(..., warm_start=previous
map, max_iter=refit_iter)``), and the stored steps are filtered again with the new parameters,
so that the filtered state is the forward filter of the stored record under the parameters
:attr:`OnlineMapper.map` holds (with a capacity: from the fitted rho of the oldest stored step).
A refit therefore costs the warm fit plus O(cells x stored steps) for the re-filter; between
refits a step is O(cells), and the filter carries on from its state (it forgets a dropped step
only at the next refit).

Until the first refit (fewer than two steps, or ``refit_every=None`` without ``warm_start``) the
chains use the prior's mean parameters (a11 = ``mean_a11``, a22 = ``mean_a22`` of the prior
spec, rho = 0.5) and the emission spec's starting hit rates; :attr:`OnlineMapper.map` is then
None and :attr:`OnlineMapper.parameters_from` says ``"prior mean"``.

The evidence is filtered as given: a solver whose ``prepare`` changes the evidence (the paper
solver's fake unknown observations) fits on its own version, the filter reads the original.
"""

from __future__ import annotations

import copy
import numbers

import torch
import torch.nn.functional as F

from torchmap.model.dynmap import DynamicMap
from torchmap.model.emission import LearnedRates, emission_spec
from torchmap.model.evidence import Evidence
from torchmap.model.forecast import chain_forecast
from torchmap.model.grid import Grid
from torchmap.inference.fit import fit_map, make_prior_spec
from torchmap.inference.solvers import make_solver

__all__ = ["OnlineMapper", "ONLINE_STATE_FORMAT"]

#: Version of the dict :meth:`OnlineMapper.state` returns.
ONLINE_STATE_FORMAT = 1

#: fit_map keywords that ``fit_options`` may set (the others are the mapper's own).
_FIT_OPTIONS = ("lengthscale", "variance", "mean_a11", "mean_a22", "init_a", "tol", "options", "emission_options",
                "predict_variance")


def _count(name: str, value, least: int, *, none: bool = False) -> int | None:
    """``value`` as an int >= ``least`` (None passes when ``none``), else a ValueError naming ``name``."""
    if value is None and none:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < least:
        also = " or None" if none else ""
        raise ValueError(f"{name} must be an integer >= {least}{also}, got {value!r}")
    return int(value)


class OnlineMapper:
    """Filtered chain state of every cell, one step of evidence at a time, with warm refits.

    Args:
        grid: the Grid of the evidence, ``grid.shape == (H, W)``
        emission, prior, solver: fit_map's components (an object or its name; see
            :func:`torchmap.inference.fit.fit_map`). ``emission="auto"`` is resolved at the
            first step ("learned" when it carries hits and passes, else "paper").
        refit_every: refit after every this many new steps (an integer >= 1), or None: never
            by itself (:meth:`refit` does it on request)
        refit_iter: the iteration cap of a scheduled warm refit (>= 1)
        capacity: keep only the last this many steps (an integer >= 2; a ring: memory and refit
            time stay bounded on a long run), or None: keep every step
        warm_start: a DynamicMap on this grid whose parameters the chains use until the first
            refit, and which that refit starts from (None: the prior's mean parameters)
        fit_options: further fit_map keywords applied to every refit: ``lengthscale``,
            ``variance``, ``mean_a11``, ``mean_a22``, ``init_a``, ``tol``, ``options``,
            ``emission_options``, ``predict_variance`` (False: the never-observed cells'
            predictive variance is left NaN, so they are "unknown"; on a lidar-sized grid it is
            most of a short refit's time)
        dtype: precision of the filter and the fits (float64 default)
    Raises:
        ValueError: a bad argument, naming it.
    """

    def __init__(self, grid: Grid, *, emission="auto", prior="dense", solver="map", refit_every: int | None = 1,
                 refit_iter: int = 10, capacity: int | None = None, warm_start: DynamicMap | None = None,
                 fit_options: dict | None = None, dtype: torch.dtype = torch.float64) -> None:
        if not isinstance(grid, Grid):
            raise ValueError(f"grid must be a torchmap.model.grid.Grid, got {type(grid).__name__}")
        refit_every = _count("refit_every", refit_every, 1, none=True)
        refit_iter = _count("refit_iter", refit_iter, 1)
        capacity = _count("capacity", capacity, 2, none=True)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        fit_options = dict(fit_options or {})
        unknown = sorted(set(fit_options) - set(_FIT_OPTIONS))
        if unknown:
            raise ValueError(f"fit_options: unknown key(s) {unknown}; known: {sorted(_FIT_OPTIONS)}")
        if warm_start is not None and (not isinstance(warm_start, DynamicMap) or warm_start.shape != grid.shape):
            raise ValueError(f"warm_start must be a DynamicMap on the {grid.shape} grid")
        # the components, checked now (a bad name fails here, not at the first refit)
        self._solver = make_solver(solver)
        self._prior = make_prior_spec(prior, **{k: fit_options[k] for k in ("lengthscale", "variance", "mean_a11",
                                                                            "mean_a22") if k in fit_options})
        if isinstance(emission, str) and emission != "auto":
            emission = emission_spec(emission, fit_options.get("emission_options"))
        elif emission != "auto":
            emission = emission_spec(emission)  # a spec: checked as fit_map checks it
        self._emission = emission
        self.grid = grid
        self.refit_every, self.refit_iter, self.capacity = refit_every, refit_iter, capacity
        self.fit_options = fit_options
        self.dtype = dtype
        self._map: DynamicMap | None = warm_start
        self._log_odds: list[torch.Tensor] = []
        self._hits: list[torch.Tensor] | None = None  # set at the first step: lists when the steps carry counts
        self._passes: list[torch.Tensor] | None = None
        self._meta: dict = {}
        self._since_refit = 0
        self._fed = 0
        self._refits = 0
        self._log_f: torch.Tensor | None = None  # (2, H, W) normalised log filtered state, None before any step

    # --- the parameters the chains use now ---------------------------------------------------
    @property
    def map(self) -> DynamicMap | None:
        """The current fit (the last refit's DynamicMap, or ``warm_start``); None before the first."""
        return self._map

    @property
    def components(self) -> tuple:
        """(emission, prior, solver): the fit_map components every refit uses (the emission resolved)."""
        return self._resolved_emission(), self._prior, self._solver

    @property
    def parameters_from(self) -> str:
        """Where the chains' parameters come from: ``"fit"`` (a refit), ``"warm_start"`` or ``"prior mean"``."""
        if self._map is None:
            return "prior mean"
        return "fit" if self._refits else "warm_start"

    @property
    def T(self) -> int:  # noqa: N802 - the number of steps, as Evidence.T
        """Number of steps fed so far."""
        return self._fed

    @property
    def stored(self) -> int:
        """Number of steps held (the refits' evidence): T, or at most ``capacity``."""
        return len(self._log_odds)

    @property
    def refits(self) -> int:
        """Number of refits done so far."""
        return self._refits

    def _logits(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(logit_a11, logit_a22, rho), each (H, W), of the current parameters."""
        H, W = self.grid.shape
        if self._map is not None:
            m = self._map
            return (m.logit_a11.to(self.dtype), m.logit_a22.to(self.dtype), m.rho.to(self.dtype))
        mu = self._prior.mean_logit(self.dtype, torch.device("cpu"))
        return (mu[0].expand(H, W), mu[1].expand(H, W), torch.full((H, W), 0.5, dtype=self.dtype))

    def _log_transition(self) -> tuple[torch.Tensor, ...]:
        """log A00, log A01, log A10, log A11, each (H, W), from the logits without underflow."""
        l11, l22, _ = self._logits()
        return F.logsigmoid(l11), F.logsigmoid(-l11), F.logsigmoid(-l22), F.logsigmoid(l22)

    def _emission_name(self) -> str:
        if self._map is not None and self._map.meta.get("emission"):
            return str(self._map.meta["emission"].get("name", "paper"))
        spec = self._resolved_emission()
        return spec.name

    def _resolved_emission(self):
        if self._emission == "auto":
            return emission_spec("auto", self.fit_options.get("emission_options"), has_counts=self._hits is not None)
        return self._emission

    def _rates(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(log q, log(1 - q)) per cell, each (2, H, W) [occupied, free], of the learned emission."""
        H, W = self.grid.shape
        spec = self._resolved_emission()
        state = (self._map.meta.get("emission") or {}) if self._map is not None else {}
        classes = getattr(spec, "classes", None)
        if classes is None:
            cls = torch.zeros(H * W, dtype=torch.int64)
        else:
            cls = torch.as_tensor(classes).to(torch.int64).reshape(-1)
        if "q_occ" in state:
            q = torch.tensor([state["q_occ"], state["q_free"]], dtype=self.dtype).T  # (K, 2)
        else:  # before the first fit: the spec's starting rates in every class
            init = spec.init if isinstance(spec, LearnedRates) else (0.5, 0.01)
            q = torch.tensor([list(init)], dtype=self.dtype).expand(int(cls.max()) + 1, 2)
        qc = q[cls].T.reshape(2, H, W)
        return torch.log(qc), torch.log1p(-qc)

    def _log_emission(self, index: slice | int) -> torch.Tensor:
        """(S, 2, H, W) log emissions of the stored steps ``index`` at the current parameters."""
        pick = lambda xs: torch.stack(xs[index] if isinstance(index, slice) else [xs[index]])  # noqa: E731
        if self._emission_name() == "paper":
            L = pick(self._log_odds)
            return torch.stack([F.logsigmoid(L), F.logsigmoid(-L)], dim=1)
        lq, l1q = self._rates()
        h, m = pick(self._hits), pick(self._passes)  # (S, H, W)
        return h[:, None] * lq + m[:, None] * l1q

    # --- the filter ------------------------------------------------------------------------------
    def _filter_step(self, log_f: torch.Tensor | None, log_e: torch.Tensor, A) -> torch.Tensor:
        """One normalised forward step: (2, H, W) log f_t from log f_{t-1} (None: t = 0) and log e_t (2, H, W)."""
        if log_f is None:
            rho = self._logits()[2]
            a = torch.stack([torch.log(rho), torch.log1p(-rho)]) + log_e
        else:
            A00, A01, A10, A11 = A
            a = torch.stack([torch.logaddexp(log_f[0] + A00, log_f[1] + A10),
                             torch.logaddexp(log_f[0] + A01, log_f[1] + A11)]) + log_e
        return a - torch.logaddexp(a[0], a[1])

    def _refilter(self) -> None:
        """The filtered state of all stored steps again, at the current parameters (O(cells x steps))."""
        log_e = self._log_emission(slice(None))
        A = self._log_transition()
        log_f = None
        for t in range(log_e.shape[0]):
            log_f = self._filter_step(log_f, log_e[t], A)
        self._log_f = log_f

    # --- input -------------------------------------------------------------------------------
    def _check_layer(self, name: str, x) -> torch.Tensor:
        H, W = self.grid.shape
        t = torch.as_tensor(x)
        if t.dtype == torch.bool or not (t.is_floating_point() or t.dtype in (torch.int16, torch.int32, torch.int64,
                                                                               torch.uint8)):
            raise ValueError(f"{name} must be a real (H, W) = {(H, W)} tensor, got dtype {t.dtype}")
        if tuple(t.shape) == (1, H, W):
            t = t[0]
        if tuple(t.shape) != (H, W):
            raise ValueError(f"{name} must have shape (H, W) = {(H, W)}, got {tuple(t.shape)}")
        t = t.to(self.dtype)
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite (found NaN or inf); use 0 for 'not observed'")
        return t

    def _check_step(self, step, hits, passes) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None, dict]:
        meta = {}
        if isinstance(step, Evidence):
            if hits is not None or passes is not None:
                raise ValueError("step: give hits and passes inside the Evidence, not as arguments")
            if step.grid.shape != self.grid.shape:
                raise ValueError(f"step is evidence on a {step.grid.shape} grid, the mapper's grid is {self.grid.shape}")
            if step.T != 1:
                raise ValueError(f"step must be the evidence of one step (T = 1), got T = {step.T}; use extend()")
            step, hits, passes, meta = step.log_odds[0], step.hits, step.passes, step.meta
            hits, passes = (None, None) if hits is None else (hits[0], passes[0])
        L = self._check_layer("step", step)
        if (hits is None) != (passes is None):
            raise ValueError("hits and passes must be given together (or both None)")
        if hits is not None:
            hits, passes = self._check_layer("hits", hits), self._check_layer("passes", passes)
            for name, x in (("hits", hits), ("passes", passes)):
                if bool((x < 0).any()):
                    raise ValueError(f"{name} must be counts >= 0")
        if self.T and (hits is not None) != (self._hits is not None):
            had = "with" if self._hits is not None else "without"
            raise ValueError(f"hits/passes: every step must carry counts or none; the earlier steps came {had} them")
        if not self.T and hits is None and self._map is None and self._emission != "auto" \
                and self._emission.needs_counts:
            raise ValueError(f'step: emission "{self._emission.name}" needs hits and passes')
        if self._map is not None and hits is None and (self._map.meta.get("emission") or {}).get("name", "paper") != "paper":
            raise ValueError("step: the map's emission is learned from hits and passes, which this step lacks")
        return L, hits, passes, meta

    # --- the public steps --------------------------------------------------------------------
    def predict_next(self) -> torch.Tensor:
        """(H, W) P(occupied at the next step | the steps so far): the one-step prediction.

        ``sum_i f_t(i) A(i, 0)`` from the filtered state at the current parameters; rho before
        any step. Call it before :meth:`update` to score the coming step's evidence online.
        """
        if self._log_f is None:
            return self._logits()[2].clone()
        A00, _, A10, _ = self._log_transition()
        return torch.exp(torch.logaddexp(self._log_f[0] + A00, self._log_f[1] + A10)).clamp(0.0, 1.0)

    def update(self, step, hits=None, passes=None) -> bool:
        """Take the evidence of one more step; refit when the schedule says so.

        Args:
            step: an Evidence with T = 1 on this grid, or (H, W) log-odds (0 = not observed)
            hits, passes: (H, W) counts >= 0 of that step (with log-odds; every step alike)
        Returns:
            True when this step triggered a refit.
        Raises:
            ValueError: a wrong shape or grid, NaN / inf, negative counts, a step with counts
                after steps without (or the reverse), naming the argument.
        """
        L, h, m, meta = self._check_step(step, hits, passes)
        if not self.T:
            self._meta = dict(meta)
            if h is not None:
                self._hits, self._passes = [], []
        self._log_odds.append(L)
        if h is not None:
            self._hits.append(h)
            self._passes.append(m)
        self._log_f = self._filter_step(self._log_f, self._log_emission(-1)[0], self._log_transition())
        self._fed += 1
        if self.capacity is not None and self.stored > self.capacity:  # the ring: drop the oldest step
            for xs in (self._log_odds, self._hits, self._passes):
                if xs is not None:
                    del xs[0]
        self._since_refit += 1
        if self.refit_every is not None and self.stored >= 2 and self._since_refit >= self.refit_every:
            self.refit()
            return True
        return False

    def extend(self, evidence: Evidence) -> None:
        """:meth:`update` with each step of ``evidence`` (T >= 1) in turn."""
        if not isinstance(evidence, Evidence):
            raise ValueError(f"evidence must be a torchmap.model.evidence.Evidence, got {type(evidence).__name__}")
        for t in range(evidence.T):
            self.update(evidence.steps(slice(t, t + 1)))

    def evidence(self) -> Evidence:
        """The stored steps as one Evidence (stored, H, W): all so far, or the last ``capacity``."""
        if not self.T:
            raise ValueError("no step has been fed yet")
        st = lambda xs: None if xs is None else torch.stack(xs)  # noqa: E731
        return Evidence(self.grid, st(self._log_odds), st(self._hits), st(self._passes), dict(self._meta))

    def refit(self, max_iter: int | None = None, *, warm: bool = True,
              predict_variance: bool | None = None) -> DynamicMap:
        """Refit the parameters on the stored steps, then filter them again with the new parameters.

        A solver with an ``emission_every`` option (the map solver: LBFGS iterations between
        updates of a learned emission) that is not below the cap updates the emission every
        ``max(1, cap // 2)`` iterations in this refit, so that the hit rates are learned online
        too (fit_options' ``options`` still override it).

        Args:
            max_iter: the solver's iteration cap (None: ``refit_iter``; 0: the solver's own,
                a full fit to its tolerance)
            warm: start from the current map (when the solver takes ``warm_start``)
            predict_variance: this refit's ``fit_map(predict_variance=)``; None = ``fit_options``'
                (default True)
        Returns:
            the new DynamicMap (also :attr:`map`)
        Raises:
            ValueError: fewer than two steps (fit_map needs T >= 2), or fit_map's own errors.
        """
        if self.stored < 2:
            raise ValueError(f"refit needs at least two stored steps, got {self.stored}")
        cap = self.refit_iter if max_iter is None else int(max_iter)
        if cap < 0:
            raise ValueError(f"max_iter must be >= 0 or None, got {max_iter!r}")
        in_specs = ("lengthscale", "variance", "mean_a11", "mean_a22", "emission_options")  # applied at __init__
        kw = {k: v for k, v in self.fit_options.items() if k not in in_specs}
        if predict_variance is not None:
            kw["predict_variance"] = bool(predict_variance)
        warm_map = self._map if (warm and self._solver.resumable) else None
        solver = self._solver
        every = solver.options().get("emission_every")
        if cap and every is not None and every >= cap:
            # A solver that updates a learned emission every `every` iterations would never do so
            # within a shorter refit, and the rates would stay where the first refit started them.
            solver = solver.replace(options={"emission_every": max(1, cap // 2)})
        self._map = fit_map(self.evidence(), self.grid, emission=self._resolved_emission(), prior=self._prior,
                            solver=solver, dtype=self.dtype, warm_start=warm_map, max_iter=cap or None, **kw)
        self._refits += 1
        self._since_refit = 0
        self._refilter()
        return self._map

    # --- what the mapper says ----------------------------------------------------------------
    def log_filtered(self) -> torch.Tensor:
        """(2, H, W) normalised log p(m_now = s | steps so far), s = occupied, free (log rho before any step)."""
        if self._log_f is None:
            rho = self._logits()[2]
            return torch.stack([torch.log(rho), torch.log1p(-rho)])
        return self._log_f.clone()

    def filtered(self) -> torch.Tensor:
        """(H, W) P(occupied now | steps so far) (rho before any step)."""
        return torch.exp(self.log_filtered()[0]).clamp(0.0, 1.0)

    def forecast(self, k: int) -> torch.Tensor:
        """(H, W) P(occupied k steps after the last one | steps so far), k >= 0 (chain_forecast)."""
        l11, l22, _ = self._logits()
        return chain_forecast(self.filtered(), torch.sigmoid(l11), torch.sigmoid(l22), k)

    # --- resume ------------------------------------------------------------------------------
    def state(self) -> dict:
        """Everything a live run needs to resume: settings, components, steps, map, filtered state.

        Returns:
            a dict of tensors, plain values, the component objects and the DynamicMap (or None);
            ``torch.save`` writes it (``torch.load(..., weights_only=False)`` reads it back).
            Its tensors are copies: feeding the mapper more steps does not change it.
        """
        st = lambda xs: None if xs is None else (torch.stack(xs) if xs else torch.zeros((0, *self.grid.shape),  # noqa: E731
                                                                                         dtype=self.dtype))
        return {
            "format": ONLINE_STATE_FORMAT,
            "grid": self.grid.to_dict(),
            "settings": {"refit_every": self.refit_every, "refit_iter": self.refit_iter, "capacity": self.capacity,
                         "fit_options": copy.deepcopy(self.fit_options), "dtype": str(self.dtype).replace("torch.", "")},
            "components": {"emission": self._emission, "prior": self._prior, "solver": self._solver},
            "log_odds": st(self._log_odds), "hits": st(self._hits), "passes": st(self._passes),
            "meta": copy.deepcopy(self._meta),
            "map": copy.deepcopy(self._map),
            "refits": self._refits, "since_refit": self._since_refit, "fed": self._fed,
            "log_filtered": None if self._log_f is None else self._log_f.clone(),
        }

    @classmethod
    def restore(cls, state: dict) -> "OnlineMapper":
        """A mapper that continues exactly where the one that wrote ``state`` (:meth:`state`) stood.

        Raises:
            ValueError: a state of another format or with missing keys.
        """
        if not isinstance(state, dict) or state.get("format") != ONLINE_STATE_FORMAT:
            raise ValueError(f"state must be a dict from OnlineMapper.state() (format {ONLINE_STATE_FORMAT})")
        try:
            s, c = state["settings"], state["components"]
            dtype = getattr(torch, s["dtype"])
            out = cls(Grid.from_dict(state["grid"]), emission=c["emission"], prior=c["prior"], solver=c["solver"],
                      refit_every=s["refit_every"], refit_iter=s["refit_iter"], capacity=s["capacity"], fit_options=s["fit_options"],
                      dtype=dtype)
            out._map = copy.deepcopy(state["map"])
            out._log_odds = [x.to(dtype) for x in state["log_odds"]]
            out._hits = None if state["hits"] is None else [x.to(dtype) for x in state["hits"]]
            out._passes = None if state["passes"] is None else [x.to(dtype) for x in state["passes"]]
            out._meta = dict(state["meta"])
            out._refits, out._since_refit, out._fed = int(state["refits"]), int(state["since_refit"]), int(state["fed"])
            lf = state["log_filtered"]
            out._log_f = None if lf is None else lf.to(dtype).clone()
        except KeyError as err:
            raise ValueError(f"state lacks the key {err.args[0]!r}") from None
        if (out._log_f is None) != (out.T == 0) or out.stored > out.T:
            raise ValueError("state: log_filtered must be given exactly when steps are")
        return out

    def __repr__(self) -> str:
        return (f"OnlineMapper(grid={self.grid.shape}, T={self.T}, refits={self._refits}, "
                f"parameters from {self.parameters_from!r})")

