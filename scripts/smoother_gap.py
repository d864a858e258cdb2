"""Measure how far the unscented smoother is from the exact posterior at the paper's noise.

Track: a 60 x 40 cm rounded rectangle (corner radius 8 cm) driven clockwise at 12 cm/s,
20 Hz, starting and ending on the mark heading -pi; R, Q, W, offset as in the paper.

Reference posterior. At the paper's Q (8e-6) plain importance sampling on the end mark has
an effective sample size of ~0, so the reference is Rao-Blackwellised: the heading is an
independent random walk and, given the whole heading path, positions are linear-Gaussian,
so p(x_k | heading path, Z_end) is exact in closed form. Only the heading path is sampled,
by importance sampling from a Laplace (Gauss-Newton) approximation of
p(heading path | Z_end), with exact weights. The script prints the ESS.

Usage: python scripts/smoother_gap.py [--samples 20000] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from torchmap.poses.motion import wrap_angle
from torchmap.poses.smoother import smooth_loop

torch.set_default_dtype(torch.float64)

W = 8.2
OFFSET = torch.tensor([-4.75, 0.0, 0.0])
R = torch.diag(torch.tensor([1e-5, 1e-5, 5e-5]))
Q = 8e-6 * torch.eye(3)
DT, SPEED, RADIUS = 0.05, 12.0, 8.0


def track_controls() -> torch.Tensor:
    """Clockwise rounded rectangle: straights 44 / 24 cm and four quarter turns of radius 8."""
    rows = []
    n_turn = round((math.pi / 2 * RADIUS) / (SPEED * DT))
    turn_dv = -(math.pi / 2) * W / (n_turn * DT)  # exactly a quarter turn over n_turn steps
    for i, straight in enumerate((22.0, 24.0, 44.0, 24.0, 22.0)):
        rows += [[SPEED, SPEED]] * round(straight / (SPEED * DT))
        if i < 4:
            rows += [[SPEED - turn_dv / 2, SPEED + turn_dv / 2]] * n_turn
    return torch.tensor(rows)


def increments(phi: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
    """Position increments of each step given the heading before it: (..., K, 2)."""
    vl, vr = controls[:, 0], controls[:, 1]
    dphi = (vr - vl) * DT / W
    chord = 0.5 * (vl + vr) * DT * torch.sinc(dphi / (2 * math.pi))
    mid = phi + 0.5 * dphi
    return torch.stack([chord * torch.cos(mid), chord * torch.sin(mid)], dim=-1)


def heading_path(eps: torch.Tensor, controls: torch.Tensor, phi0: float) -> torch.Tensor:
    """Headings 0..K from white noise eps (..., K+1): phi_0 ~ N(phi0, Q_phi), steps + N(0, R_phi)."""
    dphi = (controls[:, 1] - controls[:, 0]) * DT / W
    sd = torch.cat([Q[2, 2].sqrt().reshape(1), R[2, 2].sqrt().expand(len(dphi))])
    steps = torch.cat([torch.full((1,), phi0), dphi]) + sd * eps
    return torch.cumsum(steps, dim=-1)


def reference_posterior(controls, z_start, z_end, ks, n_samples, seed):
    K = controls.shape[0]
    x0 = (z_start - OFFSET)[:2]
    target_xy = (z_end - OFFSET)[:2]
    s_xy = Q[:2, :2] + K * R[:2, :2] + Q[:2, :2]  # Var(z_xy | heading path)
    s_inv = torch.linalg.inv(s_xy)

    def log_joint(eps):  # log p(eps) + log p(Z_end | heading path), up to a constant
        phi = heading_path(eps, controls, float(z_start[2]))
        end = x0 + increments(phi[..., :-1], controls).sum(-2)
        r = target_xy - end
        r_phi = wrap_angle(z_end[2] - phi[..., -1])
        return -0.5 * (eps**2).sum(-1) - 0.5 * torch.einsum("...i,ij,...j->...", r, s_inv, r) - 0.5 * r_phi**2 / Q[2, 2]

    # Laplace approximation by Newton's method on the (smooth, nearly quadratic) log joint.
    eps = torch.zeros(K + 1)
    for _ in range(20):
        g = torch.autograd.functional.jacobian(log_joint, eps)
        H = torch.autograd.functional.hessian(log_joint, eps)
        step = torch.linalg.solve(-H, g)
        eps = eps + step
        if float(step.abs().max()) < 1e-12:
            break
    cov_q = torch.linalg.inv(-torch.autograd.functional.hessian(log_joint, eps))
    cov_q = 0.5 * (cov_q + cov_q.T)
    gen = torch.Generator().manual_seed(seed)
    L = torch.linalg.cholesky(cov_q)
    white = torch.randn(n_samples, K + 1, generator=gen)
    samples = eps + white @ L.T
    log_q = -0.5 * (white**2).sum(-1)
    logw = log_joint(samples) - log_q
    w = torch.softmax(logw, 0)
    ess = float(1.0 / (w**2).sum())

    # Exact positions given each heading path and the end mark.
    phi = heading_path(samples, controls, float(z_start[2]))  # (N, K+1)
    inc = increments(phi[:, :-1], controls)  # (N, K, 2)
    cum = torch.cat([torch.zeros(n_samples, 1, 2), inc.cumsum(1)], dim=1)  # (N, K+1, 2)
    resid = target_xy - (x0 + cum[:, -1])  # (N, 2)
    out = {}
    for k in ks:
        c_k = Q[:2, :2] + k * R[:2, :2]  # Cov(x_k, z_xy | path) = Var(x_k | path)
        gain = c_k @ s_inv
        m_k = x0 + cum[:, k] + resid @ gain.T  # (N, 2)
        v_k = c_k - gain @ c_k.T
        pose_mean = torch.cat([m_k, phi[:, k : k + 1]], dim=1)  # (N, 3)
        mean = (w[:, None] * pose_mean).sum(0)
        dev = pose_mean - mean
        cov = torch.einsum("n,ni,nj->ij", w, dev, dev)
        cov[:2, :2] += v_k
        out[k] = (mean, cov)
    return out, ess


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    controls = track_controls()
    K = controls.shape[0]
    z = torch.tensor([45.0, 25.0, -math.pi])
    kw = dict(motion_noise=R, mark_noise=Q, wheel_base=W, mark_offset=OFFSET)
    # The smoother's ops are tiny (3x3 matrices, (K+1) x 7 points): intra-op threads only
    # add spin-waiting, which on a loaded machine costs seconds. Time it on one thread.
    torch.set_num_threads(1)
    smooth_loop(controls, DT, z, z, **kw)  # warm-up
    t0, c0 = time.perf_counter(), time.process_time()
    reps = 5
    for _ in range(reps):
        mean, cov = smooth_loop(controls, DT, z, z, **kw)
    wall, cpu = (time.perf_counter() - t0) / reps, (time.process_time() - c0) / reps
    print(
        f"track: K = {K} steps at {1 / DT:.0f} Hz, {SPEED} cm/s; "
        f"smooth_loop: {wall * 1e3:.0f} ms wall, {cpu * 1e3:.0f} ms CPU per loop (1 thread)"
    )
    ks = [K // 4, K // 2, 3 * K // 4]
    ref, ess = reference_posterior(controls, z, z, ks, args.samples, args.seed)
    print(f"reference: {args.samples} heading paths, ESS = {ess:.0f}")
    for k in ks:
        m_ref, c_ref = ref[k]
        sd = c_ref.diagonal().sqrt()
        gap = (mean[k] - m_ref) / sd
        ratio = cov[k].diagonal().sqrt() / sd
        print(
            f"k = {k:3d}: posterior sd (x, y, phi) = {sd.numpy().round(4)}; "
            f"mean gap / sd = {gap.numpy().round(3)}; smoother sd / posterior sd = {ratio.numpy().round(3)}"
        )


if __name__ == "__main__":
    main()
