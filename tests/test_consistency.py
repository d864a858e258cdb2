"""Tests of the pose-consistency measures, and of the smoother's honesty on simulated loops."""

import math

import numpy as np
import pytest
import torch

from torchmap.poses.consistency import (
    chi2_quantile,
    closure_nis,
    closure_summary,
    consistency_summary,
    loop_consistency,
    pooled_consistency,
    pose_nees,
)


def test_chi2_quantiles_against_scipy_and_tables():
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 3, 5):
        for p in (0.5, 0.95, 0.99):
            assert chi2_quantile(p, df) == pytest.approx(float(stats.chi2.ppf(p, df)), rel=1e-12, abs=0.0)
    # Printed tables: chi2_2(0.95) = 5.991, chi2_3(0.95) = 7.815, chi2_3(0.99) = 11.345.
    assert chi2_quantile(0.95, 2) == pytest.approx(5.991, abs=5e-4)
    assert chi2_quantile(0.95, 3) == pytest.approx(7.815, abs=5e-4)
    assert chi2_quantile(0.99, 3) == pytest.approx(11.345, abs=5e-4)


def test_pose_nees_hand_case_with_heading_wrap():
    mean = torch.tensor([[10.0, 20.0, math.pi - 0.05], [0.0, 0.0, 0.0]])
    cov = torch.stack([torch.diag(torch.tensor([4.0, 1.0, 0.01])),
                       torch.tensor([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 1.0]])])
    # Truth heading -3 pi + 0.05 is 0.1 rad past the mean heading pi - 0.05 (across the cut).
    truth = torch.tensor([[12.0, 21.0, -3 * math.pi + 0.05], [1.0, -1.0, 0.0]])
    e = pose_nees(mean, cov, truth)
    torch.testing.assert_close(e["residual"][0], torch.tensor([2.0, 1.0, 0.1]), rtol=0.0, atol=1e-12)
    # (2^2/4 + 1/1 + 0.1^2/0.01) = 3; position 2. Second: r = (1, -1) against [[2, 1], [1, 2]]:
    # r^T C^{-1} r = (1 + 1 + 2) / 3 = ... computed by hand: C^{-1} = [[2, -1], [-1, 2]] / 3.
    torch.testing.assert_close(e["nees3"], torch.tensor([3.0, 2.0]), rtol=0.0, atol=1e-10)
    torch.testing.assert_close(e["nees2"], torch.tensor([2.0, 2.0]), rtol=0.0, atol=1e-10)
    torch.testing.assert_close(e["position_error"], torch.tensor([math.sqrt(5.0), math.sqrt(2.0)]), rtol=0.0, atol=1e-12)
    s = consistency_summary(e["nees3"], e["nees2"], e["position_error"])
    assert s["n"] == 2 and s["mean_nees3"] == pytest.approx(2.5) and s["mean_nees2"] == pytest.approx(2.0)
    assert s["coverage95_3d"] == 1.0 and s["coverage95_2d"] == 1.0
    assert s["median_position_error"] == pytest.approx((math.sqrt(5.0) + math.sqrt(2.0)) / 2, abs=1e-12)


def test_coverage_of_samples_from_a_known_gaussian(seed):
    """Truths drawn from N(mean, cov): 95 % / 99 % coverage within binomial error, mean NEES 3."""
    gen = torch.Generator().manual_seed(seed)
    n = 20_000
    a = torch.randn(n, 3, 3, generator=gen)
    scale = torch.diag(torch.tensor([1.0, 1.0, 0.1]))  # heading sd < 0.5 rad: wrapping is immaterial
    cov = scale @ (a @ a.transpose(-1, -2) + 0.1 * torch.eye(3)) @ scale  # a different covariance per step
    mean = torch.randn(n, 3, generator=gen) * 5
    truth = mean + (torch.linalg.cholesky(cov) @ torch.randn(n, 3, 1, generator=gen)).squeeze(-1)
    truth[:, 2] += 2 * math.pi * torch.randint(-2, 3, (n,), generator=gen)  # any heading branch
    s = loop_consistency(mean, cov, truth)
    for p in (0.95, 0.99):
        se = math.sqrt(p * (1 - p) / n)  # independent steps: exact binomial standard error
        for d in ("2d", "3d"):
            assert abs(s[f"coverage{round(100 * p)}_{d}"] - p) < 4 * se, (p, d, s)
    # chi2_3 has variance 6, chi2_2 variance 4.
    assert abs(s["mean_nees3"] - 3.0) < 4 * math.sqrt(6 / n)
    assert abs(s["mean_nees2"] - 2.0) < 4 * math.sqrt(4 / n)
    # A covariance four times too small is caught: coverage of the 95 % ellipse falls to
    # P(chi2_2 <= 5.99 / 4) = 1 - exp(-0.75) = 0.53.
    small = loop_consistency(mean, cov / 4, truth)
    assert abs(small["coverage95_2d"] - (1 - math.exp(-0.75))) < 4 * math.sqrt(0.25 / n)


