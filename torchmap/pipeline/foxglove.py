"""Publishing map layers to Foxglove: a live WebSocket server, an MCAP file, or both.

Each layer, an (H, W) array on the run's :class:`~torchmap.model.grid.Grid`, is one topic
``/torchmap/<layer>`` of ``foxglove.Grid`` messages (protobuf, the Foxglove SDK's schema), one
message per :meth:`FoxglovePublisher.publish` call. The grid message says:

* ``pose``: the world position of the lower-left corner of cell (0, 0) (``Grid.origin``) in
  ``frame_id``, identity orientation; ``cell_size``: ``Grid.resolution`` in metres on both axes
  (the run's unit, ``input.unit``, converted with ``pipeline.export.UNIT_TO_METRES``);
* ``data``: the cells in torchmap's own order, row i (along y) after row i - 1, column j (along
  x) within a row. Foxglove's grid is row-major with rows along +y from the pose, so no row is
  flipped: the map appears as in torchmap's figures (``imshow(origin="lower")``), x right, y up;
* one field named after the layer: float layers as little-endian float32 (``FLOAT32``; NaN
  stays NaN, +-inf stays inf), integer or bool layers as ``UINT8`` (values 0..255).

Log time and the grid's ``timestamp`` are the step's data time ``t`` [s] since the start of the
input (so an MCAP replays at the data's own pace, starting at time 0), not wall time.

:func:`map_layers` gives the layers of a DynamicMap and its filtered state the way
``python -m torchmap.live`` shows them: ``occupancy`` (stationary P(occupied)), ``p_now``,
``log10_expected_duration`` (log10 of the expected duration at stationarity [steps]),
``forecast_k{K}``, each NaN at unobserved cells (the cells live.png hides), and ``class``
(``DynamicMap.classify`` codes 0 free, 1 occupied, 2 low dynamic, 3 high dynamic, 4 unknown).

The SDK is the optional extra ``foxglove`` (``pip install "torchmap[foxglove]"``); importing
this module does not need it, constructing a publisher does.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Mapping

import numpy as np

from torchmap.model.grid import Grid
from torchmap.pipeline.export import UNIT_TO_METRES

__all__ = ["FoxglovePublisher", "FoxgloveUnavailableError", "map_layers", "require_sdk", "INSTALL_HINT"]

INSTALL_HINT = 'pip install "torchmap[foxglove]"'

# A layer name is the last part of its topic and the grid's field name.
_LAYER_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


class FoxgloveUnavailableError(ImportError):
    """The Foxglove SDK (``foxglove-sdk``, import name ``foxglove``) is not installed."""


def _sdk():
    """The SDK's modules, or a FoxgloveUnavailableError that says how to install them."""
    try:
        import foxglove
        from foxglove import messages
        from foxglove.channels import GridChannel
    except ImportError as err:
        raise FoxgloveUnavailableError(
            f"publishing to Foxglove needs the Foxglove SDK (foxglove-sdk): {INSTALL_HINT} ({err})") from err
    return foxglove, messages, GridChannel


def require_sdk() -> None:
    """Raise FoxgloveUnavailableError (saying how to install it) unless the SDK the publisher uses imports."""
    _sdk()


