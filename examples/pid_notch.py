"""A PID controller with a notch filter on its output: a user's feedback law for ffbench.

Used by ``pid_notch.toml`` as ``law = "pid_notch.py:PIDNotch"``. The law is
called once per control tick with what the sensor reads (see
``ffbench.protocols.Controller``) and returns the feedback force [N].

The PID part is ffbench's built-in law written out (so that, without the
notch, it reproduces ``pid_plain.toml`` tick for tick):

    u_k = kp e_k + kv (r'_k - x'_k) + ki I_k,   e_k = r_k - x_k,   I_k = I_(k-1) + e_k / rate

The notch is the continuous second-order filter

    N(s) = (s^2 + 2 depth width w0 s + w0^2) / (s^2 + 2 width w0 s + w0^2),   w0 = 2 pi frequency

(gain 1 far from w0, gain ``depth`` at w0: 0 removes w0 entirely), discretised
by the bilinear (Tustin) transform with prewarping at w0,

    s = K (1 - z^-1) / (1 + z^-1),   K = w0 / tan(w0 T / 2),

so that the discrete notch sits exactly at w0 (Franklin, Powell & Workman,
Digital Control of Dynamic Systems, 3rd ed., ch. 6, Tustin's method with
prewarping). Substituting gives the biquad

    y_k = b0 u_k + b1 u_(k-1) + b2 u_(k-2) - a1 y_(k-1) - a2 y_(k-2)

with the coefficients of `notch_coefficients`, run in transposed direct form II.
"""

from __future__ import annotations

import math


def notch_coefficients(frequency: float, width: float, depth: float, rate: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The biquad (b, a) of the prewarped Tustin notch, normalised so that a[0] = 1.

    Args:
        frequency: the notch frequency f0 [Hz].
        width: the damping ratio of the notch's poles (its width: 0.3 to 0.7 is usual).
        depth: the gain at f0 (0: a full notch; 1: no filter at all).
        rate: the sampling (control) rate [Hz].
    """
    w0, T = 2 * math.pi * frequency, 1.0 / rate
    K = w0 / math.tan(w0 * T / 2)

    def quadratic(zeta: float) -> tuple[float, float, float]:
        # K^2 (1 - z^-1)^2 + 2 zeta w0 K (1 - z^-2) + w0^2 (1 + z^-1)^2, by powers of z^-1
        return (K * K + 2 * zeta * w0 * K + w0 * w0, 2 * (w0 * w0 - K * K), K * K - 2 * zeta * w0 * K + w0 * w0)

    b, a = quadratic(depth * width), quadratic(width)
    return tuple(x / a[0] for x in b), tuple(x / a[0] for x in a)  # type: ignore[return-value]


class PID:
    """PID on the tracking error, as ffbench's built-in law (gains in N/m, N s/m, N/(m s))."""

    def __init__(self, kp: float, kv: float, ki: float = 0.0) -> None:
        self.kp, self.kv, self.ki = float(kp), float(kv), float(ki)
        self.period = 0.0
        self.integral = 0.0

    def reset(self, info) -> None:
        self.period = 1.0 / info.rate
        self.integral = 0.0

    def pid(self, reading) -> float:
        e = reading.reference - reading.position
        self.integral += e * self.period
        return self.kp * e + self.kv * (reading.reference_velocity - reading.velocity) + self.ki * self.integral

    def __call__(self, k: int, reading) -> float:
        return self.pid(reading)


class PIDNotch(PID):
    """PID followed by a notch filter on its output force.

    Args:
        kp, kv, ki: the PID gains.
        frequency: the notch frequency [Hz]: the resonance `ffbench modes` reports for the plant.
        width: the damping ratio of the notch's poles.
        depth: the notch's gain at `frequency` (0: full notch, 1: no notch).
    """

    def __init__(self, kp: float, kv: float, ki: float = 0.0, frequency: float = 10.0, width: float = 0.3, depth: float = 0.0) -> None:
        super().__init__(kp, kv, ki)
        self.frequency, self.width, self.depth = float(frequency), float(width), float(depth)
        self.b = self.a = (1.0, 0.0, 0.0)
        self.s1 = self.s2 = 0.0

    def reset(self, info) -> None:
        super().reset(info)
        if not 0 < self.frequency < info.rate / 2:
            raise ValueError(f"the notch frequency {self.frequency:g} Hz must lie between 0 and the Nyquist frequency, {info.rate / 2:g} Hz")
        self.b, self.a = notch_coefficients(self.frequency, self.width, self.depth, info.rate)
        self.s1 = self.s2 = 0.0

    def __call__(self, k: int, reading) -> float:
        u = self.pid(reading)
        b0, b1, b2 = self.b
        _, a1, a2 = self.a
        y = b0 * u + self.s1  # transposed direct form II
        self.s1 = b1 * u - a1 * y + self.s2
        self.s2 = b2 * u - a2 * y
        return y
