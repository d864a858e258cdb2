"""Robot -> PC telemetry: the TM1 wire format, its encoder and a streaming parser.

The protocol is documented for robot-side implementers in ``docs/telemetry.md``. In short,
one ASCII line per sample, ``\\n`` terminated (``\\r\\n`` accepted)::

    #TM1 rate_hz=20 unit=cm sensors=2 adc=u16 vref=3.3 vscale=10*9CD4      header
    417,20850,123,-45,30512,4096,0*80C9                                      sample

Sample fields: ``seq`` (uint16, wraps at 65536), ``t_ms`` (uint32 ms, wraps at 2**32),
``v_left``, ``v_right`` (signed integers, ``vscale`` per unit/s: mm/s for a cm run),
one ``read_u16`` value per sensor, ``mark`` (0/1), then ``*`` and the CRC-16/CCITT-FALSE of
every byte before ``*`` as 4 upper-case hex digits.

Exactness: ``decode(encode(s))`` equals ``s`` array for array when the timestamps are whole
milliseconds and the wheel speeds are on the wire grid, i.e. when
``t == quantize_time(t)`` and ``wheel_speed == quantize_wheel_speed(wheel_speed, vscale)``,
and the first sequence number is in [0, 65536) with later ones increasing. Values off the
grid are rounded half to even (``numpy.round``), exactly as those two functions do.

The parser (:class:`StreamParser`) never raises on bad bytes: every line it cannot use is
counted under one key of :attr:`StreamParser.counts` (see :data:`COUNT_KEYS`) and skipped.
"""

from __future__ import annotations

import binascii
import re
import time
from collections import deque
from typing import NamedTuple

import numpy as np

from torchmap.readers.samples import RobotSamples

__all__ = [
    "PROTOCOL",
    "DEFAULT_META",
    "COUNT_KEYS",
    "BAD_LINE_KEYS",
    "SEQ_MODULUS",
    "TIME_MODULUS_MS",
    "MAX_LINE",
    "crc16",
    "quantize_wheel_speed",
    "quantize_time",
    "encode_header",
    "encode_sample",
    "encode_samples",
    "TelemetrySample",
    "StreamParser",
    "to_robot_samples",
    "decode_bytes",
    "read_recording",
    "stream_samples",
]

PROTOCOL = "TM1"
SEQ_MODULUS = 1 << 16  # seq is a uint16 on the wire
TIME_MODULUS_MS = 1 << 32  # t_ms is a uint32 on the wire
MAX_LINE = 255  # bytes before the line terminator; longer lines are discarded
# Header defaults: the paper's robot (20 Hz, cm, two Sharp IR sensors on the mbed ADC).
DEFAULT_META: dict = {"rate_hz": 20, "unit": "cm", "sensors": 2, "adc": "u16", "vref": 3.3,
                      "vscale": 10}

#: Every key of :attr:`StreamParser.counts`, in a stable order.
COUNT_KEYS = (
    "lines",          # complete lines seen (terminated, or the last one at flush)
    "samples",        # samples released
    "headers",        # valid header lines
    "blank",          # empty lines (harmless, e.g. a doubled terminator)
    "overlong",       # lines longer than MAX_LINE bytes (discarded up to the next \n)
    "non_ascii",      # lines holding a byte outside printable ASCII (non-UTF-8 included)
    "garbage",        # printable lines that start with neither a digit nor '#'
    "truncated",      # lines that end before a complete '*HHHH' checksum
    "bad_checksum",   # well-terminated lines whose CRC does not match
    "bad_format",     # CRC matches but a field is missing, out of range or malformed
    "bad_header",     # header with a good CRC but unusable content (version, sensors)
    "header_changed",  # a valid header that differs from the one in force (it takes over)
    "duplicate",      # samples whose sequence number was already seen (dropped)
    "late",           # samples arriving after the reorder window closed (dropped)
    "reordered",      # samples that arrived out of order but were put back in place
    "resync",         # sequence/time discontinuities treated as a new recording (see feed)
    "gaps",           # runs of missing sequence numbers between released samples
    "lost",           # samples missing between released samples (sum over the gaps)
)
#: The keys that count unusable lines; their sum is :attr:`StreamParser.bad_lines`.
BAD_LINE_KEYS = ("overlong", "non_ascii", "garbage", "truncated", "bad_checksum",
                 "bad_format", "bad_header")

