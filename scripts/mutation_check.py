"""Mutation check: does the test suite catch plausible one-line bugs?

Each mutation in ``MUTATIONS`` names a file, an exact piece of its text (which must occur
exactly once), the text to put in its place, and the test files that should fail ("kill" it).
The repository's working tree (tracked files and untracked files git does not ignore) is copied
once to a temporary folder; there each mutation is applied on its own, its test files run with
``python -m pytest -q -x`` under a timeout, and the file is restored before the next one. The
working tree itself is never touched.

Before the mutations, every test file the selection names runs once unmutated (the baseline):
a mutation whose test files already fail unmutated is reported as ``baseline-fails`` rather
than counted as killed. ``--no-baseline`` skips that step.

Results: ``killed`` (a test failed or errored, or the run timed out), ``survived`` (every
test passed: the suite misses this bug), ``invalid`` (the original text is not in the file
exactly once, or the mutated file does not compile: the list needs updating), ``error``
(pytest collected no test, or some other runner failure), ``baseline-fails``.

Usage::

    python scripts/mutation_check.py                 # every mutation
    python scripts/mutation_check.py --list          # names, files, test files
    python scripts/mutation_check.py --only hmm-a22-swap --only 'export-*'
    python scripts/mutation_check.py --json runs/mutations.json

Exit status: 1 if any mutation survived, 2 if none survived but some are invalid, errored or
have a failing baseline, 0 when every selected mutation was killed.

Last runs (2-core development machine, other jobs beside it): all 77 mutations of commit 26045df,
"70 killed, 0 survived, 7 invalid, 0 error, 0 baseline-fails of 77 in 759 s" (the 7 targeted code
that had been rewritten); those 7, retargeted, one new float32 one and the eight ``fft-*`` at
commit ffaa344: "16 killed, 0 survived, 0 invalid, 0 error, 0 baseline-fails of 16 in 214 s". Too
long for every CI run at present; run it by hand after changing a listed module or its tests.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    """One plausible one-line bug.

    Attributes:
        name: short unique id (``--only`` takes it or a glob of it)
        file: path relative to the repository root
        original: exact text in the file (must occur exactly once)
        mutated: the text that replaces it
        tests: test files (relative to the root) that should fail with the mutation
        kind: what sort of bug it stands for (sign, states, time, frame, unit, ...)
        note: why it is plausible / what it breaks
    """

    name: str
    file: str
    original: str
    mutated: str
    tests: tuple[str, ...]
    kind: str
    note: str = ""


def M(name, file, original, mutated, tests, kind, note=""):  # noqa: N802 - a compact table below
    return Mutation(name, file, original, mutated, tuple(tests) if not isinstance(tests, str) else (tests,), kind, note)


# --------------------------------------------------------------------------------------
# The curated list
# --------------------------------------------------------------------------------------
MUTATIONS: list[Mutation] = [
    # --- estimators and recorder: states, frames, precision, durability -------------------
    M("hmm-a22-swap", "torchmap/model/hmm.py",
      "xi[..., 1, 1] / safe[..., 1]", "xi[..., 1, 0] / safe[..., 1]",
      "tests/test_hmm.py", "states", "a22 from the free->occupied count: gives 1 - a22"),
    M("hmm-fallback-row", "torchmap/model/hmm.py",
      "a22 = torch.where(row[..., 1] > 0", "a22 = torch.where(row[..., 0] > 0",
      "tests/test_hmm.py", "states", "the zero-row fallback of a22 tested on the occupied row"),
    M("step-evidence-sample-root-transpose", "torchmap/sensing/step_evidence.py",
      "z @ root.transpose(-1, -2)", "z @ root",
      "tests/test_step_evidence.py", "frame", "sampled pose points with covariance diag(eig) instead of cov"),
    M("fft-float32-spectrum", "torchmap/prior/fft.py",
      "self._sqrt_lam = lam.sqrt().to(dtype)",
      "self._sqrt_lam = (lam.sqrt() * (1 + 2e-4 * (dtype == torch.float32))).to(dtype)",
      "tests/test_fft.py", "precision", "a 2e-4 relative error in the float32 spectrum"),
    M("record-no-periodic-fsync", "torchmap/readers/record.py",
      "                os.fsync(fh.fileno())\n", "                pass\n",
      "tests/test_record.py", "durability", "no fsync while data flows (a power cut loses everything)"),
    M("record-no-final-fsync", "torchmap/readers/record.py",
      "        os.fsync(fh.fileno())\n        fh.close()", "        fh.close()",
      "tests/test_record.py", "durability", "the tail after the last periodic fsync is never synced"),
    # --- readers/record.py ----------------------------------------------------------------
    M("record-fsync-interval-unit", "torchmap/readers/record.py",
      "if unsynced and now - last_sync >= fsync_interval:", "if unsynced and now - last_sync >= 10 * fsync_interval:",
      "tests/test_record.py", "unit", "fsync_interval read in tenths of the stated unit"),
    M("record-drops-short-write-tail", "torchmap/readers/record.py",
      "        view = view[n:]", "        view = view[len(view):]",
      "tests/test_record.py", "off-by-one", "a short write's remainder dropped"),
    # --- model/forward_backward.c: the compiled E-step on scaled emissions ---------------
    M("native-q-states-swapped", "torchmap/model/forward_backward.c",
      "Q0 = TM_SEL(V, VI, m_, a_, ONE); Q1 = TM_SEL(V, VI, m_, ONE, a_);",
      "Q0 = TM_SEL(V, VI, m_, ONE, a_); Q1 = TM_SEL(V, VI, m_, a_, ONE);",
      "tests/test_native.py", "states", "the ratio's sign read the wrong way round"),
    M("native-rescale-count-sign", "torchmap/model/forward_backward.c",
      "cnt -= low; x0 *= f; x1 *= f;", "cnt += low; x0 *= f; x1 *= f;",
      "tests/test_native.py", "sign", "the 2^300 lifts added to the log-likelihood instead of removed"),
    M("native-backward-not-lifted", "torchmap/model/forward_backward.c",
      "c0 > c1, c0, c1) < tiny, lift, one); \\\n    b0 = c0 * f; b1 = c1 * f;",
      "c0 > c1, c0, c1) < tiny, lift, one); \\\n    b0 = c0; b1 = c1;",
      "tests/test_native.py", "unit", "float64 backward messages never rescaled: underflow on long chains"),
    M("native-f32-backward-not-rescaled", "torchmap/model/forward_backward.c",
      "<< 23);                                             \\\n    b0 = c0 * f; b1 = c1 * f;",
      "<< 23);                                             \\\n    b0 = c0; b1 = c1;",
      "tests/test_native.py", "unit", "float32 backward messages never rescaled: underflow in a few hundred steps"),
    M("native-xi-unnormalised", "torchmap/model/forward_backward.c",
      "X00 += t00 * iz; X01 += t01 * iz;", "X00 += t00; X01 += t01 * iz;",
      "tests/test_native.py", "unit", "one xi term summed without its step's normaliser"),
    # --- model/hmm.py (stable public functions) -------------------------------------------
    M("hmm-emission-states-swapped", "torchmap/model/hmm.py",
      "return torch.stack([F.logsigmoid(log_odds), F.logsigmoid(-log_odds)], dim=-1)",
      "return torch.stack([F.logsigmoid(-log_odds), F.logsigmoid(log_odds)], dim=-1)",
      "tests/test_hmm.py", "states", "positive log-odds read as evidence for 'free'"),
    # --- prior/fft.py, prior/variance.py --------------------------------------------------
    M("fft-no-wrap", "torchmap/prior/fft.py",
      "dy = torch.minimum(a, P - a) * r", "dy = a * r",
      "tests/test_fft.py", "frame", "row offsets not wrapped on the torus"),
    M("fft-restrict-off-by-one", "torchmap/prior/fft.py",
      "return z[..., :H, :W].reshape(*z.shape[:-2], H * W)", "return z[..., 1:H + 1, :W].reshape(*z.shape[:-2], H * W)",
      "tests/test_fft.py", "off-by-one", "the grid read one torus row off"),
    M("fft-cg-residual-sign", "torchmap/prior/fft.py",
      "r = r - alpha * Ap", "r = r + alpha * Ap",
      "tests/test_fft.py", "sign", "conjugate-gradient residual update"),
    M("variance-pathwise-sign", "torchmap/prior/variance.py",
      "d = f - prior.cov_matvec(cg.solution, cells_I, None)", "d = f + prior.cov_matvec(cg.solution, cells_I, None)",
      "tests/test_variance.py", "sign", "pathwise conditioning adds the correction"),
    # --- prior/kernel.py, prior/dense.py --------------------------------------------------
    M("kernel-lengthscale-unit", "torchmap/prior/kernel.py",
      "return self.variance * torch.exp(-d / self.lengthscale)", "return self.variance * torch.exp(-d / (2 * self.lengthscale))",
      "tests/test_kernel.py", "unit", "OU kernel with twice the length-scale"),
    M("kernel-predictive-variance-sign", "torchmap/prior/kernel.py",
      "variances.append(kernel.variance - (v * v).sum(dim=0))", "variances.append(kernel.variance + (v * v).sum(dim=0))",
      "tests/test_kernel.py", "sign", "eq 67's explained variance added"),
    M("dense-whiten-upper", "torchmap/prior/dense.py",
      "return torch.linalg.solve_triangular(self.chol, r, upper=False).squeeze(-1)",
      "return torch.linalg.solve_triangular(self.chol.transpose(-1, -2), r, upper=True).squeeze(-1)",
      "tests/test_dense.py", "frame", "whitening by L^-T instead of L^-1"),
    # --- model/dynmap.py (stationary occupancy, Table 2 edges) ----------------------------
    M("dynmap-stationary-states-swapped", "torchmap/model/dynmap.py",
      "g1 = torch.exp(ll22 - torch.logaddexp(ll11, ll22))", "g1 = torch.exp(ll11 - torch.logaddexp(ll11, ll22))",
      "tests/test_dynmap.py", "states", "G1 = (1 - a11) / (2 - a11 - a22): the free share"),
    M("dynmap-table2-free-edge", "torchmap/model/dynmap.py",
      "free = (a11 < t.free_a11_below) & (a22 > t.free_a22_above)", "free = (a11 <= t.free_a11_below) & (a22 > t.free_a22_above)",
      "tests/test_dynmap.py", "edge", "Table 2's strict inequality made inclusive"),
    M("dynmap-table2-unknown-edge", "torchmap/model/dynmap.py",
      "unk = (a11 > t.unknown_low) & (a11 < t.unknown_high)", "unk = (a11 >= t.unknown_low) & (a11 < t.unknown_high)",
      "tests/test_dynmap.py", "edge", "the unknown box closed on one side"),
    M("dynmap-table2-rule-order", "torchmap/model/dynmap.py",
      "    labels[ld] = LOW_DYNAMIC\n    labels[occ] = OCCUPIED\n",
      "    labels[occ] = OCCUPIED\n    labels[ld] = LOW_DYNAMIC\n",
      "tests/test_dynmap.py", "order", "low dynamic wins over occupied (rule order of Table 2)"),
    M("dynmap-duration-term", "torchmap/model/dynmap.py",
      "log_e = torch.logaddexp(2 * ll11, 2 * ll22) - ll11 - ll22 - torch.logaddexp(ll11, ll22)",
      "log_e = torch.logaddexp(2 * ll11, 2 * ll22) - ll11 - ll22",
      "tests/test_dynmap.py", "formula", "eq 4 without the normalising stationary weights"),
    # --- evaluation/metrics.py ------------------------------------------------------------
    M("metrics-false-counts-transposed", "torchmap/evaluation/metrics.py",
      'out[f"F{letter}"] = int(matrix[:, code].sum() - matrix[code, code])',
      'out[f"F{letter}"] = int(matrix[code, :].sum() - matrix[code, code])',
      "tests/test_metrics.py", "frame", "false positives counted over the truth row"),
    M("metrics-observation-counts-swapped", "torchmap/evaluation/metrics.py",
      "return (L < 0).sum(dim=0).to(torch.int64), (L > 0).sum(dim=0).to(torch.int64)",
      "return (L > 0).sum(dim=0).to(torch.int64), (L < 0).sum(dim=0).to(torch.int64)",
      "tests/test_metrics.py", "states", "free and occupied observation counts swapped"),
    M("metrics-identifiable-absent", "torchmap/evaluation/metrics.py",
      "return torch.where(truth == 0, seen.any(0), (seen & occ).any(0))",
      "return torch.where(truth == 0, seen.any(0), (seen & ~occ).any(0))",
      "tests/test_metrics.py", "states", "object cells identifiable when seen while absent"),
    M("metrics-trace-dq22-count", "torchmap/evaluation/metrics.py",
      'rows["dq_da22"].append(xi[:, 1, 1] / a22 - xi[:, 1, 0] / torch.sigmoid(-l22))',
      'rows["dq_da22"].append(xi[:, 1, 1] / a22 - xi[:, 0, 1] / torch.sigmoid(-l22))',
      "tests/test_metrics.py", "states", "dQ/da22 with the occupied->free count"),
    # --- poses/motion.py ------------------------------------------------------------------
    M("motion-turn-sign", "torchmap/poses/motion.py",
      "dphi = (v_right - v_left) * dt / wheel_base", "dphi = (v_left - v_right) * dt / wheel_base",
      "tests/test_motion.py", "sides", "left and right wheels swapped in the turn rate"),
    M("motion-mid-heading", "torchmap/poses/motion.py",
      "half = 0.5 * dphi", "half = dphi",
      "tests/test_motion.py", "formula", "chord along the end heading instead of the mid heading"),
    M("motion-delta-sign", "torchmap/poses/motion.py",
      "dx = delta[..., 0] - chord_p * torch.sin(mid_p) * two_sin", "dx = delta[..., 0] + chord_p * torch.sin(mid_p) * two_sin",
      "tests/test_motion.py", "sign", "difference form of cos(a + e) - cos(a)"),
    M("motion-noise-time", "torchmap/poses/motion.py",
      "noise = noise.expand(*batch, K, 3)", "noise = noise.roll(1, dims=-2).expand(*batch, K, 3)",
      "tests/test_motion.py", "time", "process noise of the previous step"),
    M("motion-wrap-interval", "torchmap/poses/motion.py",
      "return math.pi - torch.remainder(math.pi - angle, 2.0 * math.pi)",
      "return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi",
      "tests/test_motion.py", "edge", "wrap to [-pi, pi) instead of (-pi, pi]"),
    # --- poses/sigma.py -------------------------------------------------------------------
    M("sigma-wc0-beta-sign", "torchmap/poses/sigma.py",
      "wc[0] = wm[0] + 1.0 - alpha**2 + beta", "wc[0] = wm[0] + 1.0 - alpha**2 - beta",
      "tests/test_sigma.py", "sign", "eq 84's central covariance weight"),
    M("sigma-root-rows", "torchmap/poses/sigma.py",
      "cols = root.transpose(-1, -2)  # (..., n, n), row i is S_i", "cols = root  # (..., n, n), row i is S_i",
      "tests/test_sigma.py", "frame", "rows of the Cholesky factor used as its columns"),
    M("sigma-moments-cross-sign", "torchmap/poses/sigma.py",
      "cov = cov - m.unsqueeze(-1) * c.unsqueeze(-2) - c.unsqueeze(-1) * m.unsqueeze(-2)",
      "cov = cov + m.unsqueeze(-1) * c.unsqueeze(-2) - c.unsqueeze(-1) * m.unsqueeze(-2)",
      "tests/test_sigma.py", "sign", "covariance about the wrong centre"),
    M("sigma-no-heading-wrap", "torchmap/poses/sigma.py",
      "out[..., idx] = wrap_angle(d[..., idx])", "out[..., idx] = d[..., idx]",
      "tests/test_sigma.py", "frame", "heading residuals not wrapped across +-pi"),
    # --- poses/smoother.py ----------------------------------------------------------------
    M("smoother-no-process-noise", "torchmap/poses/smoother.py",
      "cov = torch.where(live[..., None], c + R, cov)", "cov = torch.where(live[..., None], c, cov)",
      "tests/test_smoother.py", "formula", "the predicted covariance without R (eq 85 as printed)"),
    M("smoother-innovation-sign", "torchmap/poses/smoother.py",
      "innovation = z1 - predicted_mark", "innovation = predicted_mark - z1",
      "tests/test_smoother.py", "sign", "loop closure pushes the poses the wrong way"),
    M("smoother-no-mark-noise", "torchmap/poses/smoother.py",
      "P_z = z_spread[rows, n_steps] + Q", "P_z = z_spread[rows, n_steps]",
      "tests/test_smoother.py", "formula", "the mark treated as noise-free"),
    M("smoother-posterior-cov-sign", "torchmap/poses/smoother.py",
      "cov = prior_cov - gain @ P_z.unsqueeze(1) @ gain.transpose(-1, -2)  # eq 96",
      "cov = prior_cov + gain @ P_z.unsqueeze(1) @ gain.transpose(-1, -2)  # eq 96",
      "tests/test_smoother.py", "sign", "eq 96 adds the explained covariance"),
    M("smoother-body-offset-inverse-rotation", "torchmap/poses/smoother.py",
      "return torch.stack([o_xy[0] * c - o_xy[1] * s, o_xy[0] * s + o_xy[1] * c], dim=-1)",
      "return torch.stack([o_xy[0] * c + o_xy[1] * s, -o_xy[0] * s + o_xy[1] * c], dim=-1)",
      "tests/test_smoother.py", "frame", "body-frame mark offset rotated by -phi"),
    M("smoother-backward-time", "torchmap/poses/smoother.py",
      "cm, dm = diff_drive_step_delta(c[:a, : j + 1], d[:a, : j + 1], u_s[:a, j, None], dt_s[:a, j, None], wheel_base)",
      "cm, dm = diff_drive_step_delta(c[:a, : j + 1], d[:a, : j + 1], u_s[:a, j - 1, None], dt_s[:a, j, None], wheel_base)",
      "tests/test_smoother.py", "time", "the backward pass drives step j with control j - 1"),
    # --- sensing/beam.py (traversal, sensor model, geometry) ------------------------------
    M("beam-crossing-line-down", "torchmap/sensing/beam.py",
      "line = c0[:, None] + torch.where(step[:, None] > 0, k[None, :], 1 - k[None, :])",
      "line = c0[:, None] + torch.where(step[:, None] > 0, k[None, :], -k[None, :])",
      "tests/test_beam.py", "off-by-one", "moving down, the next line is the cell's own lower line"),
    M("beam-corner-tie-rule", "torchmap/sensing/beam.py",
      "pos_x = kx + torch.searchsorted(ty, tx, right=False)  # (B, Kx)",
      "pos_x = kx + torch.searchsorted(ty, tx, right=True)  # (B, Kx)",
      "tests/test_beam.py", "edge", "corner ties no longer go to the x step first"),
    M("beam-pass-log-odds-states", "torchmap/sensing/beam.py",
      "return math.log(self.p_occ_pass) - math.log(self.p_free_pass)",
      "return math.log(self.p_free_pass) - math.log(self.p_occ_pass)",
      "tests/test_beam.py", "states", "a passed cell counted as evidence of occupancy"),
    M("beam-max-range-edge", "torchmap/sensing/beam.py",
      "no_return = valid & (z >= self.max_range)  # includes +inf", "no_return = valid & (z > self.max_range)  # includes +inf",
      "tests/test_beam.py", "edge", "a reading of exactly max_range counted as a hit"),
    M("beam-compose-frame", "torchmap/sensing/beam.py",
      "x = a[..., 0] + c * b[..., 0] - s * b[..., 1]", "x = a[..., 0] + c * b[..., 0] + s * b[..., 1]",
      "tests/test_beam.py", "frame", "sensor mount rotated by the wrong sign"),
    M("beam-ir-pair-sides", "torchmap/sensing/beam.py",
      "mounts = torch.tensor([[fx, fy, angle], [fx, fy, -angle]], dtype=torch.float64)",
      "mounts = torch.tensor([[fx, fy, -angle], [fx, fy, angle]], dtype=torch.float64)",
      "tests/test_beam.py", "sides", "left and right IR sensors swapped"),
    # --- readers/telemetry.py -------------------------------------------------------------
    M("telemetry-wheels-swapped", "torchmap/readers/telemetry.py",
      "speed = (int(vl_b) / vscale, int(vr_b) / vscale)", "speed = (int(vr_b) / vscale, int(vl_b) / vscale)",
      "tests/test_telemetry.py", "sides", "decoded left and right wheel speeds swapped"),
    M("telemetry-time-unit", "torchmap/readers/telemetry.py",
      "t=t_ms / 1000.0,", "t=t_ms / 100.0,",
      "tests/test_telemetry.py", "unit", "milliseconds read as centiseconds"),
    M("telemetry-lost-off-by-one", "torchmap/readers/telemetry.py",
      'self.counts["lost"] += seq - self._last_released - 1', 'self.counts["lost"] += seq - self._last_released',
      "tests/test_telemetry.py", "off-by-one", "a gap counted one sample too long"),
    M("telemetry-seq-no-unwrap", "torchmap/readers/telemetry.py",
      "d = (wseq - rws + SEQ_MODULUS // 2) % SEQ_MODULUS - SEQ_MODULUS // 2", "d = wseq - rws",
      "tests/test_telemetry.py", "wrap", "the uint16 sequence number never unwrapped"),
    # --- pipeline/export.py ---------------------------------------------------------------
    M("export-no-row-flip", "torchmap/pipeline/export.py",
      "return header.encode(\"ascii\") + np.ascontiguousarray(px[::-1]).tobytes()",
      "return header.encode(\"ascii\") + np.ascontiguousarray(px).tobytes()",
      "tests/test_export.py", "frame", "image's first row is the smallest y"),
    M("export-cm-unit", "torchmap/pipeline/export.py",
      'UNIT_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001}', 'UNIT_TO_METRES = {"m": 1.0, "cm": 0.1, "mm": 0.001}',
      "tests/test_export.py", "unit", "centimetres converted as decimetres"),
    M("export-origin-swapped", "torchmap/pipeline/export.py",
      "origin_m = (grid.origin[0] * scale, grid.origin[1] * scale)", "origin_m = (grid.origin[1] * scale, grid.origin[0] * scale)",
      "tests/test_export.py", "frame", "origin (x, y) written as (y, x)"),
    M("export-trinary-states-swapped", "torchmap/pipeline/export.py",
      "px[p > occupied_thresh] = TRINARY_OCCUPIED", "px[p > occupied_thresh] = TRINARY_FREE",
      "tests/test_export.py", "states", "occupied cells written as free"),
    M("export-scale-sign", "torchmap/pipeline/export.py",
      "px = np.rint(255.0 * (1.0 - p)).astype(np.uint8)", "px = np.rint(255.0 * p).astype(np.uint8)",
      "tests/test_export.py", "sign", "scale mode without map_server's negation"),
    M("export-duration-log-base", "torchmap/pipeline/export.py",
      "frac = np.log10(np.maximum(d, 1.0)) / math.log10(duration_max)",
      "frac = np.log(np.maximum(d, 1.0)) / math.log10(duration_max)",
      "tests/test_export.py", "unit", "natural log over a decimal log"),
    M("export-duration-max-ignored", "torchmap/pipeline/export.py",
      "px = encode_duration(dynmap.expected_duration(), known, duration_max=duration_max)",
      "px = encode_duration(dynmap.expected_duration(), known)",
      "tests/test_export.py", "wiring", "--duration-max never reaches the layer"),
    M("export-pgm-header-transposed", "torchmap/pipeline/export.py",
      'header = "P5\\n" + "".join(f"# {c}\\n" for c in comments) + f"{W} {H}\\n255\\n"',
      'header = "P5\\n" + "".join(f"# {c}\\n" for c in comments) + f"{H} {W}\\n255\\n"',
      "tests/test_export.py", "frame", "PGM width and height swapped"),
    # --- cli/plot.py ----------------------------------------------------------------------
    M("plot-list-needs-run", "torchmap/cli/plot.py",
      'p.add_argument("run_dir", metavar="RUN_DIR", nargs="?", default=None,',
      'p.add_argument("run_dir", metavar="RUN_DIR",',
      "tests/test_plot.py", "wiring", "--list refused without a run directory"),
]

# --------------------------------------------------------------------------------------
# Pipeline-level mutations (the robot sources' wiring in torchmap/sources/robot.py: sensor
# sides, forward-predicted instead of smoothed poses; the sign of an angle, a unit), killed by
# the end-to-end accuracy tests (tests/test_e2e.py). The "fit-" names are the fit pipeline's
# wiring.
# --------------------------------------------------------------------------------------
PIPELINE_MUTATIONS: list[Mutation] = [
    M("fit-sensor-sides", "torchmap/sources/robot.py",
      "ScanLayout.ir_pair(angle=math.radians(cfg.robot.ir_angle_deg)",
      "ScanLayout.ir_pair(angle=-math.radians(cfg.robot.ir_angle_deg)",
      "tests/test_e2e.py", "sides", "the two IR sensors swapped"),
    M("fit-predicted-poses", "torchmap/sources/robot.py",
      "return (res, obs.z_end) if full else (res.mean, res.cov)",
      "return (res, obs.z_end) if full else (res.prior_mean, res.prior_cov)",
      "tests/test_e2e.py", "wiring", "forward-predicted instead of loop-closed poses"),
    M("markmodel-lag-sign", "torchmap/poses/markmodel.py",
      "return 0.5 * step, step * step / 12.0", "return -0.5 * step, step * step / 12.0",
      "tests/test_markmodel.py", "sign", "the detection lag put behind the mark"),
    M("align-endpoint-sign", "torchmap/poses/align.py",
      "ex, ey = sx + z * torch.cos(th), sy + z * torch.sin(th)", "ex, ey = sx + z * torch.cos(th), sy - z * torch.sin(th)",
      "tests/test_align.py", "frame", "beam end points mirrored"),
    M("align-distance-gradient", "torchmap/poses/align.py",
      "d2 = gv * gv / (gdx * gdx + gdy * gdy + 1e-12)", "d2 = gv * gv",
      "tests/test_align.py", "unit", "distance to the surface without the field's slope"),
    M("posterior-cavity-is-smoothed", "torchmap/model/hmm.py",
      "            c0, c1 = p0 + b0, p1 + b1\n",
      "            c0, c1 = p0 + b0 + e0[0], p1 + b1 + e1[0]\n",
      "tests/test_hmm.py", "time", "leave-one-out that keeps the step's own evidence (t = 0)"),
    # from the review of the evidence and emission code
    M("beam-entries-unsorted", "torchmap/sensing/beam.py",
      "merged = torch.sort(torch.cat([tx, ty], dim=1), dim=1).values", "merged = torch.cat([tx, ty], dim=1)",
      "tests/test_beam.py", "order", "x and y crossings not merged in traversal order"),
    M("beam-entries-clamped-start", "torchmap/sensing/beam.py",
      "entry[:, 0] = torch.maximum(_clamped_entry(gx0, gx1, grid.W), _clamped_entry(gy0, gy1, grid.H))",
      "entry[:, 0] = 0.0", "tests/test_step_evidence.py", "frame", "a start outside the grid entered at 0"),
    M("step-evidence-no-return-hit", "torchmap/sensing/step_evidence.py",
      "hit_slot = torch.where(ray_hit[a:b], gap.argmin(dim=1), n_events + 1)",
      "hit_slot = torch.where(ray_hit[a:b], gap.argmin(dim=1), n_events)",
      "tests/test_step_evidence.py", "states", "a no-return beam's end cell counted as hit"),
    M("step-evidence-pass-includes-hit", "torchmap/sensing/step_evidence.py",
      "passes.index_add_(0, cell, we * ~is_hit)", "passes.index_add_(0, cell, we)",
      "tests/test_step_evidence.py", "states", "the hit cell also counted as passed"),
    M("emission-beta-mode", "torchmap/model/emission.py",
      "den = den + (a + b - 2.0)", "den = den + (a + b - 1.0)",
      "tests/test_emission.py", "unit", "Beta posterior mean instead of mode"),
    M("emission-paper-rates", "torchmap/model/emission.py",
      "q_free = (1.0 - r_pass) / (r_hit - r_pass)", "q_free = (1.0 - r_pass) / (r_hit + r_pass)",
      "tests/test_emission.py", "sign", "the paper's hit rates solved wrongly"),
    M("emission-resume-ignored", "torchmap/inference/solvers/base.py",
      "        p.emission.load_state(s[\"emission\"])", "        pass",
      "tests/test_emission.py", "wiring", "a resumed fit forgets its learned rates"),
    M("emission-states-swapped", "torchmap/model/emission.py",
      "g = torch.stack([gamma_occ, 1.0 - gamma_occ], dim=-1)  # (n, T, 2)",
      "g = torch.stack([1.0 - gamma_occ, gamma_occ], dim=-1)  # (n, T, 2)",
      "tests/test_emission.py", "states", "the M-step fills q_occ from the free state's posterior"),
]

ALL_MUTATIONS: list[Mutation] = MUTATIONS + PIPELINE_MUTATIONS


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------
@dataclass
class Result:
    name: str
    file: str
    kind: str
    status: str  # killed / survived / invalid / error / baseline-fails
    seconds: float = 0.0
    detail: str = ""
    tests: list[str] = field(default_factory=list)


def _working_tree_files(repo: Path) -> list[str]:
    """Tracked files and untracked files git does not ignore, as paths relative to ``repo``."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=repo,
                         capture_output=True, check=True).stdout
    return sorted({p for p in out.decode().split("\0") if p})


