"""The GP predictive variance (eq 67) of an FFT prior at every cell: local kriging, pathwise.

The predictive variance (eq 67) at every cell comes by default from local kriging
(:func:`local_posterior_variance`): each unobserved cell is conditioned on its 64 nearest
observed cells and the 2 nearest in each of 16 angular sectors around it (batched small
Cholesky factors). Conditioning on fewer cells never lowers a GP variance, so the result is an
upper bound on eq 67; measured against the dense eq 67 on 15 observed patterns it is at most
1.1e-3 sigma_f^2 too high for l = 3 cells (stated bound ``LOCAL_VARIANCE_ATOL`` = 2e-3
sigma_f^2, for l <= 3 cells). Cells with no observed cell within 8 length-scales get sigma_f^2
(eq 67 there: sigma_f^2 to about 3e-7 relative), with a rigorous bound on their error.
The unbiased Monte Carlo estimate by pathwise conditioning (Wilson et al., 2020, "Efficiently
sampling functions from Gaussian process posteriors"), with K_II^-1 applied by batched
conjugate gradients on FFT matrix-vector products, is kept as ``variance_method="pathwise"``
(:func:`sample_posterior_variance`; at 64 samples its relative standard error is 18 %).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from torchmap.prior.fft import FFTGRFPrior, conjugate_gradient
from torchmap.prior.kernel import OUKernel

__all__ = [
    "PosteriorVariance",
    "sample_posterior_variance",
    "LocalVariance",
    "local_posterior_variance",
    "LOCAL_VARIANCE_ATOL",
]

#: Stated error of ``local_posterior_variance`` with its defaults and a length-scale of at most
#: 3 cells, relative to sigma_f^2: the local variance lies in [exact, exact + LOCAL_VARIANCE_ATOL
#: * sigma_f^2] (up to round-off) at every unobserved cell. Measured maximum over 15 observed
#: patterns on a 50 x 50 grid (scattered 10 % / 30 % / 80 %, square and round holes 6..30 cells
#: wide, half-planes, the bench's coverage after 3 and 100 loops, lattices, a cross) against a
#: dense solve: 1.1e-3 at l = 3 cells, 2.2e-4 at 1.5, 5e-5 at 1, 2e-6 at 0.5; the largest errors
#: sit a few cells inside a hole or the edge of a large unobserved region. Not stated for longer
#: length-scales (screening weakens in cells: 1.9e-2 at l = 10 cells with the defaults, 6.4e-3
#: with neighbors=128, sectors=32).
LOCAL_VARIANCE_ATOL = 2e-3


class PosteriorVariance(NamedTuple):
    """Monte Carlo estimate of the noise-free GP predictive variance (eq 67) at every cell.

    Attributes:
        variance: (H*W,) unbiased estimate of diag(K_** - K_*I (K_II + jitter I)^-1 K_I*)  [logit^2]
        std_error: (H*W,) its Monte Carlo standard error
        n_samples: number of pathwise samples
        cg_iterations: largest CG iteration count over the sample batches
        cg_max_relative_residual: worst final CG relative residual
    """

    variance: torch.Tensor
    std_error: torch.Tensor
    n_samples: int
    cg_iterations: int
    cg_max_relative_residual: float


def sample_posterior_variance(
    prior: FFTGRFPrior,
    observed: torch.Tensor,
    *,
    n_samples: int = 256,
    batch_size: int = 64,
    jitter: float = 1e-10,
    cg_tol: float = 1e-8,
    cg_max_iter: int | None = None,
    generator: torch.Generator | None = None,
) -> PosteriorVariance:
    """Predictive variance of the field at all cells given noise-free values at observed cells.

    Pathwise conditioning (Wilson et al. 2020): with f ~ N(0, K) over all cells and
    e ~ N(0, jitter * sigma_f^2 I) at the observed cells I,

        d = f - K_{:,I} (K_II + jitter sigma_f^2 I)^-1 (f_I + e)

    is a zero-mean draw whose covariance is exactly K - K_{:,I} (K_II + jitter sigma_f^2 I)^-1 K_{I,:}
    (the noise e makes the jittered formula exact, as in ``kernel.predict``). Hence mean(d^2) over
    samples is unbiased for eq 67, and its standard error is sd(d^2) / sqrt(n_samples). The
    posterior mean (eq 66) is not needed: in the noise-free GP the variance does not depend on
    the observed values. Cost per sample: O(M log M) per CG iteration.

    Args:
        prior: the ``FFTGRFPrior`` of the grid
        observed: (H, W) or (H*W,) bool mask of the conditioned cells
        n_samples: number of pathwise samples (relative standard error about sqrt(2 / n_samples))
        batch_size: samples per batched CG solve (memory O(batch_size * M))
        jitter: relative to the kernel variance, as ``kernel.predict``'s
        cg_tol: relative residual of the CG solves
        generator: torch random generator (seed it for reproducible estimates)
    Returns:
        PosteriorVariance(variance (H*W,), std_error (H*W,), n_samples, cg_iterations, ...)
    """
    if not isinstance(prior, FFTGRFPrior):
        raise ValueError(f"prior must be an FFTGRFPrior, got {type(prior).__name__}")
    n_cells = prior.grid.n_cells
    observed = _observed_mask(prior, observed)
    if int(n_samples) != n_samples or n_samples < 2:
        raise ValueError(f"n_samples must be an int >= 2, got {n_samples!r}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if not (float(jitter) >= 0.0):
        raise ValueError(f"jitter must be >= 0, got {jitter!r}")
    cells_I = torch.nonzero(observed).squeeze(-1)  # (n_I,)
    noise_var = float(jitter) * prior.kernel.variance

    def K_II(v):  # (..., n_I) -> (..., n_I)
        return prior.cov_matvec(v, cells_I, cells_I) + noise_var * v

    s1 = torch.zeros(n_cells, dtype=prior.dtype, device=prior.device)  # sum d^2
    s2 = torch.zeros_like(s1)  # sum d^4
    done, max_it, worst = 0, 0, 0.0
    while done < n_samples:
        s = min(batch_size, n_samples - done)
        f = prior.sample_prior(s, generator=generator)  # (s, H*W)
        if cells_I.numel() > 0:
            e = math.sqrt(noise_var) * torch.randn(
                s, cells_I.numel(), dtype=prior.dtype, device=prior.device, generator=generator
            )
            cg = conjugate_gradient(K_II, f[:, cells_I] + e, tol=cg_tol, max_iter=cg_max_iter)
            max_it = max(max_it, cg.iterations)
            worst = max(worst, float(cg.relative_residual.max()))
            d = f - prior.cov_matvec(cg.solution, cells_I, None)
        else:
            d = f
        d2 = d * d
        s1 += d2.sum(dim=0)
        s2 += (d2 * d2).sum(dim=0)
        done += s
    var = s1 / n_samples
    # Unbiased sample variance of d^2, divided by n for the standard error of its mean.
    var_of_d2 = (s2 / n_samples - var * var).clamp_min(0.0) * (n_samples / (n_samples - 1))
    return PosteriorVariance(
        variance=var,
        std_error=torch.sqrt(var_of_d2 / n_samples),
        n_samples=int(n_samples),
        cg_iterations=max_it,
        cg_max_relative_residual=worst,
    )


class LocalVariance(NamedTuple):
    """Local-kriging predictive variance (eq 67) at every cell, with its error statement.

    Attributes:
        variance: (H*W,) in the prior's dtype [logit^2]: 0 at observed cells; at unobserved
            ones sigma_f^2 - k_xN (K_NN + jitter sigma_f^2 I)^-1 k_Nx over the cell's
            conditioning set N (an upper bound on eq 67), or sigma_f^2 where N is empty
        n_local: unobserved cells with an observed cell within ``radius`` (nearest + sectors)
        n_band: unobserved cells with none within ``radius`` but one within ``far_radius``
            (conditioned on their ``far_neighbors`` nearest; cells with fewer than
            ``neighbors`` within ``radius`` are conditioned both ways, the smaller kept)
        n_far: unobserved cells with no observed cell within ``far_radius`` (sigma_f^2)
        max_neighbors: largest conditioning set used
        radius_cells, far_radius_cells: the two search radii in cells
        far_bound: rigorous bound on sigma_f^2 - eq 67 over the far cells (0 when there are
            none): max |k_xI|^2 / (lambda_min(C) + jitter sigma_f^2), with |k_xI|^2 by one FFT
            convolution and lambda_min(C) <= lambda_min(K_II) the smallest circulant eigenvalue
        atol: stated bound on (variance - eq 67) at every unobserved cell [logit^2]
            (``LOCAL_VARIANCE_ATOL * sigma_f^2`` for the default settings, NaN for others: then
            measure it, as tests/test_variance.py does)
    """

    variance: torch.Tensor
    n_local: int
    n_band: int
    n_far: int
    max_neighbors: int
    radius_cells: int
    far_radius_cells: int
    far_bound: float
    atol: float


def _observed_mask(prior: FFTGRFPrior, observed) -> torch.Tensor:
    """Validate an observed mask: (H, W) or (H*W,) bool -> (H*W,) bool on the prior's device."""
    n_cells = prior.grid.n_cells
    observed = torch.as_tensor(observed, device=prior.device)
    if observed.dtype != torch.bool or observed.numel() != n_cells or observed.shape not in (
        (n_cells,),
        tuple(prior.grid.shape),
    ):
        raise ValueError(f"observed must be a bool mask of shape {tuple(prior.grid.shape)} or ({n_cells},)")
    return observed.reshape(-1)


