"""A compiled two-state forward-backward pass: 8 or 16 cells per vector (for E-step speed).

The torch recursions in :mod:`torchmap.model.hmm` make about twenty passes over (N,)-sized tensors
per time step (each ``logaddexp`` is several kernels), so at 10^5-10^6 cells the E-step runs
at tens of times the cost of reading its input once. Here the chains run in one C loop over
time, one 64-byte vector of cells at a time (8 float64 or 16 float32 lanes), with the forward
messages in a per-thread buffer:

- each cell's steps are contiguous in memory: a block reads W steps of each of its W cells as
  one vector per cell and transposes the W x W tile in registers (so a step's W cells come
  from one load), and prefetches the next block's rows while it runs;
- log-emission pairs (:func:`forward_backward`) are read once: each step's signed likelihood
  ratio (``hmm.ScaledEmission``) and the per-cell log scale are formed along the cell's row
  (a vectorised ``exp``, within 2 ulp) before the transpose; scaled emissions
  (:func:`forward_backward_scaled`) are read as they are;
- the recursions are in probability space without per-step normalisation by a division: every
  K steps the messages are multiplied by the power of two that brings their sum into [1, 2)
  (exact, counted for the log-likelihood), K chosen per block from its smallest transition
  probability so that the messages cannot shrink by more than 2^-300 (float32: 2^-30) in
  between (every step for near-deterministic chains); each step's four xi terms are
  normalised by their own sum, which is p(y) times that step's scale factors. No ``exp``,
  ``log``, division or data-dependent branch sits on a chain. This is the same quantity as
  the log-space recursions, to round-off;
- arithmetic is in the precision of the input (log-emission pairs) or of the transition
  matrices (scaled emissions): float32 passes keep float32 ratios and messages and sum the xi
  terms (in float32 over 8 steps at a time, then in float64), the log scale and the
  log-likelihood in float64 (measured against the float64 pass: gamma within 5e-7, xi and the
  log-likelihood within 1e-6 relative; ``tests/test_native.py``), and read half the bytes;
- AVX-512 or AVX2 + FMA code where the CPU has it, picked at run time (the baseline SSE2
  code otherwise); cells are split over OpenMP threads (``torch.get_num_threads()`` of them).

The C source (``forward_backward.c`` beside this module, a package file) is compiled once per
machine and source version with the system C compiler (``cc``/``gcc``, ``-O3 -fopenmp``, a few
seconds) into ``$TORCHMAP_CACHE`` (default ``~/.cache/torchmap``; the library is named by a
hash of the source, so a changed source is built anew) and loaded with ctypes, so there are
no torch headers to build against. Without a compiler :func:`available` is False and
torchmap uses the torch recursions; set ``TORCHMAP_NATIVE=0`` to force that.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from importlib import resources
from pathlib import Path

import torch

__all__ = ["available", "compile_library", "forward_backward", "forward_backward_scaled", "scale_pairs", "status"]

#: The C source of the kernel, a package file beside this module (read when the kernel is built).
SOURCE_FILE = "forward_backward.c"

#: The compiled passes: log-emission pairs in float64 / float32 arithmetic, and ratios
#: (float64 / float32) in the arithmetic of the output dtype. Each returns the number of NaN
#: ratios it met (nonzero: NaN input, or a step where both states are impossible).
_PASSES = ("torchmap_fb_pairs_f64", "torchmap_fb_pairs_f32", "torchmap_fb_r64_s64", "torchmap_fb_r32_s64",
           "torchmap_fb_r64_s32", "torchmap_fb_r32_s32")

_lock = threading.Lock()
_state: dict = {}


def _cache_dir() -> Path:
    return Path(os.environ.get("TORCHMAP_CACHE", Path.home() / ".cache" / "torchmap"))


def _source() -> str:
    """The kernel's C source (``torchmap/model/forward_backward.c``)."""
    return resources.files("torchmap.model").joinpath(SOURCE_FILE).read_text(encoding="utf-8")


def _library_path(source: str) -> Path:
    """Where the library built from ``source`` is cached: named by a hash of the source, so a
    changed source is built anew and an unchanged one is reused."""
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    return _cache_dir() / f"fb_{digest}.so"