def copy_tree(repo: Path, dest: Path) -> None:
    """Copy the working tree (not .git, not ignored build outputs) to ``dest``."""
    for rel in _working_tree_files(repo):
        src = repo / rel
        if not src.is_file():  # deleted in the working tree, or a submodule folder
            continue
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, target)


def _env(root: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(root) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONDONTWRITEBYTECODE"] = "1"  # a same-size mutation must never meet a stale .pyc
    env.pop("PYTEST_ADDOPTS", None)
    return env


def _pytest(root: Path, tests: list[str], timeout: float, stop_first: bool) -> tuple[int | None, str, float]:
    """(exit code or None on timeout, output, seconds) of pytest on ``tests`` inside ``root``."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *(["-x"] if stop_first else []), *tests]
    t0 = time.monotonic()
    try:
        done = subprocess.run(cmd, cwd=root, env=_env(root), capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        out = (exc.stdout or b"").decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        return None, out, time.monotonic() - t0
    return done.returncode, done.stdout + done.stderr, time.monotonic() - t0


def _first_failure(output: str) -> str:
    for line in output.splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line[:200]
    tail = [ln for ln in output.strip().splitlines() if ln.strip()]
    return tail[-1][:200] if tail else ""


def _check_imports_copy(root: Path) -> None:
    """The copy, not the installed package, must be what the tests import."""
    code = "import torchmap, sys; sys.stdout.write(torchmap.__file__)"
    done = subprocess.run([sys.executable, "-c", code], cwd=root, env=_env(root), capture_output=True, text=True,
                          timeout=120)
    where = Path(done.stdout.strip()).resolve() if done.returncode == 0 else None
    if where is None or root.resolve() not in where.parents:
        raise SystemExit(f"mutation_check: the copy's tests would import torchmap from {where}, not from {root}")


def apply(root: Path, m: Mutation) -> tuple[Path, str] | str:
    """Write the mutated file; returns (path, original text) or a reason it cannot be applied."""
    path = root / m.file
    if not path.is_file():
        return f"{m.file} does not exist"
    text = path.read_text()
    n = text.count(m.original)
    if n != 1:
        return f"original text found {n} times in {m.file} (must be exactly once)"
    if m.original == m.mutated:
        return "mutated text equals the original"
    mutated = text.replace(m.original, m.mutated)
    if path.suffix == ".py":
        try:
            compile(mutated, str(path), "exec")
        except SyntaxError as exc:
            return f"the mutated file does not compile: {exc.msg} (line {exc.lineno})"
    path.write_text(mutated)
    return path, text


def run_mutation(root: Path, m: Mutation, timeout: float) -> Result:
    res = Result(m.name, m.file, m.kind, "error", tests=list(m.tests))
    missing = [t for t in m.tests if not (root / t).is_file()]
    if missing:
        res.status, res.detail = "invalid", f"test file(s) missing: {', '.join(missing)}"
        return res
    applied = apply(root, m)
    if isinstance(applied, str):
        res.status, res.detail = "invalid", applied
        return res
    path, original_text = applied
    try:
        code, output, res.seconds = _pytest(root, list(m.tests), timeout, stop_first=True)
    finally:
        path.write_text(original_text)  # restore before anything else
    if code is None:
        res.status, res.detail = "killed", f"timed out after {timeout:.0f} s"
    elif code == 0:
        res.status, res.detail = "survived", _first_failure(output)
    elif code in (1, 2, 3):  # tests failed / interrupted (errors at collection count) / internal error
        res.status, res.detail = "killed", _first_failure(output)
    else:  # 4 usage error, 5 no tests collected
        res.status, res.detail = "error", f"pytest exit {code}: {_first_failure(output)}"
    return res


def select(patterns: list[str] | None) -> list[Mutation]:
    if not patterns:
        return list(ALL_MUTATIONS)
    wanted = [p for arg in patterns for p in arg.split(",") if p]
    chosen = [m for m in ALL_MUTATIONS if any(fnmatch.fnmatchcase(m.name, p) for p in wanted)]
    unknown = [p for p in wanted if not any(fnmatch.fnmatchcase(m.name, p) for m in ALL_MUTATIONS)]
    if unknown:
        raise SystemExit(f"mutation_check: --only {', '.join(unknown)} matches no mutation (see --list)")
    return chosen


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python scripts/mutation_check.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--list", action="store_true", help="print the mutations and exit")
    ap.add_argument("--only", action="append", metavar="NAME",
                    help="run only this mutation (a name or a glob; repeatable or comma-separated)")
    ap.add_argument("--json", metavar="FILE", help="write the results as JSON")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per pytest run (default 600)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated run of the test files")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copy (its path is printed)")
    args = ap.parse_args(argv)
    chosen = select(args.only)
    names = [m.name for m in ALL_MUTATIONS]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise SystemExit(f"mutation_check: duplicate mutation names: {dupes}")
    if args.list:
        for m in chosen:
            print(f"{m.name:40s} {m.kind:10s} {m.file:26s} {' '.join(m.tests)}")
            if m.note:
                print(f"{'':40s} {m.note}")
        print(f"{len(chosen)} mutations ({len(PIPELINE_MUTATIONS)} pipeline-level)")
        return 0

    t_start = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="torchmap-mutation-"))
    root = tmp / "repo"
    results: list[Result] = []
    baseline: dict[str, dict] = {}
    try:
        copy_tree(REPO, root)
        _check_imports_copy(root)
        print(f"mutation_check: {len(chosen)} mutations on a copy of {REPO} in {root}", flush=True)
        if not args.no_baseline:
            for test in sorted({t for m in chosen for t in m.tests}):
                if not (root / test).is_file():
                    continue
                code, output, secs = _pytest(root, [test], args.timeout, stop_first=False)
                ok = code == 0
                baseline[test] = {"passed": ok, "seconds": round(secs, 2), "detail": "" if ok else _first_failure(output)}
                print(f"  baseline {test:36s} {'passes' if ok else 'FAILS'} ({secs:.1f} s)"
                      + ("" if ok else f"  {_first_failure(output)}"), flush=True)
        for m in chosen:
            bad = [t for t in m.tests if t in baseline and not baseline[t]["passed"]]
            if bad:
                res = Result(m.name, m.file, m.kind, "baseline-fails", detail=f"unmutated {', '.join(bad)} fails",
                             tests=list(m.tests))
            else:
                res = run_mutation(root, m, args.timeout)
            results.append(res)
            print(f"  {res.status:14s} {m.name:40s} {res.seconds:6.1f} s  {res.detail}", flush=True)
    finally:
        if args.keep:
            print(f"mutation_check: copy kept at {root}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    wall = time.monotonic() - t_start
    counts = {s: sum(r.status == s for r in results) for s in ("killed", "survived", "invalid", "error", "baseline-fails")}
    print(f"mutation_check: {counts['killed']} killed, {counts['survived']} survived, {counts['invalid']} invalid, "
          f"{counts['error']} error, {counts['baseline-fails']} baseline-fails of {len(results)} in {wall:.0f} s")
    for r in results:
        if r.status != "killed":
            print(f"  {r.status}: {r.name} ({r.file}) {r.detail}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({
            "repo": str(REPO), "wall_s": round(wall, 1), "counts": counts, "baseline": baseline,
            "results": [asdict(r) | {"seconds": round(r.seconds, 2)} for r in results],
        }, indent=2) + "\n")
    if counts["survived"]:
        return 1
    if counts["invalid"] or counts["error"] or counts["baseline-fails"]:
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