def _disc_offsets(R: int, sectors: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lattice offsets 0 < |o| <= R sorted by distance (ties in raster order), and their sectors.

    Returns (dy, dx, sector), each (n_off,) int64; sector in [0, max(sectors, 1)).
    """
    a = torch.arange(-R, R + 1, device=device)
    dy, dx = torch.meshgrid(a, a, indexing="ij")
    dy, dx = dy.reshape(-1), dx.reshape(-1)
    d2 = dy * dy + dx * dx
    keep = (d2 > 0) & (d2 <= R * R)
    dy, dx, d2 = dy[keep], dx[keep], d2[keep]
    order = torch.argsort(d2, stable=True)
    dy, dx = dy[order], dx[order]
    theta = torch.atan2(dy.to(torch.float64), dx.to(torch.float64))  # (-pi, pi]
    s = max(sectors, 1)
    sector = (((theta + math.pi) / (2 * math.pi)) * s).floor().to(torch.int64) % s
    return dy, dx, sector


def _chebyshev_near(flat: torch.Tensor, shape: tuple[int, int], R: int) -> torch.Tensor:
    """(H*W,) bool: an observed cell lies within Chebyshev distance R (two separable max-pools)."""
    H, W = shape
    m = flat.reshape(1, 1, H, W).to(torch.float32)
    m = torch.nn.functional.max_pool2d(m, (1, 2 * R + 1), stride=1, padding=(0, R))
    m = torch.nn.functional.max_pool2d(m, (2 * R + 1, 1), stride=1, padding=(R, 0))
    return m.reshape(-1) > 0


def _krige_cells(
    var: torch.Tensor,
    cells: torch.Tensor,
    flat: torch.Tensor,
    shape: tuple[int, int],
    kernel: OUKernel,
    resolution: float,
    *,
    R: int,
    neighbors: int,
    sectors: int,
    per_sector: int,
    noise: float,
    memory_bytes: int,
) -> tuple[torch.Tensor, int]:
    """Lower ``var`` (float64, flat) at ``cells`` to their local-kriging variance where smaller.

    Conditioning set of a cell: its ``neighbors`` nearest observed cells within R cells, and the
    ``per_sector`` nearest in each of ``sectors`` angular sectors. Cells with none keep their
    value in ``var`` (each value is an upper bound on eq 67, so the smaller of two is too).
    Returns ((n_cells_given,) int: observed cells within R, largest set size).
    """
    H, W = shape
    dev, cdt = var.device, torch.float64
    sig2, ell = kernel.variance, kernel.lengthscale
    n_in = torch.zeros(cells.numel(), dtype=torch.int64, device=dev)
    if cells.numel() == 0:
        return n_in, 0
    use_sectors = sectors > 0 and per_sector > 0
    dy, dx, sector = _disc_offsets(R, sectors if use_sectors else 0, dev)
    n_off = dy.numel()
    # The observed mask padded by R on every side (outside the grid = not observed): the
    # offsets of a cell are one add and one gather away.
    Wp = W + 2 * R
    padded = torch.zeros(H + 2 * R, Wp, dtype=torch.bool, device=dev)
    padded[R : R + H, R : R + W] = flat.reshape(H, W)
    padded = padded.reshape(-1)
    off_lin = dy * Wp + dx  # (n_off,)
    if use_sectors:
        # Offsets grouped by sector (distance order kept inside each): a segmented cumsum gives
        # each observed cell's rank inside its sector.
        group = torch.argsort(sector, stable=True)  # grouped position -> distance position
        ungroup = torch.argsort(group)  # distance position -> grouped position
        counts = torch.bincount(sector, minlength=sectors)
        start = torch.cumsum(counts, 0) - counts  # (sectors,) first grouped position
        seg_start = start[sector[group]]  # (n_off,) sector start of each grouped position
        off_lin_g = off_lin[group]
    # Each matrix is the covariance of [f_N, f_x], the cell last: the last pivot of its Cholesky
    # factor, squared, is the Schur complement sigma_f^2 - k_xN (K_NN + noise)^-1 k_Nx, i.e.
    # eq 67 on N, with no triangular solve.
    m_max = min(neighbors + (sectors * per_sector if use_sectors else 0), n_off) + 1
    # The kernel on lattice differences in [-2R, 2R]^2, indexed by u_a - u_b with
    # u = dy * side + dx, plus a last entry 0 (zero covariance: the unused slots).
    side = 4 * R + 1
    a = torch.arange(-2 * R, 2 * R + 1, device=dev, dtype=cdt) * resolution
    table = sig2 * torch.exp(-torch.sqrt(a[:, None] ** 2 + a[None, :] ** 2) / ell).reshape(-1)
    table = torch.cat([table, table.new_zeros(1)])
    zero_entry = table.numel() - 1
    centre = 2 * R * side + 2 * R  # table index of the zero difference
    u = torch.cat([dy * side + dx, dy.new_zeros(1)])  # (n_off + 1,): the last one is the cell
    per_cell = 40 * n_off + 40 * m_max * m_max
    chunk = max(1, min(cells.numel(), int(memory_bytes) // per_cell))
    max_nb = 0
    for s in range(0, cells.numel(), chunk):
        c = cells[s : s + chunk]
        n_c = c.numel()
        base = (c // W + R) * Wp + (c % W + R)  # (n_c,) padded flat index
        valid = padded[base[:, None] + off_lin]  # (n_c, n_off) observed, distance order
        cv = torch.cumsum(valid, 1, dtype=torch.int32)
        n_in[s : s + n_c] = cv[:, -1]
        keep = valid & (cv <= neighbors)
        if use_sectors:
            vg = padded[base[:, None] + off_lin_g]  # the same, grouped by sector
            cs = torch.cumsum(vg, 1, dtype=torch.int32)
            cs0 = torch.nn.functional.pad(cs, (1, 0))  # cs0[:, j] = cs[:, j - 1], cs0[:, 0] = 0
            keep |= (vg & (cs - cs0[:, seg_start] <= per_sector))[:, ungroup]
        rank = torch.cumsum(keep, 1, dtype=torch.int32)  # (n_c, n_off)
        n_sel = rank[:, -1]
        # Solve in groups of similar set sizes (multiples of 16), so that a few large sets do
        # not pad every matrix of the chunk to their size.
        size_class = (n_sel + 15) // 16
        for b in torch.unique(size_class).tolist():
            if b == 0:
                continue  # none within the disc
            rows_b = torch.nonzero(size_class == b).squeeze(-1)
            mt = int(n_sel[rows_b].max())
            max_nb = max(max_nb, mt)
            _solve_sets(var, c[rows_b], keep[rows_b], rank[rows_b], n_sel[rows_b], mt, u, n_off, table, centre,
                        zero_entry, sig2, noise)
    return n_in, max_nb


def _solve_sets(var, c, keep, rank, n_sel, mt, u, n_off, table, centre, zero_entry, sig2, noise) -> None:
    """eq 67 on each cell's set (``keep`` over the offsets, ``n_sel`` >= 1 members, at most mt),
    as the last Cholesky pivot of the covariance of [f_N, f_x]; lowers ``var[c]`` to it."""
    dev, cdt = var.device, var.dtype
    n_c = c.numel()
    rows, cols = torch.nonzero(keep, as_tuple=True)
    # sel[:, :mt] the set (unused slots: n_off, i.e. offset 0, masked below), sel[:, mt] the cell
    sel = torch.full((n_c, mt + 1), n_off, dtype=torch.int64, device=dev)
    sel[rows, (rank[rows, cols] - 1).long()] = cols
    us = u[sel]  # (n_c, mt + 1) flattened lattice offsets
    idx = (us + centre)[:, :, None] - us[:, None, :]  # (n_c, mt + 1, mt + 1) into ``table``
    ok = torch.arange(mt + 1, device=dev)[None, :] < n_sel[:, None]
    ok[:, mt] = True
    if not bool(ok.all()):
        # Unused slots: zero covariance with the others and variance sigma_f^2 (they condition
        # on nothing).
        idx.masked_fill_(~(ok[:, :, None] & ok[:, None, :]), zero_entry)
        K = table[idx]
        K.diagonal(dim1=-2, dim2=-1)[:, :mt].add_(torch.where(ok[:, :mt], noise, sig2))
    else:
        K = table[idx]
        K.diagonal(dim1=-2, dim2=-1)[:, :mt].add_(noise)
    L, info = torch.linalg.cholesky_ex(K)
    last = L[:, mt, mt]
    v = last * last  # sigma_f^2 - k_xN (K_NN + noise)^-1 k_Nx
    bad = info != 0
    if bool(bad.any()):
        # A failed pivot: in the set (cannot happen for noise > 0 on distinct points) or the last
        # one (the variance rounded to <= 0). Solve those explicitly.
        Kb = K[bad]
        Lb = torch.linalg.cholesky(Kb[:, :mt, :mt] + 1e-8 * sig2 * torch.eye(mt, dtype=cdt, device=dev))
        wb = torch.linalg.solve_triangular(Lb, Kb[:, :mt, mt:], upper=False).squeeze(-1)
        v[bad] = sig2 - (wb * wb).sum(-1)
    var[c] = torch.minimum(var[c], v.clamp(0.0, sig2))


def local_posterior_variance(
    prior: FFTGRFPrior,
    observed: torch.Tensor,
    *,
    neighbors: int = 64,
    sectors: int = 16,
    per_sector: int = 2,
    radius: float | None = None,
    far_neighbors: int = 16,
    far_radius: float | None = None,
    jitter: float = 1e-10,
    memory_bytes: int = 2**27,
    far_bound: bool = True,
) -> LocalVariance:
    """Noise-free GP variance (eq 67) at every cell by local kriging (screening of the OU kernel).

    Each unobserved cell x is conditioned on a set N(x) of observed cells: its ``neighbors``
    nearest ones within ``radius``, together with the ``per_sector`` nearest in each of
    ``sectors`` equal angular sectors around x (so that a cell inside a hole also sees the far
    side of the hole). A cell with fewer than ``neighbors`` observed cells within ``radius``
    (near the edge of the data) is also conditioned on its ``far_neighbors`` nearest within
    ``far_radius``, and keeps the smaller variance; one with none within ``far_radius`` gets
    sigma_f^2. Then

        var(x) = sigma_f^2 - k_xN (K_NN + jitter sigma_f^2 I)^-1 k_Nx          (eq 67 on N)

    as the last pivot of the Cholesky factor of the covariance of [f_N, f_x], batched over
    cells, in float64 whatever the prior's dtype, chunked to about ``memory_bytes`` of work
    space. Conditioning on a subset of the observed cells never lowers the variance, so the
    result is an upper bound on eq 67 at every cell (up to round-off). With the defaults and a
    length-scale of at most 3 cells it is at most ``LOCAL_VARIANCE_ATOL`` = 2e-3 sigma_f^2 above
    eq 67 (measured: 1.1e-3 sigma_f^2 at most over 15 observed patterns, see that constant;
    reported as ``atol``, NaN otherwise); at the far cells the exact variance lies
    within ``far_bound`` (rigorous, reported) of sigma_f^2, and measured within 3e-7 sigma_f^2
    beyond 8 length-scales of a half-plane of observed cells. Cost per unobserved cell within
    ``far_radius`` of the data: a scan of the disc of ``radius`` (or ``far_radius``) and a
    Cholesky factor of at most ``neighbors + sectors * per_sector + 1`` rows; nothing per far cell.

    Args:
        prior: the ``FFTGRFPrior`` of the grid (its grid, kernel and, for ``far_bound``, spectrum)
        observed: (H, W) or (H*W,) bool mask of the conditioned cells
        neighbors: nearest observed cells in every conditioning set (>= 1)
        sectors: angular sectors (0 = nearest cells only)
        per_sector: nearest observed cells per sector (>= 0)
        radius: search radius in the grid's unit; None = 5 length-scales
        far_neighbors: nearest observed cells within ``far_radius`` of a cell with fewer than
            ``neighbors`` within ``radius`` (>= 1)
        far_radius: beyond it a cell gets sigma_f^2; None = 8 length-scales (at least ``radius``)
        jitter: relative to sigma_f^2, as ``kernel.predict``'s
        memory_bytes: work space per chunk of cells (about)
        far_bound: compute the rigorous bound for the far cells (two FFTs of the torus)
    Returns:
        LocalVariance(variance (H*W,), n_local, n_band, n_far, max_neighbors, radius_cells,
        far_radius_cells, far_bound, atol)
    """
    if not isinstance(prior, FFTGRFPrior):
        raise ValueError(f"prior must be an FFTGRFPrior, got {type(prior).__name__}")
    flat = _observed_mask(prior, observed)
    for name, v, lo in (("neighbors", neighbors, 1), ("sectors", sectors, 0), ("per_sector", per_sector, 0),
                        ("far_neighbors", far_neighbors, 1), ("memory_bytes", memory_bytes, 1)):
        if isinstance(v, bool) or int(v) != v or v < lo:
            raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
    if not (float(jitter) >= 0.0):
        raise ValueError(f"jitter must be >= 0, got {jitter!r}")
    sig2, ell, res = prior.kernel.variance, prior.kernel.lengthscale, prior.grid.resolution
    radius_default = radius is None and far_radius is None
    radius = max(5.0 * ell, 3.0 * res) if radius is None else radius
    far_radius = max(8.0 * ell, 5.0 * res, float(radius)) if far_radius is None else far_radius
    for name, v in (("radius", radius), ("far_radius", far_radius)):
        if not (float(v) > 0 and math.isfinite(float(v))):
            raise ValueError(f"{name} must be a positive number, got {v!r}")
    if float(far_radius) < float(radius):
        raise ValueError(f"far_radius must be >= radius, got {far_radius!r} < {radius!r}")
    H, W = prior.grid.shape
    R = max(1, int(math.floor(float(radius) / res + 1e-9)))
    R_far = max(R, int(math.floor(float(far_radius) / res + 1e-9)))
    defaults = (int(neighbors), int(sectors), int(per_sector), int(far_neighbors), float(jitter)) == (64, 16, 2, 16, 1e-10)
    # The stated tolerance was measured for the default settings and l <= 3 cells (the error
    # grows with l / resolution: 2.2e-4, 1.1e-3, 1.9e-2 sigma_f^2 at 1.5, 3, 10 cells).
    defaults = defaults and radius_default and ell <= 3.0 * res * (1 + 1e-12)
    atol = LOCAL_VARIANCE_ATOL * sig2 if defaults else math.nan
    noise = float(jitter) * sig2

    var = torch.full((H * W,), sig2, dtype=torch.float64, device=prior.device)
    var[flat] = 0.0
    kw = {"noise": noise, "memory_bytes": int(memory_bytes)}
    unobs = ~flat
    # Tier 1: within R of the data (a Chebyshev pre-filter, then the disc scan).
    cand = torch.nonzero(_chebyshev_near(flat, (H, W), R) & unobs).squeeze(-1)
    n_in, nb1 = _krige_cells(var, cand, flat, (H, W), prior.kernel, res, R=R, neighbors=int(neighbors),
                             sectors=int(sectors), per_sector=int(per_sector), **kw)
    solved = torch.zeros(H * W, dtype=torch.bool, device=prior.device)
    solved[cand[n_in > 0]] = True
    # Tier 2: fewer than ``neighbors`` observed cells within R (the edge of the data: a cell
    # 15 cells from two lines of data would see only their nearest points), some within R_far:
    # also conditioned on the ``far_neighbors`` nearest within R_far, keeping the smaller.
    nb2 = 0
    if R_far > R:
        redo = _chebyshev_near(flat, (H, W), R_far) & unobs
        redo[cand[n_in >= int(neighbors)]] = False
        cand2 = torch.nonzero(redo).squeeze(-1)
        n_in2, nb2 = _krige_cells(var, cand2, flat, (H, W), prior.kernel, res, R=R_far,
                                  neighbors=int(far_neighbors), sectors=0, per_sector=0, **kw)
        solved[cand2[n_in2 > 0]] = True
        n_band = int(((n_in2 > 0) & ~torch.isin(cand2, cand[n_in > 0])).sum())
    else:
        n_band = 0
    n_local = int((n_in > 0).sum())
    far = unobs & ~solved
    n_far = int(far.sum())
    bound = _far_cell_bound(prior, flat, far, noise=noise) if far_bound and n_far > 0 else 0.0
    return LocalVariance(
        variance=var.to(prior.dtype),
        n_local=n_local,
        n_band=n_band,
        n_far=n_far,
        max_neighbors=max(nb1, nb2),
        radius_cells=R,
        far_radius_cells=R_far,
        far_bound=bound,
        atol=atol,
    )


def _far_cell_bound(prior: FFTGRFPrior, flat: torch.Tensor, far: torch.Tensor, *, noise: float) -> float:
    """max over ``far`` cells of |k_xI|^2 / (lambda_min(C) + noise), a bound on sigma_f^2 - eq 67.

    k_xI (K_II + noise I)^-1 k_Ix <= |k_xI|^2 / lambda_min(K_II + noise I), and K_II is a
    principal submatrix of the circulant C, so lambda_min(K_II) >= lambda_min(C) (Cauchy
    interlacing). |k_xI|^2 = sum_i sigma_f^4 exp(-2 |x - i| / l) is one FFT convolution of the
    mask with the OU kernel of length-scale l / 2 and variance sigma_f^4 on the same torus
    (exact for in-grid pairs, as the prior's embedding); a round-off allowance of
    64 eps sum(g) is added.
    """
    sig2, ell = prior.kernel.variance, prior.kernel.lengthscale
    P, Q = prior.torus_shape
    r = prior.grid.resolution
    a = torch.arange(P, dtype=torch.float64, device=prior.device)
    b = torch.arange(Q, dtype=torch.float64, device=prior.device)
    dist = torch.sqrt((torch.minimum(a, P - a)[:, None] * r) ** 2 + (torch.minimum(b, Q - b)[None, :] * r) ** 2)
    g = sig2 * sig2 * torch.exp(-2.0 * dist / ell)
    spec = torch.fft.rfft2(g)
    z = prior._embed(flat.to(torch.float64))
    s2 = prior._restrict(torch.fft.irfft2(spec * torch.fft.rfft2(z), s=(P, Q)))
    allowance = 64 * torch.finfo(torch.float64).eps * float(g.sum())
    lam_min = float(prior.eigenvalues.to(torch.float64).min())
    return float(s2[far].max().clamp_min(0.0) + allowance) / max(lam_min + noise, torch.finfo(torch.float64).tiny)
