"""The ``ffbench`` command line: a thin layer over the Python API.

Bad input ends with one line on stderr and exit code 2; ``check`` exits 1
when a bound fails.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from typing import Sequence

from .. import __version__
from ..errors import InputError
from ..sim.usercode import HardExit, UserCodeError

from .common import SIGNAL, Terminated, _Parser, _TYPED, _absolute_outputs, _as_typed, _on_sigint, _on_sigterm, _shown
from .run import cmd_check, cmd_list, cmd_run, cmd_sweep
from .modes import cmd_modes
from .tune import cmd_tune
from .learn import cmd_learn
from .frf import cmd_frf, cmd_shaper
from .machine import cmd_experiment, cmd_fit
from .common import summary, SCENARIOS_DIR
from .run import check_table
from .frf import frf_summary, _suggested_amplitudes

#: What `ffbench.cli` offers besides the commands' modules (tests and docs read these).
__all__ = ['main', 'build_parser', 'summary', 'SCENARIOS_DIR', 'check_table', 'cmd_run', 'frf_summary', '_suggested_amplitudes']


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ffbench", description="A MuJoCo physics testbench for feedforward motion control.")
    parser.add_argument("--version", action="version", version=f"ffbench {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    set_help = "override a scenario key, TOML value syntax (e.g. controller.kp=200); repeatable"

    p = sub.add_parser("run", help="run scenarios and print their metrics")
    p.add_argument("scenarios", nargs="+", metavar="SCENARIO", help="scenario files (.toml), directories, or names of shipped scenarios")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--traceback", action="store_true", help="when your own controller or feedforward fails, print its traceback too")
    p.add_argument("--converge", action="store_true", help="also run each scenario at a ten times finer physics step, and with a tighter friction solver, and report each metric's change (its numerical error)")
    p.add_argument("--json", metavar="PATH", help="write name, resolved scenario, metrics, divergence as JSON")
    p.add_argument("--trace", metavar="PATH", help="write the time series as CSV (a directory for several scenarios)")
    p.add_argument("--plot", metavar="PATH.png", help="write a figure: position, error with its bound, forces (several scenarios: overlaid)")
    rec = p.add_argument_group("rerun recording")
    rec.add_argument("--rrd", metavar="PATH", help="where to save the recording (default runs/<name>.rrd)")
    rec.add_argument("--no-rrd", action="store_true", help="do not save a recording")
    rec.add_argument("--spawn", action="store_true", help="open a rerun viewer and stream to it while simulating")
    rec.add_argument("--connect", metavar="URL", help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    rec.add_argument("--serve", action="store_true", help="serve a web viewer (for a machine without a screen); prints its URL, serves until Ctrl-C")
    rec.add_argument("--grpc-port", type=int, default=9876, help="port of the gRPC server for --serve / --spawn (default 9876)")
    rec.add_argument("--web-port", type=int, default=9090, help="port of the web viewer for --serve (default 9090)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("check", help="run scenarios and compare their metrics with [expect]; exit 1 on a failure")
    p.add_argument("paths", nargs="*", metavar="SCENARIO|DIR", help="default: the shipped scenarios/")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("-q", "--quiet", action="store_true", help="no notes about scenarios without bounds")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("modes", help="natural frequencies of the plant and the poles of the sampled closed loop")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--json", metavar="PATH", help="write the modes and poles as JSON")
    p.set_defaults(func=cmd_modes)

    p = sub.add_parser("tune", help="identify the feedforward gains by the course notes' tuning experiment and score them")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--write", metavar="PATH.toml", help="write the scenario with the tuned gains, if reliable (default: print the [feedforward] section)")
    p.add_argument("--runs", type=int, default=10, help="at most this many runs per method (default 10; at least 1)")
    p.add_argument("--json", metavar="PATH", help="write the gains, errors and verdict as JSON (several joints: keys <base>_<joint>)")
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("learn", help="iterative learning control on the scenario's move; fits the learned force on the feedforward basis")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--trials", type=int, default=10, help="at most this many trials (default 10)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--method", choices=("norm-optimal", "inverse", "lq"), default="norm-optimal",
                   help="the learning operator, designed on the loop's exact lifted model: norm-optimal (default), inverse (the lifted inverse), "
                        "lq (L = P^-1 + C with a Q filter)")
    p.add_argument("--weight", type=float, metavar="W", help="norm-optimal's input weight over ||J||^2 (default 1e-06; raised where the model-error range needs it)")
    p.add_argument("--gain", type=float, default=1.0, help="learning gain alpha (default 1)")
    p.add_argument("--lead", type=int, metavar="SAMPLES", help="no model: L = gain times the error this many samples ahead (with the Q filter)")
    p.add_argument("--cutoff", type=float, metavar="HZ", help="Q filter cut-off (default: none for norm-optimal and inverse; a twentieth of the control rate for lq and --lead)")
    p.add_argument("--model-error", type=float, metavar="E", help="relative error of the model the learner is designed on, and the range it must tolerate "
                                                     "(default: the scenario's feedforward.model_error)")
    p.add_argument("--rrd", metavar="PATH", help="recording of the trials (default runs/<name>-learn.rrd)")
    p.add_argument("--no-rrd", action="store_true", help="do not record")
    p.add_argument("--json", metavar="PATH", help="write the settings, the predicted contraction, the trials' rms and max errors with the measured and "
                                                  "predicted ratio, the state, the best trial, the fitted gains and the fit's rms as JSON")
    p.add_argument("--plot", metavar="PATH.png", help="write a figure: the error per trial (log axis), the measured and predicted ratio per trial, "
                                                      "the first and the best trial's errors, the learned force against the plant's exact inverse")
    p.add_argument("--write", metavar="PATH.toml", help="write the scenario with the gains fitted on the best trial (a converged or stalled learn)")
    p.set_defaults(func=cmd_learn)

    p = sub.add_parser("sweep", help="grids and Monte Carlo over tolerances and gains: percentiles and an error budget")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...", help="a grid axis (the cartesian product of all); repeatable")
    p.add_argument("--vary", action="append", default=[], metavar="KEY=WIDTH", help="a Monte Carlo source: 5%% (uniform), normal:2%%, or absolute widths; repeatable")
    p.add_argument("--samples", type=int, help="Monte Carlo draws per grid point (default: [sweep] samples, 100)")
    p.add_argument("--seed", type=int, help="the sweep's seed (default: [sweep] seed, 0)")
    p.add_argument("--out", metavar="DIR", help="write samples.csv, summary.json, plots and worst.rrd here")
    p.add_argument("--workers", type=int, help="processes (default: all cores)")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="local process pool (default) or a Ray cluster")
    p.add_argument("--address", help="Ray: the cluster's address (default: start a local Ray)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep from the samples in --out")
    p.add_argument("--worst", type=int, default=3, help="record the traces of the N worst samples to DIR/worst.rrd (default 3; 0: none)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)

    def measurement_flags(p, defaults: str) -> None:
        g = p.add_argument_group(f"the measurement (defaults: {defaults})")
        g.add_argument("--excitation", choices=("multisine", "noise", "sweep"), help="periodic multisine with random phases (default), band-limited noise, or a periodic logarithmic sweep")
        g.add_argument("--band", metavar="LOW,HIGH", help="excited band [Hz], up to the Nyquist frequency (default 1 / period to a quarter of the control rate)")
        g.add_argument("--amplitude", metavar="RMS[,RMS...]", help="RMS of the excitation force [N, or N m for a rotary joint] (default 1); one per joint separated by commas on a plant of several")
        g.add_argument("--period", type=float, help="period of the excitation [s], a whole number of ticks: the lines are 1 / period apart")
        g.add_argument("--periods", type=int, help="measured periods per realisation, at least 2")
        g.add_argument("--realisations", type=int, help="multisine: sets of random phases, each after its own transient (the coherence sees nonlinearity across them)")
        g.add_argument("--seed", type=int, help="seed of the random phases or noise (default 0)")
        g.add_argument("--transient", type=int, metavar="PERIODS", help="periods discarded per realisation (default: until the slowest closed-loop pole decays to 1e-6)")
        g.add_argument("--move", action="store_true", help="measure on the scenario's move instead of at rest")

    p = sub.add_parser("frf", help="measure the loop's frequency responses (P, S, PS, T, L) and margins, beside the exact sampled model")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    measurement_flags(p, "multisine, 1 N rms, period 2 s, 4 periods x 2 realisations: 20 s for a fast loop")
    p.add_argument("--json", metavar="PATH", help="write frf.frequency_hz, each FRF's magnitude_db and phase_deg (and under frf.model), frf.coherence, margins, model_margins, linear and caveats")
    p.add_argument("--plot", metavar="PATH.png", help="write Bode diagrams (measured and model), the coherence and the Nyquist plot of L with the modulus-margin circle")
    p.add_argument("--trace", metavar="PATH.csv", help="write the measurement's time series as CSV (with force_excitation)")
    p.add_argument("--rrd", metavar="PATH", help="write a rerun recording of the measurement's run")
    p.set_defaults(func=cmd_frf)

    p = sub.add_parser("shaper", help="shaper selection (as Klipper's calibrate_shaper): the mode from the measured FRF, every shaper's duration and vibration")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--from", dest="source", choices=("frf", "modes"), default="frf", help="the mode: fitted to the measured FRF (default) or the linearised closed loop's least damped")
    p.add_argument("--threshold", type=float, default=0.05, help="vibration allowed, a fraction of an unshaped move's (default 0.05)")
    p.add_argument("--frequency-error", type=float, default=0.1, help="the recommended shaper keeps below the threshold over the mode's frequency +- this fraction (default 0.1)")
    measurement_flags(p, "multisine, 1 N rms, period 20 s, 2 periods, 1 realisation")
    p.add_argument("--json", metavar="PATH", help="write the mode, every kind's duration, vibrations and impulses, the recommendation, linear and caveats")
    p.add_argument("--plot", metavar="PATH.png", help="write the vibration of every kind against the mode's frequency")
    p.add_argument("--write", metavar="PATH.toml", help="write the scenario with the recommended shaper")
    p.set_defaults(func=cmd_shaper)

    p = sub.add_parser("fit", help="fit a plant to a machine's log (force and encoders): parameters with 95 %% intervals, the delay, validation %% fit")
    p.add_argument("log", metavar="LOG.csv", help="columns t, force, position, optionally position_b and setpoint; '# key = value' lines (rate, units, kp, kv)")
    p.add_argument("--plant", default="sliding_mass", help="sliding_mass (default), hinge, two_mass, two_inertia, or an MJCF file (with --param; several joints: log force_<joint>, position_<joint>)")
    p.add_argument("--param", action="append", default=[], metavar="ELEMENT.ATTRIBUTE", help="an MJCF's parameter to fit: BODY.mass, JOINT.damping, JOINT.frictionloss, JOINT.armature; repeatable")
    p.add_argument("--validate", metavar="LOG2.csv", help="validate on this log (default: the last quarter of LOG, left out of the fit)")
    p.add_argument("--max-delay", type=int, default=10, help="delay candidates 0 .. this many ticks (default 10)")
    p.add_argument("--window", type=float, default=0.2, help="shooting window [s] (default 0.2)")
    p.add_argument("--json", metavar="PATH", help="write parameters {name: {value, low, high, determined}}, delay {value, ticks, cost}, fit_percent, max_error")
    p.add_argument("--write", metavar="PATH.toml", help="write a scenario on the fitted plant whose [sweep] varies each parameter over its interval")
    p.add_argument("--plot", metavar="PATH.png", help="write a figure: measured and simulated positions, residuals")
    p.add_argument("--rrd", metavar="PATH", help="the recording of the validation (default runs/<log>-fit.rrd)")
    p.add_argument("--no-rrd", action="store_true", help="do not record")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("experiment", help="write the identification experiment for ffbench fit: a move plus a multisine on the force, as a CSV to play")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--out", required=True, metavar="PLAN.csv", help="the plan: columns t, setpoint, excitation")
    p.add_argument("--duration", type=float, default=20.0, help="length of the experiment [s] (default 20)")
    p.add_argument("--amplitude", type=float, help="rms of the excitation force [N or N m] (default: twice the Coulomb level or mass times the move's acceleration)")
    p.add_argument("--seed", type=int, default=0, help="seed of the multisine's phases")
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("list", help="list the shipped scenarios with their descriptions")
    p.add_argument("--dir", help="another directory of scenarios")
    p.set_defaults(func=cmd_list)
    return parser


@contextlib.contextmanager
def _no_hard_exit():
    """While a command runs, ``os._exit()`` called in this process (by a user's law, say) is a `SystemExit`.

    Left alone it would end the process at once with the code the user gave, 0 for a passing `check` that never
    finished. Processes forked from this one (a sweep's workers) exit as they always do.
    """
    real, pid = os._exit, os.getpid()

    def hard_exit(code: int) -> None:
        if os.getpid() != pid:
            real(code)
        raise HardExit(code)

    os._exit = hard_exit
    try:
        yield
    finally:
        os._exit = real


def _one_of_each(argv: list[str], args: argparse.Namespace) -> None:
    """A flag that takes one value, given twice, is refused (argparse lets the last silently win), as is a recording
    asked for and refused at once."""
    count: dict[str, int] = {}
    for token in argv:
        if token == "--":
            break
        if token.startswith("--"):
            name = token.split("=", 1)[0]
            count[name] = count.get(name, 0) + 1
    for name, n in count.items():
        dest = name[2:].replace("-", "_")
        value = getattr(args, dest, None)
        if n > 1 and hasattr(args, dest) and not isinstance(value, (list, bool)):
            raise InputError(name, "", f"given {n} times: one value is used, give it once")
    if getattr(args, "no_rrd", False) and getattr(args, "rrd", None):
        raise InputError("--rrd", str(args.rrd), "given with --no-rrd, which records nothing: give one of them")
    if getattr(args, "spawn", False) and getattr(args, "connect", None):
        raise InputError("--connect", str(args.connect), "given with --spawn, which opens a viewer of its own: stream to one of them")


def main(argv: Sequence[str] | None = None) -> int:
    import signal

    from .. import files

    SIGNAL.terminated = SIGNAL.signalled = False
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    previous_int = signal.getsignal(signal.SIGINT)
    if previous_int is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)
    args = None
    try:
        args = build_parser().parse_args(argv)
        _one_of_each(sys.argv[1:] if argv is None else list(argv), args)
        _TYPED.clear()
        _absolute_outputs(args)  # before any user code runs: a law that changes the working folder moves no output
        try:
            with _no_hard_exit():
                return args.func(args)
        except SystemExit as exc:  # only user code calls sys.exit() inside a command: its failure, never a pass
            code = "" if exc.code is None else repr(exc.code)
            print(f"ffbench: error: your code (controller.law, feedforward.function) called {'os._exit' if isinstance(exc, HardExit) else 'sys.exit'}({code}) while ffbench ran it: "
                  "the command did not finish", file=sys.stderr)
            return 1
    except InputError as exc:
        print(f"ffbench: error: {_as_typed(str(exc))}", file=sys.stderr)
        return 2
    except UserCodeError as exc:  # the user's own code failed: one line, theirs; the traceback if asked for
        if getattr(args, "traceback", False) and exc.original is not None:
            print(exc.formatted_traceback(), file=sys.stderr, end="")
        print(f"ffbench: error: {_as_typed(str(exc))}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # output piped into e.g. `head`, which has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:
        where = f"{_shown(exc.filename)}: " if exc.filename else ""
        print(f"ffbench: error: {where}cannot write: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # last: a sweep's sample that could not run
        if type(exc).__name__ != "SampleError" or type(exc).__module__ != "ffbench.sweeps":
            raise
        print(f"ffbench: error: {_as_typed(str(exc))}", file=sys.stderr)  # a sweep's sample could not run (not bad input)
        return 3
    except KeyboardInterrupt as exc:
        term = isinstance(exc, Terminated) or SIGNAL.terminated
        print("ffbench: terminated" if term else "ffbench: interrupted", file=sys.stderr)
        return 143 if term else 130
    finally:
        files.cleanup()
        signal.signal(signal.SIGTERM, previous)
        if previous_int is signal.default_int_handler:
            signal.signal(signal.SIGINT, previous_int)


if __name__ == "__main__":
    sys.exit(main())
