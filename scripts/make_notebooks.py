"""Build notebooks/*.ipynb (outputs stripped) from the cell sources in this file.

The sources live here so that diffs stay readable; run ``python scripts/make_notebooks.py``
after editing and commit both. ``tests/test_notebooks.py`` executes the notebooks.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

ROOT = Path(__file__).resolve().parents[1]

SETUP = '''\
import math

import numpy as np
import torch
from matplotlib import pyplot as plt

# These problems are small: one thread is faster than several (thread start-up costs more than
# the work), and on a busy machine oversubscribed threads make each small op ~1000x slower.
torch.set_num_threads(1)
torch.set_default_dtype(torch.float64)
'''

PIPELINE = [
    ("md", """\
# 01: the paper's pipeline, step by step

A small run of the paper's simulated experiment (Section 6): a 3pi robot drives a closed track,
two IR sensors look at nine objects, some of which appear and disappear between loops. Each
stage below calls the torchmap module that implements it and draws what it produced:

1. the world and the simulated robot (`torchmap.sim`), split into loops at the mark (`torchmap.readers.loops`);
2. poses of one loop, predicted from the wheel speeds and smoothed by the loop closure (`torchmap.poses.smoother`, eqs 80-96);
3. one loop's log-odds grid (`torchmap.sensing.step_evidence`, eq 74/97);
4. the EM fit with the GRF prior (`torchmap.inference.fit`, eqs 53-62) and its convergence;
5. emissions and posterior of a few cells (`torchmap.model.hmm`, eqs 20-31);
6. the a11 / a22 maps, the classes against the truth (Table 2) and the expected duration (eq 4).

The config is the packaged `small.toml` with 12 loops and 2 cm cells, so that it runs in well under a minute."""),
    ("code", SETUP + '''
from torchmap import sim
from torchmap.config import default_config_path, load_config
from torchmap.evaluation.metrics import evaluate_map
from torchmap.inference.fit import fit_map
from torchmap.model import hmm
from torchmap.model.grid import Grid
from torchmap.pipeline import figures
from torchmap.poses.smoother import predict_loop, smooth_loop
from torchmap.readers.loops import split_loops
from torchmap.sensing.beam import BeamModel, ScanLayout
from torchmap.sensing.irsensor import SharpIR, adc_u16_to_volts
from torchmap.sensing.step_evidence import loop_log_odds, stack_loops

# Inline figures; selected after the imports because importing torchmap.pipeline.figures selects Agg.
%matplotlib inline

cfg = load_config(default_config_path().parent / "small.toml", ["run.loops=12"])
world = sim.World.from_toml(cfg.sim.world)
run = sim.simulate(world, loops=cfg.run.loops, seed=cfg.run.seed)
loops, loop_report = split_loops(run.samples)
# The world suggests 1 cm cells; 2 cm keeps this notebook fast. Lengths are in cm.
grid = Grid(origin=world.grid.origin, resolution=2.0, shape=(35, 45))
truth = run.truth.labels(grid)
print(f"{len(loops)} loops, {len(run.samples.t)} samples, grid {grid.shape} of {grid.resolution} cm")

fig, ax = plt.subplots(figsize=(7, 5.5))
figures.plot_world(ax, world, grid=grid, truth_labels=truth.numpy(), unit="cm");'''),
    ("md", """\
## Poses of loop 0: prediction, then loop closure

