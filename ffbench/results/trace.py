"""The trace: the one result type that metrics, recordings, plots and checks read.

Time plus labelled signal arrays of equal length, checked on construction, in
the manner of python-control's ``TimeResponseData``. Sample k is control tick
k at time ``t[k] = k / rate``: the state measured at that tick and the forces
computed there; ``force`` is the force applied over the period after it (the
one computed ``delay`` ticks earlier, clipped).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Iterator, Mapping

import numpy as np

#: Motion phases of the setpoint, as stored in the ``phase`` column.
PHASES = ("at_rest", "accelerating", "constant_velocity", "decelerating")

#: Columns a user's controller records (`RunInfo.record`): user_<name>.
USER_PREFIX = "user_"

#: Every column: unit and meaning (a linear plant's: for a rotary one see `column_unit`). Two-mass plants add the ``*_a``/``*_b`` ones.
COLUMNS: dict[str, tuple[str, str]] = {
    "t": ("s", "time of the control tick"),
    "setpoint": ("m", "setpoint position r (after the shaper, if any)"),
    "setpoint_velocity": ("m/s", "setpoint velocity r'"),
    "setpoint_acceleration": ("m/s^2", "setpoint acceleration r''"),
    "setpoint_jerk": ("m/s^3", "setpoint jerk"),
    "setpoint_snap": ("m/s^4", "setpoint snap"),
    "reference": ("m", "position reference of the feedback: the setpoint, or (model modes, two_mass) the trajectory the fed-back mass must follow for the target to follow the setpoint"),
    "reference_velocity": ("m/s", "velocity of the reference"),
    "position": ("m", "position x of the fed-back mass (the true one: errors are physical)"),
    "sensor_position": ("m", "what the sensor reads of it ([sensor] noise and resolution): what the feedback sees"),
    "velocity": ("m/s", "the velocity the feedback sees (the joint's, or the difference of the reading)"),
    "error": ("m", "tracking error r - x"),
    "force_p": ("N", "feedback, proportional part kp (reference - sensor_position)"),
    "force_i": ("N", "feedback, integral part ki int(reference - sensor_position)"),
    "force_d": ("N", "feedback, derivative part kv (reference' - x')"),
    "force_feedback": ("N", "feedback force, p + i + d"),
    "ff_acceleration": ("N", "feedforward, kfa a (model mode: the rigid-body mass times the acceleration)"),
    "ff_velocity": ("N", "feedforward, kfv v"),
    "ff_coulomb": ("N", "feedforward, kfc sign(v) (model modes: the Coulomb level times the sign of the motion of A)"),
    "ff_jerk": ("N", "feedforward, kfj jerk"),
    "ff_snap": ("N", "feedforward, kfs snap (model mode, two_mass target b: the spring's share, mA xA*'' - mA r'')"),
    "ff_inverse": ("N", "feedforward of the sampled inverse (mode sampled), without its Coulomb part"),
    "ff_function": ("N", "feedforward of your own function (feedforward mode function)"),
    "ff_learned": ("N", "feedforward learned by iterative learning control (ffbench learn)"),
    "ff_disturbance": ("N", "feedforward of measured disturbances: minus their force (open-loop kinds; a measured ripple is subtracted in the loop and shows in force_feedforward)"),
    "force_feedforward": ("N", "feedforward force (sum of the ff_* parts)"),
    "force_excitation": ("N", "ffbench frf: the excitation added to the command before the delay line"),
    "force_command": ("N", "feedback + feedforward computed at this tick (+ the excitation, ffbench frf)"),
    "force_disturbance": ("N", "[[disturbance]]: the disturbance force acting over the next period, all masses together"),
    "force": ("N", "force applied over the next period (delayed, clipped)"),
    "phase": ("", "setpoint motion phase: " + ", ".join(f"{i} {p}" for i, p in enumerate(PHASES))),
    "position_a": ("m", "two_mass: position of mass A"),
    "position_b": ("m", "two_mass: position of mass B"),
    "error_a": ("m", "two_mass: r - x_a"),
    "error_b": ("m", "two_mass: r - x_b"),
}


#: The columns of one channel (every column but time, phase, the two-body plant's a/b and the tool point's):
#: a plant of one joint has them under these names, one of several joints as ``<base>_<joint>`` (e.g. ``error_elbow``),
#: in the joint's units ("m" here reads "m or rad", "N" reads "N or N m").
CHANNEL_COLUMNS: dict[str, tuple[str, str]] = {
    name: value for name, value in COLUMNS.items() if name not in ("t", "phase", "position_a", "position_b", "error_a", "error_b")
}
#: The former name of `CHANNEL_COLUMNS`.
JOINT_COLUMNS = CHANNEL_COLUMNS

#: The tool point of a plant with several joints (a site of the model), in the world frame.
TIP_COLUMNS: dict[str, tuple[str, str]] = {
    **{f"tip_{a}": ("m", f"{a} of the tool point: MuJoCo's site position at the joints' positions (the true geometry)") for a in "xyz"},
    **{f"tip_setpoint_{a}": ("m", f"{a} of the commanded tool point: the forward kinematics of the setpoint (the nominal geometry)") for a in "xyz"},
    "tip_error": ("m", "distance between the commanded and the actual tool point"),
}
COLUMNS.update(TIP_COLUMNS)


def unit_of(base: str, unit: str) -> str:
    """The unit of a per-joint column for a joint whose positions are in `unit` ("m" or "rad")."""
    u = CHANNEL_COLUMNS[base][0]
    return rotary_unit(u) if unit == "rad" else u


def rotary_unit(unit: str) -> str:
    """A linear unit as a rotary plant has it: an angle for a position, a torque for a force, an inertia for a mass.

    m -> rad, N -> N m, kg -> kg m^2: "m/s^2" -> "rad/s^2", "N s/m" -> "N m s/rad"; others ("s", "Hz", "") unchanged.
    """
    out = re.sub(r"(?<![A-Za-z])m(?![A-Za-z])", "rad", unit)
    out = re.sub(r"(?<![A-Za-z])N(?![A-Za-z])", "N m", out)
    return re.sub(r"(?<![A-Za-z])kg(?![A-Za-z])", "kg m^2", out)


def column_unit(name: str, rotary: bool = False) -> str:
    """The unit of a trace column (`COLUMNS`), in rad and N m for a rotary plant (hinge joints); "" for a user_<name> column."""
    unit = "" if name.startswith(USER_PREFIX) and name not in COLUMNS else COLUMNS[name][0]
    return rotary_unit(unit) if rotary else unit


@dataclass(frozen=True)
class Trace:
    """Time series of one run.

    Attributes:
        columns: name -> 1-D float array, all of one length, including ``t``.
        rate: the control rate, in Hz.
        diverged_at: time of divergence in seconds (the trace ends there), or None.
        divergence: why it diverged ("" if it did not).
        interrupted_at: time at which Ctrl-C or SIGTERM stopped the run (the trace ends there), or None.
        joints: the joints of a plant with several (their columns are ``<base>_<joint>``); empty for one joint.
        units: each joint's position unit ("rad" or "m").
    """

    columns: Mapping[str, np.ndarray]
    rate: float
    diverged_at: float | None = None
    divergence: str = ""
    interrupted_at: float | None = None
    joints: tuple[str, ...] = ()
    units: tuple[str, ...] = ()
    _n: int = field(init=False, repr=False, default=0)

    def __post_init__(self) -> None:
        if "t" not in self.columns:
            raise ValueError("a trace needs a 't' column")
        n = len(self.columns["t"])
        per_joint = {f"{base}_{j}" for base in CHANNEL_COLUMNS for j in self.joints}
        for name, values in self.columns.items():
            if name not in COLUMNS and not name.startswith(USER_PREFIX) and name not in per_joint:
                raise ValueError(f"unknown trace column {name!r}")
            if np.shape(values) != (n,):
                raise ValueError(f"trace column {name!r} has shape {np.shape(values)}, expected ({n},)")
        object.__setattr__(self, "_n", n)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __contains__(self, name: object) -> bool:
        return name in self.columns

    def __iter__(self) -> Iterator[str]:
        return iter(self.columns)

    def __len__(self) -> int:
        return self._n

    @property
    def t(self) -> np.ndarray:
        return self.columns["t"]

    @property
    def diverged(self) -> bool:
        return self.diverged_at is not None

    def to_csv(self) -> str:
        """The trace as CSV text with a header row, at full float precision."""
        names = list(self.columns)
        data = np.column_stack([self.columns[n] for n in names])
        # np.savetxt's text to the byte ("%.17g" per value), 1.6x faster: Python floats format faster than numpy
        # scalars, and an interrupted run writes its trace between the signal and the exit.
        row = ",".join(["%.17g"] * len(names))
        return "\n".join([",".join(names)] + [row % tuple(r) for r in data.tolist()]) + "\n"
