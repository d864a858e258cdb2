"""Matrix-free GRF prior on a regular grid by circulant embedding (docs/design.md "Scale").

The cell centres of a ``Grid`` form a regular lattice and the OU kernel is stationary, so the
covariance K of the field over all H x W cells is block-Toeplitz. Wrapping the lattice onto a
periodic P x Q torus (P >= 2H - 2, Q >= 2W - 2) gives a block-circulant matrix C whose
restriction to the original cells is K *exactly*: for two in-grid cells the row offset
d in [0, H - 1] has torus distance min(d, P - d) = d because P - d >= 2H - 2 - (H - 1) >= d,
and likewise for columns, so every in-grid pair sees its true Euclidean distance. On grids
much larger than the length-scale l the torus is only H + 36 l (``EXACT_PAD_LENGTHSCALES``):
a pair that wraps is then >= 36 l apart on the torus, where the kernel is below 2.3e-16
sigma_f^2, so the restriction is K to float64 round-off. C is
diagonalised by the 2-D FFT; its eigenvalues are the FFT of its first row (the kernel evaluated
at wrapped distances). When every eigenvalue is positive, C^(1/2) = F^-1 diag(sqrt(lambda)) F
is real and symmetric, and

    f = restrict(C^(1/2) w),   w ~ N(0, I_M)   =>   f ~ N(0, K),

with M = P Q. The whitened prior ``l = mean + restrict(C^(1/2) w)`` therefore costs two real
FFTs, O(M log M) time and O(M) memory per evaluation, instead of an O(n^3) Cholesky.

Why one optimisation over w in R^M gives the paper's two-step answer (eqs 66/71): write
A = restrict o C^(1/2) (an n x M map with A A^T = K). For a logit vector l over the cells,
min {|w|^2 : A w = l - mean} = (l - mean)^T K^-1 (l - mean) = U(l) (eq 43), attained by
w = A^T K^-1 (l - mean). So maximising ``data(l_observed) - |w|^2 / 2`` over w is maximising
``data(l_obs) - U(l) / 2`` over all cell logits, and minimising U over the unobserved logits for
fixed observed ones gives the GP conditional mean (eq 66); what is left is the observed
marginal's U. The MAP in w is unique (|w|^2 is strictly convex and the data term depends on w
only through A w).

The predictive variance (eq 67) of an FFT prior, local kriging by default or pathwise
Monte Carlo (``variance_method``), is :mod:`torchmap.prior.variance`'s.
"""

from __future__ import annotations

import math
import warnings
from typing import TYPE_CHECKING, Callable, NamedTuple

import torch

from torchmap.model.grid import Grid
from torchmap.prior import base
from torchmap.prior.dense import DenseGRFPrior
from torchmap.prior.kernel import OUKernel

if TYPE_CHECKING:
    from torchmap.prior.variance import LocalVariance, PosteriorVariance

__all__ = [
    "FFTGRFPrior",
    "VARIANCE_METHODS",
    "conjugate_gradient",
    "make_prior",
    "PRIORS",
    "AUTO_DENSE_MAX_CELLS",
    "next_fast_len",
]

#: The prior kinds ``make_prior`` (and ``fit_map(prior=...)``) accept.
PRIORS = ("dense", "fft", "auto")

#: "auto" uses the dense Cholesky prior up to this many observed cells and the FFT prior above.
#: Dense costs O(n^3) once and O(n^2) per evaluation in the n observed cells; FFT costs
#: O(M log M) per evaluation in the M >= 4 H W torus cells. Near 2,000 observed cells the two
#: cost about the same per objective evaluation on a 2-core CPU (``python benchmarks/bench.py``).
AUTO_DENSE_MAX_CELLS = 2000

#: How ``FFTGRFPrior.predictive_variance`` computes eq 67 (``variance_method``).
VARIANCE_METHODS = ("local", "pathwise")

#: Default padding beyond the grid, in kernel length-scales (docs/design.md "Scale": about 10 keeps every
#: eigenvalue of the OU embedding positive for l = 3, 10, 30 cells).
DEFAULT_PAD_LENGTHSCALES = 10.0

