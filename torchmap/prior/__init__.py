"""The Gaussian random field prior on the logits of a11 and a22 (paper Section 4).

Takes a grid, the observed cells and an OU kernel; gives a :class:`LogitPrior` (whitened
parameters w -> zero-mean logits at its cells), the GP prediction of unobserved cells and
their predictive variance. The solvers pick a prior by name from ``PRIORS``: ``"dense"``
(:mod:`.dense`, Cholesky over the observed cells), ``"fft"`` (:mod:`.fft`, matrix-free over
every cell) and ``"auto"`` (dense up to ``fft.AUTO_DENSE_MAX_CELLS`` observed cells).

- :mod:`.kernel`: ``OUKernel``, ``predict`` (eqs 38, 66-67, 71)
- :mod:`.base`: the ``LogitPrior`` protocol, the ``PRIORS`` registry, ``register_prior``
- :mod:`.dense`: ``DenseGRFPrior``; :mod:`.fft`: ``FFTGRFPrior``, ``make_prior``
- :mod:`.variance`: an FFT prior's predictive variance (local kriging, pathwise)

Importing this package imports the modules that register into ``PRIORS``, so the registry
holds every prior whichever module of it is imported first.
"""

from __future__ import annotations

from torchmap.prior.base import PRIORS, LogitPrior, register_prior
from torchmap.prior.dense import DenseGRFPrior
from torchmap.prior.fft import FFTGRFPrior, make_prior
from torchmap.prior.kernel import OUKernel, predict
from torchmap.prior.variance import local_posterior_variance, sample_posterior_variance

__all__ = ["PRIORS", "LogitPrior", "register_prior", "OUKernel", "predict", "DenseGRFPrior", "FFTGRFPrior",
           "make_prior", "local_posterior_variance", "sample_posterior_variance"]