_UINT = re.compile(rb"^[0-9]{1,10}$")
_SINT = re.compile(rb"^-?[0-9]{1,6}$")
_HEX4 = re.compile(rb"^[0-9A-F]{4}$")
_META_TOKEN = re.compile(r"^[A-Za-z0-9_.:/+\-]+$")
_PRINTABLE = bytes(range(0x20, 0x7F))


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, xorout 0).

    Check value: ``crc16(b"123456789") == 0x29B1``. ``binascii.crc_hqx`` computes it in C.
    """
    return binascii.crc_hqx(data, 0xFFFF)


def quantize_wheel_speed(v, vscale: int = DEFAULT_META["vscale"]) -> np.ndarray:
    """Wheel speeds on the wire grid: ``round_half_even(v * vscale) / vscale``.

    The simulator applies this to its commanded speeds so that a recording replays to
    identical arrays. Idempotent; ``decode(encode(v)) == quantize_wheel_speed(v)``.

    Args:
        v: (...,) speeds  # [unit/s]
        vscale: wire integers per unit/s (10: mm/s for a cm run)

    Returns:
        (...,) float64 speeds on the grid  # [unit/s]
    """
    vscale = _check_vscale(vscale)
    return np.round(np.asarray(v, dtype=np.float64) * vscale) / vscale


def quantize_time(t) -> np.ndarray:
    """Timestamps on the wire grid (whole milliseconds): ``round_half_even(t * 1000) / 1000``.

    A simulator with dt = 0.05 s should build ``t = (k * 50) / 1000`` (integers divided
    once), which this leaves unchanged; ``k * 0.05`` is not always on the grid.

    Args:
        t: (...,) times  # [s]

    Returns:
        (...,) float64 times  # [s]
    """
    return np.round(np.asarray(t, dtype=np.float64) * 1000.0) / 1000.0


def _check_vscale(vscale) -> int:
    if isinstance(vscale, bool) or not isinstance(vscale, (int, np.integer)) or vscale < 1:
        raise ValueError(f"vscale must be a positive integer (wire units per unit/s), got {vscale!r}")
    return int(vscale)


def _with_crc(payload: bytes) -> bytes:
    return payload + b"*%04X\n" % crc16(payload)


def encode_header(meta: dict | None = None) -> bytes:
    """The ``#TM1 key=value ...*HHHH`` header line.

    Args:
        meta: header values; missing keys of :data:`DEFAULT_META` are filled in. Keys and
            values must be non-empty tokens of ``[A-Za-z0-9_.:/+-]`` (no spaces, ``=``, ``*``).
            Keys ``protocol`` and ``header_seen`` (added by the decoder) are skipped.

    Returns:
        the header line, terminated by ``\\n``
    """
    merged = dict(DEFAULT_META)
    merged.update({k: v for k, v in (meta or {}).items() if k not in ("protocol", "header_seen")})
    _check_vscale(merged["vscale"])
    parts = [b"#" + PROTOCOL.encode()]
    for key, value in merged.items():
        k, v = str(key), str(value)
        if not (_META_TOKEN.match(k) and _META_TOKEN.match(v)):
            raise ValueError(f"meta[{key!r}] = {value!r}: keys and values must be tokens of "
                             "[A-Za-z0-9_.:/+-] (no spaces, '=' or '*')")
        parts.append(f"{k}={v}".encode())
    payload = b" ".join(parts)
    if len(payload) + 5 > MAX_LINE:
        raise ValueError(f"meta makes a header of {len(payload) + 5} bytes; at most {MAX_LINE}")
    return _with_crc(payload)


def encode_sample(seq: int, t: float, wheel_speed, ir_adc, mark: bool, *,
                  vscale: int = DEFAULT_META["vscale"]) -> bytes:
    """One sample line.

    Args:
        seq: sequence number (sent modulo 65536)
        t: timestamp  # [s], >= 0, sent as round(t * 1000) ms modulo 2**32
        wheel_speed: (2,) commanded (v_left, v_right)  # [unit/s], sent as round(v * vscale)
        ir_adc: (S,) read_u16 values in [0, 65535]
        mark: mark detected at this sample
        vscale: wire integers per unit/s

    Returns:
        the sample line, terminated by ``\\n``
    """
    vscale = _check_vscale(vscale)
    ws = np.asarray(wheel_speed, dtype=np.float64).reshape(-1)
    if ws.shape != (2,):
        raise ValueError(f"wheel_speed must have shape (2,) [v_left, v_right], got {ws.shape}")
    adc = np.asarray(ir_adc).reshape(-1)
    if adc.size == 0 or np.any(adc < 0) or np.any(adc > 65535):
        raise ValueError("ir_adc must be a non-empty (S,) array of read_u16 values in [0, 65535]")
    if not (np.isfinite(t) and t >= 0):
        raise ValueError(f"t must be a finite time >= 0 [s], got {t!r}")
    lines = _encode_rows(np.array([seq], dtype=np.int64), np.array([t], dtype=np.float64),
                         ws.reshape(1, 2), adc.reshape(1, -1).astype(np.int64),
                         np.array([bool(mark)]), vscale)
    return lines


def _encode_rows(seq, t, wheel_speed, ir_adc, mark, vscale: int) -> bytes:
    """Lines for N rows (already validated arrays). Loop over samples (time steps) only."""
    seq_w = np.mod(seq, SEQ_MODULUS)
    t_w = np.mod(np.round(t * 1000.0).astype(np.int64), TIME_MODULUS_MS)
    v_w = np.round(wheel_speed * vscale)
    if np.any(np.abs(v_w) > 999_999):
        raise ValueError(f"wheel_speed * vscale must stay within +-999999, got up to {np.abs(v_w).max()}")
    v_w = v_w.astype(np.int64)
    cols = np.column_stack([seq_w, t_w, v_w, ir_adc.astype(np.int64), mark.astype(np.int64)])
    out = []
    for row in cols.tolist():
        out.append(_with_crc(",".join(map(str, row)).encode("ascii")))
    return b"".join(out)


def encode_samples(samples: RobotSamples, *, header: bool = True) -> bytes:
    """A whole recording: the header (from ``samples.meta``) and one line per sample.

    Args:
        samples: N samples; ``meta["vscale"]`` (default 10) sets the speed resolution
        header: write the header line first

    Returns:
        the byte stream a robot would send
    """
    meta = dict(DEFAULT_META)
    meta.update({k: v for k, v in samples.meta.items() if k not in ("protocol", "header_seen")})
    meta["sensors"] = samples.n_sensors
    vscale = _check_vscale(meta["vscale"])
    if len(samples) and (not np.all(np.isfinite(samples.t)) or np.any(samples.t < 0)):
        raise ValueError("samples.t must be finite times >= 0 [s]")
    body = _encode_rows(samples.seq, samples.t, samples.wheel_speed, samples.ir_adc,
                        samples.mark, vscale)
    return (encode_header(meta) if header else b"") + body


class TelemetrySample(NamedTuple):
    """One decoded sample (sequence number and time unwrapped).

    Attributes:
        seq: unwrapped sequence number
        t_ms: unwrapped timestamp  # [ms]
        wheel_speed: (v_left, v_right)  # [unit/s]
        ir_adc: one read_u16 value per sensor
        mark: mark detected
    """

    seq: int
    t_ms: int
    wheel_speed: tuple[float, float]
    ir_adc: tuple[int, ...]
    mark: bool


def _parse_meta_value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


class StreamParser:
    """Incremental TM1 parser: feed it bytes as they arrive, get samples back in order.

    Line rules, checked in this order (the first that applies counts the line, which is
    then skipped): over ``max_line`` bytes -> ``overlong``; empty -> ``blank``; a byte
    outside printable ASCII -> ``non_ascii``; first byte neither digit nor ``#`` ->
    ``garbage``; no ``*HHHH`` at the end -> ``truncated``; CRC mismatch -> ``bad_checksum``;
    bad fields -> ``bad_format`` (``bad_header`` for a header).

    Sequence rules. Sequence numbers and times are unwrapped against the newest sample seen
    (signed difference modulo 65536 and 2**32). A sample ``d`` ahead with time moving
    forward is new; ``d`` in ``[-history, 0]`` is old: a ``duplicate`` if that number was
    already seen, ``late`` if it was already released past (given up as lost), else
    ``reordered`` and put back in place. Anything else (far behind, or ahead while time goes back or stands
    still, as after a robot reboot) is a ``resync``: the samples held are released, and the
    new sample is numbered right after the last one, one nominal period later, so the
    output stays strictly increasing in seq and t. Samples are released as soon as they are
    the next number; after a gap, up to ``reorder_window`` samples are held back waiting for
    the missing ones, then released, and the missing ones count as ``lost``. Limitation: a
    robot that reboots less than ``history`` samples after its previous start looks like a
    run of late and duplicate lines until its numbers pass the old ones.

    Args:
        reorder_window: how many samples may be held back waiting for a missing one
        history: how far back (in sequence numbers) a line is still recognised as old
            (duplicate, late or reordered) rather than a resync; at least ``reorder_window``
        max_line: longest accepted line in bytes (without the terminator)
    """

    def __init__(self, *, reorder_window: int = 4, history: int = 64, max_line: int = MAX_LINE) -> None:
        if isinstance(reorder_window, bool) or not isinstance(reorder_window, int) or reorder_window < 0:
            raise ValueError(f"reorder_window must be an integer >= 0, got {reorder_window!r}")
        if isinstance(history, bool) or not isinstance(history, int) or history < max(reorder_window, 1):
            raise ValueError(f"history must be an integer >= max(reorder_window, 1), got {history!r}")
        if not isinstance(max_line, int) or max_line < 16:
            raise ValueError(f"max_line must be an integer >= 16 [bytes], got {max_line!r}")
        self.reorder_window = reorder_window
        self.history = history
        self.max_line = max_line
        self.counts: dict[str, int] = {k: 0 for k in COUNT_KEYS}
        self.meta: dict = dict(DEFAULT_META, protocol=PROTOCOL, header_seen=False)
        self.n_sensors: int | None = None
        self._buf = bytearray()
        self._skipping = False  # inside an over-long line: drop bytes up to the next \n
        self._ref: tuple[int, int, int, int] | None = None  # (wire seq, wire t, seq, t_ms)
        self._held: dict[int, TelemetrySample] = {}
        self._last_released: int | None = None
        self._last_t: int | None = None
        self._recent: deque[int] = deque(maxlen=history + 1)
        self._recent_set: set[int] = set()
        self._marks = 0

    @property
    def bad_lines(self) -> int:
        """Lines that could not be used (sum of :data:`BAD_LINE_KEYS`)."""
        return sum(self.counts[k] for k in BAD_LINE_KEYS)

    @property
    def marks(self) -> int:
        """Released samples with the mark flag set."""
        return self._marks

    def feed(self, data: bytes) -> list[TelemetrySample]:
        """Parse more bytes; never raises on their content.

        Args:
            data: bytes as they arrived (any chunking)

        Returns:
            the samples released by this call, in sequence order
        """
        out: list[TelemetrySample] = []
        if not data:
            return out
        self._buf += bytes(data)
        while True:
            nl = self._buf.find(b"\n")
            if nl < 0:
                if len(self._buf) > self.max_line + 1:  # +1: a pending '\r'
                    if not self._skipping:
                        self.counts["lines"] += 1
                        self.counts["overlong"] += 1
                    self._skipping = True
                    self._buf.clear()
                break
            line = bytes(self._buf[:nl])
            del self._buf[: nl + 1]
            if self._skipping:  # tail of an over-long line, already counted
                self._skipping = False
                continue
            self._line(line, out)
        return out

    def flush(self) -> list[TelemetrySample]:
        """End of stream: an unterminated last line counts as truncated; release all held.

        Returns:
            the samples still held, in sequence order
        """
        out: list[TelemetrySample] = []
        if self._buf and not self._skipping:
            self.counts["lines"] += 1
            self.counts["truncated"] += 1
        self._buf.clear()
        self._skipping = False
        self._release_all(out)
        return out

    # -- lines -------------------------------------------------------------------------
    def _line(self, line: bytes, out: list) -> None:
        self.counts["lines"] += 1
        if line.endswith(b"\r"):
            line = line[:-1]
        if len(line) > self.max_line:
            self.counts["overlong"] += 1
            return
        if not line:
            self.counts["blank"] += 1
            return
        if line.translate(None, _PRINTABLE):  # any byte left is not printable ASCII
            self.counts["non_ascii"] += 1
            return
        first = line[:1]
        if not (first.isdigit() or first == b"#"):
            self.counts["garbage"] += 1
            return
        if len(line) < 6 or line[-5:-4] != b"*" or not _HEX4.match(line[-4:]):
            self.counts["truncated"] += 1
            return
        payload = line[:-5]
        if crc16(payload) != int(line[-4:], 16):
            self.counts["bad_checksum"] += 1
            return
        if first == b"#":
            self._header(payload)
        else:
            self._sample(payload, out)

    def _header(self, payload: bytes) -> None:
        tokens = payload.decode("ascii").split(" ")
        if tokens[0] != "#" + PROTOCOL:
            self.counts["bad_header"] += 1
            return
        meta = dict(DEFAULT_META)
        for tok in tokens[1:]:
            key, sep, value = tok.partition("=")
            if not (sep and key and value):
                self.counts["bad_header"] += 1
                return
            meta[key] = _parse_meta_value(value)
        sensors, vscale = meta.get("sensors"), meta.get("vscale")
        if not (isinstance(sensors, int) and sensors >= 1 and isinstance(vscale, int) and vscale >= 1
                and isinstance(meta.get("rate_hz"), (int, float)) and meta["rate_hz"] > 0):
            self.counts["bad_header"] += 1
            return
        if self.n_sensors is not None and sensors != self.n_sensors:
            self.counts["bad_header"] += 1  # the output arrays have a fixed sensor count
            return
        self.counts["headers"] += 1
        new = dict(meta, protocol=PROTOCOL, header_seen=True)
        if self.meta["header_seen"] and new != self.meta:
            self.counts["header_changed"] += 1
        self.meta = new
        self.n_sensors = sensors

    def _sample(self, payload: bytes, out: list) -> None:
        fields = payload.split(b",")
        n_sensors = self.n_sensors if self.n_sensors is not None else len(fields) - 5
        if n_sensors < 1 or len(fields) != 5 + n_sensors:
            self.counts["bad_format"] += 1
            return
        seq_b, t_b, vl_b, vr_b, *adc_b, mark_b = fields
        if not (_UINT.match(seq_b) and _UINT.match(t_b) and _SINT.match(vl_b) and _SINT.match(vr_b)
                and all(_UINT.match(a) for a in adc_b) and mark_b in (b"0", b"1")):
            self.counts["bad_format"] += 1
            return
        wseq, wt, adc = int(seq_b), int(t_b), tuple(int(a) for a in adc_b)
        if wseq >= SEQ_MODULUS or wt >= TIME_MODULUS_MS or max(adc) > 65535:
            self.counts["bad_format"] += 1
            return
        self.n_sensors = n_sensors
        vscale = self.meta["vscale"]
        speed = (int(vl_b) / vscale, int(vr_b) / vscale)  # one correctly rounded division
        self._place(wseq, wt, speed, adc, mark_b == b"1", out)

    # -- sequence ----------------------------------------------------------------------
    def _place(self, wseq: int, wt: int, speed, adc, mark: bool, out: list) -> None:
        if self._ref is None:
            seq, t_ms = wseq, wt
            self._ref = (wseq, wt, seq, t_ms)
        else:
            rws, rwt, rseq, rt = self._ref
            d = (wseq - rws + SEQ_MODULUS // 2) % SEQ_MODULUS - SEQ_MODULUS // 2
            dt = (wt - rwt + TIME_MODULUS_MS // 2) % TIME_MODULUS_MS - TIME_MODULUS_MS // 2
            if d > 0 and dt > 0:
                seq, t_ms = rseq + d, rt + dt
                self._ref = (wseq, wt, seq, t_ms)
            elif -self.history <= d <= 0:
                seq, t_ms = rseq + d, rt + dt
                if seq in self._held or seq in self._recent_set:
                    self.counts["duplicate"] += 1
                    return
                if self._last_released is not None and seq <= self._last_released:
                    self.counts["late"] += 1
                    return
                self.counts["reordered"] += 1
            else:
                self.counts["resync"] += 1
                self._release_all(out)
                base_seq = max(rseq, self._last_released if self._last_released is not None else rseq)
                period_ms = max(1, int(round(1000.0 / float(self.meta["rate_hz"]))))
                seq = base_seq + 1
                t_ms = max(rt, self._last_t if self._last_t is not None else rt) + period_ms
                self._ref = (wseq, wt, seq, t_ms)
        self._held[seq] = TelemetrySample(seq, t_ms, speed, adc, mark)
        while self._held:
            first = min(self._held)
            if (self._last_released is None or first == self._last_released + 1
                    or len(self._held) > self.reorder_window):
                self._release(first, out)
            else:
                break

    def _release(self, seq: int, out: list) -> None:
        sample = self._held.pop(seq)
        if self._last_released is not None and seq > self._last_released + 1:
            self.counts["gaps"] += 1
            self.counts["lost"] += seq - self._last_released - 1
        self._last_released = seq
        self._last_t = sample.t_ms
        if len(self._recent) == self._recent.maxlen:
            self._recent_set.discard(self._recent[0])
        self._recent.append(seq)
        self._recent_set.add(seq)
        self.counts["samples"] += 1
        self._marks += int(sample.mark)
        out.append(sample)

    def _release_all(self, out: list) -> None:
        for seq in sorted(self._held):
            self._release(seq, out)


def to_robot_samples(parsed: list[TelemetrySample], meta: dict, n_sensors: int | None) -> RobotSamples:
    """The parser's samples as one RobotSamples (``meta``: the header in force, ``parser.meta``;
    ``n_sensors``: ``parser.n_sensors``, or None for the header's count)."""
    n = len(parsed)
    s = n_sensors if n_sensors is not None else int(meta.get("sensors", 2))
    if n == 0:
        return RobotSamples(seq=np.zeros(0, np.int64), t=np.zeros(0), wheel_speed=np.zeros((0, 2)),
                            ir_adc=np.zeros((0, s), np.uint16), mark=np.zeros(0, bool), meta=dict(meta))
    t_ms = np.fromiter((p.t_ms for p in parsed), dtype=np.int64, count=n)
    return RobotSamples(
        seq=np.fromiter((p.seq for p in parsed), dtype=np.int64, count=n),
        t=t_ms / 1000.0,  # exact int64 -> float64, then one correctly rounded division
        wheel_speed=np.array([p.wheel_speed for p in parsed], dtype=np.float64),
        ir_adc=np.array([p.ir_adc for p in parsed], dtype=np.uint16),
        mark=np.fromiter((p.mark for p in parsed), dtype=bool, count=n),
        meta=dict(meta),
    )


