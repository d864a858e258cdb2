"""The simulated world: objects that may switch between loops, the track, the suggested grid.

An object is a polygon or a circle with an integer id, a switching period ``p`` in loops
(0 = static) and a start state. It is present in loop ``t = 0, 1, ..., T-1`` when

    present(t) = start_present XOR (floor(t / p) is odd)        (p > 0)
    present(t) = start_present                                  (p = 0)

so an object with p = 1 changes at every loop, p = 2 every second loop, and so on (paper
Section 6.2). Its truth class follows the paper's assignment (docs/design.md "Truth classes"): static -> occupied,
switching every p <= ``high_dynamic_max_period`` loops (10 in the paper: 1, 2, 5, 10) -> high
dynamic, slower (20, 50) -> low dynamic. Label codes are those of ``evaluation.metrics``: 0 free,
1 occupied, 2 low dynamic, 3 high dynamic.

Worlds are data: ``World.from_toml(path)`` reads a file such as
``torchmap/configs/worlds/paper.toml``; unknown keys are errors that name the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchmap.model.grid import Grid
from torchmap.sim.geometry import (
    points_in_circles,
    points_in_polygons,
    ray_circle_hits,
    ray_segment_hits,
)
from torchmap.sim.track import Track

__all__ = ["WorldObject", "World", "FREE", "OCCUPIED", "LOW_DYNAMIC", "HIGH_DYNAMIC", "PAPER_WORLD"]

FREE, OCCUPIED, LOW_DYNAMIC, HIGH_DYNAMIC = 0, 1, 2, 3

PAPER_WORLD = Path(__file__).resolve().parent.parent / "configs" / "worlds" / "paper.toml"

_OBJECT_KEYS = {"id", "shape", "vertices", "center", "radius", "period", "start_present", "note"}
_TRACK_KEYS = {"waypoints", "corner_radius", "mark", "mark_half_width", "min_straight_before_mark", "note"}
_WORLD_KEYS = {"name", "unit", "high_dynamic_max_period", "note"}
_GRID_KEYS = {"origin", "resolution", "shape", "note"}
_TOP_KEYS = {"world", "track", "grid", "objects"}


@dataclass(frozen=True)
class WorldObject:
    """One object of the world.

    Args:
        id: the object's label (the paper numbers them 1..9)
        shape: "polygon" or "circle"
        vertices: (V, 2) polygon corners in order, V >= 3 (polygon only)  # [unit]
        center: (x, y) (circle only)  # [unit]
        radius: (circle only)  # [unit]
        period: switching period in loops, 0 for a static object
        start_present: state in loop 0
    """

    id: int
    shape: str
    period: int = 0
    start_present: bool = True
    vertices: tuple = ()
    center: tuple = ()
    radius: float = 0.0

    def present(self, loops: np.ndarray) -> np.ndarray:
        """(T,) bool presence in the given loop indices, by the switching rule."""
        t = np.asarray(loops, dtype=np.int64)
        if self.period == 0:
            return np.full(t.shape, self.start_present)
        flipped = (t // self.period) % 2 == 1
        return flipped != self.start_present

    def truth_class(self, high_dynamic_max_period: int = 10) -> int:
        """Truth label code of the object's cells: 1 occupied, 2 low dynamic, 3 high dynamic."""
        if self.period == 0:
            return OCCUPIED
        return HIGH_DYNAMIC if self.period <= high_dynamic_max_period else LOW_DYNAMIC

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(V, 2), (V, 2) edge start and end points of a polygon (closed)."""
        v = np.asarray(self.vertices, dtype=np.float64)
        return v, np.roll(v, -1, axis=0)


def _number(x, name: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {x!r}")
    if positive and not x > 0:
        raise ValueError(f"{name} must be > 0, got {x!r}")
    if nonneg and not x >= 0:
        raise ValueError(f"{name} must be >= 0, got {x!r}")
    return float(x)


def _points(x, name: str, n: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a list of [x, y] pairs, got {x!r}") from None
    if a.ndim != 2 or a.shape[1] != 2 or not np.all(np.isfinite(a)) or (n is not None and a.shape[0] < n):
        raise ValueError(f"{name} must be a list of at least {n or 1} finite [x, y] pairs, got {x!r}")
    return a


def _check_keys(d, allowed: set, where: str) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a table, got {type(d).__name__}")
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ValueError(f"unknown key {where}.{unknown[0]} (allowed: {', '.join(sorted(allowed))})")


def _object_from_dict(d: dict, where: str) -> WorldObject:
    _check_keys(d, _OBJECT_KEYS, where)
    for key in ("id", "shape"):
        if key not in d:
            raise ValueError(f"{where}.{key} is missing")
    oid = d["id"]
    if isinstance(oid, bool) or not isinstance(oid, int):
        raise ValueError(f"{where}.id must be an integer, got {oid!r}")
    period = d.get("period", 0)
    if isinstance(period, bool) or not isinstance(period, int) or period < 0:
        raise ValueError(f"{where}.period must be an integer >= 0 (0 = static), got {period!r}")
    start = d.get("start_present", True)
    if not isinstance(start, bool):
        raise ValueError(f"{where}.start_present must be true or false, got {start!r}")
    shape = d["shape"]
    if shape == "polygon":
        for key in ("center", "radius"):
            if key in d:
                raise ValueError(f"{where}.{key} is not used by a polygon (give vertices)")
        if "vertices" not in d:
            raise ValueError(f"{where}.vertices is missing (a polygon needs >= 3 [x, y] corners)")
        v = _points(d["vertices"], f"{where}.vertices", 3)
        area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        if abs(area) <= 0:
            raise ValueError(f"{where}.vertices encloses no area")
        return WorldObject(id=oid, shape="polygon", period=period, start_present=start,
                           vertices=tuple(map(tuple, v.tolist())))
    if shape == "circle":
        if "vertices" in d:
            raise ValueError(f"{where}.vertices is not used by a circle (give center and radius)")
        for key in ("center", "radius"):
            if key not in d:
                raise ValueError(f"{where}.{key} is missing")
        c = _points([d["center"]], f"{where}.center")[0]
        r = _number(d["radius"], f"{where}.radius", positive=True)
        return WorldObject(id=oid, shape="circle", period=period, start_present=start,
                           center=(float(c[0]), float(c[1])), radius=r)
    raise ValueError(f"{where}.shape must be \"polygon\" or \"circle\", got {shape!r}")


class World:
    """Objects, track and suggested grid of one simulated experiment.

    Args:
        objects: the objects (ids unique)
        track: the closed track with its mark
        grid: the suggested grid for runs on this world (None: none suggested)
        high_dynamic_max_period: the slowest switching period still counted as high dynamic
            [loops] (paper: 10)
        name: a label
        unit: length unit of every coordinate ("cm" for the paper's experiment)
    """

    def __init__(
        self,
        objects: list[WorldObject],
        track: Track,
        *,
        grid: Grid | None = None,
        high_dynamic_max_period: int = 10,
        name: str = "",
        unit: str = "cm",
    ) -> None:
        ids = [o.id for o in objects]
        if len(set(ids)) != len(ids):
            raise ValueError(f"objects ids must be unique, got {ids}")
        if isinstance(high_dynamic_max_period, bool) or not isinstance(high_dynamic_max_period, int) \
                or high_dynamic_max_period < 0:
            raise ValueError(f"world.high_dynamic_max_period must be an integer >= 0, got {high_dynamic_max_period!r}")
        self.objects = list(objects)
        self.track = track
        self.grid = grid
        self.high_dynamic_max_period = high_dynamic_max_period
        self.name = name
        self.unit = unit
        # Flattened geometry, so that rays meet all objects in one array operation.
        seg_a, seg_b, seg_obj = [], [], []
        c_xy, c_r, c_obj = [], [], []
        for k, o in enumerate(self.objects):  # once, at construction
            if o.shape == "polygon":
                a, b = o.edges()
                seg_a.append(a)
                seg_b.append(b)
                seg_obj.append(np.full(len(a), k))
            else:
                c_xy.append(o.center)
                c_r.append(o.radius)
                c_obj.append(k)
        self._seg_a = np.vstack(seg_a) if seg_a else np.zeros((0, 2))
        self._seg_b = np.vstack(seg_b) if seg_b else np.zeros((0, 2))
        self._seg_obj = np.concatenate(seg_obj).astype(np.int64) if seg_obj else np.zeros(0, np.int64)
        self._c_xy = np.asarray(c_xy, dtype=np.float64).reshape(-1, 2)
        self._c_r = np.asarray(c_r, dtype=np.float64)
        self._c_obj = np.asarray(c_obj, dtype=np.int64)

    # --- construction --------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict) -> "World":
        """Build from the nested dict of a world file (see ``configs/worlds/paper.toml``).

        Raises:
            ValueError: naming the first unknown, missing or malformed key.
        """
        _check_keys(d, _TOP_KEYS, "(top level)")
        w = d.get("world", {})
        _check_keys(w, _WORLD_KEYS, "world")
        hd_max = w.get("high_dynamic_max_period", 10)
        if "track" not in d:
            raise ValueError("track is missing (a [track] table with waypoints, corner_radius, mark)")
        t = d["track"]
        _check_keys(t, _TRACK_KEYS, "track")
        for key in ("waypoints", "mark"):
            if key not in t:
                raise ValueError(f"track.{key} is missing")
        _points(t["waypoints"], "track.waypoints", 3)
        _points([t["mark"]], "track.mark")
        kwargs = {}
        for key in ("mark_half_width", "min_straight_before_mark"):
            if key in t:
                kwargs[key] = _number(t[key], f"track.{key}", positive=True)
        track = Track(t["waypoints"], _number(t.get("corner_radius", 0.0), "track.corner_radius", nonneg=True),
                      t["mark"], **kwargs)
        grid = None
        if "grid" in d:
            g = d["grid"]
            _check_keys(g, _GRID_KEYS, "grid")
            for key in ("origin", "resolution", "shape"):
                if key not in g:
                    raise ValueError(f"grid.{key} is missing")
            _points([g["origin"]], "grid.origin")
            _number(g["resolution"], "grid.resolution", positive=True)
            shape = g["shape"]
            if not (isinstance(shape, list) and len(shape) == 2 and all(isinstance(s, int) and s > 0 for s in shape)):
                raise ValueError(f"grid.shape must be [H, W] positive integers, got {shape!r}")
            grid = Grid.from_dict(g)
        objs = d.get("objects", [])
        if not isinstance(objs, list):
            raise ValueError("objects must be an array of tables ([[objects]])")
        objects = [_object_from_dict(o, f"objects[{i}]") for i, o in enumerate(objs)]
        return cls(objects, track, grid=grid, high_dynamic_max_period=hd_max,
                   name=str(w.get("name", "")), unit=str(w.get("unit", "cm")))

    @classmethod
    def from_toml(cls, path) -> "World":
        """Read a world file (TOML); see :meth:`from_dict` for the keys."""
        with open(path, "rb") as f:
            return cls.from_dict(tomllib.load(f))

    @classmethod
    def paper(cls) -> "World":
        """The replica of the paper's Figure 4/5 world shipped with torchmap."""
        return cls.from_toml(PAPER_WORLD)

    # --- state over loops ----------------------------------------------------------------
    @property
    def n_objects(self) -> int:
        return len(self.objects)

    @property
    def ids(self) -> list[int]:
        return [o.id for o in self.objects]

    def presence(self, n_loops: int) -> np.ndarray:
        """(T, n_objects) bool: object k present in loop t, by the switching rule."""
        t = np.arange(int(n_loops))
        if not self.objects:
            return np.zeros((len(t), 0), dtype=bool)
        return np.stack([o.present(t) for o in self.objects], axis=1)

    def truth_classes(self) -> np.ndarray:
        """(n_objects,) int64 label code of each object (1 occupied, 2 LD, 3 HD)."""
        return np.array([o.truth_class(self.high_dynamic_max_period) for o in self.objects], dtype=np.int64)

    # --- geometry ------------------------------------------------------------------------
    def inside(self, points: np.ndarray) -> np.ndarray:
        """(M, n_objects) bool: point m lies inside object k (circles: boundary included)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.zeros((pts.shape[0], self.n_objects), dtype=bool)
        if len(self._seg_a):
            poly = points_in_polygons(pts, self._seg_a, self._seg_b, self._seg_obj, self.n_objects)
            is_poly = np.array([o.shape == "polygon" for o in self.objects])
            out[:, is_poly] = poly[:, is_poly]
        if len(self._c_r):
            out[:, self._c_obj] = points_in_circles(pts, self._c_xy, self._c_r)
        return out

    def cast(
        self, origins: np.ndarray, directions: np.ndarray, present: np.ndarray, chunk: int = 8192
    ) -> tuple[np.ndarray, np.ndarray]:
        """First object boundary along each ray, counting only the objects present for it.

        Args:
            origins: (R, 2) ray origins  # [unit]
            directions: (R, 2) unit directions
            present: (R, n_objects) bool, which objects exist for each ray (its loop's state)
            chunk: rays per vectorised block (bounds memory at chunk x edges)

        Returns:
            distance: (R,) distance to the first hit, ``inf`` for none  # [unit]
            hit: (R,) int64 index (into ``objects``) of the object hit, -1 for none
        """
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 2)
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 2)
        present = np.asarray(present, dtype=bool).reshape(origins.shape[0], self.n_objects)
        n = origins.shape[0]
        distance = np.full(n, np.inf)
        hit = np.full(n, -1, dtype=np.int64)
        for i in range(0, n, chunk):  # memory blocks of rays, each fully vectorised
            sl = slice(i, i + chunk)
            o, d, p = origins[sl], directions[sl], present[sl]
            cand_t = [np.full((len(o), 1), np.inf)]
            cand_obj = [np.array([-1])]
            if len(self._seg_a):
                t = ray_segment_hits(o, d, self._seg_a, self._seg_b)  # (r, S)
                cand_t.append(np.where(p[:, self._seg_obj], t, np.inf))
                cand_obj.append(self._seg_obj)
            if len(self._c_r):
                t = ray_circle_hits(o, d, self._c_xy, self._c_r)  # (r, C)
                cand_t.append(np.where(p[:, self._c_obj], t, np.inf))
                cand_obj.append(self._c_obj)
            all_t = np.concatenate(cand_t, axis=1)
            all_obj = np.concatenate(cand_obj)
            best = np.argmin(all_t, axis=1)
            distance[sl] = all_t[np.arange(len(o)), best]
            hit[sl] = all_obj[best]
        return distance, hit

    # --- truth on a grid -----------------------------------------------------------------
    def _cell_membership(self, grid: Grid) -> np.ndarray:
        """(H*W, n_objects) bool: the cell's centre lies inside the object."""
        return self.inside(grid.centers(dtype=torch.float64).numpy())

    def labels(self, grid: Grid) -> torch.Tensor:
        """Truth class of every cell: the most dynamic class of the objects covering its centre.

        Returns:
            (H, W) int64: 0 free, 1 occupied, 2 low dynamic, 3 high dynamic
        """
        member = self._cell_membership(grid)  # (M, K)
        codes = np.where(member, self.truth_classes()[None, :], FREE)  # codes grow with dynamics
        lab = codes.max(axis=1) if self.n_objects else np.zeros(grid.n_cells, dtype=np.int64)
        return torch.from_numpy(lab.astype(np.int64).reshape(grid.shape))

    def mixed_cells(self, grid: Grid, samples: int = 6) -> torch.Tensor:
        """Cells an object's face crosses: part of the cell inside an object, part outside.

        Their truth label (by the centre) is a convention: a face lying in the cell reflects the
        beams whichever side of it the centre is, so no grid estimator can tell them right from
        the data; the evaluation reports them apart. Measured on a ``samples`` x ``samples``
        lattice of points per cell.

        Returns:
            (H, W) bool
        """
        H, W = grid.shape
        r = grid.resolution
        offs = (np.arange(samples) + 0.5) / samples * r  # sub-cell offsets
        x0, y0 = grid.origin
        xs = x0 + np.arange(W)[:, None] * r + offs[None, :]  # (W, s)
        ys = y0 + np.arange(H)[:, None] * r + offs[None, :]  # (H, s)
        px = np.broadcast_to(xs[None, :, None, :], (H, W, samples, samples))
        py = np.broadcast_to(ys[:, None, :, None], (H, W, samples, samples))
        pts = np.stack([px, py], axis=-1).reshape(-1, 2)
        inside = self.inside(pts).any(axis=1) if self.n_objects else np.zeros(len(pts), dtype=bool)
        frac = inside.reshape(H, W, samples * samples).mean(axis=2)
        return torch.from_numpy((frac > 0) & (frac < 1))

    def occupancy(self, grid: Grid, n_loops: int) -> torch.Tensor:
        """True occupancy of every cell in every loop.

        Returns:
            (T, H, W) bool: some present object covers the cell's centre in loop t
        """
        member = self._cell_membership(grid).astype(np.int64)  # (M, K)
        pres = self.presence(n_loops).astype(np.int64)  # (T, K)
        occ = (pres @ member.T) > 0  # (T, M)
        return torch.from_numpy(occ.reshape(int(n_loops), *grid.shape))

    def to_dict(self) -> dict:
        """The world as the nested dict ``from_dict`` reads."""
        objs = []
        for o in self.objects:
            e = {"id": o.id, "shape": o.shape, "period": o.period, "start_present": o.start_present}
            if o.shape == "polygon":
                e["vertices"] = [list(v) for v in o.vertices]
            else:
                e["center"], e["radius"] = list(o.center), o.radius
            objs.append(e)
        d = {"world": {"name": self.name, "unit": self.unit,
                       "high_dynamic_max_period": self.high_dynamic_max_period},
             "track": self.track.to_dict(), "objects": objs}
        if self.grid is not None:
            d["grid"] = self.grid.to_dict()
        return d