def test_pooling_and_closure_nis(seed):
    gen = torch.Generator().manual_seed(seed)
    loops = []
    for k in (4, 9):
        mean = torch.zeros(k, 3)
        cov = torch.eye(3).expand(k, 3, 3)
        loops.append(loop_consistency(mean, cov, torch.randn(k, 3, generator=gen)))
    out = pooled_consistency(loops)
    assert out["loops"] == 2 and out["pooled"]["n"] == 13
    assert out["per_loop"]["mean_nees3"] == [pytest.approx(r["mean_nees3"]) for r in loops]
    both = torch.cat([r["nees3"] for r in loops])
    assert out["pooled"]["mean_nees3"] == pytest.approx(float(both.mean()), rel=1e-14)
    # NIS: nu = (1, 2, 2 pi + 0.5) against diag(1, 4, 0.25): 1 + 1 + 1 = 3.
    nis = closure_nis(torch.tensor([1.0, 2.0, 2 * math.pi + 0.5]), torch.diag(torch.tensor([1.0, 4.0, 0.25])))
    assert nis == pytest.approx(3.0, abs=1e-12)
    c = closure_summary([3.0, 1.0, 20.0], torch.tensor([[1.0, 0.0, 0.0], [-1.0, 2.0, 0.0], [0.0, 1.0, 0.3]]),
                        torch.diag(torch.tensor([1.0, 4.0, 0.25])).expand(3, 3, 3))
    assert c["mean_nis"] == pytest.approx(8.0) and c["fraction_above_chi2_95"] == pytest.approx(1 / 3)
    assert c["innovation_sd_predicted"] == pytest.approx([1.0, 2.0, 0.5])
    assert c["innovation_mean"] == pytest.approx([0.0, 1.0, 0.1])


