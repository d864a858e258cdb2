"""Sharp GP2Y0A41SK0F infrared range sensor and the mbed LPC1768 ADC.

The sensor's analog output voltage falls with distance. A public fit of its datasheet curve
is the power law ``d = coef * V ** power`` with d in cm, V in volts, coef = 12.08 and
power = -1.058 (datasheet: about 0.4 V at 30 cm, about 2.25 V or more at 4 cm). The mbed's
ADC is 12 bit with a 3.3 V reference; ``AnalogIn.read_u16()`` stretches the 12-bit code to
16 bit by repeating its top bits: ``u16 = (code << 4) | (code >> 8)``.

Both directions are here so that the simulator (distance -> voltage -> ADC code) and the
pipeline (ADC code -> voltage -> distance) share one calibration, set in the config.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SharpIR", "adc_u16_to_volts", "volts_to_adc_u16", "ADC_BITS", "ADC_VREF"]

ADC_BITS = 12  # mbed LPC1768
ADC_VREF = 3.3  # [V]


@dataclass(frozen=True)
class SharpIR:
    """Power-law calibration ``distance = coef * voltage ** power``.

    Args:
        coef: distance at 1 V  # [cm]
        power: exponent (negative: the voltage falls with distance)
    """

    coef: float = 12.08
    power: float = -1.058

    def __post_init__(self) -> None:
        if not (self.coef > 0 and np.isfinite(self.coef)):
            raise ValueError(f"coef must be a positive number [cm at 1 V], got {self.coef!r}")
        if not (self.power < 0 and np.isfinite(self.power)):
            raise ValueError(f"power must be a negative number, got {self.power!r}")

    def distance(self, volts):
        """Distance for each voltage; NaN for a voltage that is not positive or not finite.

        Args:
            volts: array-like of voltages  # [V]
        Returns:
            float64 array of distances, same shape  # [cm]
        """
        v = np.asarray(volts, dtype=np.float64)
        ok = np.isfinite(v) & (v > 0)
        out = np.full(v.shape, np.nan)
        out[ok] = self.coef * v[ok] ** self.power
        return out

    def voltage(self, distance):
        """Voltage for each distance (inverse of ``distance``); NaN for d <= 0 or not finite.

        Args:
            distance: array-like of distances  # [cm]
        Returns:
            float64 array of voltages  # [V]
        """
        d = np.asarray(distance, dtype=np.float64)
        ok = np.isfinite(d) & (d > 0)
        out = np.full(d.shape, np.nan)
        out[ok] = (d[ok] / self.coef) ** (1.0 / self.power)
        return out


def volts_to_adc_u16(volts, vref: float = ADC_VREF, bits: int = ADC_BITS) -> np.ndarray:
    """What ``read_u16()`` returns for a voltage: quantise to ``bits``, stretch to 16 bit.

    Voltages are clipped to [0, vref] as the ADC does; NaN reads as 0.

    Returns:
        uint16 array, same shape as ``volts``
    """
    v = np.nan_to_num(np.asarray(volts, dtype=np.float64), nan=0.0)
    full = (1 << bits) - 1
    code = np.clip(np.floor(v / vref * (full + 1)), 0, full).astype(np.uint32)
    u16 = (code << (16 - bits)) | (code >> (2 * bits - 16))
    return u16.astype(np.uint16)


def adc_u16_to_volts(u16, vref: float = ADC_VREF, bits: int = ADC_BITS) -> np.ndarray:
    """Voltage at the centre of the ADC bin that a ``read_u16()`` value stands for.

    Returns:
        float64 array of voltages  # [V]
    """
    u = np.asarray(u16)
    if u.size and (np.any(u < 0) or np.any(u > 0xFFFF)):
        raise ValueError("u16 must hold read_u16 values in [0, 65535]")
    code = u.astype(np.uint32) >> (16 - bits)
    return (code.astype(np.float64) + 0.5) * vref / (1 << bits)
