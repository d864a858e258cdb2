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
    # One set of defaults: what python -m torchmap.fit runs is what fit_map does when called
    # without arguments, component by component (torchmap.pipeline.components maps the config).
    import inspect

    from torchmap.config import Config
    from torchmap.inference.fit import fit_map
    from torchmap.inference.solvers import SOLVERS, EMSolver, MapSolver, PaperSolver
    from torchmap.inference.solvers import map as map_solver
    from torchmap.model.emission import LearnedRates
    from torchmap.prior.base import GRFPrior

    cfg = Config()
    sig = inspect.signature(fit_map).parameters
    assert sig["solver"].default == cfg.fit.solver == "map"
    spec = GRFPrior()
    assert spec.mean_a11 == cfg.prior.mean_a11 and spec.mean_a22 == cfg.prior.mean_a22
    assert spec.kernel.lengthscale == cfg.prior.lengthscale and spec.kernel.variance == cfg.prior.variance
    assert all(cls().init_a == cfg.prior.init_a for cls in SOLVERS.values())
    assert map_solver.DEFAULT_MAX_ITER == cfg.fit.map_max_iter and map_solver.DEFAULT_TOL == cfg.fit.map_tol
    assert MapSolver().max_iter == cfg.fit.map_max_iter and MapSolver().tol == cfg.fit.map_tol
    assert MapSolver().emission_every == cfg.emission.every
    assert cfg.fit.map_history_size == 0 and MapSolver().history_size is None
    assert map_solver.auto_history(10**4) == map_solver.DEFAULT_HISTORY
    assert MapSolver().keep_curvature == cfg.fit.map_keep_curvature is False
    assert EMSolver().mstep_max_iter == cfg.fit.em_mstep_max_iter
    paper = PaperSolver()
    assert (paper.halt_at, paper.fake_more_than, paper.fake_n) == (cfg.fit.paper_halt_at, cfg.fit.paper_fake_more_than,
                                                                   cfg.fit.paper_fake_n)
    rates = LearnedRates()
    assert rates.init == (cfg.emission.init_q_occ, cfg.emission.init_q_free)
    assert rates.prior_occ == cfg.emission.prior_occ and rates.prior_free == cfg.emission.prior_free
    # The CLI's "forward" is the forward beam model's sweeps (torchmap.inference.forward_sweeps) over fit_map:
    # its first beliefs are fit_map's "learned", the per-cell counts, which is what fit_map's
    # "auto" gives evidence with counts (and what a source without rays is fitted with)
    assert sig["emission"].default == "auto" and cfg.emission.model == "forward"


def test_config_fields_that_mirror_a_domain_dataclass_share_its_default():
    # Every config field that a domain dataclass also has: the same default (torchmap.config
    # reads them from the torch-free modules; the domain classes are those same classes).
    import math

    from torchmap.model.dynmap import ClassThresholds
    from torchmap.sensing.beam import BeamModel
    from torchmap.sim.run import SimParams

    cfg = Config()
    thresholds, beam, sim = ClassThresholds(), BeamModel(), SimParams()
    pairs = []  # (dotted config key, config default, domain default)
    for fl in dataclasses.fields(ClassThresholds):  # [classify] mirrors ClassThresholds field for field
        pairs.append((f"classify.{fl.name}", getattr(cfg.classify, fl.name), getattr(thresholds, fl.name)))
    assert {fl.name for fl in dataclasses.fields(cfg.classify)} == {fl.name for fl in dataclasses.fields(ClassThresholds)}
    for fl in dataclasses.fields(BeamModel):  # the beam model's six numbers are [sensor]'s
        pairs.append((f"sensor.{fl.name}", getattr(cfg.sensor, fl.name), getattr(beam, fl.name)))
    sim_names = {fl.name for fl in dataclasses.fields(SimParams)}
    same_name = sorted(sim_names & {fl.name for fl in dataclasses.fields(cfg.sim)})
    assert len(same_name) == 10, same_name
    for name in same_name:
        pairs.append((f"sim.{name}", getattr(cfg.sim, name), getattr(sim, name)))
    renamed = {"run.loops": "loops", "run.seed": "seed", "robot.wheel_base": "wheel_base",
               "sensor.sharp_coef": "ir_coef", "sensor.sharp_power": "ir_power", "sensor.adc_vref": "adc_vref"}
    for key, name in renamed.items():
        section, field = key.split(".")
        pairs.append((key, getattr(getattr(cfg, section), field), getattr(sim, name)))
    # the two IR mounts at (ir_offset, +-ir_angle_deg)
    fx, fy = cfg.robot.ir_offset
    mounts = ((fx, fy, math.radians(cfg.robot.ir_angle_deg)), (fx, fy, -math.radians(cfg.robot.ir_angle_deg)))
    pairs.append(("robot.ir_angle_deg, robot.ir_offset", mounts, sim.ir_mounts))
    assert len(pairs) == 11 + 6 + 10 + 6 + 1
    wrong = [(key, c, d) for key, c, d in pairs if c != d or type(c) is not type(d)]
    assert not wrong, wrong
    # and the sim source's mapping of a default config gives the default SimParams
    from torchmap.sim.__main__ import sim_params_from_config

    assert sim_params_from_config(cfg) == sim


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