def test_bad_shapes():
    with pytest.raises(ValueError, match="cov"):
        pose_nees(torch.zeros(3, 3), torch.zeros(2, 3, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="truth"):
        pose_nees(torch.zeros(3, 3), torch.eye(3).expand(3, 3, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="at least one"):
        pooled_consistency([])


def _simulated_coverage(model: str, world, loops, truth_poses):
    from torchmap.config import load_config
    from torchmap.sources.robot import LoopMapper

    cfg = load_config(None, [f'pose.mark_model="{model}"'])
    mapper = LoopMapper(cfg, None, world)  # the grid is not used for poses
    return mapper.consistency(loops, truth_poses)


def test_smoother_is_honest_on_simulated_loops_with_the_detection_model():
    """The main check: the 95 % position ellipse covers 95 % of the true poses.

    Simulator (paper world, paper R, 12 cm/s at 20 Hz, closed-loop line follower), 14 loops
    of about 264 steps, seed 5. Steps along a loop are strongly correlated (one loop's dead
    reckoning drifts as a whole), so the Monte Carlo error is set by the number of loops,
    not of steps. Between loops the per-loop coverage of the 95 % ellipse has a standard
    deviation of 0.12 (detection model) and 0.14 (fixed Q), measured over the 100 loops of
    the default run; with 0.15 the 14 nearly independent loops give a standard error of
    0.15 / sqrt(14) = 0.040 on the pooled coverage, and the test allows 3 of them (0.12).
    It also checks that the loops it sees agree that well.

    Measured here: detection model 0.898 inside the 95 % ellipse, 0.994 inside the 99 %
    one, mean NEES 3.9; the paper's fixed Q 0.536 and 0.623, mean NEES 330. Over the 100
    loops of the default run: detection 0.952 / 0.984, mean NEES 3.03; fixed 0.559 / 0.610,
    mean NEES 325.
    """
    import torchmap.sim as sim
    from torchmap.readers.loops import split_loops

    world = sim.World.from_toml(sim.PAPER_WORLD)
    run = sim.simulate(world, loops=14, seed=5)
    loops, _ = split_loops(run.samples)
    assert len(loops) == 14
    det = _simulated_coverage("detection", world, loops, run.truth.poses)
    fixed = _simulated_coverage("fixed", world, loops, run.truth.poses)
    print("detection", det["pooled"], "\nfixed", fixed["pooled"])
    per = np.asarray(det["per_loop"]["coverage95_2d"])
    se_seen = per.std(ddof=1) / math.sqrt(per.size)
    print(f"standard error seen over loops: {se_seen:.3f}")
    assert se_seen < 0.06  # the band below is only meaningful if the loops agree this well
    tol = 3 * 0.15 / math.sqrt(len(loops))
    assert abs(det["pooled"]["coverage95_2d"] - 0.95) < tol
    assert abs(det["pooled"]["coverage99_2d"] - 0.99) < tol
    assert det["pooled"]["mean_nees3"] < 6.0  # 3 when honest; the fixed Q gives ~100x that
    assert fixed["pooled"]["coverage95_2d"] < 0.95 - tol
    assert fixed["pooled"]["mean_nees3"] > 30.0
    # The loop-closure NIS (no truth needed) agrees: both models see the same innovation,
    # so it cannot tell them apart at this dead-reckoning spread (docs/design.md "The mark model on a robot").
    assert 1.0 < det["closure"]["mean_nis"] < 6.0


def _detection_states(world, run, loops):
    """(L, 2) true (cross-track, heading) errors of the wheel axis at each loop's end detection."""
    phi = float(world.track.mark_heading)
    t = np.array([math.cos(phi), math.sin(phi)])
    nrm = np.array([-math.sin(phi), math.cos(phi)])
    pose = run.truth.poses[np.array([lp.end_seq for lp in loops])]
    d = pose[:, :2] + 4.75 * t - np.asarray(world.track.mark)  # the mark observation's point, P + offset
    return torch.tensor(np.column_stack([d @ nrm, np.remainder(pose[:, 2] - phi + math.pi, 2 * math.pi) - math.pi]))


@pytest.mark.parametrize("name, overconfident", [("corner", True), ("paper", False)])
def test_mark_check_sees_an_unsettled_follower_that_the_closure_misses(name, overconfident):
    """The truth-free mark check on the simulator (30 loops, seed 3). On the corner world (the
    mark 11.7 cm after a 100 degree corner) the follower arrives about 0.2 cm off the line and
    0.046 rad off its direction, loop after loop: the settled follower's fixed spreads
    (0.034 cm, 0.0113 rad) are overconfident there and the check says so, while the
    loop-closure NIS reads about 3 on both worlds (docs/results.md "The mark model"). On the paper world the same values
    pass. The estimate passes on both; where the commands identify a component, its offset
    agrees with the truth's (within 4 standard errors, or half the spread the mark model
    uses) and that spread covers the truth's."""
    import torchmap.sim as sim
    from torchmap.config import load_config
    from torchmap.poses.follower import mark_check
    from torchmap.readers.loops import split_loops
    from torchmap.sources.robot import LoopMapper

    world = sim.World.from_toml(sim.PAPER_WORLD.parent / f"{name}.toml")
    run = sim.simulate(world, loops=30, seed=3)
    loops, _ = split_loops(run.samples)
    cfg = load_config(None, [])
    mapper = LoopMapper(cfg, None, world)
    mapper.prepare(loops)
    rep = mapper.mark_report()
    pop = rep["follower"]["population"]
    post = mapper.follower.state_mean, mapper.follower.state_cov
    p = cfg.pose
    fixed = mark_check(*post, torch.zeros(2), torch.diag(torch.tensor([p.mark_cross_sd, p.mark_heading_sd]) ** 2),
                       components=pop["identified"], fit=mapper.follower)
    print(name, "fixed", fixed, "\nestimate", rep["mark_check"])
    assert any(pop["identified"])
    assert fixed["healthy"] is not overconfident
    if overconfident:
        assert fixed["mean_nees_low"] > 5 * fixed["expected_mean_nees"]
    assert rep["mark_check"]["healthy"] is True
    truth = _detection_states(world, run, loops)
    se = (mapper.follower.offset_cov.diagonal() + post[1].diagonal(dim1=-2, dim2=-1).mean(0) / len(loops)).sqrt()
    err = torch.tensor(pop["mean"]) - truth.mean(0)
    est = rep["follower"]["estimate"]
    used_sd = torch.tensor([est["cross_sd"], est["heading_sd"]])
    print("offset", pop["mean"], "truth", truth.mean(0).tolist(), "se", se.tolist(), "sd used", used_sd.tolist())
    for i, ok in enumerate(pop["identified"]):
        if ok:
            # On a settled follower the cross-track offset's standard error is optimistic
            # (8 runs of 30 loops of the paper world: errors of RMS 1.6 standard errors), but
            # the offset is then far inside the spread the mark model gives it.
            assert abs(float(err[i])) < max(4 * float(se[i]), 0.5 * float(used_sd[i])), (i, err, se, used_sd)
            # the truth's spread about the estimated offset is covered (within 2 x either way)
            rms_about = float((truth[:, i] - pop["mean"][i]).pow(2).mean().sqrt())
            assert 0.5 < float(used_sd[i]) / rms_about < 2.0, (i, used_sd, rms_about)
