"""torchmap.pipeline.foxglove: map layers as foxglove.Grid topics, in an MCAP file and on a
WebSocket server.

What the publisher writes is read back with readers independent of the SDK that wrote it: the
``mcap`` package's reader, protobuf messages built from the FileDescriptorSet the file (or the
server's advertisement) carries, and the ``websockets`` client speaking the Foxglove WebSocket
protocol. Cell positions are checked with Foxglove's documented rule (row-major, rows along +y
from the grid's pose, a cell's corner at pose + (column, row) * cell_size).
"""

from __future__ import annotations

import base64
import json
import math
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from websockets.exceptions import WebSocketException
from websockets.sync.client import connect

import torchmap.cli.live as live
from torchmap.config import load_config
from torchmap.model.dynmap import DynamicMap
from torchmap.model.grid import Grid
from torchmap.pipeline import foxglove as fx
from torchmap.sim.lidar import simulate_lidar, write_carmen_log

ROOT = Path(__file__).resolve().parents[1]

GRID = Grid(origin=(-150.0, 40.0), resolution=5.0, shape=(4, 6))  # cm
TIMES = (0.0, 120.0, 240.5)  # [s]
F32_RTOL = 2.0 ** -24  # float32 round-to-nearest, relative


def _layers(seed: int) -> dict[str, np.ndarray]:
    g = np.random.default_rng(seed)
    occ = g.uniform(0.0, 1.0, GRID.shape)
    occ[0, 1] = np.nan  # an unobserved cell
    return {"occupancy": occ, "p_now": g.uniform(0.0, 1.0, GRID.shape),
            "class": g.integers(0, 5, GRID.shape), "observed": g.uniform(size=GRID.shape) > 0.5}


def _message_class(schema_name: str, schema_data: bytes):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _cells(msg, n_rows: int) -> np.ndarray:
    """(rows, columns) cell values of a decoded foxglove.Grid with one field."""
    (field,) = msg.fields
    numeric_type = field.DESCRIPTOR.fields_by_name["type"].enum_type.values_by_number[field.type].name
    dtype = {"FLOAT32": "<f4", "FLOAT64": "<f8", "UINT8": "<u1"}[numeric_type]
    assert field.offset == 0
    assert msg.cell_stride == np.dtype(dtype).itemsize
    assert msg.row_stride == msg.column_count * msg.cell_stride
    assert len(msg.data) == n_rows * msg.row_stride
    return np.frombuffer(msg.data, dtype=dtype).reshape(n_rows, msg.column_count)


def _read_mcap(path):
    """{topic: [(log_time, decoded message)]}, {schema names}, {channel encodings}, metadata."""
    out, schemas, encodings = {}, set(), set()
    with open(path, "rb") as f:
        reader = make_reader(f)
        classes = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            schemas.add((schema.name, schema.encoding))
            encodings.add(channel.message_encoding)
            cls = classes.setdefault(schema.id, _message_class(schema.name, schema.data))
            out.setdefault(channel.topic, []).append((message.log_time, cls.FromString(message.data)))
        f.seek(0)
        metadata = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    return out, schemas, encodings, metadata


def test_an_mcap_of_three_steps_reads_back_with_the_published_values_and_geometry(tmp_path):
    path = tmp_path / "live.mcap"
    published = [_layers(seed) for seed in (11, 12, 13)]
    with fx.FoxglovePublisher(GRID, mcap_path=path, unit="cm") as pub:
        assert pub.port is None and pub.url is None
        for step, (t, layers) in enumerate(zip(TIMES, published), start=1):
            pub.publish(step, t, layers)
    assert pub.closed
    topics, schemas, encodings, metadata = _read_mcap(path)
    assert set(topics) == {"/torchmap/occupancy", "/torchmap/p_now", "/torchmap/class", "/torchmap/observed"}
    assert schemas == {("foxglove.Grid", "protobuf")} and encodings == {"protobuf"}
    assert metadata["torchmap.grid"]["unit"] == "cm"
    assert json.loads(metadata["torchmap.grid"]["shape"]) == [4, 6]
    for topic, messages in topics.items():
        name = topic.rsplit("/", 1)[1]
        assert [lt for lt, _ in messages] == [round(t * 1e9) for t in TIMES]
        for (log_time, msg), layers in zip(messages, published):
            assert msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == log_time
            assert msg.frame_id == "map"
            torch.testing.assert_close(
                torch.tensor([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z]),
                torch.tensor([-1.5, 0.4, 0.0], dtype=torch.float64), rtol=1e-12, atol=1e-12)
            q = msg.pose.orientation
            assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)
            torch.testing.assert_close(torch.tensor([msg.cell_size.x, msg.cell_size.y]),
                                       torch.tensor([0.05, 0.05], dtype=torch.float64), rtol=1e-12, atol=0.0)
            assert msg.column_count == GRID.W and msg.fields[0].name == name
            cells = _cells(msg, GRID.H)
            sent = layers[name]
            if name in ("class", "observed"):
                assert cells.dtype == np.uint8
                np.testing.assert_array_equal(cells, sent.astype(np.uint8))
            else:
                assert cells.dtype == np.float32
                torch.testing.assert_close(torch.from_numpy(cells.astype(np.float64)), torch.from_numpy(sent),
                                           rtol=F32_RTOL, atol=0.0, equal_nan=True)