#: The torus is at least H + 36 l (and W + 36 l) cells, or (2H - 2) x (2W - 2) where that is
#: smaller. Two in-grid cells whose row offset d wraps (d > P / 2) are then at torus distance
#: >= P - d >= 36 l + 1 cells, so C and K differ there by at most sigma_f^2 exp(-36) = 2.3e-16
#: sigma_f^2: K to float64 round-off, with (H + 36 l)^2 instead of (2H)^2 torus points.
EXACT_PAD_LENGTHSCALES = 36.0


def next_fast_len(n: int) -> int:
    """Smallest integer >= n whose only prime factors are 2, 3 and 5 (fast FFT sizes)."""
    if n <= 1:
        return 1
    m = n
    while True:
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


def _parse_pad(pad, kernel: OUKernel, resolution: float) -> tuple[int, int]:
    if pad is None:
        p = int(math.ceil(DEFAULT_PAD_LENGTHSCALES * kernel.lengthscale / resolution))
        return p, p
    if isinstance(pad, (int,)) and not isinstance(pad, bool):
        pads = (pad, pad)
    else:
        try:
            pads = tuple(pad)
        except TypeError:
            pads = ()
    if len(pads) != 2 or any(isinstance(p, bool) or int(p) != p or p < 0 for p in pads):
        raise ValueError(f"pad must be None, a non-negative int or (pad_rows, pad_cols) of them, got {pad!r}")
    return int(pads[0]), int(pads[1])


class _RestrictedCirculant(torch.autograd.Function):
    """y = restrict(F^-1 diag(s) F z) for a real, even spectrum s, with its adjoint as backward.

    The operator is a real symmetric circulant C_s (its kernel is even) followed by the
    restriction R to the grid, so its adjoint is C_s R^T: zero-pad the gradient to the torus and
    apply the same spectrum. Autograd's own backward of ``rfft2``/``irfft2`` goes through a full
    complex transform and padded copies; this is one real transform pair, as the forward.

    forward(z (..., P, Q), spectrum (P, Q // 2 + 1) real, shape (H, W)) -> (..., H * W)
    """

    @staticmethod
    def forward(ctx, z, spectrum, shape):
        P, Q = z.shape[-2:]
        H, W = shape
        ctx.save_for_backward(spectrum)
        ctx.torus, ctx.grid = (P, Q), (H, W)
        y = torch.fft.irfft2(spectrum * torch.fft.rfft2(z), s=(P, Q))
        return y[..., :H, :W].reshape(*z.shape[:-2], H * W)

    @staticmethod
    def backward(ctx, g):
        (spectrum,) = ctx.saved_tensors
        (P, Q), (H, W) = ctx.torus, ctx.grid
        g = g.reshape(*g.shape[:-1], H, W)
        # rfft2 with s = (P, Q) zero-pads g to the torus (R^T) inside the transform
        return torch.fft.irfft2(spectrum * torch.fft.rfft2(g, s=(P, Q)), s=(P, Q)), None, None


