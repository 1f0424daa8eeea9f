"""Iterative learning control (``ffbench learn``): f_(j+1) = Q (f_j + alpha L e_j) over repeated trials.

The design works on the loop's exact lifted model (BACKGROUND.md section 6):
over a trial of N ticks the sampled closed loop (the lumped plant with the
parameters times 1 + model_error, discretised exactly with the zero-order
hold, the input delay line, the PD(+I) law) maps the learned force samples f
to the tracking error samples linearly, e = e0 - J f, with J the N x N
lower-triangular Toeplitz matrix of its impulse response (`Lifted`). The
error is the sensor's (r - reading), or the load's (r - x_B) where the
scenario's feedforward targets B of a two-mass plant. J feeds back the
joint's velocity (sensor.velocity = "measured"); with a velocity by
difference, sensor noise or resolution it is the loop's linear part only.

A plant without a lumped model (a robot, a user's MJCF of several joints) learns per channel: channel j's
learned force from its own error, on the lifted model of MuJoCo's linearisation of the loop about the home
pose (`linearised`: the diagonal of the MIMO lifted model, whose (ticks N)^2 entries are not needed), each
channel's step chosen on its own model. Coupling and the change of the inertia along the move are not in
those models, so no contraction is guaranteed; the norm is the rms over every channel (each in its own
unit), `Trial.rms_channels` each channel's. On decoupled axes (an XY stage) each axis learns exactly as
the one-joint plant it is. lq needs the lumped model (it inverts its transfer function).

Where the lumped design cannot guarantee contraction over the model-error range, the model is
re-identified from trial 0 (`identify`, ``ffbench fit``) and the learner redesigned on it.

This module runs the trials and gives the verdict; the design (the lifted model, the operators, the predicted
contraction, the re-identification) is `ffbench.analysis.learning_design`.

Methods (L):
- norm-optimal (default; Amann, Owens and Rogers 1996): each update minimises
  ||e_(j+1)||^2 + w ||f_(j+1) - f_j||^2 on the model, L = (J^T J + w I)^-1 J^T,
  solved exactly over the finite horizon by a backward Riccati recursion. On
  an exact model the trial map I - J L = w (J J^T + w I)^-1 never grows the
  error, for any w > 0. w = `WEIGHT` ||J||^2: the error is learned at every
  frequency where the loop's gain |J| is above a hundredth of its largest,
  slowly where it is below (there its components shrink by w / (|J|^2 + w)
  per trial).
- inverse: the same with w = `INVERSE_WEIGHT` ||J||^2, the lifted inverse (one
  trial on an exact model; it amplifies model error).
- lq: today's frequency-domain learner, L = P^-1 (ZPETC of the sampled
  plant) + C (the feedback law), with the zero-phase Butterworth Q filter run
  without end padding (`scipy.signal.filtfilt` pads by odd reflection by
  default, which fed the end of the trial back into itself: a trial map of
  spectral radius 1.8-2.1 on notes-pd-order2).
- `lead` (no model): L = gain times the error `lead` samples ahead, with Q.

Before the first learned trial the trial map's contraction is predicted (see
`Design`): its norm on the model and at worst over the model-error range (the
design must tolerate plants whose parameters are the model's divided by
1 +- |model_error|, all together and one at a time): the lifted map's for
short trials, sup over frequency of |Q (1 - alpha L J)| for long ones; for lq
and lead also the spectral radius of the lifted map of the learned force,
Q (I - alpha L J), the trial's ends included. Where the norm-optimal
condition fails over the range the weight is raised (`FALLBACK`) until it
holds; where no weight makes it hold, the learner says so, and a trial that
makes the error worse than the best sends it back to the best trial with a
quarter of the step (`BACKOFFS`). Each update's step is the one that
minimises the model's predicted error (at most 1; `lead` keeps its step,
it has no model). Beside each trial: the
measured ratio rms_j / rms_base (base: the trial the update was computed
from, the one before unless backing off) and the ratio the model predicted
for it (worst over the range too).

States, by one norm (rms of the error):
- diverged: a trial's run diverged; or the norm is over `WORSE_THAN_FIRST`
  times the first trial's; or it rose in each of the last `RISING_TRIALS`
  trials and is over `ABOVE_BEST` times the best (geometric growth).
- converged: the norm is at most `CONVERGED` of the first trial's, or at the
  floor that rounding and the sensor leave (`floor`).
- stalled: no trial beat the best for `STALLED_TRIALS` trials, or the norm
  changed by under `SETTLED_CHANGE`, above those levels: the floor is named
  (sensor noise or encoder resolution, Coulomb friction, which the linear J
  does not have, the Q cut-off, or the finite horizon: what no force within
  the trial can reach on the model).
- stopped: the trials ran out while it was still improving.

Only a converged or stalled learn's best trial is fitted onto the
feedforward basis (acceleration, velocity, Coulomb, jerk, snap), evaluated
where that force acts (after the input delay, at the middle of the hold):
gains that carry over to other moves, with the fit's rms residual.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from ..plan import feedforward, inverse, setpoint as setpoint_mod
from ..sim import runner
from ..errors import InputError
from ..plant import Plant
from ..scenario import MAX_MODEL_ERROR, Scenario
from .learning_design import (  # noqa: F401 (the design's public names, re-exported: ffbench.analysis.learning is their home for callers)
    DENSE_TICKS, FALLBACK, FALLBACKS, IDENTIFY_WINDOWS, INVERSE_WEIGHT, WEIGHT, WEIGHT_RANGE, Design, Identified, Lifted, NormOptimal, _design,
    error_range, identify, lifted, linearised, robust_steps, target_b)

METHODS = ("norm-optimal", "inverse", "lq")
STATES = ("converged", "stalled", "stopped", "diverged")
#: The slowest Q filter, over the control rate: its second-order poles sit (2 pi fc / rate)^2 ~ 4e-9 from 1, which
#: double precision still resolves (at 1e-7 of the rate scipy's filter design fails, at 1e-9 its output is wrong).
MIN_CUTOFF = 1e-5
#: A model-based learner whose trial is worse than the best goes back to the best with a quarter of the step, at most this often in a row.
BACKOFFS = 3
#: Diverged: the error norm over this multiple of the first trial's.
WORSE_THAN_FIRST = 1.05
#: Diverged: the norm rose in each of this many trials in a row ...
RISING_TRIALS = 3
#: ... and is over this multiple of the best so far (a steady rise, not a wobble at the floor).
ABOVE_BEST = 1.2
#: Converged: the error norm at most this fraction of the first trial's.
CONVERGED = 1e-3
#: Stalled: no new best for this many trials ...
STALLED_TRIALS = 3
#: ... or the norm changed by less than this fraction from the trial before.
SETTLED_CHANGE = 0.01
#: Rounding floor of the error norm [m]: the physics matches the exact sampled loop to about 1e-11 of the motion.
ROUNDING_FLOOR = 1e-12
#: A stalled learn's gains are fitted on the basis only from a best trial at least this many times better than the
#: first: a learned force that hardly helped (an unstable loop's, whose updates are all but zero) is no feedforward to
#: paste. A converged learn's always are (at the floor its force is right, also where the first trial already was).
FIT_IMPROVEMENT = 2.0
#: Gains are given only where the basis carries the learned force: the fit's rms residual at most this share of the
#: force's rms in motion (measured on the shipped scenarios: 0.5-17 % where the gains are the plant's, 43-82 % where
#: they are not: a two-body plant whose A tracks the move, its force holding the spring's ringing pull, which the
#: setpoint's derivatives cannot express).
BASIS_SHARE = 0.25


@dataclass
class Trial:
    """One trial: its error norm, maximum error, the learned signal it ran with, and its rate.

    `measured_ratio` is rms_j / rms_base (the trial its update was computed from: the one before, unless
    the learner backed off to the best); `predicted_ratio` what the model predicted for it
    (`predicted_worst`: at worst over the model-error range); NaN for trial 0.
    """

    index: int
    rms_error: float
    max_abs_error: float
    learned: np.ndarray = field(repr=False)
    error: np.ndarray = field(repr=False)
    t: np.ndarray = field(repr=False)
    feedforward: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # the total feedforward force [N]
    measured_ratio: float = math.nan
    predicted_ratio: float = math.nan
    predicted_worst: float = math.nan
    rms_channels: list[float] = field(default_factory=list)  # each channel's rms error (a plant of several joints: in their order)


@dataclass
class Learning:
    """The outcome of ``ffbench learn``.

    Attributes:
        scenario: the scenario learned on.
        trials: every trial, in order.
        state: one of `STATES` (see the module's docstring).
        reason: why it ended in that state.
        best: the index of the best trial (lowest error norm), the one the fit uses.
        gains: the best trial's feedforward fitted on the basis (empty unless converged or stalled, and for several channels).
        fit_rms: rms residual of the basis fit [N].
        settings: the learning's settings (method, weight, gain, lead, cutoff, model_error, trials).
        contraction: the predicted contraction per trial before the first learned one (see `Design`).
        inverse_force: the force the plant's exact sampled inverse needs at each tick [N] (None: not known).
        floor: the stalled learn's floor ("" otherwise).
        identified: the model re-identified from trial 0 where the design could not guarantee contraction over the
            model-error range (`Identified`; None: not tried). Where it was used (`Identified.used`), `contraction` and
            `settings` are the new design's.
        unfitted: why no gains were fitted ("" where they were).
    """

    scenario: Scenario
    trials: list[Trial]
    state: str
    reason: str
    best: int
    gains: dict[str, float]
    fit_rms: float
    settings: dict[str, Any] = field(default_factory=dict)
    contraction: dict[str, Any] = field(default_factory=dict)
    inverse_force: np.ndarray | None = field(default=None, repr=False)
    floor: str = ""
    identified: "Identified | None" = None
    unfitted: str = ""

    @property
    def converged(self) -> bool:
        return self.state == "converged"

    @property
    def diverged(self) -> bool:
        return self.state == "diverged"

    @property
    def best_trial(self) -> Trial:
        return self.trials[self.best]

    @property
    def improvement(self) -> float:
        """The first trial's error norm (rms) over the best trial's: the norm the best trial is chosen by."""
        best = self.best_trial.rms_error
        return self.trials[0].rms_error / best if best else math.inf

    def to_json(self) -> dict[str, Any]:
        """The JSON layout of ``ffbench learn --json`` (non-finite numbers as "inf"/null)."""
        from ..files import json_safe

        return json_safe({
            "name": self.scenario.name,
            "scenario": self.scenario.to_dict(),
            "settings": dict(self.settings),
            "contraction": dict(self.contraction),
            "state": self.state,
            "reason": self.reason,
            "floor": self.floor,
            "best_trial": self.best,
            "improvement": self.improvement,
            "trials": [{"index": t.index, "rms_error": t.rms_error, "max_abs_error": t.max_abs_error, "measured_ratio": t.measured_ratio,
                        "predicted_ratio": t.predicted_ratio, "predicted_worst": t.predicted_worst, "rms_channels": t.rms_channels} for t in self.trials],
            "gains": dict(self.gains),
            "fit_rms": self.fit_rms,
            "identified": self.identified.to_json() if self.identified else None,
            "unfitted": self.unfitted,
        })


def check_settings(s: Scenario, trials: int, gain: float, lead: int | None, cutoff: float | None, model_error, method: str, weight: float | None) -> None:
    """Raise `InputError` (named by the CLI flag) for a setting learning cannot use."""
    if not isinstance(trials, int) or trials < 1:
        raise InputError("--trials", str(trials), "must be at least 1")
    if not (isinstance(gain, (int, float)) and math.isfinite(gain) and gain > 0):
        raise InputError("--gain", str(gain), "must be a finite number > 0 (the learning gain alpha)")
    if lead is not None and not 0 <= lead < s.n_ticks:
        raise InputError("--lead", str(lead), f"must be >= 0 samples and below the trial's {s.n_ticks} ticks" if lead >= 0 else "must be >= 0 samples")
    if method not in METHODS:
        raise InputError("--method", str(method), f"must be one of {', '.join(METHODS)}")
    lo, hi = WEIGHT_RANGE
    if weight is not None and not lo <= weight <= hi:  # nan and inf too
        raise InputError("--weight", str(weight), f"must be in {lo:g} .. {hi:g} (norm-optimal's w over ||J||^2: below, w is lost in the rounding of "
                                                  f"||J||^2; above, the error shrinks by less than 0.1 % per trial)")
    nyquist = s.controller.rate / 2
    if cutoff is not None and not (math.isfinite(cutoff) and 0 < cutoff < nyquist):
        raise InputError("--cutoff", str(cutoff), f"must be > 0 Hz and below the Nyquist frequency, {nyquist:g} Hz (half the control rate)")
    slowest = MIN_CUTOFF * s.controller.rate
    if cutoff is not None and cutoff < slowest:  # 1e-300 Hz: scipy's filtfilt raised LinAlgError (a traceback)
        raise InputError("--cutoff", str(cutoff), f"must be at least {slowest:g} Hz ({MIN_CUTOFF:g} of the control rate): a slower Q filter's "
                                                  "poles are lost in rounding ((2 pi fc / rate)^2 against 1)")
    values = model_error.values() if isinstance(model_error, Mapping) else [model_error]
    for v in values:
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and -1 < v <= MAX_MODEL_ERROR):  # the cap of feedforward.model_error
            raise InputError("--model-error", str(model_error), f"must be a relative error in (-1, {MAX_MODEL_ERROR:g}] "
                                                                "(the model's parameters are the plant's times 1 + error)")


# -- the lifted model ----------------------------------------------------------------------


#: Columns of the basis (each scaled to norm 1) whose smallest singular value is below this are collinear over the move:
#: the move does not tell their gains apart (an acceleration that only rises, with one sign of velocity: kfa ~ kfc).
COLLINEAR = 1e-6


def fit_basis(s: Scenario, t: np.ndarray, force: np.ndarray, two_mass: bool) -> tuple[dict[str, float], float, float, list[str]]:
    """Least-squares gains of a feedforward force on the setpoint's derivatives (samples in motion): the gains, the
    rms residual [N], that residual over the force's rms in motion (the share of the force the basis leaves), and
    the gains the move does not tell apart (their columns collinear; an all-zero column, such as snap on an
    acceleration-limited move, is left at 0 and not counted).

    The force computed at tick k acts after the input delay, over the period
    that follows: the derivatives are taken at t + (delay ticks + 1/2) / rate.
    """
    sp = setpoint_mod.build(s).sample(t + (s.delay_ticks + 0.5) / s.controller.rate)
    names = ["kfa", "kfv", "kfc"] + (["kfj", "kfs"] if two_mass else [])
    cols = {"kfa": sp.acceleration, "kfv": sp.velocity, "kfc": np.sign(sp.velocity), "kfj": sp.jerk, "kfs": np.broadcast_to(sp.snap, t.shape)}
    moving = np.abs(sp.velocity) > 1e-9
    A = np.column_stack([cols[n][moving] for n in names])
    theta, *_ = np.linalg.lstsq(A, force[moving], rcond=None)
    resid = force[moving] - A @ theta
    rms, scale = (float(np.sqrt(np.mean(x**2))) if len(x) else 0.0 for x in (resid, force[moving]))
    norms = np.linalg.norm(A, axis=0)
    used = np.flatnonzero(norms > 0)
    tied: list[str] = []
    if len(used) > 1 and len(A) >= len(used):
        _, sv, vt = np.linalg.svd(A[:, used] / norms[used], full_matrices=False)
        if sv[-1] < COLLINEAR * sv[0]:
            tied = [names[used[i]] for i in np.flatnonzero(np.abs(vt[-1]) > 0.1)]
    return dict(zip(names, map(float, theta))), rms, rms / scale if scale else 0.0, tied


def inverse_force(s: Scenario, plant: Plant, t: np.ndarray) -> np.ndarray | None:
    """The feedforward the true plant's exact sampled inverse needs in this loop (the feedback acting on r): None where
    the inverse is not exact (zeros left to ZPETC) or cannot be designed."""
    c = s.controller
    exact = dataclasses.replace(s, feedforward=dataclasses.replace(s.feedforward, model_error=0.0, zpetc_margin=0.0))
    try:
        d, z = inverse.sampled(exact, plant.params, plant.two_mass, setpoint_mod.build(s), t)
    except inverse.DesignError:
        return None
    if len(z.unacceptable):
        return None
    r = setpoint_mod.build(s).sample(t)
    gap = r.position - d.reference  # the loop's feedback acts on r, the design's on its reference (zero error on it)
    return sum(d.parts.values()) - (c.kp * gap + c.kv * (r.velocity - d.reference_velocity) + c.ki / c.rate * np.cumsum(gap))


def floor(s: Scenario) -> float:
    """The error norm below which there is nothing left to learn [m]: rounding, or what the sensor alone reports."""
    sensor = _sensor_rms(s)
    return max(ROUNDING_FLOOR, 2.0 * sensor)


def _sensor_rms(s: Scenario) -> float:
    """The rms the sensor alone reports (noise and resolution; the largest channel's where they are per joint)."""
    noise, resolution = (float(np.max(np.asarray(v, dtype=float))) for v in (s.sensor.noise, s.sensor.resolution))
    return math.sqrt(noise**2 + resolution**2 / 12)


def _floor_name(s: Scenario, plant: Plant, trial: Trial, cutoff: float | None, models: list[Lifted] = ()) -> str:
    """What a stalled learn's floor is (`models`: the lifted models the learner designed on)."""
    sensor = _sensor_rms(s)
    if sensor > 0 and trial.rms_error <= 10 * sensor:
        return f"sensor noise and encoder resolution (their rms {sensor:.3g})"
    modes = [z for m in models for z in np.linalg.eigvals(m.A)]
    z = max(modes, key=abs, default=0.0)
    if abs(z) >= 1.0:
        hz = abs(np.angle(z)) * s.controller.rate / (2 * math.pi)
        return (f"the model's unstable loop (a {hz:.3g} Hz mode of |z| = {abs(z):.4g} per tick): its response grows over the trial, "
                f"so ||J||, and the weight w (a multiple of ||J||^2) with it, are so large that each update is all but zero")
    if plant.lumped and plant.params.coulomb:
        return f"Coulomb friction ({plant.params.coulomb:g}): stick and slip, which the linear model J does not have"
    if cutoff:
        return f"the Q filter's cut-off ({cutoff:g} Hz): what it removes is not learned"
    if trial.predicted_ratio > 0.9:
        return "the finite horizon: what no force within the trial can change on the model (its first ticks, its slow modes)"
    return "the model error: the plant does not follow the model's prediction"


def _verdict(trials: list[Trial], best: int, level: float) -> tuple[str, str] | None:
    """The state after the latest trial, with its reason, or None to go on learning."""
    now = trials[-1]
    j = now.index
    if not math.isfinite(now.rms_error):
        return "diverged", f"trial {j}'s run diverged"
    if now.rms_error <= level:
        return "converged", f"the error norm {now.rms_error:.3g} is at the floor of rounding and the sensor ({level:.3g})"
    if j == 0:
        return None
    first, prev = trials[0].rms_error, trials[-2].rms_error
    if now.rms_error > WORSE_THAN_FIRST * first:
        return "diverged", f"trial {j}'s error norm {now.rms_error:.3g} is above the first trial's ({first:.3g}): learning made it worse"
    norms = [t.rms_error for t in trials]
    rising = len(norms) > RISING_TRIALS and all(b > a for a, b in zip(norms[-RISING_TRIALS - 1 :], norms[-RISING_TRIALS:]))
    if rising and now.rms_error > ABOVE_BEST * norms[best]:
        return "diverged", f"the error norm rose for {RISING_TRIALS} trials, to {now.rms_error / norms[best]:.3g}x the best (trial {best})"
    settled = abs(now.rms_error - prev) <= SETTLED_CHANGE * prev
    if settled or j - best >= STALLED_TRIALS:
        why = f"the error norm changed by under {SETTLED_CHANGE:.0%} from trial {j - 1}" if settled else f"no trial beat trial {best} for {STALLED_TRIALS} trials"
        if norms[best] <= CONVERGED * first:
            return "converged", f"the best trial is at {norms[best] / first:.3g} of the first trial's (at most {CONVERGED:g}), and {why}"
        return "stalled", why
    return None




#: The note of a plant without a lumped model: what its per-channel models leave out.
LINEARISED = ("each channel learns on its own lifted model from MuJoCo's linearisation about the home pose (the diagonal of the "
              "MIMO model): coupling between the channels and the change of the robot's inertia along the move are not in it, "
              "so no contraction is guaranteed")


def _view(designs: list[Design], note: str) -> Design:
    """The design as reported: the one channel's, or every channel's together (the worst norms, `channels` each one's)."""
    if len(designs) == 1 and not note:
        return designs[0]
    cs = [d.contraction for d in designs]
    nums = lambda key: [c[key] for c in cs if c[key] is not None]  # noqa: E731
    contraction = {"nominal": max(nums("nominal"), default=None), "worst": max(nums("worst"), default=None), "lifted": all(c["lifted"] for c in cs),
                   "halving_below_hz": min(nums("halving_below_hz"), default=None), "radius": max(nums("radius"), default=None), "guaranteed": False,
                   "note": "; ".join(dict.fromkeys([note] + [c["note"] for c in cs if c["note"]])), "channels": cs}  # each note once
    settings = {**designs[0].settings, "norm_J": max(d.settings["norm_J"] for d in designs)}
    return Design(designs[0].update, designs[0].model, [], contraction, settings)


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 and math.isfinite(a) and math.isfinite(b) else math.nan


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2)))


