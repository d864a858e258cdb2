"""A compiled two-state forward-backward pass: one fused loop per cell (issue 13, E-step speed).

The torch recursions in :mod:`torchmap.hmm` make about twenty passes over (N,)-sized tensors
per time step (each ``logaddexp`` is several kernels), so at 10^5-10^6 cells the E-step runs
at tens of times the cost of reading its input once. Here each cell's chain is one C loop over
time with everything in registers and the forward messages in a per-thread buffer:

- the recursions are the scaled (Rabiner) form in probability space: emissions are divided
  by the larger of the two states (one ``exp`` per step), every forward message is normalised
  and its normaliser's log accumulated, and the backward pass reuses the same normalisers.
  This is the same quantity as the log-space recursions, to round-off;
- arithmetic is double precision whatever the input dtype (float32 inputs get float64
  accumulation and float32 outputs);
- cells are split over OpenMP threads (``torch.get_num_threads()`` of them).

The C source is compiled once per machine with the system C compiler (``cc``/``gcc``,
``-O3 -fopenmp``, under a second) into ``$TORCHMAP_CACHE`` (default
``~/.cache/torchmap``) and loaded with ctypes, so there are no torch headers to build against.
Without a compiler :func:`available` is False and torchmap uses the torch recursions; set
``TORCHMAP_NATIVE=0`` to force that.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import torch

__all__ = ["available", "forward_backward", "status"]

_SRC = r"""
#include <math.h>
#include <stdlib.h>
#include <stdint.h>

#define FB(NAME, S)                                                                              \
void NAME(const S* e, const S* lA, const S* lp, S* gam, S* xi, S* ll,                             \
          int64_t N, int64_t T, int full, int nthreads) {                                         \
  _Pragma("omp parallel num_threads(nthreads)")                                                   \
  {                                                                                               \
    double* buf = (double*)malloc(sizeof(double) * 5 * (size_t)T);                               \
    double *a0 = buf, *a1 = buf + T, *c = buf + 2 * T, *q0 = buf + 3 * T, *q1 = buf + 4 * T;      \
    _Pragma("omp for schedule(static)")                                                           \
    for (int64_t n = 0; n < N; ++n) {                                                             \
      const S* en = e + n * T * 2;                                                                \
      const double A00 = exp((double)lA[n * 4]), A01 = exp((double)lA[n * 4 + 1]);                \
      const double A10 = exp((double)lA[n * 4 + 2]), A11 = exp((double)lA[n * 4 + 3]);            \
      double logc = 0.0;                                                                          \
      for (int64_t t = 0; t < T; ++t) {                                                           \
        const double e0 = en[2 * t], e1 = en[2 * t + 1];                                          \
        if (e0 >= e1) { q0[t] = 1.0; q1[t] = exp(e1 - e0); logc += e0; }                          \
        else { q1[t] = 1.0; q0[t] = exp(e0 - e1); logc += e1; }                                   \
      }                                                                                           \
      double x0 = exp((double)lp[n * 2]) * q0[0], x1 = exp((double)lp[n * 2 + 1]) * q1[0];        \
      double s = x0 + x1;                                                                         \
      c[0] = s; a0[0] = x0 / s; a1[0] = x1 / s; logc += log(s);                                  \
      for (int64_t t = 1; t < T; ++t) {                                                           \
        x0 = (a0[t - 1] * A00 + a1[t - 1] * A10) * q0[t];                                         \
        x1 = (a0[t - 1] * A01 + a1[t - 1] * A11) * q1[t];                                         \
        s = x0 + x1;                                                                              \
        c[t] = s; a0[t] = x0 / s; a1[t] = x1 / s; logc += log(s);                                \
      }                                                                                           \
      double b0 = 1.0, b1 = 1.0, x00 = 0.0, x01 = 0.0, x10 = 0.0, x11 = 0.0;                      \
      for (int64_t t = T - 1; t >= 1; --t) {                                                      \
        if (full) { const double g0 = a0[t] * b0, g1 = a1[t] * b1; gam[n * T + t] = (S)(g0 / (g0 + g1)); } \
        const double u0 = q0[t] * b0 / c[t], u1 = q1[t] * b1 / c[t];                              \
        x00 += a0[t - 1] * A00 * u0; x01 += a0[t - 1] * A01 * u1;                                 \
        x10 += a1[t - 1] * A10 * u0; x11 += a1[t - 1] * A11 * u1;                                 \
        b0 = A00 * u0 + A01 * u1; b1 = A10 * u0 + A11 * u1;                                       \
      }                                                                                           \
      const double g0 = a0[0] * b0, g1 = a1[0] * b1;                                              \
      gam[full ? n * T : n] = (S)(g0 / (g0 + g1));                                                \
      xi[n * 4] = (S)x00; xi[n * 4 + 1] = (S)x01; xi[n * 4 + 2] = (S)x10; xi[n * 4 + 3] = (S)x11; \
      ll[n] = (S)logc;                                                                            \
    }                                                                                             \
    free(buf);                                                                                    \
  }                                                                                               \
}

