"""The model: a grid of two-state Markov chains and what the evidence says about them.

Takes per-step evidence on a grid (``Evidence``: hits, passes, log-odds (T, H, W)); gives the
emission models that turn it into per-state likelihoods, the chains' forward-backward pass
(torch recursions, or the compiled kernel of ``native``), the fitted map (``DynamicMap``:
a11, a22, rho, classes, GP queries), per-step posteriors and forecasts.

- :mod:`.grid`, :mod:`.evidence`: the grid and the evidence every source produces
- :mod:`.emission`: observation models; :mod:`.hmm`, :mod:`.native`: the E-step
- :mod:`.dynmap`: the result; :mod:`.posterior`, :mod:`.forecast`: what can be read off it
"""

from __future__ import annotations

from torchmap._lazy import lazy_exports

# public name -> module that defines it (imported on first use)
_EXPORTS = {
    "Grid": "torchmap.model.grid",
    "Evidence": "torchmap.model.evidence",
    "FixedLogOdds": "torchmap.model.emission",
    "LearnedHitRate": "torchmap.model.emission",
    "forward_backward": "torchmap.model.hmm",
    "ScaledEmission": "torchmap.model.hmm",
    "DynamicMap": "torchmap.model.dynmap",
    "ClassThresholds": "torchmap.model.dynmap",
    "step_posteriors": "torchmap.model.posterior",
    "forecast_map": "torchmap.model.forecast",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