def compile_library(cc: str, source: Path, out: Path, defines: tuple[str, ...] = ()) -> None:
    """Compile the kernel's C ``source`` into the shared library ``out`` with compiler ``cc``.

    ``defines``: extra ``-D`` settings, e.g. ``("TM_LEVEL=1",)`` to fix the instruction set
    (the tests build the code paths this machine would not pick). Raises
    ``subprocess.CalledProcessError`` / ``TimeoutExpired`` when the build fails.
    """
    subprocess.run([cc, "-O3", "-fopenmp", "-fPIC", "-shared", "-std=gnu11", *(f"-D{d}" for d in defines), str(source),
                    "-o", str(out), "-lm"], check=True, capture_output=True, timeout=120)


def _build() -> ctypes.CDLL | None:
    """Compile (once per machine and source version) and load the library, or None."""
    if os.environ.get("TORCHMAP_NATIVE", "1") == "0":
        _state["why"] = "disabled by TORCHMAP_NATIVE=0"
        return None
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    try:
        source = _source()
    except OSError as err:
        _state["why"] = f"the kernel's source {SOURCE_FILE} cannot be read: {err}"
        return None
    target = _library_path(source)
    if not target.is_file():
        if cc is None:
            _state["why"] = "no C compiler (cc/gcc) found"
            return None
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                src = Path(tmp) / "fb.c"
                src.write_text(source)
                out = Path(tmp) / "fb.so"
                compile_library(cc, src, out)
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
    for name in _PASSES:
        fn = getattr(lib, name)
        fn.argtypes = [p, p, p, p, p, p, i64, i64, i32, i32]
        fn.restype = i64
    for name in ("torchmap_scale_f64", "torchmap_scale_f32"):
        fn = getattr(lib, name)
        fn.argtypes = [p, p, p, i64, i64, i32]
        fn.restype = i64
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


def _gamma_out(N: int, T: int, full_gamma: bool, both_states: bool, dtype: torch.dtype) -> tuple[torch.Tensor, int]:
    """The gamma output tensor and the kernel's ``full`` code (0: t = 0, 1: (N, T), 2: (N, T, 2))."""
    if not full_gamma:
        return torch.empty((N, 1), dtype=dtype), 0
    if both_states:
        return torch.empty((N, T, 2), dtype=dtype), 2
    return torch.empty((N, T), dtype=dtype), 1


