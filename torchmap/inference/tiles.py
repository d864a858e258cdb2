"""Tiled fits: a map cut into overlapping tiles, each fitted on its own, then put back together.

A map too large for one machine (or one process) is cut into a grid of tiles. Every tile has a
*core*, and the cores cover the map exactly once; the tile is fitted on its core grown by an
``overlap`` of cells on every side (the *padded* tile, clipped at the map's edges) with the
ordinary :func:`torchmap.inference.fit.fit_map`, and the output takes each cell from the tile(s)
whose core is at or near it. Tiles are independent, so they run anywhere: one after the other
in this process (``client=None``), or as tasks of a Dask distributed cluster (``client=``), the
same function either way.

Why this is close to the untiled fit. The GRF couples cells through the OU kernel, whose
correlation at distance d is exp(-d / l). Leaving out the evidence beyond the padded tile
changes a core cell's MAP logits by roughly that correlation at the distance to the padded
border, which is at least the overlap: the default overlap is ``ceil(OVERLAP_LENGTHSCALES * l /
resolution)`` cells with ``OVERLAP_LENGTHSCALES = 5``, so that exp(-5) = 0.7 % of a unit of
logit is the scale of the largest effect. In practice it is smaller still, because the observed
cells between a core cell and the border screen it (the measured differences are in
``tests/test_tiles.py``).

Blending (``blend=``):

- ``"core"`` (default): a cell takes every layer (logits, rho, variance, observed) from the one
  tile whose core holds it. Every cell's values then come from one coherent fit whose evidence
  reaches at least ``overlap`` cells beyond it in every direction, so the error bound above holds
  uniformly; across a seam the map may step by up to twice that error.
- ``"smooth"``: a partition of unity across each seam: along each axis a tile's weight is
  clip(1/2 + s / b, 0, 1) with s the signed distance of the cell centre to the tile's core edge
  (positive inside; edges on the map's border do not count) and b = the overlap, so the two
  weights of neighbouring tiles add up to 1 in a band of width b centred on the seam, and the
  2-D weights are products (normalised). No step at the seams; cells near a seam mix values
  that lie at least b / 2 from their tile's padded border. ``observed`` is taken from the cores.

Learned emission rates (``emission="learned"``): the untiled fit shares one pair of hit rates per
emission class over the whole map. ``emission_rates="pooled"`` (default) gets the same model:
pass 1 fits each tile with its own learned rates; every tile returns the M-step sufficient
statistics of its *core* cells under its fit (sum of gamma * hits and gamma * readings per
class and state, one forward-backward pass); the sums over tiles give one pooled M-step (the
global M-step given the tiles' posteriors, with the Beta prior once); pass 2 refits every tile
with the rates held there (``emission="counts_fixed"``, warm-started from pass 1). ``"tile"``
keeps pass 1 only: each tile keeps its own rates (a spatially varying emission model; one pass).
Either way ``meta["emission"]`` reports the per-tile rates and their spread, and its
``q_occ`` / ``q_free`` are the pooled ones (so that :mod:`torchmap.model.posterior` can read the map).

Tiles without an observed cell are not fitted: they get the prior (mean logits, rho 0.5, the
kernel's variance), as fit_map gives far from every observed cell.

Workers receive plain numpy arrays and dicts (the tile's evidence arrays, its grid as a dict,
the fit keywords) and return plain arrays: nothing torchmap-specific has to be pickled, and
:func:`_fit_tile` is a module-level function so that worker processes can import it.
"""

from __future__ import annotations

import inspect
import math
import os
import socket
import time
from dataclasses import dataclass

import numpy as np
import torch

from torchmap.inference.fit import fit_map
from torchmap.model import hmm
from torchmap.model.dynmap import DynamicMap
from torchmap.model.emission import DEFAULT_INIT_RATES, FLAT_BETA, LearnedHitRate
from torchmap.model.evidence import Evidence
from torchmap.model.grid import Grid
from torchmap.prior.base import GRFPrior
from torchmap.prior.kernel import OUKernel

__all__ = ["Tile", "plan_tiles", "fit_tiled", "border_distance", "local_client", "OVERLAP_LENGTHSCALES", "BLENDS", "EMISSION_RATES"]