@pytest.mark.parametrize("unit, metres", [("m", 1.0), ("cm", 0.01), ("mm", 0.001)])
def test_a_cell_sits_where_foxglove_places_it(tmp_path, unit, metres):
    """One marked cell: Foxglove's rule puts its world point (in metres) inside it, so the map is
    neither flipped nor transposed."""
    grid = Grid(origin=(-3.0, 7.0), resolution=0.5, shape=(5, 8))
    point = torch.tensor([[-0.2, 7.6]], dtype=torch.float64)  # grid units: row 1 of 5, column 5 of 8
    flat = int(grid.cell_of(point)[0])
    values = np.zeros(grid.shape)
    values.reshape(-1)[flat] = 1.0
    path = tmp_path / "one.mcap"
    with fx.FoxglovePublisher(grid, mcap_path=path, unit=unit) as pub:
        pub.publish(0, 0.0, {"marked": values})
    (msg,) = [m for _, m in _read_mcap(path)[0]["/torchmap/marked"]]
    cells = _cells(msg, grid.H)
    row, col = np.argwhere(cells == 1.0)[0]
    corner = np.array([msg.pose.position.x + col * msg.cell_size.x, msg.pose.position.y + row * msg.cell_size.y])
    xy = point[0].numpy() * metres
    assert np.all(corner <= xy + 1e-12) and np.all(xy < corner + [msg.cell_size.x, msg.cell_size.y])


def _recv_json(ws, op: str, deadline: float) -> dict:
    while time.monotonic() < deadline:
        frame = ws.recv(timeout=max(deadline - time.monotonic(), 0.01))
        if isinstance(frame, str) and json.loads(frame)["op"] == op:
            return json.loads(frame)
    raise AssertionError(f"no {op!r} message from the server")


def test_the_websocket_server_streams_the_grids_to_a_subscribed_client_and_stops(tmp_path):
    layers = _layers(21)
    pub = fx.FoxglovePublisher(GRID, port=0, unit="cm", mcap_path=tmp_path / "both.mcap")
    try:
        assert pub.port > 0 and pub.url == f"ws://127.0.0.1:{pub.port}"
        pub.publish(1, 10.0, layers)  # opens the topics: the server advertises them
        deadline = time.monotonic() + 20.0
        with connect(pub.url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
            advertised = {c["topic"]: c for c in _recv_json(ws, "advertise", deadline)["channels"]}
            channel = advertised["/torchmap/occupancy"]
            assert channel["encoding"] == "protobuf" and channel["schemaName"] == "foxglove.Grid"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
            frame = None
            step = 2
            while frame is None and time.monotonic() < deadline:  # the subscription takes effect in its own time
                pub.publish(step, 10.0 + step, layers)
                try:
                    got = ws.recv(timeout=0.5)
                except TimeoutError:
                    got = None
                frame = got if isinstance(got, bytes) else None
                step += 1
            assert frame is not None, "no message data from the server"
            opcode, sub_id, log_time = frame[0], *struct.unpack_from("<IQ", frame, 1)
            assert (opcode, sub_id) == (1, 7)
            assert log_time % 10**9 == 0 and 12 <= log_time // 10**9 <= 10 + step
            cls = _message_class("foxglove.Grid", base64.b64decode(channel["schema"]))
            msg = cls.FromString(frame[13:])
            torch.testing.assert_close(torch.from_numpy(_cells(msg, GRID.H).astype(np.float64)),
                                       torch.from_numpy(layers["occupancy"]), rtol=F32_RTOL, atol=0.0,
                                       equal_nan=True)
        port = pub.port
    finally:
        pub.close()
    assert pub.port is None
    # stopped: no handshake completes (the port refuses the connection, or a socket the server is
    # still closing accepts it and hangs up without an HTTP response)
    with pytest.raises((OSError, WebSocketException)):
        connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5)
    # the MCAP beside it holds every step published
    assert len(_read_mcap(tmp_path / "both.mcap")[0]["/torchmap/p_now"]) == step - 1


