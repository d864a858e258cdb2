"""What the robot sends: one sample per control period, as arrays.

This is the single in-memory form of robot telemetry. The simulator produces it, the
telemetry decoder (serial link or recording) produces it, and the pipeline consumes it:
nothing downstream knows where the samples came from.

Sample k carries the commanded wheel speeds held from its timestamp to the next sample's,
the IR readings taken at its timestamp (at the pose the robot has then), and a flag that is
set when the reflectance sensors detect the mark at that sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RobotSamples"]


@dataclass
class RobotSamples:
    """N robot samples.

    Attributes:
        seq: (N,) int64 sequence numbers (increasing by one on a clean link)
        t: (N,) float64 timestamps  # [s]
        wheel_speed: (N, 2) float64 commanded (v_left, v_right)  # [unit/s], unit of the run
        ir_adc: (N, S) uint16 raw ADC readings (mbed ``read_u16``), one column per sensor
        mark: (N,) bool, True where the mark was detected
        meta: free-form header values (protocol version, sample rate, units, ...)
    """

    seq: np.ndarray
    t: np.ndarray
    wheel_speed: np.ndarray
    ir_adc: np.ndarray
    mark: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.seq = np.asarray(self.seq, dtype=np.int64).reshape(-1)
        n = self.seq.shape[0]
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        self.wheel_speed = np.asarray(self.wheel_speed, dtype=np.float64).reshape(n, 2)
        ir = np.asarray(self.ir_adc)
        if n == 0:  # reshape(0, -1) is undefined: keep the sensor count of a (0, S) array
            ir = ir.reshape(0, ir.shape[-1] if ir.ndim == 2 else 0)
        if ir.ndim == 1:
            ir = ir.reshape(n, -1)
        if ir.size and (np.any(ir < 0) or np.any(ir > 65535)):
            raise ValueError("ir_adc must hold read_u16 values in [0, 65535]")
        self.ir_adc = ir.astype(np.uint16).reshape(n, -1) if n else ir.astype(np.uint16)
        self.mark = np.asarray(self.mark, dtype=bool).reshape(-1)
        for name in ("t", "mark"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name} has {getattr(self, name).shape[0]} samples, seq has {n}")

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    @property
    def n_sensors(self) -> int:
        return int(self.ir_adc.shape[1])

    def take(self, index) -> "RobotSamples":
        """A subset (slice, integer array or boolean mask) with the same meta."""
        return RobotSamples(
            seq=self.seq[index], t=self.t[index], wheel_speed=self.wheel_speed[index],
            ir_adc=self.ir_adc[index], mark=self.mark[index], meta=dict(self.meta),
        )

    def equals(self, other: "RobotSamples") -> bool:
        """Exact equality of all arrays (meta ignored)."""
        return (
            len(self) == len(other)
            and np.array_equal(self.seq, other.seq)
            and np.array_equal(self.t, other.t)
            and np.array_equal(self.wheel_speed, other.wheel_speed)
            and np.array_equal(self.ir_adc, other.ir_adc)
            and np.array_equal(self.mark, other.mark)
        )

    @staticmethod
    def concatenate(parts: list["RobotSamples"]) -> "RobotSamples":
        if not parts:
            raise ValueError("concatenate needs at least one RobotSamples")
        return RobotSamples(
            seq=np.concatenate([p.seq for p in parts]),
            t=np.concatenate([p.t for p in parts]),
            wheel_speed=np.concatenate([p.wheel_speed for p in parts]),
            ir_adc=np.concatenate([p.ir_adc for p in parts]),
            mark=np.concatenate([p.mark for p in parts]),
            meta=dict(parts[0].meta),
        )
