"""Config tree: packaged defaults, TOML files, typed --set overrides, errors naming the key."""

import dataclasses
import json
import math

import pytest

from torchmap.config import (
    Config,
    ConfigError,
    config_to_dict,
    config_to_toml,
    default_config_path,
    load_config,
)


def test_packaged_default_is_the_paper_config():
    assert default_config_path().is_file()
    cfg = load_config()
    # Values the paper states (Section 6), read back from the packaged file.
    assert cfg.run.loops == 100
    assert (cfg.sensor.p_occ_hit, cfg.sensor.p_free_hit) == (0.998, 0.002)
    assert (cfg.sensor.p_occ_pass, cfg.sensor.p_free_pass) == (0.008, 0.992)
    assert cfg.sensor.max_range == 20.0
    assert cfg.pose.motion_noise == (1e-5, 1e-5, 5e-5)
    assert cfg.pose.mark_noise == (8e-6, 8e-6, 8e-6)
    assert cfg.pose.mark == (45.0, 25.0, -math.pi)
    assert cfg.pose.mark_offset == (-4.75, 0.0, 0.0)
    assert (cfg.prior.lengthscale, cfg.prior.variance) == (3.0, 25.0)
    assert (cfg.prior.mean_a11, cfg.prior.mean_a22, cfg.prior.init_a) == (0.5, 0.5, 0.5)  # ours; paper 0.9/0.99
    assert (cfg.robot.wheel_base, cfg.robot.diameter, cfg.robot.ir_angle_deg) == (8.2, 9.5, 30.0)
    # The world path is relative to the config file and comes back absolute.
    assert cfg.sim.world == str((default_config_path().parent / "worlds" / "paper.toml").resolve())


def test_file_keys_and_relative_paths(tmp_path):
    f = tmp_path / "run.toml"
    f.write_text('[run]\nloops = 7\n[sim]\nworld = "w/x.toml"\n[grid]\nshape = [4, 5]\n')
    cfg = load_config(f)
    assert cfg.run.loops == 7
    assert cfg.grid.shape == (4, 5)
    assert cfg.sim.world == str((tmp_path / "w" / "x.toml").resolve())
    assert cfg.fit.solver == Config().fit.solver  # untouched keys keep their defaults


def test_set_overrides_are_typed():
    cfg = load_config(
        None,
        [
            "run.loops=5",
            "prior.lengthscale=4",  # an int literal for a float field becomes a float
            "fit.solver=map",  # a bare word is a string
            'run.device="cpu"',
            "run.progress=false",
            "grid.origin=[-1, 2.5]",
            "pose.mark_noise=[1e-4, 1e-4, 2e-4]",
        ],
    )
    assert cfg.run.loops == 5 and type(cfg.run.loops) is int
    assert cfg.prior.lengthscale == 4.0 and type(cfg.prior.lengthscale) is float
    assert cfg.fit.solver == "map"
    assert cfg.run.progress is False
    assert cfg.grid.origin == (-1.0, 2.5)
    assert cfg.pose.mark_noise == (1e-4, 1e-4, 2e-4)


@pytest.mark.parametrize(
    "override, key, suggestion",
    [
        ("fit.solvr=map", "fit.solvr", "fit.solver"),
        ("prior.lenghtscale=3", "prior.lenghtscale", "prior.lengthscale"),
        ("priro.lengthscale=3", "priro", "prior"),
    ],
)
def test_typo_in_set_names_the_key(override, key, suggestion):
    with pytest.raises(ConfigError, match=key) as err:
        load_config(None, [override])
    assert suggestion in str(err.value)