def test_without_the_sdk_the_publisher_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove now raises ImportError
    with pytest.raises(fx.FoxgloveUnavailableError, match=r'pip install "torchmap\[foxglove\]"') as err:
        fx.FoxglovePublisher(GRID, mcap_path=tmp_path / "x.mcap")
    assert isinstance(err.value, ImportError)
    assert not (tmp_path / "x.mcap").exists()


def test_the_module_imports_without_the_sdk():
    code = ("import sys; sys.modules['foxglove'] = None; import torchmap.pipeline.foxglove as fx; "
            "import torchmap.pipeline; assert torchmap.pipeline.FoxglovePublisher is fx.FoxglovePublisher")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_bad_input_names_the_key_and_publishes_nothing_of_that_step(tmp_path):
    path = tmp_path / "bad.mcap"
    good = _layers(31)
    with fx.FoxglovePublisher(GRID, mcap_path=path) as pub:
        pub.publish(1, 5.0, good)
        wrong = r"layer 'p_now' must have the grid's shape \(H, W\) = \(4, 6\), got \(6, 4\)"
        with pytest.raises(ValueError, match=wrong):
            pub.publish(2, 6.0, {"occupancy": good["occupancy"], "p_now": good["p_now"].T})
        with pytest.raises(ValueError, match=r"layer 'class': integer values must lie in \[0, 255\]"):
            pub.publish(2, 6.0, {"class": np.full(GRID.shape, 256)})
        with pytest.raises(ValueError, match=r"layer 'c' must hold floats"):
            pub.publish(2, 6.0, {"c": np.full(GRID.shape, "a")})
        with pytest.raises(ValueError, match="layer name 'a/b'"):
            pub.publish(2, 6.0, {"a/b": good["p_now"]})
        with pytest.raises(ValueError, match="non-empty mapping"):
            pub.publish(2, 6.0, {})
        with pytest.raises(ValueError, match="step must be an integer >= 1"):
            pub.publish(0, 6.0, good)
        with pytest.raises(ValueError, match=r"t must be a finite time \[s\] >= 5.0"):
            pub.publish(2, 4.0, good)
        with pytest.raises(ValueError, match="t must be a finite time"):
            pub.publish(2, float("nan"), good)
        pub.publish(1, 5.0, good)  # the same step again (the live command's final refit): allowed
    with pytest.raises(RuntimeError, match="closed"):
        pub.publish(3, 7.0, good)
    topics = _read_mcap(path)[0]
    assert {t: len(m) for t, m in topics.items()} == {f"/torchmap/{k}": 2 for k in good}


@pytest.mark.parametrize("kwargs, match", [
    (dict(), "nothing to publish to"),
    (dict(port=0, unit="km"), "unit must be one of"),
    (dict(port=70000), r"port must be an integer in \[0, 65535\]"),
    (dict(port=0, frame_id=""), "frame_id must be a non-empty string"),
    (dict(port=0, topic_prefix="torchmap"), "topic_prefix must start with '/'"),
])
def test_bad_settings_raise_naming_the_key(kwargs, match):
    with pytest.raises(ValueError, match=match):
        fx.FoxglovePublisher(GRID, **kwargs)
    with pytest.raises(ValueError, match="grid must be a torchmap.model.grid.Grid"):
        fx.FoxglovePublisher(GRID.to_dict(), port=0)


def test_a_missing_folder_or_a_taken_port_is_an_oserror_naming_the_key(tmp_path):
    with pytest.raises(OSError, match="mcap_path: cannot create"):
        fx.FoxglovePublisher(GRID, mcap_path=tmp_path / "no" / "such" / "x.mcap")
    with fx.FoxglovePublisher(GRID, port=0) as first:
        with pytest.raises(OSError, match=f"port: cannot serve on 127.0.0.1:{first.port}"):
            fx.FoxglovePublisher(GRID, port=first.port, mcap_path=tmp_path / "y.mcap")


