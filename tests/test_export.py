"""ROS map_server export, read back by an independent map_server loader written here.

The loader below follows ROS 1 map_server's ``image_loader.cpp`` (noetic) for one grey
channel: occ = (255 - pixel) / 255 with negate 0; trinary: occ > occupied_thresh -> 100,
occ < free_thresh -> 0, else -1; scale: the same ends, in between ``1 + 98 * ratio`` truncated
to an integer; raw: the pixel value, stored in an int8 grid (255 -> -1); image row j is grid
row H - 1 - j. The P5 header and the YAML are parsed by hand (no code from torchmap.pipeline.export).
"""

import json
import re

import numpy as np
import pytest
import torch

from torchmap.cli import export as export_cli
from torchmap.pipeline import export
from torchmap.model.dynmap import DynamicMap
from torchmap.model.grid import Grid

# A non-square grid with a non-zero origin, in centimetres, so a transposition, a missing flip
# or a missing unit conversion shows.
GRID = Grid(origin=(-12.5, 30.0), resolution=2.5, shape=(7, 11))


def _dynmap(seed: int, grid: Grid = GRID, p_observed: float = 0.6) -> DynamicMap:
    g = torch.Generator().manual_seed(seed)
    H, W = grid.shape
    l11 = torch.randn(H, W, generator=g, dtype=torch.float64) * 3.0
    l22 = torch.randn(H, W, generator=g, dtype=torch.float64) * 3.0 + 1.0
    observed = torch.rand(H, W, generator=g) < p_observed
    return DynamicMap(grid, l11, l22, torch.full((H, W), 0.5, dtype=torch.float64),
                      torch.zeros(2, H, W, dtype=torch.float64), observed, meta={"solver": "test"})


# --------------------------------------------------------------------------------------
# The independent reader
# --------------------------------------------------------------------------------------
def read_pgm(path):
    """(rows, cols) uint8 image of a binary P5 PGM, in image order (first row first)."""
    data = path.read_bytes()
    pos = 0
    tokens = []
    while len(tokens) < 4:
        c = data[pos:pos + 1]
        if c == b"#":  # comment to end of line
            pos = data.index(b"\n", pos) + 1
        elif c.isspace():
            pos += 1
        else:
            start = pos
            while not data[pos:pos + 1].isspace():
                pos += 1
            tokens.append(data[start:pos].decode("ascii"))
    pos += 1  # exactly one whitespace byte after maxval
    magic, width, height, maxval = tokens[0], int(tokens[1]), int(tokens[2]), int(tokens[3])
    assert magic == "P5" and maxval == 255
    pixels = np.frombuffer(data[pos:], dtype=np.uint8)
    assert pixels.size == width * height, "pixel data length must be exactly width * height"
    return pixels.reshape(height, width)


def read_yaml(path):
    """The flat ``key: value`` map_server YAML (numbers, a 3-list, strings); comments skipped."""
    out = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        key, value = (s.strip() for s in line.split(":", 1))
        if value.startswith("["):
            out[key] = [float(v) for v in value.strip("[]").split(",")]
        elif re.fullmatch(r"[-+0-9.eE]+", value):
            out[key] = float(value)
        else:
            out[key] = value
    return out


def load_map(yaml_path):
    """What map_server publishes: (H, W) int grid (row 0 = smallest y) and the YAML dict."""
    meta = read_yaml(yaml_path)
    img = read_pgm(yaml_path.parent / meta["image"]).astype(np.float64)
    if int(meta["negate"]):
        img = 255.0 - img
    mode = meta.get("mode", "trinary")
    if mode == "raw":
        values = img.astype(np.int64)
        values = np.where(values > 127, values - 256, values)  # int8 storage of OccupancyGrid.data
    else:
        occ = (255.0 - img) / 255.0
        values = np.full(img.shape, -1, dtype=np.int64)
        if mode == "scale":
            ratio = (occ - meta["free_thresh"]) / (meta["occupied_thresh"] - meta["free_thresh"])
            values = (1 + 98 * ratio).astype(np.int64)  # C assignment truncates toward zero
        values[occ > meta["occupied_thresh"]] = 100
        values[occ < meta["free_thresh"]] = 0
    return values[::-1], meta  # image row j is map row H - 1 - j