FB(torchmap_fb_f64, double)
FB(torchmap_fb_f32, float)
"""

_lock = threading.Lock()
_state: dict = {}


def _cache_dir() -> Path:
    return Path(os.environ.get("TORCHMAP_CACHE", Path.home() / ".cache" / "torchmap"))


def _build() -> ctypes.CDLL | None:
    """Compile (once per machine and source version) and load the library, or None."""
    if os.environ.get("TORCHMAP_NATIVE", "1") == "0":
        _state["why"] = "disabled by TORCHMAP_NATIVE=0"
        return None
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    digest = hashlib.sha256(_SRC.encode()).hexdigest()[:16]
    target = _cache_dir() / f"fb_{digest}.so"
    if not target.is_file():
        if cc is None:
            _state["why"] = "no C compiler (cc/gcc) found"
            return None
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                src = Path(tmp) / "fb.c"
                src.write_text(_SRC)
                out = Path(tmp) / "fb.so"
                subprocess.run([cc, "-O3", "-fopenmp", "-fPIC", "-shared", "-std=c99", str(src), "-o", str(out), "-lm"],
                               check=True, capture_output=True, timeout=120)
                os.replace(out, target)  # atomic: a concurrent build loses nothing
        except (OSError, subprocess.SubprocessError) as err:
            _state["why"] = f"building the kernel failed: {err}"
            return None
    try:
        lib = ctypes.CDLL(str(target))
    except OSError as err:
        _state["why"] = f"loading {target} failed: {err}"
        return None
    p, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    for name in ("torchmap_fb_f64", "torchmap_fb_f32"):
        fn = getattr(lib, name)
        fn.argtypes = [p, p, p, p, p, p, i64, i64, i32, i32]
        fn.restype = None
    _state["why"] = f"loaded {target}"
    return lib


def _library() -> ctypes.CDLL | None:
    with _lock:
        if "lib" not in _state:
            _state["lib"] = _build()
        return _state["lib"]


def available() -> bool:
    """True when the compiled kernel can be used (built now if needed)."""
    return _library() is not None


def status() -> str:
    """Why the kernel is or is not in use (for reports and bug reports)."""
    _library()
    return _state.get("why", "")


def forward_backward(log_emission: torch.Tensor, log_transition: torch.Tensor, log_initial: torch.Tensor,
                     full_gamma: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The compiled E-step on CPU float32/float64 tensors (no autograd).

    Args:
        log_emission: (N, T, 2); log_transition: (N, 2, 2) rows = from-state; log_initial: (N, 2)
        full_gamma: gamma for every t or for t = 0 only
    Returns:
        (gamma_occ (N, T) or (N, 1), xi (N, 2, 2), log_likelihood (N,)) in the input dtype
    Raises:
        RuntimeError: the kernel is not available (check :func:`available` first).
    """
    lib = _library()
    if lib is None:
        raise RuntimeError(f"the compiled forward-backward is not available: {status()}")
    e = log_emission.contiguous()
    dtype = e.dtype
    A = log_transition.to(dtype).contiguous()
    p = log_initial.to(dtype).contiguous()
    N, T = int(e.shape[0]), int(e.shape[1])
    gam = torch.empty((N, T if full_gamma else 1), dtype=dtype)
    xi = torch.empty((N, 2, 2), dtype=dtype)
    ll = torch.empty((N,), dtype=dtype)
    fn = lib.torchmap_fb_f64 if dtype == torch.float64 else lib.torchmap_fb_f32
    fn(e.data_ptr(), A.data_ptr(), p.data_ptr(), gam.data_ptr(), xi.data_ptr(), ll.data_ptr(), N, T, int(full_gamma),
       max(1, torch.get_num_threads()))
    return gam, xi, ll
