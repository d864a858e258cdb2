"""The simulated 3pi robot: a line-following controller and the IR sensing chain.

Controller. The real robot follows a black line with five reflectance sensors under its
head; here a pure-pursuit controller steers the TRUE pose towards the track point one
look-ahead distance ahead of the closest track point. Pure pursuit asks for a path curvature
``kappa = 2 sin(alpha) / L`` (alpha: bearing of the look-ahead point in the robot frame,
L: look-ahead distance); the wheel speeds for forward speed v are
``v_left = v (1 - kappa W / 2)`` and ``v_right = v (1 + kappa W / 2)``, clipped to the wheel
speed limits. With L close to the head offset (4.75 cm) it behaves like a line follower that
steers its head onto the line, and it re-aligns with the line after any drift.

IR chain. True distance d -> Sharp GP2Y0A41SK0F voltage V(d) (the calibration of
``torchmap.sensing.irsensor``) -> Gaussian noise -> 12-bit ADC -> ``read_u16``. The noise has two
independent parts: a constant electrical part ``noise_volts`` and an optical part whose
standard deviation is ``noise_rel * d`` in distance, carried to volts through the slope
``|dV/dd| = V / (|power| d)``:

    sigma_V(d)^2 = noise_volts^2 + (noise_rel * V(d) / |power|)^2

so the distance error ``sigma_V / |dV/dd|`` grows with distance (about 0.2 cm at 10 cm,
0.5 cm at 20 cm, 1 cm at 30 cm with the defaults), as the datasheet's "noisier beyond
20 cm" says. A ray that meets no object closer than ``far_distance`` reads as an object at
``far_distance`` (40 cm: about 0.32 V, the low floor of the real sensor's output when it
looks at nothing in range); objects beyond it are not seen either.
"""

from __future__ import annotations

import math

import numpy as np

from torchmap.sensing.irsensor import ADC_BITS, ADC_VREF, SharpIR, volts_to_adc_u16
from torchmap.sim.track import Track

__all__ = ["PurePursuit", "ir_voltage_std", "ir_adc"]


class PurePursuit:
    """Pure-pursuit line follower on a :class:`Track`, acting on the true pose.

    Args:
        track: the track to follow (driven in increasing arc length)
        speed: forward speed  # [unit/s]
        lookahead: look-ahead distance along the track  # [unit]
        wheel_base: distance between the wheels W  # [unit]
        max_wheel_speed: each commanded wheel speed is clipped to [-max, max]  # [unit/s]
    """

    def __init__(self, track: Track, *, speed: float, lookahead: float, wheel_base: float,
                 max_wheel_speed: float) -> None:
        self.track = track
        self.speed = float(speed)
        self.lookahead = float(lookahead)
        self.half_base = 0.5 * float(wheel_base)
        self.max_wheel_speed = float(max_wheel_speed)
        self._ahead = max(1, int(round(self.lookahead / track.spacing)))
        # Search window for the closest point: a little behind, up to 4 look-aheads ahead.
        self._window = np.arange(-10, 4 * self._ahead + 10)
        self.index = 0

    def reset(self, index: int = 0) -> None:
        """Start at track point ``index`` (0 = the mark)."""
        self.index = int(index) % self.track.n_points

    def closest_index(self, x: float, y: float) -> int:
        """Index of the track point closest to (x, y) near the last one; updates the state."""
        idx = (self.index + self._window) % self.track.n_points
        pts = self.track.points[idx]
        d2 = (pts[:, 0] - x) ** 2 + (pts[:, 1] - y) ** 2
        self.index = int(idx[int(np.argmin(d2))])
        return self.index

    def command(self, pose) -> tuple[float, float]:
        """Wheel speeds (v_left, v_right) for the pose (x, y, phi)  # [unit/s]."""
        x, y, phi = float(pose[0]), float(pose[1]), float(pose[2])
        i = self.closest_index(x, y)
        gx, gy = self.track.points[(i + self._ahead) % self.track.n_points]
        dx, dy = gx - x, gy - y
        alpha = math.atan2(dy, dx) - phi
        dist = math.hypot(dx, dy)
        kappa = 2.0 * math.sin(alpha) / max(dist, 1e-9)  # [1/unit]
        v = self.speed
        vl = min(max(v * (1.0 - kappa * self.half_base), -self.max_wheel_speed), self.max_wheel_speed)
        vr = min(max(v * (1.0 + kappa * self.half_base), -self.max_wheel_speed), self.max_wheel_speed)
        return vl, vr


def ir_voltage_std(distance, *, sensor: SharpIR = SharpIR(), noise_volts: float = 0.01,
                   noise_rel: float = 0.02) -> np.ndarray:
    """Standard deviation of the sensor voltage at each distance (module docstring).

    Args:
        distance: (...) true distances  # [unit of the calibration, cm]

    Returns:
        (...) sigma_V  # [V]
    """
    v = sensor.voltage(distance)
    return np.sqrt(noise_volts**2 + (noise_rel * v / abs(sensor.power)) ** 2)


def ir_adc(
    distance,
    rng: np.random.Generator | None,
    *,
    sensor: SharpIR = SharpIR(),
    noise_volts: float = 0.01,
    noise_rel: float = 0.02,
    far_distance: float = 40.0,
    vref: float = ADC_VREF,
    bits: int = ADC_BITS,
) -> tuple[np.ndarray, np.ndarray]:
    """The read_u16 values the mbed reports for true distances.

    Args:
        distance: (...) true distance to the first object, ``inf`` for none  # [cm]
        rng: noise source; None (or both noise levels 0) for the noise-free chain
        sensor: calibration distance <-> voltage
        noise_volts: electrical noise std  # [V]
        noise_rel: optical noise std as a fraction of the distance
        far_distance: what a ray with nothing closer reads as  # [cm]
        vref, bits: the ADC

    Returns:
        adc: (...) uint16 ``read_u16`` values
        volts: (...) the noisy analog voltages that were digitised  # [V]
    """
    d = np.minimum(np.asarray(distance, dtype=np.float64), far_distance)
    v = sensor.voltage(d)
    if rng is not None and (noise_volts > 0 or noise_rel > 0):
        v = v + rng.standard_normal(v.shape) * ir_voltage_std(
            d, sensor=sensor, noise_volts=noise_volts, noise_rel=noise_rel)
    return volts_to_adc_u16(v, vref=vref, bits=bits), v