def stationary_oracle(dm):
    """Eq 6, G1 = (1 - a22) / (2 - a11 - a22), in plain numpy from the logits."""
    a11 = 1.0 / (1.0 + np.exp(-dm.logit_a11.numpy()))
    a22 = 1.0 / (1.0 + np.exp(-dm.logit_a22.numpy()))
    return (1.0 - a22) / (2.0 - a11 - a22)


# --------------------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------------------
def test_trinary_cell_by_cell_and_geometry(tmp_path):
    dm = _dynmap(seed=1)
    written = export.export_ros(dm, tmp_path / "out" / "map", unit="cm")
    assert [p.name for p in written] == ["map.pgm", "map.yaml"]
    values, meta = load_map(tmp_path / "out" / "map.yaml")
    assert values.shape == GRID.shape
    p = stationary_oracle(dm)
    obs = dm.observed.numpy()
    expected = np.full(GRID.shape, -1)
    expected[obs & (p > 0.65)] = 100
    expected[obs & (p < 0.196)] = 0
    # The random map must exercise all three values, observed and not, or the test says little.
    assert {(-1, True), (0, True), (100, True), (-1, False)} <= set(zip(expected.ravel(), obs.ravel()))
    np.testing.assert_array_equal(values, expected)
    # Geometry in metres: 2.5 cm cells, lower-left corner at (-12.5 cm, 30 cm).
    assert meta["image"] == "map.pgm"
    assert meta["mode"] == "trinary" and meta["negate"] == 0.0
    assert meta["occupied_thresh"] == 0.65 and meta["free_thresh"] == 0.196
    assert meta["resolution"] == pytest.approx(0.025, rel=1e-12)
    assert meta["origin"] == pytest.approx([-0.125, 0.30, 0.0], rel=1e-12, abs=1e-15)
    assert not [f for f in (tmp_path / "out").iterdir() if f.name.startswith(".")]  # no temporary files left


def test_top_image_row_is_largest_y(tmp_path):
    """Hand case: only the top grid row (largest y) occupied, only column 0 free."""
    grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(3, 4))
    l11 = torch.full((3, 4), -5.0, dtype=torch.float64)
    l22 = torch.full((3, 4), 0.0, dtype=torch.float64)  # G1 = (1-0.5)/(2-0.0067-0.5) ~ 0.335: unknown
    l11[2, :], l22[2, :] = 8.0, -8.0  # occupied (G1 ~ 1)
    l22[:2, 0] = 8.0  # free (G1 ~ 3e-4)
    dm = DynamicMap(grid, l11, l22, torch.full((3, 4), 0.5), torch.zeros(2, 3, 4), torch.ones(3, 4, dtype=torch.bool))
    export.export_ros(dm, tmp_path / "m", unit="m")
    img = read_pgm(tmp_path / "m.pgm")
    np.testing.assert_array_equal(img, [[0, 0, 0, 0], [254, 205, 205, 205], [254, 205, 205, 205]])