class FFTGRFPrior:
    """GRF prior N(mean, K) over every cell of a grid, matrix-free by circulant embedding.

    The whitened parameter lives on the padded torus: ``w`` has ``n = P * Q`` entries, and
    ``to_logit(w)`` returns the logits of the ``H * W`` grid cells in flat order ``i * W + j``.

    Args:
        grid: the ``Grid`` whose cell centres carry the field
        kernel: an ``OUKernel`` (length-scale in the grid's unit)
        mean: prior mean of the logits, a scalar or a tensor broadcastable to (..., H*W)
            (e.g. shape (2, 1) for the two fields a11, a22 optimised as one batch)
        pad: cells added beyond the grid on each axis before rounding up to a fast FFT size:
            None = ceil(10 length-scales / resolution); an int or (pad_rows, pad_cols). The torus
            is never smaller than min(2H - 2, H + 36 l) x min(2W - 2, W + 36 l): the minimal
            exact embedding, or one exact to float64 round-off (``EXACT_PAD_LENGTHSCALES``).
        eig_rtol: every eigenvalue must exceed ``eig_rtol * max eigenvalue``; otherwise the
            torus grows by about 1.5x per axis until it does (``extra_pad`` reports how much)
        max_grow: at most this many growth steps before giving up with ``ValueError``
        variance_method: how ``predictive_variance`` computes eq 67: "local" (default, local
            kriging, :func:`local_posterior_variance`: deterministic, an upper bound within
            ``LOCAL_VARIANCE_ATOL * sigma_f^2`` of the exact value for l <= 3 cells; about 1 s
            at 10^4 cells on one CPU thread) or "pathwise" (unbiased Monte Carlo,
            :func:`sample_posterior_variance`, ``variance_samples`` samples of one CG solve each:
            18 % relative standard error at 64 samples, and tens of times the time: 49 s
            against 0.8 s at 10^4 cells, ``scripts/variance_scaling.py``)
        variance_options: keywords passed to the method's function (e.g. ``{"neighbors": 96}``
            for "local", ``{"cg_tol": 1e-6}`` for "pathwise")
        variance_samples: pathwise samples (method "pathwise"); 0 = no variance whatever the
            method (``predictive_variance`` returns NaN, for runs that do not want it)
        variance_seed: seed of the pathwise generator (reproducible maps)
        dtype, device: of the stored spectrum (float64 CPU by default)

    Attributes:
        n: number of whitened parameters M = P * Q
        cells: (H*W,) int64 flat indices of the cells ``to_logit`` returns (all of them)
        torus_shape: (P, Q)
        pad: (P - H, Q - W) cells of padding actually used
        extra_pad: (rows, cols) added by the automatic positivity fix (0, 0 when none)
        eigenvalues: (P, Q // 2 + 1) eigenvalues of C (the real FFT half-spectrum)
        min_eigenvalue_ratio: min / max eigenvalue of C
    """

    def __init__(
        self,
        grid: Grid,
        kernel: OUKernel,
        mean,
        *,
        pad=None,
        eig_rtol: float = 1e-10,
        max_grow: int = 12,
        variance_method: str = "local",
        variance_options: dict | None = None,
        variance_samples: int = 64,
        variance_seed: int = 0,
        dtype: torch.dtype = torch.float64,
        device=None,
    ) -> None:
        if int(variance_samples) != variance_samples or variance_samples < 0 or variance_samples == 1:
            raise ValueError(f"variance_samples must be 0 (no variance) or an int >= 2, got {variance_samples!r}")
        if variance_method not in VARIANCE_METHODS:
            raise ValueError(f"variance_method must be one of {VARIANCE_METHODS}, got {variance_method!r}")
        if variance_options is not None and not isinstance(variance_options, dict):
            raise ValueError(f"variance_options must be None or a dict, got {type(variance_options).__name__}")
        self.variance_method = variance_method
        self.variance_options = dict(variance_options or {})
        self.variance_samples = int(variance_samples)
        self.variance_seed = int(variance_seed)
        self.last_variance: LocalVariance | PosteriorVariance | None = None
        if not isinstance(grid, Grid):
            raise ValueError(f"grid must be a torchmap.model.grid.Grid, got {type(grid).__name__}")
        if not isinstance(kernel, OUKernel):
            raise ValueError(f"kernel must be an OUKernel, got {type(kernel).__name__}")
        if not (0.0 <= float(eig_rtol) < 1.0):
            raise ValueError(f"eig_rtol must be in [0, 1), got {eig_rtol!r}")
        self.grid = grid
        self.kernel = kernel
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        H, W = grid.shape
        n_cells = H * W
        pad_y, pad_x = _parse_pad(pad, kernel, grid.resolution)
        # The torus needs (2H - 2) x (2W - 2) for an exact restriction, but only H + 36 l for
        # one exact to float64 round-off (EXACT_PAD_LENGTHSCALES): on large grids 3-4x fewer
        # parameters w, FFT work and LBFGS memory.
        ex_y, ex_x = (int(math.ceil(EXACT_PAD_LENGTHSCALES * kernel.lengthscale / grid.resolution)),) * 2
        P0 = next_fast_len(max(H + pad_y, min(2 * H - 2, H + ex_y), 1))
        Q0 = next_fast_len(max(W + pad_x, min(2 * W - 2, W + ex_x), 1))
        P, Q = P0, Q0
        for step in range(max_grow + 1):
            lam = self._spectrum(P, Q)
            ratio = float(lam.min() / lam.max())
            if ratio > eig_rtol:
                break
            if step == max_grow:
                raise ValueError(
                    f"no positive circulant embedding up to torus {P}x{Q} for lengthscale="
                    f"{kernel.lengthscale} on a {H}x{W} grid of resolution {grid.resolution}; "
                    "pass a larger pad"
                )
            P, Q = next_fast_len(int(math.ceil(1.5 * P))), next_fast_len(int(math.ceil(1.5 * Q)))
        self.torus_shape = (P, Q)
        self.n = P * Q
        self.pad = (P - H, Q - W)
        self.extra_pad = (P - P0, Q - Q0)
        if self.extra_pad != (0, 0):
            warnings.warn(
                f"FFTGRFPrior: the {P0}x{Q0} embedding had a non-positive eigenvalue; "
                f"padded by {self.extra_pad[0]} rows and {self.extra_pad[1]} columns more "
                f"(torus {P}x{Q})",
                stacklevel=2,
            )
        self.eigenvalues = lam.to(dtype)  # (P, Q//2 + 1)
        self.min_eigenvalue_ratio = ratio
        self._sqrt_lam = lam.sqrt().to(dtype)
        self._inv_lam = 1.0 / self.eigenvalues  # C^-1's spectrum: the CG preconditioner
        self.cells = torch.arange(n_cells, device=self.device)
        self.mean = torch.as_tensor(mean, dtype=dtype, device=self.device)
        if self.mean.ndim > 0 and self.mean.shape[-1] not in (1, n_cells):
            raise ValueError(
                f"mean must be a scalar or broadcastable to (..., {n_cells}), got {tuple(self.mean.shape)}"
            )
        if not torch.isfinite(self.mean).all():
            raise ValueError("mean must be finite")

    # --- spectrum ----------------------------------------------------------------------
    def _spectrum(self, P: int, Q: int) -> torch.Tensor:
        """Eigenvalues of the circulant embedding on a P x Q torus: (P, Q // 2 + 1)."""
        r = self.grid.resolution
        # Always float64: in float32 the FFT's round-off (~1e-7 of the largest eigenvalue) would
        # swamp the smallest eigenvalues of a long length-scale and fail the positivity check.
        a = torch.arange(P, dtype=torch.float64, device=self.device)
        b = torch.arange(Q, dtype=torch.float64, device=self.device)
        dy = torch.minimum(a, P - a) * r  # (P,) wrapped row offsets  [unit]
        dx = torch.minimum(b, Q - b) * r  # (Q,)
        dist = torch.sqrt(dy[:, None] ** 2 + dx[None, :] ** 2)  # (P, Q)
        first_row = self.kernel.variance * torch.exp(-dist / self.kernel.lengthscale)
        # The first row is even in both axes, so its FFT is real; drop the round-off imaginary part.
        return torch.fft.rfft2(first_row).real

    # --- torus <-> grid ----------------------------------------------------------------
    def _apply_spectrum(self, z: torch.Tensor, spectrum: torch.Tensor) -> torch.Tensor:
        """Circulant multiply on the torus: z (..., P, Q) -> F^-1 diag(spectrum) F z."""
        return torch.fft.irfft2(spectrum * torch.fft.rfft2(z), s=self.torus_shape)

    def _restrict(self, z: torch.Tensor) -> torch.Tensor:
        """(..., P, Q) torus field -> (..., H*W) grid cells."""
        H, W = self.grid.shape
        return z[..., :H, :W].reshape(*z.shape[:-2], H * W)

    def _embed(self, v: torch.Tensor, cells: torch.Tensor | None = None) -> torch.Tensor:
        """(..., k) values at flat grid cells (all cells when None) -> (..., P, Q), zero elsewhere."""
        H, W = self.grid.shape
        P, Q = self.torus_shape
        z = v.new_zeros(*v.shape[:-1], P, Q)
        if cells is None:
            z[..., :H, :W] = v.reshape(*v.shape[:-1], H, W)
        else:
            flat = (cells // W) * Q + cells % W  # torus flat index of each grid cell
            z = z.reshape(*v.shape[:-1], P * Q)
            z[..., flat] = v
            z = z.reshape(*v.shape[:-1], P, Q)
        return z

    # --- the prior interface (same as DenseGRFPrior) -----------------------------------
    def to_logit(self, w: torch.Tensor) -> torch.Tensor:
        """Logits of all grid cells from whitened torus parameters: l = mean + restrict(C^(1/2) w).

        Args:
            w: (..., M) whitened parameters, M = P * Q (``self.n``)
        Returns:
            (..., H*W) logits in flat cell order (differentiable in w)
        """
        if w.shape[-1:] != (self.n,):
            raise ValueError(f"w must have shape (..., {self.n}), got {tuple(w.shape)}")
        z = w.reshape(*w.shape[:-1], *self.torus_shape)
        return self.mean + _RestrictedCirculant.apply(z, self._sqrt_lam.to(w.dtype), self.grid.shape)

    def sample_prior(self, n_samples: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """Zero-mean prior draws f ~ N(0, K) at all cells: (n_samples, H*W)."""
        w = torch.randn(n_samples, self.n, dtype=self.dtype, device=self.device, generator=generator)
        return self.to_logit(w) - self.mean

    def cov_matvec(
        self, v: torch.Tensor, cells_in: torch.Tensor | None = None, cells_out: torch.Tensor | None = None
    ) -> torch.Tensor:
        """K v between cell subsets, matrix-free: restrict_out(C embed_in(v)).

        Args:
            v: (..., k_in) values at ``cells_in`` (all H*W cells when None)
            cells_in, cells_out: (k,) int64 flat grid indices, or None for all cells
        Returns:
            (..., k_out) = K[cells_out, cells_in] @ v
        """
        z = self._apply_spectrum(self._embed(v, cells_in), self.eigenvalues.to(v.dtype))
        out = self._restrict(z)
        return out if cells_out is None else out[..., cells_out]

    def whiten(self, logit: torch.Tensor, *, tol: float = 1e-10, max_iter: int | None = None) -> torch.Tensor:
        """Minimum-norm whitened parameters w with ``to_logit(w) == logit`` (warm starts).

        w = C^(1/2) embed(K^-1 (l - mean)), with K^-1 by conjugate gradients; |w|^2 = ``quad(l)``.

        Args:
            logit: (..., H*W) logits of all cells
            tol: relative residual of the CG solve
        Returns:
            (..., M)
        """
        r = torch.as_tensor(logit, dtype=self.dtype, device=self.device) - self.mean
        if r.shape[-1:] == (self.grid.n_cells,) and bool((r == r[..., :1]).all()):
            # Constant rows: the cold start of every fit whose prior mean is not its initial
            # value, the same field for every fit with that mean. Solved once per prior and
            # kept, keyed by the constants themselves, so a repeat returns the same numbers.
            c = r[..., 0]
            if not bool(c.any()):
                return r.new_zeros(*r.shape[:-1], self.n)
            cache = self.__dict__.setdefault("_whiten_cache", {})
            key = (tuple(r.shape), tuple(c.reshape(-1).tolist()), float(tol), max_iter)
            if key not in cache:
                cache[key] = self._whiten_solve(r, tol, max_iter)
            return cache[key].clone()
        return self._whiten_solve(r, tol, max_iter)

    def inverse_matvec_approx(self, v: torch.Tensor) -> torch.Tensor:
        """restrict(C^-1 embed(v)) for (..., H*W) values at all cells: the torus's inverse
        covariance in place of K^-1, the preconditioner of the CG solves with K.

        K is C restricted to the grid; away from the grid's edges (further than a few
        length-scales) K^-1 acts as C^-1 does, so the preconditioned system is the identity
        plus a part living at the edges, and CG needs 14-20 products with K instead of 120-175
        (64^2 and 300^2 cells, l = 3 cells, constant right-hand sides, tol 1e-10).
        """
        return self._restrict(self._apply_spectrum(self._embed(v), self._inv_lam.to(v.dtype)))

    def _solve(self, r: torch.Tensor, tol: float, max_iter: int | None) -> torch.Tensor:
        """K^-1 r over all cells, (..., H*W), by CG preconditioned with the torus inverse."""
        return conjugate_gradient(self.cov_matvec, r, tol=tol, max_iter=max_iter,
                                  precondition=self.inverse_matvec_approx).solution

    def _whiten_solve(self, r: torch.Tensor, tol: float, max_iter: int | None) -> torch.Tensor:
        """(..., H*W) centred logits -> (..., M) minimum-norm whitened parameters, by CG."""
        u = self._solve(r, tol, max_iter)
        return self._apply_spectrum(self._embed(u), self._sqrt_lam).reshape(*u.shape[:-1], self.n)

    def quad(self, logit: torch.Tensor, *, tol: float = 1e-10, max_iter: int | None = None) -> torch.Tensor:
        """U = (l - mu)^T K^-1 (l - mu) over all cells (eq 43), by CG.  (..., H*W) -> (...)."""
        r = torch.as_tensor(logit, dtype=self.dtype, device=self.device) - self.mean
        r = r.expand(torch.broadcast_shapes(r.shape, self.mean.shape))
        u = self._solve(r, tol, max_iter)
        return (r * u).sum(dim=-1)

    def predictive_variance(self, observed: torch.Tensor) -> torch.Tensor:
        """Noise-free GP variance (eq 67) of every cell given the observed ones.

        The hook ``fit_map`` calls for covered, unobserved cells. With
        ``variance_method="local"`` (default) a deterministic upper bound within
        ``LOCAL_VARIANCE_ATOL * sigma_f^2`` of eq 67 (:func:`local_posterior_variance`);
        with "pathwise" an unbiased estimate from ``variance_samples`` samples (relative
        standard error ~ sqrt(2 / samples), :func:`sample_posterior_variance`). The method's
        full result (error bounds, standard errors, counts) is kept in ``self.last_variance``.

        Args:
            observed: (H*W,) or (H, W) bool mask of the observed cells
        Returns:
            (H*W,) variance [logit^2] in the prior's dtype; all NaN when ``variance_samples == 0``
        """
        # torchmap.prior.variance imports this module (its functions take an FFTGRFPrior)
        from torchmap.prior.variance import local_posterior_variance, sample_posterior_variance

        if self.variance_samples == 0:
            return torch.full((self.grid.n_cells,), math.nan, dtype=self.dtype, device=self.device)
        if self.variance_method == "local":
            self.last_variance = local_posterior_variance(self, observed, **self.variance_options)
            return self.last_variance.variance
        gen = torch.Generator(device=self.device).manual_seed(self.variance_seed)
        opts = {"batch_size": min(64, self.variance_samples), **self.variance_options}
        self.last_variance = sample_posterior_variance(
            self, observed, n_samples=self.variance_samples, generator=gen, **opts
        )
        return self.last_variance.variance

    def __repr__(self) -> str:
        P, Q = self.torus_shape
        return f"FFTGRFPrior(grid={self.grid.shape}, torus=({P}, {Q}), kernel={self.kernel!r})"


class CGResult(NamedTuple):
    """Result of :func:`conjugate_gradient`.

    Attributes:
        solution: (..., n)
        iterations: number of matrix-vector products done
        converged: (...) bool, relative residual <= tol
        relative_residual: (...) |b - A x| / |b| as tracked by the recursion
    """

    solution: torch.Tensor
    iterations: int
    converged: torch.Tensor
    relative_residual: torch.Tensor


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    *,
    tol: float = 1e-10,
    max_iter: int | None = None,
    precondition: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> CGResult:
    """Solve A x = b for symmetric positive definite A, batched over the leading dims of b.

    Args:
        matvec: x (..., n) -> A x (..., n), applied to all systems at once
        b: (..., n) right-hand sides
        tol: stop when every system's relative residual |b - A x| / |b| <= tol
        max_iter: matrix-vector products at most (default 10 n, capped at 10,000)
        precondition: r (..., n) -> M r, M symmetric positive definite and close to A^-1
            (preconditioned CG; None = plain CG). The stopping rule is the same residual.
    Returns:
        CGResult(solution (..., n), iterations, converged (...), relative_residual (...))
    """
    n = b.shape[-1]
    if max_iter is None:
        max_iter = min(10 * n, 10_000)

    def _ratio(num, den):
        # Systems already solved (r = p = 0) would divide 0 by 0: freeze them.
        return torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(den))

    x = torch.zeros_like(b)
    r = b.clone()
    z = r if precondition is None else precondition(r)
    p = z.clone()
    rs = (r * r).sum(dim=-1, keepdim=True)
    rz = rs if precondition is None else (r * z).sum(dim=-1, keepdim=True)
    b_norm = rs.sqrt().clamp_min(torch.finfo(b.dtype).tiny)
    it = 0
    for it in range(1, max_iter + 1):
        if bool((rs.sqrt() <= tol * b_norm).all()):
            it -= 1
            break
        Ap = matvec(p)
        alpha = _ratio(rz, (p * Ap).sum(dim=-1, keepdim=True))
        x = x + alpha * p
        r = r - alpha * Ap
        rs = (r * r).sum(dim=-1, keepdim=True)
        if precondition is None:
            z, rz_new = r, rs
        else:
            z = precondition(r)
            rz_new = (r * z).sum(dim=-1, keepdim=True)
        p = z + _ratio(rz_new, rz) * p
        rz = rz_new
    rel = (rs.sqrt() / b_norm).squeeze(-1)
    return CGResult(solution=x, iterations=it, converged=rel <= tol, relative_residual=rel)


def _build_fft(grid: Grid, observed_cells: torch.Tensor, kernel: OUKernel, dtype, device) -> FFTGRFPrior:
    """``PRIORS`` builder: a zero-mean FFT prior over every cell (the solver adds the mean)."""
    return FFTGRFPrior(grid, kernel, 0.0, dtype=dtype, device=device)


def _build_auto(grid: Grid, observed_cells: torch.Tensor, kernel: OUKernel, dtype, device):
    """``PRIORS`` builder: dense up to ``AUTO_DENSE_MAX_CELLS`` observed cells, FFT above."""
    if observed_cells.numel() <= AUTO_DENSE_MAX_CELLS:
        return base.PRIORS["dense"](grid, observed_cells, kernel, dtype, device)
    return _build_fft(grid, observed_cells, kernel, dtype, device)


def make_prior(
    kind: str,
    grid: Grid,
    observed_mask: torch.Tensor,
    kernel: OUKernel,
    mean,
    *,
    pad=None,
    dtype: torch.dtype = torch.float64,
    device=None,
):
    """Build the GRF prior ``fit_map`` optimises over, by name.

    Every returned prior has ``.n`` (whitened parameters), ``.to_logit(w (..., n)) -> (..., k)``
    and ``.cells`` ((k,) int64 flat grid indices of the k logits it returns):

    - "dense": ``DenseGRFPrior`` over the observed cells only (k = number observed); the other
      cells come from ``kernel.predict`` afterwards.
    - "fft": ``FFTGRFPrior`` over every cell (k = H*W); unobserved cells come out of the same
      optimisation (their logits are the GP conditional mean, eq 66) and need no predict step.
    - "auto": "dense" up to ``AUTO_DENSE_MAX_CELLS`` observed cells, "fft" above.

    Args:
        kind: "dense", "fft" or "auto"
        grid: the map's ``Grid``
        observed_mask: (H, W) or (H*W,) bool, cells observed in at least one loop
        kernel: the ``OUKernel``
        mean: scalar prior mean of the logits, or (H*W,) per cell (restricted for "dense")
        pad: passed to ``FFTGRFPrior``
    Returns:
        a ``DenseGRFPrior`` (with ``.cells`` set) or an ``FFTGRFPrior``
    """
    if kind not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}, got {kind!r}")
    n_cells = grid.n_cells
    mask = torch.as_tensor(observed_mask)
    if mask.dtype != torch.bool or mask.numel() != n_cells:
        raise ValueError(f"observed_mask must be a bool tensor of shape {tuple(grid.shape)}, got {mask.dtype} {tuple(mask.shape)}")
    mask = mask.reshape(-1)
    n_obs = int(mask.sum())
    if kind == "auto":
        kind = "dense" if n_obs <= AUTO_DENSE_MAX_CELLS else "fft"
    if kind == "fft":
        return FFTGRFPrior(grid, kernel, mean, pad=pad, dtype=dtype, device=device)
    if n_obs == 0:
        raise ValueError("observed_mask has no observed cell: the dense prior needs at least one")
    cells = torch.nonzero(mask).squeeze(-1)
    m = torch.as_tensor(mean, dtype=dtype)
    if m.ndim > 0:
        if m.shape != (n_cells,):
            raise ValueError(f"mean must be a scalar or ({n_cells},) for the dense prior, got {tuple(m.shape)}")
        m = m[cells]
    points = grid.centers(dtype=dtype)[cells]
    points = points.to(device) if device is not None else points
    return DenseGRFPrior(points, kernel, m.to(points.device), cells=cells)


# "fft" and "auto" in the registry of fit_map(prior=...); torchmap.prior imports this module.
base.register_prior("fft", _build_fft)
base.register_prior("auto", _build_auto)