#: Default overlap in kernel length-scales: the OU correlation exp(-d / l) is exp(-5) = 0.7 % at d = 5 l.
OVERLAP_LENGTHSCALES = 5.0

#: Accepted values of ``fit_tiled(blend=...)``.
BLENDS = ("core", "smooth")

#: Accepted values of ``fit_tiled(emission_rates=...)``.
EMISSION_RATES = ("pooled", "tile")

#: fit_map keywords a tiled fit cannot pass on to every tile.
_PER_FIT_KEYWORDS = ("state", "callback", "warm_start")


@dataclass(frozen=True)
class Tile:
    """One tile of a plan: index ranges on the whole grid, half-open, (i0, i1, j0, j1).

    Attributes:
        index: (row, column) of the tile in the plan's grid of tiles.
        core: the cells the tile is responsible for; the cores of a plan cover the grid once.
        padded: the core grown by the overlap on every side, clipped to the grid: what the
            tile's fit sees.
    """

    index: tuple[int, int]
    core: tuple[int, int, int, int]
    padded: tuple[int, int, int, int]

    @property
    def shape(self) -> tuple[int, int]:
        """(h, w) of the padded tile."""
        i0, i1, j0, j1 = self.padded
        return (i1 - i0, j1 - j0)

    @property
    def core_in_padded(self) -> tuple[int, int, int, int]:
        """The core's ranges relative to the padded tile's first row and column."""
        i0, i1, j0, j1 = self.core
        p0, _, q0, _ = self.padded
        return (i0 - p0, i1 - p0, j0 - q0, j1 - q0)


def _pair(name: str, value, minimum: int) -> tuple[int, int]:
    v = (value, value) if isinstance(value, (int, np.integer)) else tuple(value) if isinstance(value, (tuple, list)) else None
    if v is None or len(v) != 2 or not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= minimum for x in v):
        raise ValueError(f"{name} must be an integer >= {minimum} or a pair (rows, columns) of them, got {value!r}")
    return int(v[0]), int(v[1])