def learn(
    s: Scenario,
    trials: int = 10,
    gain: float = 1.0,
    lead: int | None = None,
    cutoff: float | None = None,
    model_error=None,
    method: str = "norm-optimal",
    weight: float | None = None,
    report: Callable[[Any], None] | None = None,
) -> Learning:
    """Run up to `trials` trials of iterative learning on the scenario's move (see the module's docstring).

    model_error: the model's parameters are the plant's times 1 + model_error (None: the scenario's
    feedforward.model_error); the design must tolerate that much. weight: norm-optimal's w over ||J||^2.
    report: called with the `Design` before the first trial, then with each `Trial` as it ends.
    """
    from ..plant import build

    plant = build(s)
    model_error = s.feedforward.model_error if model_error is None else model_error
    check_settings(s, trials, gain, lead, cutoff, model_error, method, weight)
    if not plant.lumped and method == "lq" and lead is None:
        raise InputError("--method", method, f"lq inverts the lumped model's sampled transfer function; this plant ({', '.join(plant.joints)}) has none: use norm-optimal or inverse")
    p = inverse.model_parameters(plant.params, model_error) if plant.lumped else None
    if plant.lumped:  # the exact sampled loop of the lumped model, over the model-error range
        designs = [_design(s, plant, method, weight, gain, lead, cutoff, model_error, p)]
    else:  # each channel on its own, on MuJoCo's linearisation about the home pose
        designs = [_design(s, plant, method, weight, gain, lead, cutoff, model_error, models=(m, [])) for m in linearised(s, plant)]
    design = _view(designs, "" if plant.lumped else LINEARISED)
    identified: Identified | None = None
    if report:
        report(design)
    on_b = target_b(s, plant)
    n = plant.n
    f = np.zeros((s.n_ticks, n))
    out: list[Trial] = []
    best = 0
    level = floor(s)
    state, reason = "stopped", f"the {trials} trials ran out while the error was still improving"
    predicted = worst = math.nan
    scale, backoffs, base = 1.0, 0, 0
    ready = runner.prepare(s, learned=f)  # planned once: each trial changes only its learned part

    def run(f: np.ndarray):
        parts = {**ready.plan.ff_parts, "ff_learned": f}
        return runner.whole(runner.run(dataclasses.replace(ready, plan=dataclasses.replace(ready.plan, ff_parts=parts, ff=feedforward.total(parts))))).trace

    def shaped(x: np.ndarray) -> np.ndarray:  # one channel's signals as one column, as ever; several as (ticks, channels)
        return x[:, 0].copy() if x.ndim == 2 and x.shape[1] == 1 else x

    for j in range(trials):
        tr = run(f)
        col = lambda base, i: base if not tr.joints else f"{base}_{tr.joints[i]}"  # noqa: E731
        e = np.column_stack([tr[col("setpoint", i)] - (tr["position_b"] if on_b else tr[col("sensor_position", i)]) for i in range(n)])
        ff = np.column_stack([tr[col("force_feedforward", i)] for i in range(n)])
        finite = len(e) == s.n_ticks
        out.append(Trial(j, _rms(e) if finite else math.inf, float(np.max(np.abs(e))) if finite else math.inf, shaped(f.copy()), shaped(e), tr.t, shaped(ff)))
        out[-1].rms_channels = [_rms(e[:, i]) if finite else math.inf for i in range(n)]
        if j:
            out[-1].measured_ratio = _ratio(out[-1].rms_error, out[base].rms_error)
            out[-1].predicted_ratio, out[-1].predicted_worst = predicted, worst
        if report:
            report(out[-1])
        worse = j > 0 and not out[-1].rms_error <= out[best].rms_error * (1 + SETTLED_CHANGE)
        if out[-1].rms_error < out[best].rms_error:
            best = j
        if worse and design.settings["method"] != "lead":  # a model-based learner backs off to the best trial, with a smaller step
            backoffs += 1
            if backoffs > BACKOFFS:
                state, reason = "stalled", f"{BACKOFFS} ever smaller steps from trial {best} each made the error worse"
                break
            scale /= 4
        else:
            backoffs = 0
            verdict = _verdict(out, best, level)
            if verdict:
                state, reason = verdict
                break
        if j == trials - 1:
            if worse:  # it ran out while backing off from this trial: not "still improving"
                reason = (f"trial {j}'s run diverged and" if not math.isfinite(out[-1].rms_error) else f"trial {j} made the error worse than trial {best}, and")
                reason += f" the {trials} trials ran out"
                if not math.isfinite(out[-1].rms_error):
                    state = "diverged"
            break
        if j == 0 and not design.contraction["guaranteed"] and design.settings["method"] in ("norm-optimal", "inverse") and plant.lumped:
            # The model is not good enough to promise contraction: re-identify it from the trial just run, design on that.
            found = identify(s, plant, tr, j, p, model_error)
            if found is not None and not found.used:  # the fit explains the trial no better than the model: keep it
                identified = found
                if report:
                    report(found)
            elif found is not None:
                from ..scenario import INERTIAS

                found.contraction = design.contraction
                p = {INERTIAS.get(k, k): v for k, v in found.new.items()}
                designs = [_design(s, plant, method, weight, gain, lead, cutoff, found.tolerance, p)]
                design = _view(designs, "")
                identified = found
                if report:
                    report(found)
                    report(design)
        base = best if worse and design.settings["method"] != "lead" else j
        f0, e0 = out[base].learned.reshape(s.n_ticks, n), out[base].error.reshape(s.n_ticks, n)
        change = np.column_stack([d.update(f0[:, i], e0[:, i]) - f0[:, i] for i, d in enumerate(designs)])
        steps, predicted, worst = robust_steps([e0[:, i] for i in range(n)], [[m @ change[:, i] for m in [d.model] + d.family] for i, d in enumerate(designs)],
                                               fixed=design.settings["method"] == "lead")
        f = f0 + scale * np.asarray(steps) * change
        if scale < 1:
            predicted, worst = math.nan, math.nan
    first = out[0].rms_error
    if state == "stopped" and trials == 1:
        reason = "one trial: nothing learned yet"
    elif state == "stopped" and out[best].rms_error <= CONVERGED * first:
        state, reason = "converged", f"the error norm fell to {out[best].rms_error / first:.3g} of the first trial's (at most {CONVERGED:g})"
    name = _floor_name(s, plant, out[-1], design.settings["cutoff"], [d.model for d in designs]) if state == "stalled" else ""
    if name:
        reason = f"{reason}: stalled at {out[best].rms_error / first:.3g} of the first trial's; the floor is {name}"
    b = out[best]
    if state not in ("converged", "stalled") or not math.isfinite(b.rms_error):
        unfitted = f"only a converged or stalled learn's force is fitted on the basis (this one {state})"
    elif b.feedforward.ndim != 1:
        unfitted = "the basis fit takes one channel's force; this plant has several"
    elif state == "stalled" and not b.rms_error * FIT_IMPROVEMENT <= first:  # converged: at the floor, its force is right
        unfitted = (f"the learned force hardly helped (the best trial {first / b.rms_error if b.rms_error else math.inf:.3g}x better than the first, "
                    f"under {FIT_IMPROVEMENT:g}x): nothing to carry over to other moves")
    else:
        unfitted = ""
    gains, fit_rms, share, tied = fit_basis(s, b.t, b.feedforward, plant.two_mass) if not unfitted else ({}, math.nan, math.nan, [])
    if tied:  # a move that only accelerates (cut by the duration): kfa and kfc fitted as any of a line of pairs
        unfitted = (f"the move does not tell {', '.join(tied)} apart (their columns are collinear over the motion: a move that only "
                    "accelerates, or a cosine path, whose snap is its acceleration times -w^2): any of many gains fit this force; "
                    "learn on a move that accelerates, cruises and decelerates")
        gains = {}
    elif gains and not share <= BASIS_SHARE:  # the learned force is not one the gains can carry to other moves
        unfitted = (f"the basis leaves {share:.0%} of the learned force's rms unexplained (rms residual {fit_rms:.3g} {'N m' if plant.units[0] == 'rad' else 'N'}, over {BASIS_SHARE:.0%}): "
                    "gains fitted to it would not give that force on this move, let alone on others")
        gains = {}
    settings = {"trials": trials, "gain": gain, "lead": lead, "model_error": model_error, **design.settings}
    inv = inverse_force(s, plant, out[0].t) if plant.lumped else None
    return Learning(s, out, state, reason, best, gains, fit_rms, settings, design.contraction, inv, name, identified, unfitted)