def forward_backward(log_emission: torch.Tensor, log_transition: torch.Tensor, log_initial: torch.Tensor,
                     full_gamma: bool, *, both_states: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The compiled E-step on log-emission pairs (CPU float32/float64 tensors, no autograd).

    The pairs are read once: each step's signed ratio and the log_scale (see
    ``hmm.ScaledEmission``) are formed in registers (a vectorised ``exp``) and the recursions
    run on them, in the input's precision (float32 messages and ratios with float64 sums of
    xi, log_scale and log-likelihood, or float64 throughout).

    Args:
        log_emission: (N, T, 2) float32 or float64; log_transition: (N, 2, 2) rows = from-state;
            log_initial: (N, 2)
        full_gamma: gamma for every t or for t = 0 only
        both_states: with ``full_gamma``, gamma as (N, T, 2) (occupied, free) instead of (N, T)
    Returns:
        (gamma_occ (N, T), (N, T, 2) or (N, 1), xi (N, 2, 2), log_likelihood (N,)) in the input dtype
    Raises:
        RuntimeError: the kernel is not available (check :func:`available` first).
        ValueError: NaN, or a step where both states have log emission -inf.
    """
    lib = _library()
    if lib is None:
        raise RuntimeError(f"the compiled forward-backward is not available: {status()}")
    e = log_emission.contiguous()
    dtype = e.dtype
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"log_emission must be float32 or float64, got {dtype}")
    N, T = int(e.shape[0]), int(e.shape[1])
    gam, full = _gamma_out(N, T, full_gamma, both_states, dtype)
    xi = torch.empty((N, 2, 2), dtype=dtype)
    ll = torch.empty((N,), dtype=dtype)
    A = log_transition.to(dtype).contiguous()
    p = log_initial.to(dtype).contiguous()
    fn = lib.torchmap_fb_pairs_f64 if dtype == torch.float64 else lib.torchmap_fb_pairs_f32
    if fn(e.data_ptr(), A.data_ptr(), p.data_ptr(), gam.data_ptr(), xi.data_ptr(), ll.data_ptr(), N, T, full,
          max(1, torch.get_num_threads())):
        raise ValueError("log_emission contains NaN, or a step where both states are impossible (-inf, -inf)")
    return gam, xi, ll


def forward_backward_scaled(ratio: torch.Tensor, log_transition: torch.Tensor, log_initial: torch.Tensor,
                            full_gamma: bool, *, both_states: bool = False
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The compiled E-step on scaled emissions (``hmm.ScaledEmission.ratio``), no autograd.

    Reads one number per cell-step (4 or 8 bytes, against 8 or 16 for the log-emission pairs)
    and evaluates no ``exp`` or ``log`` per step; arithmetic in the precision of
    ``log_transition`` (float32 with float64 sums of xi and log-likelihood, or float64).

    Args:
        ratio: (N, T) float32 or float64 signed likelihood ratios (see ``hmm.ScaledEmission``)
        log_transition: (N, 2, 2) rows = from-state; log_initial: (N, 2); both float32 or
            float64, which is the outputs' dtype
        full_gamma: gamma for every t or for t = 0 only
        both_states: with ``full_gamma``, gamma as (N, T, 2) (occupied, free) instead of (N, T)
    Returns:
        (gamma_occ (N, T), (N, T, 2) or (N, 1), xi (N, 2, 2), log-likelihood *without* the
        emissions' log_scale (N,)) in the dtype of ``log_transition``
    Raises:
        RuntimeError: the kernel is not available (check :func:`available` first).
    """
    lib = _library()
    if lib is None:
        raise RuntimeError(f"the compiled forward-backward is not available: {status()}")
    r = ratio.contiguous()
    if r.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"ratio must be float32 or float64, got {r.dtype}")
    dtype = log_transition.dtype if log_transition.dtype in (torch.float32, torch.float64) else torch.float64
    A = log_transition.to(dtype).contiguous()
    p = log_initial.to(dtype).contiguous()
    N, T = int(r.shape[0]), int(r.shape[1])
    gam, full = _gamma_out(N, T, full_gamma, both_states, dtype)
    xi = torch.empty((N, 2, 2), dtype=dtype)
    ll = torch.empty((N,), dtype=dtype)
    name = f"torchmap_fb_r{64 if r.dtype == torch.float64 else 32}_s{64 if dtype == torch.float64 else 32}"
    getattr(lib, name)(r.data_ptr(), A.data_ptr(), p.data_ptr(), gam.data_ptr(), xi.data_ptr(), ll.data_ptr(), N, T,
                       full, max(1, torch.get_num_threads()))
    return gam, xi, ll


def scale_pairs(log_emission: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(ratio (N, T), log_scale (N,)) in float64 of (N, T, 2) CPU log-emission pairs (see
    ``hmm.ScaledEmission``), in one pass of C.

    Raises:
        RuntimeError: the kernel is not available. ValueError: NaN, or both states -inf.
    """
    lib = _library()
    if lib is None:
        raise RuntimeError(f"the compiled forward-backward is not available: {status()}")
    e = log_emission.contiguous()
    N, T = int(e.shape[0]), int(e.shape[1])
    ratio = torch.empty((N, T), dtype=torch.float64)
    log_scale = torch.empty((N,), dtype=torch.float64)
    fn = lib.torchmap_scale_f64 if e.dtype == torch.float64 else lib.torchmap_scale_f32
    if fn(e.data_ptr(), ratio.data_ptr(), log_scale.data_ptr(), N, T, max(1, torch.get_num_threads())):
        raise ValueError("log_emission contains NaN, or a step where both states are impossible (-inf, -inf)")
    return ratio, log_scale