def _splits(n: int, size: int) -> list[int]:
    """Boundaries of ceil(n / size) balanced ranges covering [0, n) (sizes differ by at most 1)."""
    k = -(-n // size)
    return [(i * n) // k for i in range(k + 1)]


def plan_tiles(grid: Grid, tile_shape, overlap) -> list[Tile]:
    """Cut the grid into tiles whose cores cover it exactly once.

    Along each axis the N cells are split into ceil(N / size) ranges of balanced sizes (they
    differ by at most one cell, none is larger than ``size``); the padded range is the core
    grown by ``overlap`` cells on both sides, clipped to [0, N).

    Args:
        grid: the whole map's Grid, shape (H, W).
        tile_shape: largest core size, an int or (rows, columns), >= 1.
        overlap: cells added on each side, an int or (rows, columns), >= 0.
    Returns:
        the tiles in row-major order of their ``index``.
    Raises:
        ValueError: a bad grid, tile_shape or overlap.
    """
    if not isinstance(grid, Grid):
        raise ValueError(f"grid must be a torchmap.model.grid.Grid, got {type(grid).__name__}")
    th, tw = _pair("tile_shape", tile_shape, 1)
    oh, ow = _pair("overlap", overlap, 0)
    H, W = grid.shape
    rows, cols = _splits(H, th), _splits(W, tw)
    tiles = []
    for a in range(len(rows) - 1):
        for b in range(len(cols) - 1):
            i0, i1, j0, j1 = rows[a], rows[a + 1], cols[b], cols[b + 1]
            padded = (max(0, i0 - oh), min(H, i1 + oh), max(0, j0 - ow), min(W, j1 + ow))
            tiles.append(Tile(index=(a, b), core=(i0, i1, j0, j1), padded=padded))
    return tiles


def border_distance(tiles: list[Tile], shape: tuple[int, int]) -> np.ndarray:
    """(H, W) int: cells between each cell and the nearest core edge inside the map (a seam).

    A cell on a seam row or column has distance 0; edges on the map's border do not count, and
    a map of one tile has distance H + W everywhere. A cell at distance d is at least
    ``overlap + d`` cells from the padded border of the tile that holds it.
    """
    H, W = shape
    big = H + W
    out = np.full((H, W), big, dtype=np.int64)
    for t in tiles:
        i0, i1, j0, j1 = t.core
        ii = np.arange(i0, i1)[:, None]
        jj = np.arange(j0, j1)[None, :]
        d = np.full((i1 - i0, j1 - j0), big, dtype=np.int64)
        if i0 > 0:
            d = np.minimum(d, ii - i0)
        if i1 < H:
            d = np.minimum(d, i1 - 1 - ii)
        if j0 > 0:
            d = np.minimum(d, jj - j0)
        if j1 < W:
            d = np.minimum(d, j1 - 1 - jj)
        out[i0:i1, j0:j1] = d
    return out


def _axis_weight(n_padded: int, p0: int, c0: int, c1: int, n: int, width: int, blend: str) -> np.ndarray:
    """1-D blending weight over a padded range [p0, p0 + n_padded) for the core [c0, c1) of [0, n)."""
    x = np.arange(p0, p0 + n_padded) + 0.5  # cell centres
    if blend == "core" or width == 0:
        return ((x > c0) & (x < c1)).astype(np.float64)
    s = np.full(n_padded, np.inf)
    if c0 > 0:
        s = np.minimum(s, x - c0)
    if c1 < n:
        s = np.minimum(s, c1 - x)
    return np.clip(0.5 + s / width, 0.0, 1.0)


def _fit_map_defaults() -> dict:
    """fit_map's keyword defaults, its prior shortcuts (None there) read from the GRFPrior defaults."""
    d = {k: p.default for k, p in inspect.signature(fit_map).parameters.items() if p.default is not inspect.Parameter.empty}
    spec = GRFPrior()
    prior = {"lengthscale": spec.kernel.lengthscale, "variance": spec.kernel.variance, "mean_a11": spec.mean_a11,
             "mean_a22": spec.mean_a22}
    return {**d, **{k: v for k, v in prior.items() if d.get(k) is None}}


# --------------------------------------------------------------------------------------
# What a worker runs (module level: worker processes import it)
# --------------------------------------------------------------------------------------
def _rate_statistics(dm: DynamicMap, ev: Evidence, classes: np.ndarray | None, n_classes: int, core: tuple) -> dict:
    """M-step sufficient statistics of the learned hit rates over the tile's observed core cells.

    Returns {"num": (K, 2), "den": (K, 2)} lists: sum of gamma_s * hits and gamma_s * (hits +
    passes) per class k and state s (0 occupied, 1 free), gamma from one forward-backward pass
    of the tile's fitted chains and rates.
    """
    h, w = ev.grid.shape
    T = ev.T
    mask = torch.zeros(h, w, dtype=torch.bool)
    i0, i1, j0, j1 = core
    mask[i0:i1, j0:j1] = True
    cells = (ev.observed & mask).reshape(-1).nonzero().squeeze(-1)
    num = torch.zeros(n_classes, 2, dtype=torch.float64)
    den = torch.zeros(n_classes, 2, dtype=torch.float64)
    if cells.numel() == 0:
        return {"num": num.tolist(), "den": den.tolist()}
    hits = ev.hits.reshape(T, -1)[:, cells].T
    passes = ev.passes.reshape(T, -1)[:, cells].T
    cls = None if classes is None else torch.as_tensor(classes, dtype=torch.int64).reshape(-1)[cells]
    state = dm.meta["emission"]
    model = LearnedHitRate(hits, passes, cls, n_classes=int(state["n_classes"]), fixed=True)
    model.load_state(state)
    l11 = dm.logit_a11.reshape(-1)[cells].to(torch.float64)
    l22 = dm.logit_a22.reshape(-1)[cells].to(torch.float64)
    rho = dm.rho.reshape(-1)[cells].to(torch.float64).clamp(1e-300, 1.0 - 1e-16)
    fb = hmm.forward_backward(model.log_emission(), hmm.log_transition_from_logits(l11, l22),
                              torch.stack([torch.log(rho), torch.log1p(-rho)], dim=-1))
    g = torch.stack([fb.gamma[..., 0], 1.0 - fb.gamma[..., 0]], dim=-1)  # (n, T, 2)
    idx = torch.zeros(cells.numel(), dtype=torch.int64) if cls is None else cls
    num.index_add_(0, idx, (g * hits[..., None]).sum(dim=1))
    den.index_add_(0, idx, (g * (hits + passes)[..., None]).sum(dim=1))
    return {"num": num.tolist(), "den": den.tolist()}


def _fit_tile(payload: dict, warm: dict | None = None, rates: dict | None = None) -> dict:
    """Fit one tile from plain arrays; return plain arrays (runs on a worker or in this process).

    Args:
        payload: {"index", "core_local", "grid" (Grid.to_dict), "log_odds" (T, h, w), "hits",
            "passes" (or None), "meta", "fit_kwargs", "classes" ((h, w) int or None),
            "n_classes", "threads" (torch threads to use, or None to leave them), "stats"}
        warm: the result of an earlier pass on this tile (its logits warm-start this one).
        rates: {"q_occ": [K], "q_free": [K]}: hold the emission rates there ("counts_fixed").
    Returns:
        {"logit_a11", "logit_a22", "rho" (h, w), "logit_variance" (2, h, w), "observed" (h, w)
        numpy arrays, "meta", "history", "empty", "wall_s", "host", "pid", "stats" (or None)}
    """
    t0 = time.perf_counter()
    if payload.get("threads") is not None and torch.get_num_threads() != payload["threads"]:
        torch.set_num_threads(int(payload["threads"]))

    grid = Grid.from_dict(payload["grid"])
    tens = lambda x: None if x is None else torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
    ev = Evidence(grid, tens(payload["log_odds"]), tens(payload["hits"]), tens(payload["passes"]), dict(payload["meta"]))
    kw = dict(payload["fit_kwargs"])
    classes = payload.get("classes")
    if classes is not None:
        kw["emission_options"] = {**dict(kw.get("emission_options") or {}), "classes": torch.from_numpy(classes)}
    stats = None
    empty = not bool(ev.observed.any())
    if empty:
        d = {**_fit_map_defaults(), **kw}
        h, w = grid.shape
        m11, m22 = (math.log(p) - math.log1p(-p) for p in (float(d["mean_a11"]), float(d["mean_a22"])))
        res = {"logit_a11": np.full((h, w), m11), "logit_a22": np.full((h, w), m22), "rho": np.full((h, w), 0.5),
               "logit_variance": np.full((2, h, w), float(d["variance"])), "observed": np.zeros((h, w), dtype=bool),
               "meta": {"iterations": 0, "converged": True, "n_observed": 0, "empty": True}, "history": {}}
    else:
        if rates is not None:
            k_tile = int(classes.max()) + 1 if classes is not None else 1
            kw["emission"] = "counts_fixed"
            eo = dict(kw.get("emission_options") or {})
            eo["init"] = (float(rates["q_occ"][0]), float(rates["q_free"][0]))
            kw["emission_options"] = eo
            if warm is not None:  # rates per class go in through the warm start (loaded as the fixed rates)
                wmeta = dict(warm["meta"])
                wmeta["emission"] = {"name": "counts_fixed", "q_occ": list(rates["q_occ"][:k_tile]),
                                     "q_free": list(rates["q_free"][:k_tile]), "n_classes": k_tile}
                warm = {**warm, "meta": wmeta}
        if warm is not None and not warm.get("empty"):
            kw["warm_start"] = DynamicMap(grid, torch.from_numpy(warm["logit_a11"]), torch.from_numpy(warm["logit_a22"]),
                                          torch.from_numpy(warm["rho"]), torch.from_numpy(warm["logit_variance"]),
                                          torch.from_numpy(warm["observed"]), {}, warm["meta"])
        prior = kw.get("prior")
        if callable(prior) and not isinstance(prior, str):  # a PRIORS-style builder: this tile's prior
            d = {**_fit_map_defaults(), **kw}
            dev = torch.device("cpu") if d.get("device") is None else torch.device(d["device"])
            kernel = OUKernel(lengthscale=float(d["lengthscale"]), variance=float(d["variance"]))
            kw["prior"] = prior(grid, ev.observed.reshape(-1).nonzero().squeeze(-1).to(dev), kernel, d.get("dtype", torch.float64), dev)
        dm = fit_map(ev, grid, **kw)
        if payload.get("stats") and dm.meta.get("emission", {}).get("name") in ("learned", "counts_fixed"):
            stats = _rate_statistics(dm, ev, classes, int(payload["n_classes"]), payload["core_local"])
        arr = lambda x: x.detach().cpu().numpy()  # noqa: E731
        res = {"logit_a11": arr(dm.logit_a11), "logit_a22": arr(dm.logit_a22), "rho": arr(dm.rho),
               "logit_variance": arr(dm.logit_variance), "observed": arr(dm.observed), "meta": dm.meta,
               "history": dm.history}
        res["meta"]["empty"] = False
    res.update({"index": payload["index"], "empty": empty, "stats": stats, "wall_s": time.perf_counter() - t0,
                "host": socket.gethostname(), "pid": os.getpid()})
    return res


# --------------------------------------------------------------------------------------
# The tiled fit
# --------------------------------------------------------------------------------------
def _require_distributed():
    try:
        import distributed
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError('fit_tiled(client=...) needs Dask distributed: pip install "torchmap[dask]" '
                          '(or pip install "dask[distributed]")') from e
    return distributed


def local_client(n_workers: int = 2, *, processes: bool = True, threads_per_worker: int = 1, **cluster_kwargs):
    """A ``dask.distributed.Client`` on a new ``LocalCluster`` set up for torch tiles.

    Dask's nanny starts worker processes with ``MALLOC_TRIM_THRESHOLD_=65536``; with it glibc
    gives every large tensor back to the system and faults it in again, which made the tiles'
    fits 1.6x slower here (10^5 cells, 3 EM iterations: 30 s against 19 s). This cluster's
    workers start without it. Close the client and its cluster with ``client.close();
    client.cluster.close()`` (or use it as a context manager and close the cluster after).

    Raises:
        ImportError: Dask distributed is not installed.
    """
    distributed = _require_distributed()
    import dask

    cluster_kwargs.setdefault("dashboard_address", None)
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = distributed.LocalCluster(n_workers=n_workers, threads_per_worker=threads_per_worker,
                                           processes=processes, **cluster_kwargs)
    return distributed.Client(cluster)


def _run(fn, payloads: list, client, extra: list | None = None, rates=None) -> list:
    """fn(payload, extra_i, rates) for every tile: here one by one, or as tasks on the client."""
    extra = [None] * len(payloads) if extra is None else extra
    if client is None:
        return [fn(p, e, rates) for p, e in zip(payloads, extra)]
    return [client.submit(fn, p, e, rates, pure=False) for p, e in zip(payloads, extra)]


def fit_tiled(
    evidence,
    grid: Grid,
    *,
    tile_shape,
    overlap=None,
    client=None,
    blend: str = "core",
    emission_rates: str = "pooled",
    threads: int | None = 1,
    **fit_kwargs,
) -> DynamicMap:
    """Fit a map as overlapping tiles, each with :func:`~torchmap.inference.fit.fit_map`, and blend them.

    Args:
        evidence: an :class:`~torchmap.model.evidence.Evidence` on ``grid``, or (T, H, W) log-odds.
        grid: the whole map's Grid (H, W).
        tile_shape: largest core of a tile, an int or (rows, columns) [cells] (see :func:`plan_tiles`).
        overlap: cells of evidence added on each side of a core, an int or a pair; None =
            ``ceil(OVERLAP_LENGTHSCALES * lengthscale / grid.resolution)`` (5 length-scales:
            the OU correlation there is exp(-5) = 0.7 %), with the ``lengthscale`` passed on to
            fit_map (or its default).
        client: a ``dask.distributed.Client``: tiles run as its tasks; None runs them in this
            process one after the other (the same function, :func:`_fit_tile`). For worker
            processes on this machine, :func:`local_client` starts them without Dask's
            ``MALLOC_TRIM_THRESHOLD_`` (1.6x slower torch fits otherwise).
        blend: "core" (each cell from the tile whose core holds it) or "smooth" (a partition
            of unity across the seams); see the module docstring.
        emission_rates: with ``emission="learned"``: "pooled" (one set of rates for the whole
            map, from the tiles' pooled M-step statistics, then a second pass with the rates held
            there; needs solver "em" or "map") or "tile" (each tile keeps its own; one pass).
        threads: torch threads in each task on a client (default 1: one core per worker
            thread); None leaves them. Without a client this process's setting is kept.
        **fit_kwargs: passed to every tile's fit_map (solver, prior as a name or as a builder
            ``builder(tile_grid, observed_cells, kernel, dtype, device) -> LogitPrior`` (the
            ``PRIORS`` signature; module-level, so that workers can unpickle it), lengthscale,
            max_iter, emission, emission_options with ``classes`` an (H, W) map, cropped per
            tile, ...). ``state``, ``callback``, ``warm_start`` and ``LogitPrior`` objects
            belong to one fit and are refused.
    Returns:
        DynamicMap on ``grid``. ``meta`` holds fit_map's keys (from the tiles) with
        ``iterations`` the largest tile's, ``converged`` True when every fitted tile converged,
        ``n_observed`` of the whole map, ``timings`` {"pass1_s", "pass2_s", "assemble_s",
        "total_s", "tiles_s" (sum of the tiles' wall times)}, ``emission`` (module docstring)
        and ``tiled`` = {"tile_shape", "overlap", "blend", "emission_rates", "n_tiles", "tiles":
        [{"index", "core", "padded", "empty", "iterations", "converged", "n_observed",
        "wall_s", "host", "pid", "q_occ", "q_free"}]}; ``history`` = {"tiles": [{"index",
        "passes": [history of each pass]}]}.
    Raises:
        ValueError: a bad argument (those of plan_tiles, an unknown blend or emission_rates,
            evidence on another grid, a per-fit keyword).
        ImportError: a client without Dask distributed installed.
    """
    t_start = time.perf_counter()
    if not isinstance(grid, Grid):
        raise ValueError(f"grid must be a torchmap.model.grid.Grid, got {type(grid).__name__}")
    if blend not in BLENDS:
        raise ValueError(f"blend must be one of {BLENDS}, got {blend!r}")
    if emission_rates not in EMISSION_RATES:
        raise ValueError(f"emission_rates must be one of {EMISSION_RATES}, got {emission_rates!r}")
    if threads is not None and not (isinstance(threads, int) and threads >= 1):
        raise ValueError(f"threads must be None or an integer >= 1, got {threads!r}")
    bad = [k for k in _PER_FIT_KEYWORDS if fit_kwargs.get(k) is not None]
    if bad:
        raise ValueError(f"fit_tiled cannot pass {bad} to every tile (they belong to one fit)")
    prior = fit_kwargs.get("prior")
    if prior is not None and not isinstance(prior, str) and (
            not callable(prior) or (hasattr(prior, "to_logit") and not isinstance(prior, type))):
        raise ValueError("fit_tiled needs prior as a name or a PRIORS-style builder (each tile builds its own prior), "
                         f"not {type(prior).__name__}")
    if not isinstance(evidence, Evidence):
        evidence = Evidence(grid, torch.as_tensor(evidence))
    if evidence.grid.shape != grid.shape:
        raise ValueError(f"evidence is on a {evidence.grid.shape} grid, grid is {grid.shape}")
    if client is not None:
        _require_distributed()

    defaults = _fit_map_defaults()
    lengthscale = float(fit_kwargs.get("lengthscale", defaults.get("lengthscale", 3.0)))
    if overlap is None:
        overlap = math.ceil(OVERLAP_LENGTHSCALES * lengthscale / grid.resolution - 1e-9)
    tiles = plan_tiles(grid, tile_shape, overlap)
    oh, ow = _pair("overlap", overlap, 0)
    H, W = grid.shape

    emission = fit_kwargs.get("emission", defaults.get("emission", "paper"))
    if emission == "auto":  # fit_map's "auto": learned rates when the evidence has counts
        emission = "learned" if evidence.has_counts else "paper"
    solver = fit_kwargs.get("solver", defaults.get("solver", "em"))
    solver = getattr(solver, "name", solver)  # a Solver object or its name
    eo = dict(fit_kwargs.get("emission_options") or {})
    classes = eo.pop("classes", None)
    if classes is not None:
        classes = torch.as_tensor(classes).cpu().numpy().astype(np.int64)
        if classes.shape != (H, W):
            raise ValueError(f"emission_options['classes'] must be an (H, W) = {(H, W)} int map, got {classes.shape}")
    n_classes = 1 if classes is None else int(classes.max()) + 1
    pooled = emission == "learned" and emission_rates == "pooled"
    if pooled and solver not in ("em", "map"):
        raise ValueError(f'emission_rates="pooled" needs solver "em" or "map" (the second pass is warm-started), '
                         f'not {solver!r}; use emission_rates="tile"')
    base_kw = {k: v for k, v in fit_kwargs.items() if k != "emission_options"}
    if "emission" in fit_kwargs or emission != "paper":
        base_kw["emission"] = emission
    if eo:
        base_kw["emission_options"] = eo

    np_of = lambda x: None if x is None else x.detach().cpu().numpy()  # noqa: E731
    payloads = []
    for t in tiles:
        sub = evidence.crop(*t.padded)
        i0, i1, j0, j1 = t.padded
        payloads.append({
            "index": list(t.index), "core_local": t.core_in_padded, "grid": sub.grid.to_dict(),
            "log_odds": np.ascontiguousarray(np_of(sub.log_odds)), "hits": None if sub.hits is None else np.ascontiguousarray(np_of(sub.hits)),
            "passes": None if sub.passes is None else np.ascontiguousarray(np_of(sub.passes)), "meta": dict(evidence.meta),
            "fit_kwargs": base_kw, "classes": None if classes is None else np.ascontiguousarray(classes[i0:i1, j0:j1]),
            "n_classes": n_classes, "threads": threads if client is not None else None, "stats": emission == "learned",
        })
    if client is not None:
        payloads = client.scatter(payloads)

    # --- pass 1 (and the pooled rates' pass 2) -------------------------------------------
    out1 = _run(_fit_tile, payloads, client)
    res1 = out1 if client is None else client.gather(out1)
    t_pass1 = time.perf_counter()
    prior_occ = tuple(float(v) for v in eo.get("prior_occ", FLAT_BETA))
    prior_free = tuple(float(v) for v in eo.get("prior_free", FLAT_BETA))
    pooled_q = None
    if emission == "learned":
        num = sum(np.asarray(r["stats"]["num"]) for r in res1 if r["stats"] is not None)
        den = sum(np.asarray(r["stats"]["den"]) for r in res1 if r["stats"] is not None)
        if isinstance(num, np.ndarray):
            a = np.array([prior_occ[0], prior_free[0]])
            b = np.array([prior_occ[1], prior_free[1]])
            init = np.array(eo.get("init", DEFAULT_INIT_RATES), dtype=np.float64)  # fit_map's default
            nn, dd = num + (a - 1.0), den + (a + b - 2.0)
            q = np.where(dd > 0, nn / np.maximum(dd, 1e-300), init[None, :])
            pooled_q = np.clip(q, 1e-9, 1.0 - 1e-9)
    res = res1
    passes_hist = [[r["history"]] for r in res1]
    if pooled and pooled_q is not None:
        rates = {"q_occ": pooled_q[:, 0].tolist(), "q_free": pooled_q[:, 1].tolist()}
        out2 = _run(_fit_tile, payloads, client, extra=out1, rates=rates)
        res = out2 if client is None else client.gather(out2)
        for h, r in zip(passes_hist, res):
            h.append(r["history"])
    t_pass2 = time.perf_counter()

    # --- assemble --------------------------------------------------------------------------
    acc = {k: np.zeros((H, W)) for k in ("logit_a11", "logit_a22", "rho")}
    acc["logit_variance"] = np.zeros((2, H, W))
    wsum = np.zeros((H, W))
    observed = np.zeros((H, W), dtype=bool)
    for t, r in zip(tiles, res):
        i0, i1, j0, j1 = t.padded
        c0, c1, d0, d1 = t.core
        wi = _axis_weight(i1 - i0, i0, c0, c1, H, oh, blend)
        wj = _axis_weight(j1 - j0, j0, d0, d1, W, ow, blend)
        w = wi[:, None] * wj[None, :]
        for k in ("logit_a11", "logit_a22", "rho"):
            acc[k][i0:i1, j0:j1] += w * r[k]
        acc["logit_variance"][:, i0:i1, j0:j1] += w[None] * r["logit_variance"]
        wsum[i0:i1, j0:j1] += w
        a0, a1, b0, b1 = t.core_in_padded
        observed[c0:c1, d0:d1] = r["observed"][a0:a1, b0:b1]
    fitted = [r for r in res if not r["empty"]]
    dtype = fit_kwargs.get("dtype", torch.float64)
    device = fit_kwargs.get("device")
    to_t = lambda x: torch.as_tensor(x, dtype=dtype, device=device)  # noqa: E731
    layers = {k: to_t(v / (wsum if v.ndim == 2 else wsum[None])) for k, v in acc.items()}
    t_end = time.perf_counter()

    # --- meta and history ------------------------------------------------------------------
    meta: dict = {}
    if fitted:
        meta.update({k: v for k, v in fitted[0]["meta"].items() if k not in ("timings", "emission", "empty")})
    else:  # nothing observed anywhere
        d = {**defaults, **fit_kwargs}
        meta.update({"solver": solver, "kernel": {"name": "ou", "lengthscale": lengthscale, "variance": float(d["variance"])},
                     "mean_a11": float(d["mean_a11"]), "mean_a22": float(d["mean_a22"]),
                     "mean_logit_a11": float(res[0]["logit_a11"].flat[0]), "mean_logit_a22": float(res[0]["logit_a22"].flat[0])})
    tile_rows = []
    for t, r, r1 in zip(tiles, res, res1):
        em = (r1["meta"].get("emission") or {}) if not r1["empty"] else {}
        tile_rows.append({"index": list(t.index), "core": list(t.core), "padded": list(t.padded), "empty": r["empty"],
                          "iterations": r["meta"].get("iterations", 0), "converged": bool(r["meta"].get("converged", True)),
                          "n_observed": int(r["meta"].get("n_observed", 0)), "wall_s": r["wall_s"] + (r1["wall_s"] if r is not r1 else 0.0),
                          "host": r["host"], "pid": r["pid"], "q_occ": em.get("q_occ"), "q_free": em.get("q_free")})
    meta["iterations"] = max([row["iterations"] for row in tile_rows] + [0])
    meta["converged"] = all(row["converged"] for row in tile_rows)
    meta["n_observed"] = int(observed.sum())
    meta["T"] = evidence.T
    meta["timings"] = {"pass1_s": t_pass1 - t_start, "pass2_s": t_pass2 - t_pass1, "assemble_s": t_end - t_pass2,
                       "total_s": time.perf_counter() - t_start, "tiles_s": float(sum(row["wall_s"] for row in tile_rows))}
    if emission == "learned":
        per = [row for row in tile_rows if row["q_occ"] is not None]
        spread = {}
        for name in ("q_occ", "q_free"):
            vals = [[row[name][k] for row in per if k < len(row[name])] for k in range(n_classes)]
            spread[f"{name}_min"] = [min(v) if v else None for v in vals]
            spread[f"{name}_max"] = [max(v) if v else None for v in vals]
        meta["emission"] = {"name": "learned", "n_classes": n_classes, "prior_occ": list(prior_occ), "prior_free": list(prior_free),
                            "q_occ": None if pooled_q is None else pooled_q[:, 0].tolist(),
                            "q_free": None if pooled_q is None else pooled_q[:, 1].tolist(),
                            "rates": emission_rates, "tile_spread": spread, "history": []}
    else:
        states = [r["meta"].get("emission") or {"name": emission} for r in fitted]  # the tile that saw the most classes
        meta["emission"] = dict(max(states, key=lambda e: e.get("n_classes", 0))) if states else {"name": emission}
    meta["tiled"] = {"tile_shape": list(_pair("tile_shape", tile_shape, 1)), "overlap": [oh, ow], "blend": blend,
                     "emission_rates": emission_rates if emission == "learned" else None,
                     "overlap_lengthscales": OVERLAP_LENGTHSCALES, "n_tiles": len(tiles),
                     "n_empty": sum(row["empty"] for row in tile_rows), "client": None if client is None else str(client),
                     "tiles": tile_rows}
    history = {"tiles": [{"index": list(t.index), "passes": h} for t, h in zip(tiles, passes_hist)]}
    return DynamicMap(grid=grid, logit_a11=layers["logit_a11"], logit_a22=layers["logit_a22"], rho=layers["rho"],
                      logit_variance=layers["logit_variance"], observed=torch.as_tensor(observed, device=device),
                      history=history, meta=meta)