def decode_bytes(data: bytes, *, reorder_window: int = 4) -> tuple[RobotSamples, dict]:
    """Decode a whole byte stream (never raises on its content).

    Args:
        data: the raw bytes, e.g. a recording
        reorder_window: see :class:`StreamParser`

    Returns:
        (samples, counts): the decoded samples (``meta`` from the last valid header, or
        :data:`DEFAULT_META` with ``header_seen=False``) and the parser counts
    """
    parser = StreamParser(reorder_window=reorder_window)
    parsed = parser.feed(data) + parser.flush()
    return to_robot_samples(parsed, parser.meta, parser.n_sensors), dict(parser.counts)


def read_recording(path, *, reorder_window: int = 4) -> tuple[RobotSamples, dict]:
    """Decode a recording file written by ``python -m torchmap.record``.

    Args:
        path: file of raw telemetry bytes
        reorder_window: see :class:`StreamParser`

    Returns:
        (samples, counts), as :func:`decode_bytes`
    """
    with open(path, "rb") as fh:
        return decode_bytes(fh.read(), reorder_window=reorder_window)


def stream_samples(samples: RobotSamples, port_url: str, *, rate_factor: float = 1.0,
                   faults=None, seed: int = 0, baudrate: int = 9600,
                   header_every_s: float = 10.0, open_port=None, sleep=time.sleep):
    """Send samples over a serial port or socket as the robot would, in real time.

    Line k is written when ``(t_k - t_0) / rate_factor`` seconds have passed since the start
    (``rate_factor=0`` writes as fast as possible). The header is sent first and repeated
    every ``header_every_s`` of sample time so a recorder started late still gets it.

    Args:
        samples: what to send
        port_url: anything ``serial.serial_for_url`` accepts (device, ``socket://h:p``, ...)
        rate_factor: playback speed-up (1: real time)
        faults: a :class:`torchmap.sim.faults.FaultSpec`, applied to the sample lines, or None
        seed: seed of the fault injection
        baudrate: serial baud rate (ignored by sockets)
        header_every_s: header repetition period  # [s] of sample time; 0: only once
        open_port: port factory (default ``serial.serial_for_url``), for tests
        sleep: the sleep function, for tests

    Returns:
        the :class:`torchmap.sim.faults.FaultLog` of what was injected (empty without faults)
    """
    from torchmap.sim import faults as _faults

    if not (np.isfinite(rate_factor) and rate_factor >= 0):
        raise ValueError(f"rate_factor must be >= 0 (0: as fast as possible), got {rate_factor!r}")
    header = encode_header(dict(samples.meta, sensors=samples.n_sensors))
    if len(samples) == 0:
        lines = []
    else:
        lines = encode_samples(samples, header=False).splitlines(keepends=True)
    body = b"".join(lines)
    ends = np.cumsum([len(x) for x in lines]).astype(np.int64)
    if faults is not None:
        body, log = _faults.inject_faults(body, faults, seed=seed)
        ends = log.map_offsets(ends)
    else:
        log = _faults.FaultLog()
    if open_port is None:
        import serial
        open_port = serial.serial_for_url
    port = open_port(port_url, baudrate=baudrate, timeout=1.0, write_timeout=5.0)
    try:
        port.write(header)
        start = time.monotonic()
        last_header_t = samples.t[0] if len(samples) else 0.0
        prev_end = 0
        for k in range(len(lines)):
            if rate_factor > 0:
                wait = start + (samples.t[k] - samples.t[0]) / rate_factor - time.monotonic()
                if wait > 0:
                    sleep(wait)
            if header_every_s > 0 and samples.t[k] - last_header_t >= header_every_s:
                port.write(header)
                last_header_t = samples.t[k]
            port.write(body[prev_end: ends[k]])
            prev_end = int(ends[k])
        if prev_end < len(body):
            port.write(body[prev_end:])
        port.flush()
    finally:
        port.close()
    return log