def test_typo_in_file_names_the_dotted_key(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[sensor]\nmax_rnage = 30.0\n")
    with pytest.raises(ConfigError, match=r"sensor\.max_rnage.*sensor\.max_range"):
        load_config(f)
    f.write_text("[sensors]\nmax_range = 30.0\n")
    with pytest.raises(ConfigError, match="sensors"):
        load_config(f)


@pytest.mark.parametrize(
    "override, key",
    [
        ("run.loops=2.5", "run.loops"),
        ("run.loops=true", "run.loops"),  # bool is not an int here
        ("prior.lengthscale=abc", "prior.lengthscale"),
        ("run.progress=1", "run.progress"),
        ("grid.shape=[3]", "grid.shape"),
        ("grid.shape=[3, 4.5]", "grid.shape"),
        ("pose.mark=3", "pose.mark"),
        ("fit.solver=3", "fit.solver"),
        ("input.window=true", "input.window"),
        ("input.window=[1, 2]", "input.window"),
    ],
)
def test_wrong_types_rejected(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(None, [override])


@pytest.mark.parametrize(
    "override, key",
    [
        ("sensor.p_occ_hit=1.0", "sensor.p_occ_hit"),
        ("prior.lengthscale=0", "prior.lengthscale"),
        ("prior.mean_a22=1.5", "prior.mean_a22"),
        ("sensor.max_range=3.0", "sensor.max_range"),
        ("fit.solver=newton", "fit.solver"),
        ("run.device=tpu", "run.device"),
        ("run.loops=1", "run.loops"),
        ("grid.resolution=-1", "grid.resolution"),
        ('input.window="automatic"', "input.window"),
        ("input.window=0", "input.window"),
        ("input.window=-30.0", "input.window"),
        ("input.laser_range_max=-1.0", "input.laser_range_max"),
        ('pose.mark_spread="measured"', "pose.mark_spread"),
        ("pose.follower_window=0", "pose.follower_window"),
    ],
)
def test_bad_values_rejected(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(None, [override])


def test_window_is_seconds_or_auto_and_round_trips(tmp_path):
    cfg = load_config(None, ['input.window="auto"'])
    assert cfg.input.window == "auto"
    assert load_config(None, ["input.window=30"]).input.window == 30.0  # an int is seconds, as a float
    assert load_config(None, ["input.window=auto"]).input.window == "auto"  # a bare word is a string
    f = tmp_path / "config.toml"
    f.write_text(config_to_toml(cfg))
    assert load_config(f).input.window == "auto"
    with pytest.raises(ConfigError, match=r'input\.window must be a positive number of seconds or "auto"'):
        load_config(None, ['input.window="120 s"'])
    with pytest.raises(ConfigError, match=r"input\.window must be float or string, got True"):
        load_config(None, ["input.window=true"])


def test_config_error_is_value_error_and_malformed_override():
    with pytest.raises(ValueError, match="section.key=value"):
        load_config(None, ["run.loops"])
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("/nonexistent/config.toml")


def test_resolved_config_round_trips(tmp_path):
    cfg = load_config(None, ["run.loops=9", "pose.alpha=0.001", "run.name=with \"quotes\""])
    f = tmp_path / "config.toml"
    f.write_text(config_to_toml(cfg))
    back = load_config(f)
    assert config_to_dict(back) == config_to_dict(cfg)
    # Every section and every field of the dataclass tree is written.
    d = config_to_dict(cfg)
    assert set(d) == {fl.name for fl in dataclasses.fields(Config)}
    for fl in dataclasses.fields(Config):
        assert set(d[fl.name]) == {g.name for g in dataclasses.fields(getattr(cfg, fl.name))}


def test_library_and_cli_share_their_defaults():
    # One set of defaults: what python -m torchmap.fit runs is what fit_map does
    # when called without arguments.
    import inspect

    from torchmap.config import Config
    from torchmap.inference.fit import fit_map
    from torchmap.inference.solvers import map as map_solver

    cfg = Config()
    sig = inspect.signature(fit_map).parameters
    assert sig["solver"].default == cfg.fit.solver == "map"
    assert sig["mean_a11"].default == cfg.prior.mean_a11 and sig["mean_a22"].default == cfg.prior.mean_a22
    assert sig["lengthscale"].default == cfg.prior.lengthscale and sig["variance"].default == cfg.prior.variance
    assert sig["init_a"].default == cfg.prior.init_a
    assert map_solver.DEFAULT_MAX_ITER == cfg.fit.map_max_iter and map_solver.DEFAULT_TOL == cfg.fit.map_tol
    assert cfg.fit.map_history_size == 0 and map_solver.auto_history(10**4) == map_solver.DEFAULT_HISTORY and map_solver.DEFAULT_KEEP_CURVATURE == cfg.fit.map_keep_curvature is False
    # The CLI's "forward" is the forward beam model's sweeps (torchmap.inference.forward_sweeps) over fit_map:
    # its first beliefs are fit_map's "learned", the per-cell counts, which is what fit_map's
    # "auto" gives evidence with counts (and what a source without rays is fitted with)
    assert sig["emission"].default == "auto" and cfg.emission.model == "forward"


def test_follower_window_must_fit_on_the_straight_before_the_mark():
    from torchmap.sim.world import PAPER_WORLD
    from torchmap.sources import SOURCES

    for path in sorted(PAPER_WORLD.parent.glob("*.toml")):  # every shipped world takes the default window
        SOURCES["sim"].check(load_config(None, [f"sim.world={json.dumps(str(path))}"]))
    # the paper world has 21 cm of straight before its mark
    with pytest.raises(ConfigError, match=r"pose\.follower_window must fit on the 21 of straight track"):
        SOURCES["sim"].check(load_config(None, [f"sim.world={json.dumps(str(PAPER_WORLD))}", "pose.follower_window=25"]))
    SOURCES["sim"].check(load_config(None, [f"sim.world={json.dumps(str(PAPER_WORLD))}", "pose.follower_window=25",
                                            'pose.mark_spread="fixed"']))