The robot has no encoders: its pose comes from the commanded wheel speeds through the
differential-drive model (eq 76-78) and the unscented transform, so the 3-sigma ellipses grow
along the loop (the paper's Figure 10). The mark seen at both ends of the loop closes it: the
smoother (eqs 88-96) pulls the poses back and shrinks the ellipses (Figure 11)."""),
    ("code", '''\
p, f64 = cfg.pose, torch.float64
pose_kw = dict(
    motion_noise=torch.diag(torch.tensor(p.motion_noise)), mark_noise=torch.diag(torch.tensor(p.mark_noise)),
    wheel_base=cfg.robot.wheel_base, mark_offset=torch.tensor(p.mark_offset), alpha=p.alpha, beta=p.beta,
    kappa=p.kappa, offset_frame=p.offset_frame,
)
mark = torch.tensor(p.mark)  # (45 cm, 25 cm, -pi): the pose at the mark


def loop_poses(loop, smooth=True):
    u, dt = torch.as_tensor(loop.controls, dtype=f64), torch.as_tensor(loop.dt, dtype=f64)
    if smooth:
        return smooth_loop(u, dt, mark, mark, **pose_kw)
    return predict_loop(u, dt, mark, **pose_kw)


pred_mean, pred_cov = loop_poses(loops[0], smooth=False)
smooth_mean, smooth_cov = loop_poses(loops[0])
true_xy = run.truth.poses[loops[0].samples.seq.astype(np.int64), :2]
fig, axes = plt.subplots(1, 2, figsize=(13, 5))
figures.plot_pose_prediction(axes[0], pred_mean, pred_cov, mark=p.mark[:2], true_xy=true_xy, unit="cm")
figures.plot_corrected_poses(axes[1], smooth_mean, smooth_cov, mark=p.mark[:2], true_xy=true_xy,
                           predicted_xy=pred_mean[:, :2], unit="cm")
err_pred = np.linalg.norm(pred_mean[:, :2].numpy() - true_xy, axis=1).max()
err_smooth = np.linalg.norm(smooth_mean[:, :2].numpy() - true_xy, axis=1).max()
print(f"largest position error: predicted {err_pred:.2f} cm, smoothed {err_smooth:.2f} cm")'''),
    ("md", """\
## One loop's log-odds grid

Each IR reading is a beam; cells it passes get log(0.008 / 0.992) < 0, the cell where it ends
gets log(0.998 / 0.002) > 0 (the paper's inverse sensor model), mixed over the pose
uncertainty (eq 74/97 with a positive-weight point set). A cell no beam touched has L = 0:
"not observed in this loop". Stacking the loops gives the (T, H, W) input of the HMM."""),
    ("code", '''\
e = cfg.sensor
model = BeamModel(p_occ_hit=e.p_occ_hit, p_free_hit=e.p_free_hit, p_occ_pass=e.p_occ_pass,
                  p_free_pass=e.p_free_pass, min_range=e.min_range, max_range=e.max_range)
layout = ScanLayout.ir_pair(angle=math.radians(cfg.robot.ir_angle_deg), offset=cfg.robot.ir_offset)
sharp = SharpIR(coef=e.sharp_coef, power=e.sharp_power)


def loop_grid(loop):
    mean, cov = loop_poses(loop)
    volts = adc_u16_to_volts(loop.readings, vref=e.adc_vref, bits=e.adc_bits)
    with np.errstate(divide="ignore"):  # 0 V reads as an infinite distance: no return
        ranges = torch.as_tensor(sharp.distance(volts), dtype=f64)
    L, _ = loop_log_odds(grid, mean, cov, ranges, layout.beam_angles, layout.mounts, model)
    return L


L = stack_loops([loop_grid(loop) for loop in loops])  # (T, H, W)
fig, ax = plt.subplots(figsize=(7, 5))
lim = float(L[0].abs().max())
im = ax.imshow(L[0].numpy(), origin="lower", extent=grid.extent, cmap="RdBu_r", vmin=-lim, vmax=lim)
fig.colorbar(im, ax=ax, label="log-odds L (occupied > 0)")
ax.set_title("Loop 0: log-odds per cell")
print(f"L: {tuple(L.shape)}; cells observed at least once: {int((L != 0).any(0).sum())} of {grid.n_cells}")'''),
    ("md", """\
## EM with the GRF prior

`fit_map` alternates the batched forward-backward E-step with an M-step that maximises the
expected transition counts plus the GRF log prior over the whitened logits (LBFGS). The
monitored objective, the log posterior, must increase at every iteration."""),
    ("code", '''\
q = cfg.prior
dm = fit_map(L, grid, solver="em", lengthscale=q.lengthscale, variance=q.variance, mean_a11=q.mean_a11,
             mean_a22=q.mean_a22, max_iter=30)
history = dm.history["em"]["history"]
fig, ax = plt.subplots(figsize=(7, 4))
figures.plot_convergence(ax, history, name=dm.history["em"].get("name", "objective"))
print(f"{dm.meta['iterations']} iterations; objective increased at every step: {bool(np.all(np.diff(history) >= -1e-9 * abs(history[-1])))}")'''),
    ("md", """\
## Emissions and posterior of a few cells

The normalised emission of a cell in loop t is (logsigmoid(L), logsigmoid(-L)) (eqs 26-31).
With the fitted a11, a22 and rho of each cell, the forward-backward posterior gamma gives
P(occupied at loop t | all loops): it follows the evidence where there is some and falls
back on the chain's dynamics in loops where the cell was not seen (L = 0)."""),
    ("code", '''\
flat_L = L.reshape(L.shape[0], -1)  # (T, H*W)
n_occ = (flat_L > 0).sum(0)
n_free = (flat_L < 0).sum(0)
# Three cells: mostly free, mostly occupied, and one seen both ways (a switching object).
cells = [int(torch.argmax(n_free - 10 * n_occ)), int(torch.argmax(n_occ - 10 * n_free)),
         int(torch.argmax(torch.minimum(n_occ, n_free)))]
le = hmm.log_emission_from_log_odds(flat_L[:, cells].T)  # (3, T, 2)
lt = hmm.log_transition_from_logits(dm.logit_a11.reshape(-1)[cells], dm.logit_a22.reshape(-1)[cells])
rho = dm.rho.reshape(-1)[cells]
li = torch.stack([torch.log(rho), torch.log1p(-rho)], dim=-1)  # (3, 2): log P(m0 = occupied), log P(m0 = free)
fb = hmm.forward_backward(le, lt, li)
fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
for k, c in enumerate(cells):
    i, j = divmod(c, grid.W)
    axes[0].plot(flat_L[:, c].numpy(), marker="o", label=f"cell ({i}, {j})")
    axes[1].plot(fb.gamma[k, :, 0].numpy(), marker="o")
axes[0].set_ylabel("log-odds L")
axes[0].legend(fontsize="small")
axes[1].set_ylabel("P(occupied | all loops)")
axes[1].set_xlabel("loop t")
axes[1].set_ylim(-0.05, 1.05);'''),
    ("md", """\
## The map: a11, a22, classes against the truth, expected duration

Hatched cells are the ones never observed; their values are the GP prediction from the
observed ones (eqs 66-72). Table 2 turns (a11, a22) into classes; the truth labels come from
the simulated world (static objects occupied, fast-switching ones high dynamic, slow ones low
dynamic). With 12 loops the slow objects (20 and 50 loops) cannot be told from static ones,
so do not expect the paper's numbers here."""),
    ("code", '''\
observed = dm.observed.numpy()
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
figures.plot_probability_map(axes[0], dm.a11.numpy(), grid, hide=~observed, title="a11 (observed space)", label="a11", unit="cm")
figures.plot_probability_map(axes[1], dm.a22.numpy(), grid, hide=~observed, title="a22 (observed space)", label="a22", unit="cm")
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
figures.plot_class_map(axes[0], dm.classify().numpy(), grid, title="classification", legend=False, unit="cm")
figures.plot_class_map(axes[1], truth.numpy(), grid, title="truth", unit="cm")
scores = evaluate_map(dm, truth)
print({block: round(scores[block]["accuracy"], 3) for block in ("observed", "unobserved", "all") if block in scores})
fig, ax = plt.subplots(figsize=(7, 4.5))
figures.plot_expected_duration(ax, dm.expected_duration().numpy(), grid, log=True, unit="cm");'''),
]

PRIOR = [
    ("md", """\
# 02: what the GRF prior buys

A synthetic field of Markov chains on a 16 x 16 grid of 1-unit cells, with known a11 and a22:
a free background, an occupied block and a dynamic block. Every cell's chain runs for 40 loops;
the columns are observed in fewer and fewer loops from left to right, and the two rightmost
columns never. We compare per-cell EM (`solver="independent"`, the closed-form Baum-Welch of
eqs 18-19, what plain HMM grids do) with EM under the GRF prior (`solver="em"`, Section 4.1),
then look at the prior's two parameters and at the GP prediction variance of unobserved cells."""),
    ("code", SETUP + '''
from torchmap.inference.fit import fit_map
from torchmap.model.grid import Grid
from torchmap.pipeline import figures

# Inline figures; selected after the imports because importing torchmap.pipeline.figures selects Agg.
%matplotlib inline

rng = np.random.default_rng(0)
H, W, T = 16, 16, 40
grid = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(H, W))
a11 = np.full((H, W), 0.3)   # free background: leaves "occupied" fast
a22 = np.full((H, W), 0.98)  # and stays free
a11[3:8, 2:9], a22[3:8, 2:9] = 0.98, 0.3    # an occupied block
a11[9:14, 5:13], a22[9:14, 5:13] = 0.7, 0.7  # a dynamic block, switching every ~3 loops

# The true chains, state True = occupied, started from the stationary distribution (eq 6).
occ = np.zeros((T, H, W), dtype=bool)
occ[0] = rng.random((H, W)) < (1 - a22) / (2 - a11 - a22)
for t in range(1, T):  # a loop over time steps, all cells at once
    stay = np.where(occ[t - 1], a11, a22)
    occ[t] = np.where(rng.random((H, W)) < stay, occ[t - 1], ~occ[t - 1])

# Loops in which each column is observed: 40, 40, 40, 40, 12, 12, 12, 12, 4, 4, 4, 4, 2, 2, 0, 0.
n_seen = np.repeat([40, 12, 4, 2, 0], [4, 4, 4, 2, 2])
rank = rng.random((T, H, W)).argsort(axis=0).argsort(axis=0)  # a random order of the loops per cell
seen = rank < n_seen[None, None, :]
# A reading is right 90 % of the time; L = +-log(0.9/0.1) like a weak beam, 0 where not seen.
correct = rng.random((T, H, W)) < 0.9
L = torch.tensor(np.where(seen, np.where(occ == correct, 1.0, -1.0) * math.log(9.0), 0.0))
print("observed cells:", int(seen.any(0).sum()), "of", H * W)'''),
    ("md", """\
## Per-cell EM against GRF EM

Both solvers see the same log-odds. Where a cell was observed in all 40 loops both do well;
with 2 to 4 observations per-cell EM has almost nothing to go on (its estimates jump to 0 or 1),
while the GRF borrows strength from the neighbours."""),
    ("code", '''\
independent = fit_map(L, grid, solver="independent")
with_prior = fit_map(L, grid, solver="em", lengthscale=3.0, variance=25.0, max_iter=40)

fig, axes = plt.subplots(1, 3, figsize=(16, 4))
figures.plot_probability_map(axes[0], a11, grid, title="true a11", label="a11", unit="cells")
figures.plot_probability_map(axes[1], independent.a11.numpy(), grid, title="per-cell EM a11", label="a11", unit="cells")
figures.plot_probability_map(axes[2], with_prior.a11.numpy(), grid, title="GRF EM a11", label="a11", unit="cells")

groups = [(40, "40 loops"), (12, "12 loops"), (4, "4 loops"), (2, "2 loops")]
rows = []
for n, name in groups:
    cols = n_seen == n
    for label, dm in (("per-cell EM", independent), ("GRF EM", with_prior)):
        err = 0.5 * (np.abs(dm.a11.numpy() - a11)[:, cols].mean() + np.abs(dm.a22.numpy() - a22)[:, cols].mean())
        rows.append((name, label, err))
fig, ax = plt.subplots(figsize=(7, 3.5))
width = 0.38
for k, label in enumerate(("per-cell EM", "GRF EM")):
    errs = [r[2] for r in rows if r[1] == label]
    ax.bar(np.arange(len(groups)) + (k - 0.5) * width, errs, width, label=label)
ax.set_xticks(np.arange(len(groups)), [g[1] for g in groups])
ax.set_ylabel("mean |a - a_true| (a11 and a22)")
ax.set_xlabel("loops in which the cell was observed")
ax.legend()
for r in rows:
    print(f"{r[0]:>9}  {r[1]:<12} {r[2]:.3f}")'''),
    ("md", """\
## Length-scale and variance

The OU kernel K(c, c') = sigma_f^2 exp(-|c - c'| / l) (eq 38) says how far a cell's neighbours
inform it (l) and how far the logits may stray from the prior mean (sigma_f^2). A short l makes
the GRF close to per-cell EM; a long one smooths across the block edges. A small variance pulls
every cell to the prior mean (a11 = 0.9, a22 = 0.99)."""),
    ("code", '''\
settings = [(1.0, 25.0), (10.0, 25.0), (3.0, 1.0), (3.0, 100.0)]
fig, axes = plt.subplots(1, len(settings), figsize=(18, 3.8))
for ax, (lengthscale, variance) in zip(axes, settings):
    dm = fit_map(L, grid, solver="em", lengthscale=lengthscale, variance=variance, max_iter=25)
    err = np.abs(dm.a11.numpy() - a11)[:, n_seen > 0].mean()
    figures.plot_probability_map(ax, dm.a11.numpy(), grid, label="a11",
                               title=f"l = {lengthscale:g}, var = {variance:g}: err {err:.3f}", unit="cells")'''),
    ("md", """\
## Prediction variance against distance to observed space

Never-observed cells get the GP's noise-free predictive variance (eq 67), stored in
`DynamicMap.logit_variance`. It grows with the distance d to the nearest observed cell. Given
only that nearest cell, the OU kernel's variance would be sigma_f^2 (1 - exp(-2 d / l));
conditioning on more cells can only lower it, so that curve is an upper bound, and
sigma_f^2 = 25 is the limit far away."""),
    ("code", '''\
observed = with_prior.observed.numpy().reshape(-1)
centres = grid.centers().numpy()
d = np.linalg.norm(centres[~observed, None, :] - centres[None, observed, :], axis=-1).min(axis=1)
var = with_prior.logit_variance[0].numpy().reshape(-1)[~observed]
dd = np.linspace(0, d.max() * 1.1, 100)
fig, ax = plt.subplots(figsize=(7, 4))
ax.scatter(d, var, s=12, label="unobserved cells")
ax.plot(dd, 25.0 * (1 - np.exp(-2 * dd / 3.0)), color="k", label="nearest cell alone: 25 (1 - exp(-2d/l))")
ax.axhline(25.0, color="0.5", ls=":", label="prior variance")
ax.set_xlabel("distance to the nearest observed cell [cells]")
ax.set_ylabel("predictive variance of logit a11")
ax.legend(fontsize="small")
print("observed cells have variance 0:", bool((with_prior.logit_variance[0].numpy().reshape(-1)[observed] == 0).all()))
print("bound holds:", bool(np.all(var <= 25.0 * (1 - np.exp(-2 * d / 3.0)) + 1e-9)))'''),
]

LIDAR = [
    ("md", """\
# 03: a dynamic map from a real lidar log

A CARMEN log (`data/carmen/fhw-corrected.log.gz`, the FHW museum from the Radish data set, 488
scans of 180 beams with SLAM-corrected poses) through the same estimator: one log-odds grid per
120 s window (`torchmap.readers.carmen`, the beam model of `torchmap.sensing.beam`), the GRF-HMM fit
(`torchmap.inference.fit`), and the held-out test of `torchmap.evaluation.heldout`: every later window is
predicted from the windows before it only and scored on its own confident cells, against a static
occupancy grid and the per-cell HMM. Coarse settings (0.5 m cells, every 4th beam, short fits)
keep it under a minute; `python -m torchmap.fit --config configs/carmen.toml` runs the full one."""),
    ("code", SETUP + '''
from pathlib import Path

from torchmap.evaluation.heldout import heldout_evaluation
from torchmap.pipeline.figures import plot_heldout_logloss
from torchmap.inference.fit import fit_map
from torchmap.pipeline import figures
from torchmap.readers.carmen import read_carmen
from torchmap.readers.steps import window_indices
from torchmap.sensing.scan_evidence import build_window_grids, grid_for_scans, lidar_beam_model

log = Path("..") / "data" / "carmen" / "fhw-corrected.log.gz"
scans, counts = read_carmen(log)
print(f"{scans.pose.shape[0]} scans of {scans.ranges.shape[1]} beams; malformed lines: {counts}")
fig, ax = plt.subplots(figsize=(4, 6))
ax.plot(scans.pose[:, 0], scans.pose[:, 1], lw=0.8)
ax.set_aspect("equal"); ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.set_title("corrected laser poses");'''),
    ("md", """\
## One log-odds grid per window

Readings at or beyond the 15 m modelling range are free rays with no hit. Each window is one
time step of every cell's Markov chain; a window that does not see a cell leaves L = 0."""),
    ("code", '''\
windows = window_indices(scans.t, window=120.0)
grid = grid_for_scans(scans, resolution=0.5, margin=15.0)
model = lidar_beam_model()
L, stats = build_window_grids(scans, windows, grid, model, beam_step=4)
print(f"{L.shape[0]} windows on a {grid.shape} grid of {grid.resolution} m; "
      f"cells observed at least once: {int((L != 0).any(0).sum())}")
fig, axes = plt.subplots(1, 2, figsize=(8, 5))
for ax, t in zip(axes, (0, L.shape[0] // 2)):
    lim = float(L[t].abs().max()) or 1.0
    ax.imshow(L[t].numpy(), origin="lower", extent=grid.extent, cmap="RdBu_r", vmin=-lim, vmax=lim)
    ax.set_title(f"window {t}: log-odds")'''),
    ("md", """\
## The map of dynamics

The GRF prior has a 1 m length-scale; prior means 0.5 / 0.5 (docs/design.md "Prior means" says why not the
paper's 0.9 / 0.99)."""),
    ("code", '''\
dm = fit_map(L, grid, solver="map", lengthscale=1.0, variance=25.0, mean_a11=0.5, mean_a22=0.5, max_iter=40)
observed = dm.observed.numpy()
fig, axes = plt.subplots(1, 3, figsize=(13, 5))
figures.plot_probability_map(axes[0], dm.stationary().numpy(), grid, hide=~observed, title="stationary occupancy", label="P(occupied)", unit="m")
figures.plot_class_map(axes[1], dm.classify().numpy(), grid, title="classes", unit="m")
figures.plot_expected_duration(axes[2], dm.expected_duration().numpy(), grid, log=True, unit="m")
print(f"{dm.meta['iterations']} LBFGS iterations; {int(observed.sum())} observed cells")'''),
    ("md", """\
## Held-out prediction

Parameters are fitted on the first half of the windows; each later window is predicted from
the windows before it (forward filtering, one transition) and scored on its cells with
|L| > 2. Lower log-loss is better."""),
    ("code", '''\
res = heldout_evaluation(L, grid, fit_kwargs={"lengthscale": 1.0, "mean_a11": 0.5, "mean_a22": 0.5, "max_iter": 30},
                         grf_solver="map", predictor="bma")
for name, score in res["heldout"].items():
    print(f"{name:12s} AUC {score['auc']:.3f}  log-loss {score['logloss']:.3f}  Brier {score['brier']:.3f}  n {score['n']}")
fig, ax = plt.subplots(figsize=(7, 4))
plot_heldout_logloss(ax, res["per_window"]);'''),
]


def build(cells) -> nbformat.NotebookNode:
    nb = new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    nb.cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src) for kind, src in cells]
    for k, cell in enumerate(nb.cells):
        cell["id"] = f"cell-{k:02d}"  # stable ids keep the stored JSON diff-free between builds
    return nb


NOTEBOOKS = {"01_pipeline.ipynb": PIPELINE, "02_prior.ipynb": PRIOR, "03_lidar.ipynb": LIDAR}


def main() -> None:
    out = ROOT / "notebooks"
    out.mkdir(exist_ok=True)
    for name, cells in NOTEBOOKS.items():
        nb = build(cells)
        nbformat.validate(nb)
        nbformat.write(nb, out / name)
        print(out / name)


if __name__ == "__main__":
    main()
