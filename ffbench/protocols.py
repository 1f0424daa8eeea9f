"""The public contract for user code that runs inside ffbench's loop.

Three things a user can bring, each from a scenario file (``"my_file.py:Name"``,
a file relative to the scenario, or an importable ``"module:Name"``) or from
Python (`ffbench.run(scenario, controller=..., feedforward=...)`):

- a feedback **controller** (`Controller`): called once per control tick with
  what the sensor reads, it returns the feedback force [N]. It replaces the
  built-in PD(+I); a configured feedforward is still added. Its output goes
  through the same delay line, force limit and zero-order hold as the
  built-in law, and is the trace's ``force_feedback``.
- a **feedforward function** (`FeedforwardFunction`): called once before the
  run with the whole setpoint, it returns the feedforward force at every
  control tick [N] (zero cost in the loop).
- a **setpoint** (`ffbench.plan.setpoint.Setpoint`): any object with ``end`` [s]
  and ``sample(t) -> Samples``.

Units are SI: positions in m, velocities in m/s, forces in N, times in s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from .plan.setpoint import Samples


class Reading:
    """What the controller sees at one tick (one object, updated in place every tick: copy what you keep).

    Attributes:
        k: the tick index.
        t: the tick's time [s].
        position: the sensor's reading of the fed-back mass [m] (after `[sensor]`).
        velocity: the velocity the feedback sees [m/s] (the joint's, or the difference of the reading).
        setpoint, setpoint_velocity, setpoint_acceleration, setpoint_jerk, setpoint_snap:
            the setpoint (after the shaper) at this tick [m, m/s, m/s^2, m/s^3, m/s^4].
        reference, reference_velocity: what the built-in feedback would compare with
            (the setpoint, or for a load-side design the motor-side trajectory) [m, m/s].
        position_a, velocity_a, position_b, velocity_b: two_mass: the readings of both masses
            (the fed-back one through the sensor, the other as the joint has it); NaN for a sliding mass.
        force_feedforward: the feedforward force that will be added to this tick's output [N]
            (the scenario's `[feedforward]`, including measured disturbances).
        force_applied: the force the actuator applied over the period that just ended [N]
            (after the delay line and the force limit; 0 at tick 0): what an observer needs.
    """

    __slots__ = ("k", "t", "position", "velocity", "setpoint", "setpoint_velocity", "setpoint_acceleration", "setpoint_jerk",
                 "setpoint_snap", "reference", "reference_velocity", "position_a", "velocity_a", "position_b", "velocity_b",
                 "force_feedforward", "force_applied")

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, float("nan"))
        self.k = 0

    def __repr__(self) -> str:
        return "Reading(" + ", ".join(f"{n}={getattr(self, n)!r}" for n in self.__slots__) + ")"


@dataclass
class RunInfo:
    """What the controller is told once, before the run (`Controller.reset`).

    Attributes:
        rate: the control rate [Hz].
        delay_ticks: the input delay in whole ticks (a force returned at tick k acts from tick k + delay_ticks).
        plant: the effective plant parameters (``mass``, ``viscous``, ``coulomb``; for two_mass
            ``mass_a``, ``mass_b``, ``stiffness``, ``damping``, ``viscous``, ``coulomb``; for the rotary
            plants ``inertia`` or ``inertia_a``, ``inertia_b`` in place of the masses) [SI].
        kind: "sliding_mass", "two_mass", "rotary_inertia", "two_inertia", or "mjcf" (any other model; `plant` is then empty). On a rotary plant (hinge
            joints) every position here is an angle [rad] and every force a torque [N m].
        measure: the fed-back mass, "a" or "b".
        setpoint: the whole run's setpoint at the ticks (after the shaper): `Samples` with
            arrays ``t``, ``position``, ``velocity``, ``acceleration``, ``jerk``, ``snap``, for look-ahead.
        n_ticks: ticks in the run.
        joints: the actuated joints' names, in actuator order (one for a plant of one joint).
        units: each joint's position unit, "m" or "rad".

    With several joints every position, velocity and force in the `Reading` is a read-only numpy
    array (one value per joint, in actuator order), the setpoint's arrays are (ticks, joints), and
    the law returns one force per joint.
    """

    rate: float
    delay_ticks: int
    plant: Mapping[str, float]
    kind: str
    measure: str
    setpoint: Samples
    n_ticks: int
    joints: tuple[str, ...] = ()
    units: tuple[str, ...] = ()
    _signals: dict[str, np.ndarray] | None = None
    _k: int = 0

    def record(self, name: str, value: float) -> None:
        """Record one of the controller's own signals at the current tick.

        It becomes the trace column ``user_<name>`` and the recording's
        ``signals/user/<name>``; ticks where it was not recorded hold NaN.
        """
        signals = self._signals if self._signals is not None else {}
        self._signals = signals
        column = signals.get(name)
        if column is None:
            if not isinstance(name, str) or not name.isidentifier():
                raise ValueError(f"a signal name is an identifier (letters, digits, '_'), got {name!r}")
            column = signals[name] = np.full(self.n_ticks, np.nan)
        column[self._k] = value


@runtime_checkable
class Controller(Protocol):
    """A feedback law: ``reset(info)`` once, then ``__call__(k, reading) -> force`` exactly once per tick.

    The returned force [N] must be a finite real number; a law that raises or
    returns anything else ends the run at that tick (the trace up to there is
    kept).
    """

    def reset(self, info: RunInfo) -> None: ...

    def __call__(self, k: int, reading: Reading) -> float: ...


class FeedforwardFunction(Protocol):
    """``function(setpoint, plant, **params) -> forces``: the feedforward force at every control tick [N].

    Args:
        setpoint: `Samples` of the setpoint at t + lookahead for every tick (arrays ``t``,
            ``position``, ``velocity``, ``acceleration``, ``jerk``, ``snap``).
        plant: the effective plant parameters (as `RunInfo.plant`), a mapping also readable
            as attributes (``plant.mass``).
        params: the scenario's ``[feedforward.params]``.

    Returns:
        an array of one finite force per tick.
    """

    def __call__(self, setpoint: Samples, plant: Any, **params: Any) -> np.ndarray: ...


class Parameters(dict):
    """A plant's parameters: a dict whose keys are also attributes (``plant.mass``)."""

    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None
