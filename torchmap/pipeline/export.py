"""A fitted dynamic map as ROS ``map_server`` files (``python -m torchmap.export``: torchmap.cli.export).

The main layer is the stationary occupancy probability G1 (eq 6) as a ``PREFIX.pgm`` +
``PREFIX.yaml`` pair that ``map_server`` (ROS 1) and ``nav2_map_server`` (ROS 2) load as a
``nav_msgs/OccupancyGrid``. Optional extra layers (the expected duration, eq 4, and the
Table 2 classes) are further PGM/YAML pairs in ``raw`` mode, so that the loaded grid's cell
values are the encoded numbers themselves; their encodings are written as comments in their
YAML files.

map_server's loading rules, which this module writes for (``negate: 0``, one grey channel):

* the image's first row is the map's top row: grid row ``H - 1`` (largest y) comes first;
* ``occ = (255 - pixel) / 255`` is read as the occupancy probability;
* ``trinary``: ``occ > occupied_thresh`` -> 100, ``occ < free_thresh`` -> 0, else -1 (unknown);
* ``scale``: as trinary at both ends, in between a value proportional to
  ``(occ - free_thresh) / (occupied_thresh - free_thresh)``;
* ``raw``: the cell value is the pixel value (255 is -1 in the int8 grid).

So the occupancy layer is written as: trinary: 0 for occupied (G1 > occupied_thresh), 254 for
free (G1 < free_thresh), 205 for unknown; scale: ``round(255 (1 - G1))``; raw:
``round(100 G1)`` and 255 for unknown, which loads as the OccupancyGrid percentage itself.
Cells never observed are unknown unless ``predicted_unobserved`` is set, in which case their GP
prediction (eqs 66-72) is written like any other cell. A PGM has no alpha channel, which is
map_server's only way to mark a cell unknown in ``scale`` mode, so in scale mode an unobserved
cell is written as 205 and map_server reads it as a nearly free cell (value 0 or 1); use
trinary or raw when unknown space must stay unknown.

Example::

    python -m torchmap.export runs/paper --ros runs/paper/ros/map --layers duration,class
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from torchmap.io import atomic_write_bytes, atomic_write_text

__all__ = [
    "UNIT_TO_METRES",
    "MODES",
    "LAYERS",
    "TRINARY_OCCUPIED",
    "TRINARY_FREE",
    "TRINARY_UNKNOWN",
    "RAW_UNKNOWN",
    "encode_occupancy",
    "encode_duration",
    "encode_classes",
    "pgm_bytes",
    "export_ros",
    "run_unit",
]

#: Metres per run unit (``input.unit`` of the config).
UNIT_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
MODES = ("trinary", "scale", "raw")
LAYERS = ("duration", "class")

# Trinary pixel values, the ones ROS's own map_saver writes.
TRINARY_OCCUPIED = 0  # occ = 1.0
TRINARY_FREE = 254  # occ = 1/255 ~ 0.004
TRINARY_UNKNOWN = 205  # occ = 50/255 ~ 0.196: between the default thresholds
#: Raw-mode pixel for "unknown": the uint8 255 is the int8 -1 of an OccupancyGrid.
RAW_UNKNOWN = 255


def _check_thresholds(mode: str, occupied_thresh: float, free_thresh: float) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    for name, v in (("occupied_thresh", occupied_thresh), ("free_thresh", free_thresh)):
        if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
            raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
    if not free_thresh < occupied_thresh:
        raise ValueError(f"free_thresh must be < occupied_thresh, got {free_thresh} >= {occupied_thresh}")
    if mode == "trinary":
        # The three pixel values must read back as the three classes under these thresholds.
        if not occupied_thresh < (255 - TRINARY_OCCUPIED) / 255:
            raise ValueError(f"occupied_thresh must be < 1 in trinary mode (pixel 0 must read occupied), got {occupied_thresh}")
        if not free_thresh > (255 - TRINARY_FREE) / 255:
            raise ValueError(f"free_thresh must be > 1/255 in trinary mode (pixel 254 must read free), got {free_thresh}")
        unknown_occ = (255 - TRINARY_UNKNOWN) / 255
        if not free_thresh <= unknown_occ <= occupied_thresh:
            raise ValueError(
                f"free_thresh must be <= 50/255 = {unknown_occ:.6f} <= occupied_thresh in trinary mode, so that "
                f"the unknown pixel 205 reads as unknown; got free_thresh={free_thresh}, occupied_thresh={occupied_thresh}"
            )


def encode_occupancy(
    occupancy: torch.Tensor | np.ndarray,
    known: torch.Tensor | np.ndarray,
    *,
    mode: str = "trinary",
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
) -> np.ndarray:
    """Pixel values of the occupancy layer, in grid orientation (row 0 = smallest y).

    Args:
        occupancy: (H, W) occupancy probability in [0, 1] (the stationary G1, eq 6)
        known: (H, W) bool, cells to write; the others are written as unknown
        mode: "trinary", "scale" or "raw" (see the module docstring for each encoding)
        occupied_thresh, free_thresh: map_server's thresholds on the occupancy probability
    Returns:
        (H, W) uint8 pixel values (flip the rows before writing an image).
    Raises:
        ValueError: a bad mode or thresholds, shapes that differ, or a probability outside [0, 1].
    """
    _check_thresholds(mode, occupied_thresh, free_thresh)
    p = np.asarray(occupancy.detach().cpu() if hasattr(occupancy, "detach") else occupancy, dtype=np.float64)
    k = np.asarray(known.detach().cpu() if hasattr(known, "detach") else known, dtype=bool)
    if p.ndim != 2 or p.shape != k.shape:
        raise ValueError(f"occupancy and known must be (H, W) arrays of one shape, got {p.shape} and {k.shape}")
    if not np.all((p >= 0.0) & (p <= 1.0)):  # also rejects NaN
        raise ValueError("occupancy must hold probabilities in [0, 1] (no NaN)")
    if mode == "trinary":
        px = np.full(p.shape, TRINARY_UNKNOWN, dtype=np.uint8)
        px[p > occupied_thresh] = TRINARY_OCCUPIED
        px[p < free_thresh] = TRINARY_FREE
        px[~k] = TRINARY_UNKNOWN
    elif mode == "scale":
        px = np.rint(255.0 * (1.0 - p)).astype(np.uint8)
        px[~k] = TRINARY_UNKNOWN  # no alpha channel in a PGM: see the module docstring
    else:  # raw: the pixel is the OccupancyGrid value itself
        px = np.rint(100.0 * p).astype(np.uint8)
        px[~k] = RAW_UNKNOWN
    return px


def encode_duration(duration: torch.Tensor | np.ndarray, known: torch.Tensor | np.ndarray, *,
                    duration_max: float = 1000.0) -> np.ndarray:
    """Raw-mode pixels of the expected duration E(d) (eq 4) on a log scale.

    ``pixel = round(254 * log10(E) / log10(duration_max))``, clipped to [0, 254]: 0 is one loop
    (E(d) >= 1 always), 254 is ``duration_max`` loops or more (including +inf); 255 is unknown.
    Decode with ``E = 10 ** (pixel / 254 * log10(duration_max))``, exact to a factor of
    ``duration_max ** (1 / 508)`` (1.4 % for 1000 loops).

    Args:
        duration: (H, W) expected duration [loops], >= 1
        known: (H, W) bool, cells to write; the others get 255
        duration_max: duration [loops] of pixel 254, > 1
    Returns:
        (H, W) uint8 pixel values in grid orientation.
    """
    if not (isinstance(duration_max, (int, float)) and duration_max > 1.0 and math.isfinite(duration_max)):
        raise ValueError(f"duration_max must be a finite number of loops > 1, got {duration_max!r}")
    d = np.asarray(duration.detach().cpu() if hasattr(duration, "detach") else duration, dtype=np.float64)
    k = np.asarray(known.detach().cpu() if hasattr(known, "detach") else known, dtype=bool)
    if d.ndim != 2 or d.shape != k.shape:
        raise ValueError(f"duration and known must be (H, W) arrays of one shape, got {d.shape} and {k.shape}")
    if np.any(np.isnan(d)) or np.any(d < 1.0 - 1e-9):
        raise ValueError("duration must be >= 1 loop (eq 4) and not NaN")
    with np.errstate(divide="ignore"):
        frac = np.log10(np.maximum(d, 1.0)) / math.log10(duration_max)  # +inf for E = inf
    px = np.rint(254.0 * np.clip(frac, 0.0, 1.0)).astype(np.uint8)
    px[~k] = RAW_UNKNOWN
    return px


def encode_classes(labels: torch.Tensor | np.ndarray, known: torch.Tensor | np.ndarray) -> np.ndarray:
    """Raw-mode pixels of the Table 2 class codes: 0 free, 1 occupied, 2 low dynamic,
    3 high dynamic, 4 unknown (Table 2's own class); 255 where the cell is not written.

    Args:
        labels: (H, W) int codes in 0..4
        known: (H, W) bool, cells to write
    Returns:
        (H, W) uint8 pixel values in grid orientation.
    """
    lab = np.asarray(labels.detach().cpu() if hasattr(labels, "detach") else labels)
    k = np.asarray(known.detach().cpu() if hasattr(known, "detach") else known, dtype=bool)
    if lab.ndim != 2 or lab.shape != k.shape:
        raise ValueError(f"labels and known must be (H, W) arrays of one shape, got {lab.shape} and {k.shape}")
    if lab.size and (lab.min() < 0 or lab.max() > 4):
        raise ValueError("labels must be class codes in 0..4")
    px = lab.astype(np.uint8)
    px[~k] = RAW_UNKNOWN
    return px


def pgm_bytes(pixels_grid: np.ndarray, comments: Iterable[str] = ()) -> bytes:
    """A binary P5 PGM (maxval 255) of a grid-oriented uint8 array.

    Args:
        pixels_grid: (H, W) uint8, row 0 = smallest y (the grid's row order)
        comments: header comment lines (without ``#``)
    Returns:
        the file's bytes; the image's first row is grid row H - 1 (the largest y), as
        map_server expects.
    """
    px = np.asarray(pixels_grid)
    if px.ndim != 2 or px.dtype != np.uint8:
        raise ValueError(f"pixels_grid must be an (H, W) uint8 array, got {px.shape} {px.dtype}")
    H, W = px.shape
    header = "P5\n" + "".join(f"# {c}\n" for c in comments) + f"{W} {H}\n255\n"
    return header.encode("ascii") + np.ascontiguousarray(px[::-1]).tobytes()


def _yaml_text(image: str, resolution_m: float, origin_m: Sequence[float], mode: str,
               occupied_thresh: float, free_thresh: float, comments: Sequence[str]) -> str:
    lines = [f"# {c}" for c in comments]
    lines += [
        f"image: {image}",
        f"resolution: {resolution_m!r}",
        f"origin: [{origin_m[0]!r}, {origin_m[1]!r}, 0.0]",
        "negate: 0",
        f"occupied_thresh: {occupied_thresh!r}",
        f"free_thresh: {free_thresh!r}",
        f"mode: {mode}",
    ]
    return "\n".join(lines) + "\n"


def export_ros(
    dynmap,
    prefix: str | os.PathLike,
    *,
    unit: str,
    mode: str = "trinary",
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
    layers: Sequence[str] = (),
    predicted_unobserved: bool = False,
    duration_max: float = 1000.0,
    thresholds=None,
) -> list[Path]:
    """Write the map's stationary occupancy (and optional layers) as map_server PGM/YAML pairs.

    Files: ``PREFIX.pgm`` / ``PREFIX.yaml`` (occupancy, in ``mode``), and for each layer
    ``PREFIX_duration.*`` (expected duration, log scale, raw mode) and ``PREFIX_class.*``
    (Table 2 codes, raw mode). Every file is written atomically; ``image`` in each YAML is the
    PGM's file name, relative to the YAML's directory.

    Args:
        dynmap: a :class:`torchmap.model.dynmap.DynamicMap`
        prefix: output path without extension; its directory is created if missing
        unit: the grid's length unit, one of ``UNIT_TO_METRES`` ("m", "cm", "mm");
            ``resolution`` and ``origin`` are written in metres
        mode: occupancy encoding, "trinary" (default), "scale" or "raw" (module docstring)
        occupied_thresh, free_thresh: map_server's thresholds, written to the YAML and used to
            threshold G1 in trinary mode
        layers: any of "duration", "class"
        predicted_unobserved: write the GP prediction at never-observed cells instead of
            unknown (in every layer)
        duration_max: expected duration [loops] of the duration layer's pixel 254
        thresholds: :class:`torchmap.model.dynmap.ClassThresholds` for the class layer (Table 2's)
    Returns:
        the paths written: PGM, YAML, then each layer's PGM and YAML.
    Raises:
        ValueError: an unknown unit, mode or layer, or bad thresholds.
    """
    if unit not in UNIT_TO_METRES:
        raise ValueError(f"unit must be one of {sorted(UNIT_TO_METRES)}, got {unit!r}")
    layers = tuple(layers)
    for layer in layers:
        if layer not in LAYERS:
            raise ValueError(f"layers must be among {LAYERS}, got {layer!r}")
    _check_thresholds(mode, occupied_thresh, free_thresh)
    if not (isinstance(duration_max, (int, float)) and duration_max > 1.0 and math.isfinite(duration_max)):
        raise ValueError(f"duration_max must be a finite number of loops > 1, got {duration_max!r}")
    prefix = Path(prefix)
    if prefix.name in ("", ".", ".."):
        raise ValueError(f"prefix must end in a file name stem, got {str(prefix)!r}")
    scale = UNIT_TO_METRES[unit]
    grid = dynmap.grid
    resolution_m = grid.resolution * scale
    origin_m = (grid.origin[0] * scale, grid.origin[1] * scale)
    observed = dynmap.observed.detach().cpu().numpy().astype(bool)
    known = np.ones_like(observed) if predicted_unobserved else observed
    unobserved_note = ("never-observed cells hold the GP prediction (eqs 66-72)" if predicted_unobserved
                       else "never-observed cells are unknown")
    source = (f"torchmap dynamic map, grid {grid.H} x {grid.W} cells of {grid.resolution:g} {unit}, "
              f"solver {dynmap.meta.get('solver', '?')}")
    written: list[Path] = []

    def write_pair(path_stem: Path, pixels: np.ndarray, layer_mode: str, comments: list[str]) -> None:
        pgm = path_stem.with_name(path_stem.name + ".pgm")
        yml = path_stem.with_name(path_stem.name + ".yaml")
        written.append(atomic_write_bytes(pgm, pgm_bytes(pixels, comments=[source])))
        written.append(atomic_write_text(yml, _yaml_text(pgm.name, resolution_m, origin_m, layer_mode,
                                                         occupied_thresh, free_thresh, [source, *comments])))

    occupancy = dynmap.stationary().detach().cpu().numpy()
    occ_comments = {
        "trinary": [f"stationary occupancy G1 (eq 6): pixel {TRINARY_OCCUPIED} = G1 > occupied_thresh, "
                    f"{TRINARY_FREE} = G1 < free_thresh, {TRINARY_UNKNOWN} = in between or unknown"],
        "scale": ["stationary occupancy G1 (eq 6): pixel = round(255 * (1 - G1)); "
                  f"unknown cells are {TRINARY_UNKNOWN}, which scale mode reads as nearly free (a PGM has no alpha)"],
        "raw": ["stationary occupancy G1 (eq 6): pixel = round(100 * G1), the OccupancyGrid value; "
                f"{RAW_UNKNOWN} (int8 -1) = unknown"],
    }[mode]
    write_pair(prefix, encode_occupancy(occupancy, known, mode=mode, occupied_thresh=occupied_thresh,
                                        free_thresh=free_thresh), mode, [*occ_comments, unobserved_note])
    if "duration" in layers:
        px = encode_duration(dynmap.expected_duration(), known, duration_max=duration_max)
        comments = [
            f"expected duration E(d) (eq 4) [loops], raw mode: pixel = round(254 * log10(E) / log10({duration_max!r})) "
            f"clipped to 0..254; E = 10 ** (pixel / 254 * {math.log10(duration_max)!r}); {RAW_UNKNOWN} = unknown",
            unobserved_note,
        ]
        write_pair(prefix.with_name(prefix.name + "_duration"), px, "raw", comments)
    if "class" in layers:
        px = encode_classes(dynmap.classify(thresholds), known)
        comments = [
            "Table 2 classes, raw mode: 0 free, 1 occupied, 2 low dynamic, 3 high dynamic, 4 unknown (Table 2); "
            f"{RAW_UNKNOWN} = not written",
            unobserved_note,
        ]
        write_pair(prefix.with_name(prefix.name + "_class"), px, "raw", comments)
    return written


def run_unit(run_dir: str | os.PathLike, dynmap=None) -> str | None:
    """The length unit of a run: ``config.input.unit`` of its report.json, else ``meta["unit"]``."""
    report = Path(run_dir) / "report.json"
    if report.is_file():
        unit = json.loads(report.read_text()).get("config", {}).get("input", {}).get("unit")
        if unit:
            return str(unit)
    if dynmap is not None and dynmap.meta.get("unit"):
        return str(dynmap.meta["unit"])
    return None