def _as_numpy(value) -> np.ndarray:
    """A numpy view of an array or a (CPU or device) torch tensor."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


class FoxglovePublisher:
    """Publishes the (H, W) layers of a map on ``grid`` to Foxglove, one ``foxglove.Grid`` topic each.

    Args:
        grid: the map's grid (origin and resolution in ``unit``)
        mcap_path: write an MCAP file here (replaced if it exists; its folder must exist), or None
        port: serve a Foxglove WebSocket on this port (0: a free one, see :attr:`port`), or None
        host: the address the server binds to
        unit: the grid's length unit, one of ``UNIT_TO_METRES`` ("m", "cm", "mm")
        frame_id: the frame the grids are placed in
        topic_prefix: topics are ``f"{topic_prefix}/{layer}"``
    Raises:
        FoxgloveUnavailableError: (an ImportError) the SDK is not installed.
        ValueError: no sink (neither ``mcap_path`` nor ``port``), a bad unit, port, frame or grid.
        OSError: the MCAP file cannot be created, or the port cannot be bound.

    A context manager: leaving the block closes the publisher (:meth:`close`).
    """

    def __init__(self, grid: Grid, *, mcap_path=None, port: int | None = None, host: str = "127.0.0.1",
                 unit: str = "cm", frame_id: str = "map", topic_prefix: str = "/torchmap") -> None:
        if not isinstance(grid, Grid):
            raise ValueError(f"grid must be a torchmap.model.grid.Grid, got {type(grid).__name__}")
        if unit not in UNIT_TO_METRES:
            raise ValueError(f"unit must be one of {sorted(UNIT_TO_METRES)}, got {unit!r}")
        if mcap_path is None and port is None:
            raise ValueError("mcap_path and port are both None: nothing to publish to")
        if port is not None and (isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535):
            raise ValueError(f"port must be an integer in [0, 65535] (0: a free port), got {port!r}")
        if not isinstance(frame_id, str) or not frame_id:
            raise ValueError(f"frame_id must be a non-empty string, got {frame_id!r}")
        if not isinstance(topic_prefix, str) or not topic_prefix.startswith("/") or topic_prefix.endswith("/"):
            raise ValueError(f"topic_prefix must start with '/' and not end with one, got {topic_prefix!r}")
        foxglove, self._messages, self._GridChannel = _sdk()
        self.grid, self.unit, self.frame_id, self.topic_prefix = grid, unit, frame_id, topic_prefix
        self.metres = UNIT_TO_METRES[unit]  # metres per grid unit
        # A context of our own: the channels reach this publisher's sinks only, never the
        # SDK's global context (another publisher in the process, or a user's own logging).
        self._context = foxglove.Context()
        self._channels: dict = {}
        self._mcap = self._server = None
        self._last = (-1, -math.inf)  # (step, t) of the last publish
        self.closed = False
        self.host = host
        try:
            if mcap_path is not None:
                try:
                    self._mcap = foxglove.open_mcap(Path(mcap_path), allow_overwrite=True, context=self._context)
                except OSError as err:
                    raise OSError(f"mcap_path: cannot create {str(mcap_path)!r}: {err}") from err
                self._mcap.write_metadata("torchmap.grid", {
                    "origin": repr(list(grid.origin)), "resolution": repr(grid.resolution),
                    "shape": repr(list(grid.shape)), "unit": unit, "frame_id": frame_id})
            if port is not None:
                try:
                    self._server = foxglove.start_server(name="torchmap", host=host, port=port, context=self._context)
                except RuntimeError as err:  # the SDK reports a failed bind as a RuntimeError
                    raise OSError(f"port: cannot serve on {host}:{port}: {err}") from err
        except BaseException:
            self.close()
            raise

    # --- sinks ---------------------------------------------------------------------------
    @property
    def port(self) -> int | None:
        """The port the WebSocket server listens on (the chosen one for ``port=0``), None without one."""
        return None if self._server is None or self.closed else self._server.port

    @property
    def url(self) -> str | None:
        """``ws://host:port`` of the server (Foxglove: Open connection -> Foxglove WebSocket), or None."""
        return None if self.port is None else f"ws://{self.host}:{self.port}"

    def topic(self, layer: str) -> str:
        """The topic of a layer."""
        return f"{self.topic_prefix}/{layer}"

    # --- publishing ----------------------------------------------------------------------
    def _encode(self, name: str, value) -> tuple[np.ndarray, object]:
        """(little-endian cell values (H, W), the field's numeric type) of one layer, validated."""
        if not isinstance(name, str) or not _LAYER_NAME.match(name):
            raise ValueError(f"layer name {name!r}: use letters, digits and '_' (a topic name part)")
        arr = _as_numpy(value)
        if arr.shape != self.grid.shape:
            raise ValueError(f"layer {name!r} must have the grid's shape (H, W) = {self.grid.shape}, "
                             f"got {arr.shape}")
        types = self._messages.PackedElementFieldNumericType
        if arr.dtype.kind == "f":
            return np.ascontiguousarray(arr, dtype="<f4"), types.Float32
        if arr.dtype.kind in "biu":
            if arr.size and (int(arr.min()) < 0 or int(arr.max()) > 255):
                raise ValueError(f"layer {name!r}: integer values must lie in [0, 255] (sent as uint8), got "
                                 f"[{int(arr.min())}, {int(arr.max())}]")
            return np.ascontiguousarray(arr, dtype="<u1"), types.Uint8
        raise ValueError(f"layer {name!r} must hold floats, integers or bools, got dtype {arr.dtype}")

    def publish(self, step: int, t: float, layers: Mapping[str, object]) -> None:
        """Publish one step's layers, each as one ``foxglove.Grid`` message on its topic.

        Args:
            step: the step's number (>= 0; never below the last one published, equal allowed)
            t: the step's data time [s] since the start of the input (>= 0, never below the
                last one): the messages' log time and grid timestamp
            layers: name -> (H, W) float, integer (0..255) or bool array or tensor; a name
                seen for the first time opens its topic
        Raises:
            ValueError: a bad step, time, layer name, shape or value range (naming it); nothing
                of this step is published then.
            RuntimeError: the publisher is closed.
        """
        if self.closed:
            raise RuntimeError("the Foxglove publisher is closed")
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < max(self._last[0], 0):
            raise ValueError(f"step must be an integer >= {max(self._last[0], 0)}, got {step!r}")
        t = float(t)
        if not math.isfinite(t) or t < max(self._last[1], 0.0):
            raise ValueError(f"t must be a finite time [s] >= {max(self._last[1], 0.0)}, got {t!r}")
        if not isinstance(layers, Mapping) or not layers:
            raise ValueError("layers must be a non-empty mapping of name -> (H, W) array")
        encoded = {name: self._encode(name, value) for name, value in layers.items()}  # all checked first
        log_time = round(t * 1e9)  # [ns]
        m = self._messages
        stamp = m.Timestamp(log_time // 1_000_000_000, log_time % 1_000_000_000)
        r = self.grid.resolution * self.metres
        pose = m.Pose(position=m.Vector3(x=self.grid.origin[0] * self.metres, y=self.grid.origin[1] * self.metres,
                                         z=0.0),
                      orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        for name, (arr, kind) in encoded.items():
            channel = self._channels.get(name)
            if channel is None:
                channel = self._channels[name] = self._GridChannel(self.topic(name), context=self._context)
            size = arr.dtype.itemsize
            msg = m.Grid(timestamp=stamp, frame_id=self.frame_id, pose=pose, column_count=self.grid.W,
                         cell_size=m.Vector2(x=r, y=r), row_stride=self.grid.W * size, cell_stride=size,
                         fields=[m.PackedElementField(name=name, offset=0, type=kind)], data=arr.tobytes())
            channel.log(msg, log_time=log_time)
        self._last = (int(step), t)

    def close(self) -> None:
        """Finish the MCAP file and stop the server (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for channel in self._channels.values():
            channel.close()
        if self._mcap is not None:
            self._mcap.close()
        if self._server is not None:
            self._server.stop()

    def __enter__(self) -> "FoxglovePublisher":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


def map_layers(dynmap, p_now, forecasts: Mapping[int, object] | None = None, *,
               thresholds=None) -> dict[str, np.ndarray]:
    """The layers ``python -m torchmap.live`` publishes, from a DynamicMap and its filtered state.

    Args:
        dynmap: the DynamicMap
        p_now: (H, W) P(occupied now | steps so far) (``OnlineMapper.filtered()``)
        forecasts: K -> (H, W) P(occupied K steps on) (``OnlineMapper.forecast(K)``), or None
        thresholds: ``ClassThresholds`` of the ``class`` layer (None: the defaults)
    Returns:
        name -> (H, W) numpy array: ``occupancy`` (stationary P(occupied)), ``p_now``,
        ``log10_expected_duration`` (log10 [steps], >= 0, inf where both states absorb) and
        ``forecast_k{K}``, float64, NaN at unobserved cells; ``class`` int64 codes (0 free,
        1 occupied, 2 low dynamic, 3 high dynamic, 4 unknown) at every cell.
    """
    hidden = ~_as_numpy(dynmap.observed).astype(bool)

    def shown(name: str, value) -> np.ndarray:
        arr = np.array(_as_numpy(value), dtype=np.float64)  # a copy: NaN goes in
        if arr.shape != dynmap.grid.shape:
            raise ValueError(f"{name} must have the map's shape (H, W) = {dynmap.grid.shape}, got {arr.shape}")
        arr[hidden] = np.nan
        return arr

    layers = {"occupancy": shown("occupancy", dynmap.stationary()), "p_now": shown("p_now", p_now),
              "class": _as_numpy(dynmap.classify(thresholds)).astype(np.int64),
              "log10_expected_duration": shown("log10_expected_duration",
                                               np.log10(_as_numpy(dynmap.expected_duration())))}
    for k, value in sorted((forecasts or {}).items()):
        layers[f"forecast_k{int(k)}"] = shown(f"forecast_k{int(k)}", value)
    return layers