@pytest.mark.parametrize("mode", ["scale", "raw"])
def test_scale_and_raw_modes_with_predicted_unobserved(tmp_path, mode):
    dm = _dynmap(seed=2)
    export.export_ros(dm, tmp_path / "map", unit="mm", mode=mode, predicted_unobserved=True)
    values, meta = load_map(tmp_path / "map.yaml")
    assert meta["mode"] == mode
    assert meta["resolution"] == pytest.approx(0.0025, rel=1e-12)
    p = stationary_oracle(dm)
    img = read_pgm(tmp_path / "map.pgm")[::-1].astype(np.float64)
    if mode == "scale":
        occ = (255.0 - img) / 255.0
        np.testing.assert_allclose(occ, p, rtol=0, atol=0.5 / 255 + 1e-12)  # one 8-bit quantisation step
        ratio = (p - 0.196) / (0.65 - 0.196)
        expected = np.where(p > 0.65, 100, np.where(p < 0.196, 0, 1 + 98 * ratio))
        clear = (np.abs(p - 0.65) > 1 / 255) & (np.abs(p - 0.196) > 1 / 255)  # not flipped by quantisation
        assert clear.sum() > 0.8 * p.size
        np.testing.assert_allclose(values[clear], expected[clear], rtol=0, atol=1.0)
        assert ((values > 0) & (values < 100)).any()  # the graded range is used
    else:
        # Raw: map_server's grid holds the percentage itself; every cell known here.
        assert (values >= 0).all()
        np.testing.assert_allclose(values, 100 * p, rtol=0, atol=0.5 + 1e-9)


def test_raw_mode_unknown_is_minus_one(tmp_path):
    dm = _dynmap(seed=3)
    export.export_ros(dm, tmp_path / "map", unit="cm", mode="raw")
    values, _ = load_map(tmp_path / "map.yaml")
    obs = dm.observed.numpy()
    assert (values[~obs] == -1).all()
    np.testing.assert_allclose(values[obs], 100 * stationary_oracle(dm)[obs], rtol=0, atol=0.5 + 1e-9)


def test_layers_duration_and_class(tmp_path):
    dm = _dynmap(seed=4)
    written = export.export_ros(dm, tmp_path / "map", unit="cm", layers=("duration", "class"), duration_max=1000.0)
    assert [p.name for p in written] == ["map.pgm", "map.yaml", "map_duration.pgm", "map_duration.yaml",
                                         "map_class.pgm", "map_class.yaml"]
    obs = dm.observed.numpy()
    # Duration: eq 4 in numpy, E = G1 / (1 - a11) + G2 / (1 - a22); decoded from the raw value.
    a11 = 1.0 / (1.0 + np.exp(-dm.logit_a11.numpy()))
    a22 = 1.0 / (1.0 + np.exp(-dm.logit_a22.numpy()))
    g1 = (1.0 - a22) / (2.0 - a11 - a22)
    e = g1 / (1.0 - a11) + (1.0 - g1) / (1.0 - a22)
    values, meta = load_map(tmp_path / "map_duration.yaml")
    assert meta["mode"] == "raw" and meta["resolution"] == pytest.approx(0.025, rel=1e-12)
    assert "log10" in (tmp_path / "map_duration.yaml").read_text()  # the encoding is documented
    assert (values[~obs] == -1).all()
    v = values[obs].astype(np.float64)
    v = np.where(v < 0, v + 256, v)  # back to the uint8 pixel (a long duration is > 127)
    decoded = 10 ** (v / 254 * 3.0)
    inside = e[obs] < 1000.0 / 1.02
    assert inside.sum() > 10 and (~inside).sum() > 0  # both regimes occur in this map
    np.testing.assert_allclose(np.log10(decoded[inside]), np.log10(e[obs][inside]), rtol=0, atol=1.5 / 254 * 3.0 / 2)
    assert (v[~inside] >= 253).all()
    # Class codes: the map's Table 2 classes where observed, -1 (unknown) elsewhere.
    values, meta = load_map(tmp_path / "map_class.yaml")
    labels = dm.classify().numpy()
    np.testing.assert_array_equal(values[obs], labels[obs])
    assert (values[~obs] == -1).all()
    assert len(np.unique(labels[obs])) >= 3


def _run_dir(tmp_path, dm, unit="cm"):
    run = tmp_path / "run"
    run.mkdir()
    dm.save(run / "map.npz")
    (run / "report.json").write_text(json.dumps({"config": {"input": {"unit": unit}}}))
    return run


