"""``python -m torchmap.sim``: simulate a configured run and stream it as the robot would.

The simulated run's telemetry (TM1 lines, ``docs/telemetry.md``) goes to a serial port or
socket at the real sample rate or ``--rate-factor`` times faster, or straight to a file with
``--write``. Faults of a noisy link can be injected with a seed; what was injected is
written as JSON (``--fault-log``), with offsets into the clean sample-line stream so that a
test or a user can compare it with the parser's counts.

Usage::

    python -m torchmap.record --port /dev/pts/5 --out run.tm1 &         # the PC side
    python -m torchmap.sim --port /dev/pts/4 --rate-factor 20             # the "robot"
    python -m torchmap.sim --port socket://127.0.0.1:7000 --loops 5 \\
        --faults bit_flips=20,dropped_bytes=10,garbage_bursts=3,missed_marks=1 \\
        --fault-seed 7 --fault-log faults.json
    python -m torchmap.sim --write run.tm1 --config torchmap/configs/small.toml

The run is the one ``python -m torchmap.fit`` simulates for the same config (``--config``,
``--set``; ``--loops`` and ``--seed`` are shorthands for ``run.loops`` and ``run.seed``), so
``python -m torchmap.fit --telemetry`` on a clean recording of it gives the same map.

Exit codes: 0 when everything was sent, 2 when nothing could start (bad option or config,
the port cannot be opened, the output file exists), 130 when interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import re
import sys
import time
from pathlib import Path

import numpy as np
import serial

from torchmap.config import ConfigError, load_config
from torchmap.io import atomic_savez, atomic_write_json
from torchmap.readers.telemetry import stream_samples
from torchmap.sim import SimParams, World, simulate
from torchmap.sim.faults import FaultLog, FaultSpec, miss_marks

__all__ = ["FAULT_KEYS", "parse_faults", "sim_params_from_config", "simulate_config", "main"]

_PROG = "torchmap.sim"

#: Keys of ``--faults``: the three byte faults of :class:`torchmap.sim.faults.FaultSpec` and the
#: missed marks of :func:`torchmap.sim.faults.miss_marks`.
FAULT_KEYS = ("bit_flips", "dropped_bytes", "garbage_bursts", "missed_marks")

_META_BAD = re.compile(r"[^A-Za-z0-9_.:/+\-]")  # characters a TM1 header token may not hold


def parse_faults(text: str | None) -> dict[str, int]:
    """Parse ``--faults``: comma-separated ``key=count`` with keys from :data:`FAULT_KEYS`.

    Args:
        text: e.g. ``"bit_flips=5,missed_marks=1"``; None or ``""`` for no faults

    Returns:
        a count >= 0 for every key of :data:`FAULT_KEYS` (0 where not given)

    Raises:
        ValueError: on an unknown key, a repeated key or a count that is not an integer >= 0
    """
    counts = {k: 0 for k in FAULT_KEYS}
    seen: set[str] = set()
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in counts:
            raise ValueError(f"--faults: {item!r} must be key=count with key one of {', '.join(FAULT_KEYS)}")
        if key in seen:
            raise ValueError(f"--faults: {key} given twice")
        if not re.fullmatch(r"[0-9]+", value.strip()):
            raise ValueError(f"--faults: {key} must be an integer >= 0, got {value.strip()!r}")
        counts[key] = int(value)
        seen.add(key)
    return counts


def sim_params_from_config(cfg):
    """The :class:`~torchmap.sim.SimParams` of a resolved config.

    ``run.loops`` and ``run.seed`` give the number of loops and the noise seed; ``sim.*`` the
    controller, noise and IR chain; ``robot.*`` the wheel base and the two IR mounts at
    ``(ir_offset, +-ir_angle_deg)``; ``sensor.*`` the Sharp calibration and ADC reference. This
    is the mapping ``torchmap.fit`` uses, so both produce the same run for a config.

    Args:
        cfg: a :class:`torchmap.config.Config` from :func:`torchmap.config.load_config`

    Returns:
        SimParams
    """
    angle = math.radians(cfg.robot.ir_angle_deg)  # [rad]
    fx, fy = cfg.robot.ir_offset  # [cm] forward, left
    s = cfg.sim
    return SimParams(
        loops=cfg.run.loops, seed=cfg.run.seed, dt=s.dt, speed=s.speed, lookahead=s.lookahead,
        max_wheel_speed=s.max_wheel_speed, wheel_base=cfg.robot.wheel_base, head_offset=s.head_offset,
        motion_noise=tuple(s.motion_noise), ir_mounts=((fx, fy, angle), (fx, fy, -angle)),
        ir_noise_volts=s.ir_noise_volts, ir_noise_rel=s.ir_noise_rel, ir_far_distance=s.ir_far_distance,
        ir_coef=cfg.sensor.sharp_coef, ir_power=cfg.sensor.sharp_power, adc_vref=cfg.sensor.adc_vref,
        max_loop_factor=s.max_loop_factor,
    )


def simulate_config(cfg):
    """Simulate the run a config describes: the world file ``sim.world``, :func:`sim_params_from_config`.

    Returns:
        :class:`~torchmap.sim.SimRun`
    """
    return simulate(World.from_toml(cfg.sim.world), sim_params_from_config(cfg))


class _CountingPort:
    """Wraps a port (or a file) and counts the bytes written to it."""

    def __init__(self, port) -> None:
        self.port = port
        self.bytes = 0

    def write(self, data: bytes) -> int:
        self.port.write(data)
        self.bytes += len(data)
        return len(data)

    def flush(self) -> None:
        self.port.flush()

    def close(self) -> None:
        self.port.close()


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=f"python -m {_PROG}",
        description="Simulate the paper's experiment for a config and send its TM1 telemetry to a "
                    "serial port or socket as the robot would (or write it to a file), optionally "
                    "with seeded link faults.",
        epilog="Example: python -m torchmap.sim --port socket://127.0.0.1:7000 --rate-factor 20 "
               "--faults bit_flips=5,missed_marks=1 --fault-log faults.json",
    )
    dest = ap.add_mutually_exclusive_group(required=True)
    dest.add_argument("--port", metavar="PORT",
                      help="where to send: a device path (/dev/ttyUSB0, /dev/pts/N) or any pyserial URL "
                           "(socket://HOST:PORT, spy://..., loop://; loop:// is read by nobody outside "
                           "this process, so it fills up after 4 KiB)")
    dest.add_argument("--write", metavar="FILE",
                      help="write the byte stream (header, sample lines, faults) to FILE instead of a port, "
                           "as fast as possible; it is what a recorder on the port would have recorded")
    ap.add_argument("--config", metavar="FILE", default=None,
                    help="TOML run config, as for torchmap.fit (default: the packaged paper.toml)")
    ap.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], dest="overrides",
                    help="override one config value (TOML literal; repeatable), e.g. --set sim.speed=10")
    ap.add_argument("--loops", type=int, default=None, metavar="N", help="number of loops (run.loops)")
    ap.add_argument("--seed", type=int, default=None, metavar="S", help="simulator noise seed (run.seed)")
    ap.add_argument("--rate-factor", type=float, default=1.0, metavar="X",
                    help="send X times faster than the sample rate (default 1: real time; 0: as fast as "
                         "possible). A real serial link caps it: 9600 baud carries about 1.3x the 20 Hz "
                         "stream (docs/telemetry.md); pseudo-terminals and sockets have no such limit")
    ap.add_argument("--baud", type=int, default=9600, metavar="B",
                    help="serial baud rate (default 9600; ignored by sockets)")
    ap.add_argument("--header-every", type=float, default=10.0, metavar="SECONDS",
                    help="repeat the header every SECONDS of sample time (default 10; 0: once at the start)")
    ap.add_argument("--faults", default="", metavar="SPEC",
                    help="faults to inject, comma-separated key=count: bit_flips (bytes with one bit "
                         "inverted), dropped_bytes (bytes removed), garbage_bursts (runs of 1-16 random "
                         "bytes inserted), missed_marks (mark flags cleared before encoding). Byte faults "
                         "hit only sample lines, never header lines")
    ap.add_argument("--fault-seed", type=int, default=0, metavar="S",
                    help="seed of the fault positions and contents (default 0)")
    ap.add_argument("--fault-log", metavar="FILE", default=None,
                    help="write what was sent and injected as JSON (offsets into the clean stream of "
                         "sample lines, missed mark sequence numbers, bytes sent)")
    ap.add_argument("--out-samples", metavar="FILE", default=None,
                    help="write the samples that were encoded (after missed marks) as .npz arrays seq, t, "
                         "wheel_speed, ir_adc, mark")
    ap.add_argument("--overwrite", action="store_true", help="let --write replace an existing file")
    return ap


def _error(message: str) -> int:
    print(f"{_PROG}: error: {message}", file=sys.stderr, flush=True)
    return 2


def _wire_meta(meta: dict) -> dict:
    """Header-safe metadata: in string values (a world name with spaces), characters a TM1
    token may not hold become ``_``; numbers are kept (the encoder needs ``vscale`` an int)."""
    return {k: (_META_BAD.sub("_", v) or "_") if isinstance(v, str) else v for k, v in meta.items()}


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m torchmap.sim``; returns the exit code."""
    ap = _parser()
    args = ap.parse_args(argv)
    if not (math.isfinite(args.rate_factor) and args.rate_factor >= 0):
        ap.error("--rate-factor must be >= 0 (0: as fast as possible)")
    if not (math.isfinite(args.header_every) and args.header_every >= 0):
        ap.error("--header-every must be >= 0 [s]")
    if args.baud < 1:
        ap.error("--baud must be a positive integer")
    if args.fault_seed < 0:
        ap.error("--fault-seed must be an integer >= 0")
    try:
        fault_counts = parse_faults(args.faults)
    except ValueError as exc:
        ap.error(str(exc))
    if args.write is not None and os.path.exists(args.write) and not args.overwrite:
        return _error(f"{args.write} exists; refusing to overwrite it (use --overwrite)")

    overrides = list(args.overrides)
    if args.loops is not None:  # shorthands go last, so they win over --set
        overrides.append(f"run.loops={args.loops}")
    if args.seed is not None:
        overrides.append(f"run.seed={args.seed}")
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as exc:
        return _error(f"config: {exc}")
    if cfg.input.source != "sim":
        return _error(f'input.source is {cfg.input.source!r}; python -m {_PROG} simulates ("sim") runs only')
    if not Path(cfg.sim.world).is_file():
        return _error(f"sim.world: world file {cfg.sim.world!r} does not exist")

    try:
        run = simulate_config(cfg)
    except (ValueError, RuntimeError) as exc:  # a SimParams value the config check misses (dt), a lost robot
        return _error(f"simulator: {exc}")
    samples = run.samples
    samples.meta = _wire_meta(samples.meta)
    log = FaultLog()
    if fault_counts["missed_marks"]:
        samples, log = miss_marks(samples, fault_counts["missed_marks"], seed=args.fault_seed)
    byte_faults = {k: fault_counts[k] for k in ("bit_flips", "dropped_bytes", "garbage_bursts")}
    spec = FaultSpec(**byte_faults) if any(byte_faults.values()) else None

    counter: dict[str, _CountingPort] = {}
    if args.write is not None:
        target = args.write

        def open_port(url, **kwargs):  # the file stands in for the port
            counter["port"] = _CountingPort(open(url, "wb" if args.overwrite else "xb"))
            return counter["port"]

        rate_factor = 0.0
    else:
        target = args.port

        def open_port(url, **kwargs):
            counter["port"] = _CountingPort(serial.serial_for_url(url, **kwargs))
            return counter["port"]

        rate_factor = args.rate_factor
    duration = float(samples.t[-1] - samples.t[0]) if len(samples) else 0.0  # [s] of sample time
    eta = f", about {duration / rate_factor:.1f} s" if rate_factor > 0 else ""
    print(f"{_PROG}: sending {len(samples)} samples ({cfg.run.loops} loops, {duration:.1f} s of sample time"
          f"{eta}) to {target}", file=sys.stderr, flush=True)
    start = time.monotonic()
    try:
        byte_log = stream_samples(samples, target, rate_factor=rate_factor, faults=spec, seed=args.fault_seed,
                                  baudrate=args.baud, header_every_s=args.header_every, open_port=open_port)
    except (serial.SerialException, OSError, queue.Full) as exc:
        if "port" not in counter:
            return _error(f"cannot open {target}: {exc}")
        # A write timeout (SerialTimeoutException; queue.Full from loop://) means nobody is reading.
        reason = str(exc) or "the port accepted no data for 5 s; is anything reading it?"
        return _error(f"sending to {target} failed after {counter['port'].bytes} bytes: {reason}")
    except KeyboardInterrupt:
        sent = counter["port"].bytes if "port" in counter else 0
        print(f"\n{_PROG}: interrupted after {sent} bytes", file=sys.stderr, flush=True)
        return 130
    byte_log.missed_mark_seqs = list(log.missed_mark_seqs)
    elapsed = time.monotonic() - start
    sent = counter["port"].bytes

    if args.fault_log is not None:
        injected = byte_log.to_dict()
        atomic_write_json(args.fault_log, {
            "target": target, "config": args.config, "loops": cfg.run.loops, "seed": cfg.run.seed,
            "fault_seed": args.fault_seed, "rate_factor": rate_factor, "header_every_s": args.header_every,
            "samples": len(samples), "marks": int(np.count_nonzero(samples.mark)), "bytes_sent": sent,
            "requested": fault_counts,
            "injected_counts": {k: len(injected[k]) for k in FAULT_KEYS},
            "offsets_note": "byte offsets index the clean stream of sample lines (without header lines); "
                            "a garbage burst is inserted just before the byte at its offset",
            "injected": injected,
        })
    if args.out_samples is not None:
        atomic_savez(args.out_samples, seq=samples.seq, t=samples.t, wheel_speed=samples.wheel_speed,
                     ir_adc=samples.ir_adc, mark=samples.mark)
    injected_text = ", ".join(f"{k}={len(v)}" for k, v in byte_log.to_dict().items() if len(v)) or "none"
    print(f"{_PROG}: sent {len(samples)} samples, {sent} bytes in {elapsed:.1f} s to {target}; "
          f"faults injected: {injected_text}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
