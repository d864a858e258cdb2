"""The forward beam model inside the fit: mean-field sweeps alternating with the chains' fit.

``emission.model = "forward"`` (:mod:`torchmap.sensing.forward_model`). One call of
:class:`ForwardSweeps` does, ``emission.forward_sweeps`` times,

    occupancy (T, N) --ray_messages--> per-step emissions e_{c,t}(s), parameter M-step
                     --fit_map (emission "paper": the messages as per-step log-odds)--> chains
                     --smoothed posteriors--> occupancy

with the messages damped (``emission.forward_damping``: the new log-odds mixed with the
previous sweep's), because every cell is updated at once from its ray neighbours' old beliefs
and undamped parallel updates can swing (a face and the cell in front of it hand a reading to
each other). The first call starts from a fit of the per-cell counts (``emission.model =
"learned"``), whose posteriors are the first beliefs; later calls (the alignment rounds, at new
poses) start from the last call's beliefs and parameters, so the sweeps carry on across rounds.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Callable

import torch

from torchmap.model.evidence import Evidence
from torchmap.model.posterior import step_posteriors
from torchmap.sensing.forward_model import ForwardParams, Rays, ray_messages, update_parameters

__all__ = ["ForwardSweeps"]


class ForwardSweeps:
    """Mean-field sweeps of one run (state carried from call to call).

    Args:
        grid: the run's Grid
        params: the starting parameters; ``q_occ`` / ``q_free`` are replaced by the first
            counts fit's learned rates (a free rate floored at ``q_free_floor``)
        sweeps: sweeps per call, >= 1
        damping: weight of the new messages, in (0, 1]; 1 = undamped
        window, reach, surface: :func:`torchmap.sensing.forward_model.ray_messages`'s
        prior_occ, prior_free, prior_eps: Beta priors of the parameters' M-step
        q_free_floor: the least starting q_free (a counts fit drives it to ~0, which would make
            the first sweep treat every reading in free space as junk)
    """

    def __init__(self, grid, params: ForwardParams, *, sweeps: int = 2, damping: float = 0.5, window: int = 5,
                 reach: float = 3.0, surface: str = "entry", prior_occ=(1.0, 1.0), prior_free=(1.0, 1.0),
                 prior_eps=(1.0, 1.0), q_free_floor: float = 1e-4) -> None:
        if int(sweeps) != sweeps or sweeps < 1:
            raise ValueError(f"sweeps must be an integer >= 1, got {sweeps!r}")
        if not (0.0 < damping <= 1.0):
            raise ValueError(f"damping must be in (0, 1], got {damping!r}")
        self.grid, self.params = grid, params
        self.sweeps, self.damping, self.window, self.reach = int(sweeps), float(damping), int(window), float(reach)
        self.surface = surface
        self.priors = {"prior_occ": tuple(prior_occ), "prior_free": tuple(prior_free), "prior_eps": tuple(prior_eps)}
        self.q_free_floor = float(q_free_floor)
        self.occupancy: torch.Tensor | None = None  # (T, N) the last beliefs
        self.log_odds: torch.Tensor | None = None  # (T, H, W) the last (damped) messages
        self.history: list[dict] = []

    @classmethod
    def from_config(cls, emission, grid) -> "ForwardSweeps":
        """The sweeps of a run's ``[emission]`` section (torchmap.config.EmissionConfig)."""
        e = emission
        params = ForwardParams(q_occ=e.init_q_occ, q_free=e.init_q_free, sigma=e.forward_sigma * grid.resolution,
                               pose_scale=e.forward_pose_scale, eps=e.forward_eps)
        return cls(grid, params, sweeps=e.forward_sweeps, damping=e.forward_damping, window=e.forward_window,
                   reach=e.forward_reach, surface=e.forward_surface, prior_occ=e.prior_occ, prior_free=e.prior_free,
                   prior_eps=e.prior_eps)

    def checkpoint(self) -> dict:
        """What :meth:`restore` needs to go on where these sweeps stopped (tensors and plain values)."""
        return {"params": self.params.to_dict(), "occupancy": self.occupancy, "log_odds": self.log_odds,
                "history": list(self.history)}

    def restore(self, saved: dict) -> None:
        """Continue from a :meth:`checkpoint` (a resumed run: the same beliefs give the same messages)."""
        self.params = ForwardParams(**saved["params"])
        self.occupancy, self.log_odds = saved["occupancy"], saved["log_odds"]
        self.history = list(saved.get("history") or [])

    def state(self) -> dict:
        """JSON-able summary for the report: the parameters and every sweep's numbers."""
        return {"params": self.params.to_dict(), "sweeps": self.sweeps, "damping": self.damping,
                "window": self.window, "reach": self.reach, "surface": self.surface, "history": list(self.history)}

    def __call__(self, fit: Callable[..., tuple], evidence: Evidence, rays: Rays, *, warm=None,
                 state_name: str = "fit_state.pt", max_iter: int | None = None, label: str = "fit",
                 predict_variance: bool = True, inner_max_iter: int | None = None):
        """Sweep, fit, sweep, fit, ... at one set of rays (one round of poses).

        Args:
            fit: the pipeline's fit, ``fit(evidence, *, state_name, warm, max_iter, label, emission)``
            evidence: the per-cell counts evidence at these rays' poses (the first beliefs' fit
                and the "seen" bookkeeping of the evaluation)
            rays: the rays of the same readings
            warm, state_name, max_iter, label: as the fit's
            predict_variance: the last fit's predictive variance of unobserved cells (as the
                fit's); the fits before it are read for their logits and rho only, never with it
            inner_max_iter: iteration cap of the fits before the last (their maps give the next
                sweep's beliefs only); None = ``max_iter``
        Returns:
            (DynamicMap, the Evidence it was fitted on (log-odds = the last messages), whether
            the last fit resumed from a checkpoint)
        """
        grid = self.grid
        T, (H, W) = evidence.T, grid.shape
        dm, resumed = warm, False
        if self.occupancy is None:
            dm, resumed = fit(evidence, state_name=state_name.replace(".pt", "_counts.pt"), warm=warm,
                              max_iter=max_iter, label=f"{label}, counts", emission="learned", predict_variance=False)
            em = dm.meta.get("emission") or {}
            if "q_occ" in em:
                q_occ, q_free = float(em["q_occ"][0]), max(float(em["q_free"][0]), self.q_free_floor)
                self.params = replace(self.params, q_occ=q_occ, q_free=min(q_free, 0.5 * q_occ))
            self.occupancy = step_posteriors(dm, evidence, "smoothed").reshape(T, H * W)
        soft = evidence
        for k in range(self.sweeps):
            t0 = time.perf_counter()
            msg = ray_messages(rays, self.occupancy, self.params, window=self.window, reach=self.reach,
                               surface=self.surface)
            used = self.params
            self.params = update_parameters(msg, self.params, resolution=grid.resolution, **self.priors)
            L = msg.log_odds(T, (H, W))
            if self.log_odds is not None and self.damping < 1.0 and self.log_odds.shape == L.shape:
                # Damped: a (step, cell) the new sweep does not see keeps nothing of the old.
                L = torch.where(L != 0, self.damping * L + (1.0 - self.damping) * self.log_odds, L)
            self.log_odds = L
            soft = Evidence(grid, L, meta=dict(evidence.meta, emission="forward"))
            t1 = time.perf_counter()
            last = k == self.sweeps - 1
            cap = max_iter if last or inner_max_iter is None else inner_max_iter
            dm, resumed = fit(soft, state_name=state_name.replace(".pt", f"_sweep{k}.pt"), warm=dm, max_iter=cap,
                              label=f"{label}, sweep {k + 1}/{self.sweeps}", emission="paper",
                              predict_variance=predict_variance and last)
            self.occupancy = step_posteriors(dm, soft, "smoothed").reshape(T, H * W)
            st = msg.stats
            self.history.append({
                "label": label, "sweep": k, "params_used": used.to_dict(), "params_after": self.params.to_dict(),
                "expected_loglik": msg.expected_loglik, "mean_junk": st["mean_junk"], "readings": st["readings"],
                "timings": {"messages_s": t1 - t0, "fit_s": time.perf_counter() - t1},
            })
        dm.meta["forward"] = self.state()
        return dm, soft, resumed