def test_cli_predicted_and_unknown_unobserved(tmp_path, capsys):
    dm = _dynmap(seed=5)
    run = _run_dir(tmp_path, dm, unit="cm")
    assert export_cli.main([str(run), "--ros", str(tmp_path / "a" / "map"), "--layers", "class"]) == 0
    assert export_cli.main([str(run), "--ros", str(tmp_path / "b" / "map"), "--predicted-unobserved",
                        "--occupied-thresh", "0.7", "--free-thresh", "0.1"]) == 0
    a, meta_a = load_map(tmp_path / "a" / "map.yaml")
    b, meta_b = load_map(tmp_path / "b" / "map.yaml")
    assert (tmp_path / "a" / "map_class.yaml").is_file()
    assert meta_a["resolution"] == pytest.approx(0.025, rel=1e-12)
    assert meta_b["occupied_thresh"] == 0.7 and meta_b["free_thresh"] == 0.1
    obs = dm.observed.numpy()
    p = stationary_oracle(dm)
    assert (a[~obs] == -1).all()
    expected_b = np.where(p > 0.7, 100, np.where(p < 0.1, 0, -1))
    np.testing.assert_array_equal(b, expected_b)
    assert (b[~obs] != -1).any()  # predicted cells are known


def test_unit_from_meta_and_explicit_unit(tmp_path):
    dm = _dynmap(seed=6)
    dm.meta["unit"] = "m"
    run = tmp_path / "run"
    run.mkdir()
    dm.save(run / "map.npz")  # no report.json: the unit comes from the map's meta
    assert export_cli.main([str(run), "--ros", str(tmp_path / "m")]) == 0
    assert read_yaml(tmp_path / "m.yaml")["resolution"] == pytest.approx(2.5, rel=1e-12)
    assert export_cli.main([str(run), "--ros", str(tmp_path / "c"), "--unit", "cm"]) == 0
    assert read_yaml(tmp_path / "c.yaml")["resolution"] == pytest.approx(0.025, rel=1e-12)


def test_bad_arguments(tmp_path, capsys):
    dm = _dynmap(seed=7)
    with pytest.raises(ValueError, match="unit"):
        export.export_ros(dm, tmp_path / "m", unit="inch")
    with pytest.raises(ValueError, match="layers"):
        export.export_ros(dm, tmp_path / "m", unit="cm", layers=("speed",))
    with pytest.raises(ValueError, match="mode"):
        export.export_ros(dm, tmp_path / "m", unit="cm", mode="binary")
    # 205 would read as free with free_thresh 0.25: refused in trinary mode, allowed in scale mode.
    with pytest.raises(ValueError, match="free_thresh"):
        export.export_ros(dm, tmp_path / "m", unit="cm", free_thresh=0.25)
    export.export_ros(dm, tmp_path / "s", unit="cm", mode="scale", free_thresh=0.25)
    with pytest.raises(ValueError, match="free_thresh must be < occupied_thresh"):
        export.export_ros(dm, tmp_path / "m", unit="cm", mode="scale", free_thresh=0.7)
    with pytest.raises(ValueError, match="duration_max"):
        export.export_ros(dm, tmp_path / "m", unit="cm", layers=("duration",), duration_max=1.0)
    assert not (tmp_path / "m.pgm").exists()  # nothing written before the checks
    run = _run_dir(tmp_path, dm)
    assert export_cli.main([str(run), "--ros", str(tmp_path / "x"), "--free-thresh", "0.3"]) == 2
    assert "free_thresh" in capsys.readouterr().err
    assert export_cli.main([str(tmp_path / "nowhere"), "--ros", str(tmp_path / "x")]) == 2


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit):
        export_cli.main(["--help"])
    text = capsys.readouterr().out
    for option in ("--ros", "--mode", "--occupied-thresh", "--free-thresh", "--layers", "--duration-max",
                   "--unknown-unobserved", "--predicted-unobserved", "--unit"):
        assert option in text
    assert "205" in text and "log10" in text  # the encodings are in the help


