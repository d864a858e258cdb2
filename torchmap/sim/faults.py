"""Seeded fault injection for telemetry: bit flips, dropped bytes, garbage bursts, missed marks.

Byte faults act on a byte stream (what travels over the serial link); a missed mark acts on
the samples before they are encoded (the robot's reflectance sensors did not see the mark).
Every injection is logged, with offsets into the *original* stream, so tests and the fit
report can compare what the parser counted with what was done.

Example:
    >>> data = encode_samples(samples)
    >>> bad, log = inject_faults(data, FaultSpec(bit_flips=5, garbage_bursts=2), seed=1)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from torchmap.readers.samples import RobotSamples

__all__ = ["FaultSpec", "FaultLog", "inject_faults", "miss_marks"]


@dataclass(frozen=True)
class FaultSpec:
    """How many faults of each kind to inject.

    Args:
        bit_flips: bytes that get one bit inverted (distinct bytes)
        dropped_bytes: bytes removed (distinct bytes; may include flipped ones)
        garbage_bursts: bursts of uniformly random bytes inserted between original bytes
        burst_length: (min, max) length of a burst, both included  # [bytes]
        skip_first: bytes at the start left untouched (e.g. the header line)
    """

    bit_flips: int = 0
    dropped_bytes: int = 0
    garbage_bursts: int = 0
    burst_length: tuple[int, int] = (1, 16)
    skip_first: int = 0

    def __post_init__(self) -> None:
        for name in ("bit_flips", "dropped_bytes", "garbage_bursts", "skip_first"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        lo, hi = self.burst_length
        if not (1 <= lo <= hi):
            raise ValueError(f"burst_length must be (min, max) with 1 <= min <= max, got {self.burst_length!r}")


@dataclass
class FaultLog:
    """What was injected. Offsets index the original stream.

    Attributes:
        flip_offsets: (F,) offsets of the flipped bytes
        flip_bits: (F,) bit index 0..7 inverted in each
        drop_offsets: (D,) offsets of the removed bytes
        burst_offsets: (B,) a burst is inserted just before this original byte
        burst_bytes: the B bursts' contents
        missed_mark_seqs: sequence numbers whose mark flag was cleared
    """

    flip_offsets: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    flip_bits: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    drop_offsets: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    burst_offsets: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    burst_bytes: list[bytes] = field(default_factory=list)
    missed_mark_seqs: list[int] = field(default_factory=list)

    def map_offsets(self, offsets) -> np.ndarray:
        """Map boundaries of the original stream to the corrupted one.

        A boundary ``o`` sits between original bytes ``o - 1`` and ``o``; a burst inserted
        before byte ``o`` lands after the boundary.

        Args:
            offsets: (M,) boundaries in the original stream

        Returns:
            (M,) int64 boundaries in the corrupted stream
        """
        o = np.asarray(offsets, dtype=np.int64)
        drops = np.sort(self.drop_offsets)
        order = np.argsort(self.burst_offsets, kind="stable")
        b_off = self.burst_offsets[order]
        b_len = np.array([len(self.burst_bytes[i]) for i in order], dtype=np.int64)
        inserted_before = np.concatenate([[0], np.cumsum(b_len)])[np.searchsorted(b_off, o, side="left")]
        return o - np.searchsorted(drops, o, side="left") + inserted_before

    def to_dict(self) -> dict:
        """JSON-able summary and details."""
        return {
            "bit_flips": [{"offset": int(o), "bit": int(b)} for o, b in zip(self.flip_offsets, self.flip_bits)],
            "dropped_bytes": [int(o) for o in self.drop_offsets],
            "garbage_bursts": [{"offset": int(o), "length": len(b)}
                               for o, b in zip(self.burst_offsets, self.burst_bytes)],
            "missed_marks": [int(s) for s in self.missed_mark_seqs],
        }


def inject_faults(data: bytes, spec: FaultSpec, *, seed: int) -> tuple[bytes, FaultLog]:
    """Corrupt a byte stream as a noisy serial link might.

    Positions are drawn uniformly (without replacement within a kind) from the bytes after
    ``spec.skip_first``; the counts are clipped to the bytes available.

    Args:
        data: the clean stream
        spec: how many faults of each kind
        seed: seed of ``numpy.random.default_rng``

    Returns:
        (corrupted bytes, log)
    """
    if not isinstance(spec, FaultSpec):
        raise ValueError(f"spec must be a FaultSpec, got {type(spec).__name__}")
    rng = np.random.default_rng(seed)
    arr = np.frombuffer(bytes(data), dtype=np.uint8).copy()
    lo = min(spec.skip_first, arr.size)
    avail = arr.size - lo
    flips = np.sort(rng.choice(avail, size=min(spec.bit_flips, avail), replace=False)) + lo
    bits = rng.integers(0, 8, size=flips.size)
    arr[flips] ^= (1 << bits).astype(np.uint8)
    drops = np.sort(rng.choice(avail, size=min(spec.dropped_bytes, avail), replace=False)) + lo
    n_b = spec.garbage_bursts
    b_off = np.sort(rng.integers(lo, arr.size + 1, size=n_b))
    b_len = rng.integers(spec.burst_length[0], spec.burst_length[1] + 1, size=n_b)
    garbage = rng.integers(0, 256, size=int(b_len.sum())).astype(np.uint8)
    keep = np.ones(arr.size, dtype=bool)
    keep[drops] = False
    # Insert the bursts into the (flipped) stream and the keep-mask alike, then drop.
    at = np.repeat(b_off, b_len)
    out = np.insert(arr, at, garbage)[np.insert(keep, at, True)]
    bounds = np.concatenate([[0], np.cumsum(b_len)])
    log = FaultLog(flip_offsets=flips.astype(np.int64), flip_bits=bits.astype(np.int64),
                   drop_offsets=drops.astype(np.int64), burst_offsets=b_off.astype(np.int64),
                   burst_bytes=[garbage[bounds[i]:bounds[i + 1]].tobytes() for i in range(n_b)])
    return out.tobytes(), log


def miss_marks(samples: RobotSamples, n: int = 1, *, seed: int,
               log: FaultLog | None = None) -> tuple[RobotSamples, FaultLog]:
    """Clear the mark flag of ``n`` randomly chosen mark samples (a missed detection).

    Args:
        samples: clean samples
        n: how many marks to miss (clipped to the marks present)
        seed: seed of ``numpy.random.default_rng``
        log: a log to extend (a new one if None)

    Returns:
        (samples with those flags cleared, log with ``missed_mark_seqs``)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be an integer >= 0, got {n!r}")
    rng = np.random.default_rng(seed)
    idx = np.flatnonzero(samples.mark)
    chosen = np.sort(rng.choice(idx, size=min(n, idx.size), replace=False))
    out = samples.take(slice(None))
    out.mark = out.mark.copy()
    out.mark[chosen] = False
    log = log if log is not None else FaultLog()
    log.missed_mark_seqs.extend(int(s) for s in samples.seq[chosen])
    return out, log