def test_map_layers_match_the_map_and_hide_unobserved_cells():
    g = torch.Generator().manual_seed(41)
    H, W = GRID.shape
    l11 = torch.randn(H, W, generator=g, dtype=torch.float64) * 3.0
    l22 = torch.randn(H, W, generator=g, dtype=torch.float64) * 3.0
    observed = torch.rand(H, W, generator=g, dtype=torch.float64) > 0.3
    m = DynamicMap(grid=GRID, logit_a11=l11, logit_a22=l22, rho=torch.full((H, W), 0.5, dtype=torch.float64),
                   logit_variance=torch.zeros(2, H, W, dtype=torch.float64), observed=observed)
    p_now = torch.rand(H, W, generator=g, dtype=torch.float64)
    f5 = torch.rand(H, W, generator=g, dtype=torch.float64)
    layers = fx.map_layers(m, p_now, {5: f5})
    assert list(layers) == ["occupancy", "p_now", "class", "log10_expected_duration", "forecast_k5"]
    a11, a22 = 1.0 / (1.0 + np.exp(-l11.numpy())), 1.0 / (1.0 + np.exp(-l22.numpy()))
    g1 = (1.0 - a22) / (2.0 - a11 - a22)  # eq 6, directly
    duration = g1 / (1.0 - a11) + (1.0 - g1) / (1.0 - a22)  # eq 4, directly
    hide = ~observed.numpy()
    for name, want in (("occupancy", g1), ("p_now", p_now.numpy()), ("log10_expected_duration", np.log10(duration)),
                       ("forecast_k5", f5.numpy())):
        assert np.isnan(layers[name][hide]).all(), name
        torch.testing.assert_close(torch.from_numpy(layers[name][~hide]), torch.from_numpy(want[~hide]),
                                   rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(layers["class"], m.classify().numpy())
    assert layers["class"].dtype == np.int64 and set(np.unique(layers["class"])) <= {0, 1, 2, 3, 4}
    assert not torch.isnan(p_now).any()  # the caller's tensor is left alone
    with pytest.raises(ValueError, match=r"p_now must have the map's shape"):
        fx.map_layers(m, p_now.T)


@pytest.mark.slow
def test_a_live_replay_published_step_by_step_matches_its_map_files(tmp_path):
    """The live command's replay with a publisher fed at every step: the MCAP's last grids are the
    map.npz the command wrote last (stationary occupancy, p_now, a forecast, classes), cell for cell."""
    run = simulate_lidar(duration=30.0, scan_rate=2.0, n_beams=31, fov=math.pi, range_max=5.0, seed=5)
    log = write_carmen_log(run, tmp_path / "room.log")
    out = tmp_path / "out"
    cfg = load_config(str(ROOT / "configs" / "carmen.toml"), [
        f"input.path={json.dumps(str(log))}", "input.window=5.0", "sensor.max_range=4.0", "grid.margin=1.0",
        "grid.resolution=0.5", "run.threads=1", f"run.out={json.dumps(str(out))}"])
    path = tmp_path / "live.mcap"
    times, pubs = [], []

    def on_step(step, mapper):
        if mapper.map is None:
            return
        if not pubs:
            pubs.append(fx.FoxglovePublisher(mapper.grid, mcap_path=path, unit=cfg.input.unit))
        with np.load(out / "map.npz", allow_pickle=False) as z:
            t_end = float(z["t_end"])
        times.append(t_end)
        pubs[0].publish(step, t_end, fx.map_layers(mapper.map, mapper.filtered(), {1: mapper.forecast(1)}))

    try:
        live.replay(cfg, forecasts=(1,), on_step=on_step, log=lambda line: None)
    finally:
        for pub in pubs:
            pub.close()
    topics = _read_mcap(path)[0]
    assert len(times) >= 3
    assert {t: len(m) for t, m in topics.items()} == {
        f"/torchmap/{k}": len(times) for k in ("occupancy", "p_now", "class", "log10_expected_duration", "forecast_k1")}
    assert [lt for lt, _ in topics["/torchmap/p_now"]] == [round(t * 1e9) for t in times]
    final = DynamicMap.load(out / "map.npz")
    with np.load(out / "map.npz", allow_pickle=False) as z:
        p_now, f1 = z["p_now"], z["forecast_k1"]
    hide = ~final.observed.numpy()
    assert 0 < hide.sum() < hide.size
    H = final.grid.H
    for name, want in (("occupancy", final.stationary().numpy()), ("p_now", p_now), ("forecast_k1", f1)):
        got = _cells(topics[f"/torchmap/{name}"][-1][1], H).astype(np.float64)
        assert np.isnan(got[hide]).all()
        # atol: float32's smallest normal number (below it float32 keeps fewer digits)
        torch.testing.assert_close(torch.from_numpy(got[~hide]), torch.from_numpy(want[~hide]),
                                   rtol=F32_RTOL, atol=1.2e-38)
    np.testing.assert_array_equal(_cells(topics["/torchmap/class"][-1][1], H), final.classify().numpy())