def test_cli_mode_duration_max_and_unknown_unobserved(tmp_path, capsys):
    """--mode, --duration-max and --unknown-unobserved reach the files (read back by the loader
    above; the duration layer against eq 4 in numpy), and equal the library call's files."""
    dm = _dynmap(seed=8)
    run = _run_dir(tmp_path, dm, unit="cm")
    obs = dm.observed.numpy()
    p = stationary_oracle(dm)
    cli = tmp_path / "cli" / "map"
    assert export_cli.main([str(run), "--ros", str(cli), "--mode", "raw", "--layers", "duration",
                        "--duration-max", "50", "--unknown-unobserved"]) == 0
    names = ["map.pgm", "map.yaml", "map_duration.pgm", "map_duration.yaml"]
    assert capsys.readouterr().out.split() == [str(cli.parent / n) for n in names]
    values, meta = load_map(cli.parent / "map.yaml")
    assert meta["mode"] == "raw"
    assert (values[~obs] == -1).all()
    np.testing.assert_allclose(values[obs], 100 * p[obs], rtol=0, atol=0.5 + 1e-9)
    # duration layer, 254 = 50 loops: pixel = round(254 log10(E) / log10(50)) clipped to 0..254
    a11 = 1.0 / (1.0 + np.exp(-dm.logit_a11.numpy()))
    a22 = 1.0 / (1.0 + np.exp(-dm.logit_a22.numpy()))
    e = p / (1.0 - a11) + (1.0 - p) / (1.0 - a22)
    expected = np.rint(254 * np.clip(np.log10(e) / np.log10(50.0), 0.0, 1.0))
    img = read_pgm(cli.parent / "map_duration.pgm")[::-1].astype(np.int64)
    np.testing.assert_array_equal(img[obs], expected[obs])
    assert (img[~obs] == 255).all()
    assert (expected[obs] == 254).any() and ((expected[obs] > 0) & (expected[obs] < 254)).any()
    assert "log10(50.0)" in (cli.parent / "map_duration.yaml").read_text()
    # the same files as the library call with the same options
    api = tmp_path / "api" / "map"
    export.export_ros(dm, api, unit="cm", mode="raw", layers=("duration",), duration_max=50.0,
                      predicted_unobserved=False)
    for n in names:
        assert (cli.parent / n).read_bytes() == (api.parent / n).read_bytes(), n
    # --unknown-unobserved is the default; --predicted-unobserved is not
    assert export_cli.main([str(run), "--ros", str(tmp_path / "dflt" / "map"), "--mode", "raw"]) == 0
    assert (tmp_path / "dflt" / "map.pgm").read_bytes() == (cli.parent / "map.pgm").read_bytes()
    assert export_cli.main([str(run), "--ros", str(tmp_path / "pred" / "map"), "--mode", "raw",
                        "--predicted-unobserved"]) == 0
    assert (tmp_path / "pred" / "map.pgm").read_bytes() != (cli.parent / "map.pgm").read_bytes()
    # --mode scale from the command line
    assert export_cli.main([str(run), "--ros", str(tmp_path / "sc" / "map"), "--mode", "scale"]) == 0
    assert load_map(tmp_path / "sc" / "map.yaml")[1]["mode"] == "scale"
    capsys.readouterr()
    # bad values: a refusal with a reason, not a traceback
    assert export_cli.main([str(run), "--ros", str(tmp_path / "x"), "--layers", "duration", "--duration-max", "1"]) == 2
    assert "duration_max" in capsys.readouterr().err
    for bad in (["--mode", "binary"], ["--unknown-unobserved", "--predicted-unobserved"]):
        with pytest.raises(SystemExit) as exc:
            export_cli.main([str(run), "--ros", str(tmp_path / "x"), *bad])
        assert exc.value.code == 2, bad
