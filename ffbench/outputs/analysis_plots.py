"""Figures of the analyses: a learning run's trials, a measured frequency response (one joint or the matrix of several), a shaper selection."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402

from ..files import atomic_path  # noqa: E402
from ..results.trace import rotary_unit  # noqa: E402
from .figures import _legend_outside, _write_png


def save_learning(learning: Any, path: Path) -> None:
    """Write the figure of an ILC run (`ffbench.analysis.learning.Learning`) as a PNG, atomically.

    Top left: the rms and max error of each trial on a log axis (the best trial ringed). Top right: the
    measured ratio rms_j / rms_(j-1) per trial beside the model's prediction (and its worst case over the
    model-error range). Bottom left: the error of the first and of the best trial over time. Bottom right:
    the best trial's feedforward against the force the plant's exact sampled inverse needs (where known):
    where they differ is what the learning has not found, or what the basis misses.
    """
    from ..plant import is_rotary

    trials = learning.trials
    best = learning.best_trial
    rotary = is_rotary(learning.scenario)
    m_, n_ = (rotary_unit("m"), rotary_unit("N")) if rotary else ("m", "N")
    fig, ((top, rate), (bottom, force)) = plt.subplots(2, 2, figsize=(13, 7.5), constrained_layout=True)
    fig.suptitle(f"{learning.scenario.name}: iterative learning ({learning.settings.get('method')}), {learning.state} ({learning.reason})", fontsize=9, wrap=True)
    idx = [t.index for t in trials]
    finite = lambda xs: [x if math.isfinite(x) else np.nan for x in xs]  # noqa: E731
    top.semilogy(idx, finite([t.rms_error for t in trials]), "o-", color="tab:blue", label="rms error")
    top.semilogy(idx, finite([t.max_abs_error for t in trials]), "s--", color="tab:red", ms=4, label="max error")
    top.semilogy([best.index], [best.rms_error], "o", ms=12, mfc="none", mec="0.15", label=f"best: trial {best.index}")
    top.set_xlabel("trial")
    top.set_ylabel(f"error [{m_}]")
    top.set_xticks(idx)
    later = trials[1:]
    if later:
        rate.semilogy([t.index for t in later], finite([t.measured_ratio for t in later]), "o-", color="tab:blue", label="measured rms_j / rms_(j-1)")
        rate.semilogy([t.index for t in later], finite([t.predicted_ratio for t in later]), "x--", color="tab:green", ms=8, label="predicted on the model")
        rate.semilogy([t.index for t in later], finite([t.predicted_worst for t in later]), "+:", color="tab:orange", ms=8, label="predicted, worst over the model-error range")
    rate.axhline(1.0, color="0.4", lw=0.8)
    c = learning.contraction
    rate.set_title("contraction per trial" + (f" (bound {c['nominal']:.3g}, worst {c['worst']:.3g})" if c.get("nominal") is not None else ""), fontsize=9)
    rate.set_xlabel("trial")
    rate.set_ylabel("ratio")
    rate.set_xticks(idx)
    first = trials[0]
    shown = [first] + ([best] if best.index != first.index else [])
    for trial, color, what in zip(shown, ("tab:red", "tab:green"), ("", ", best")):
        # |error| on a log axis: the best trial's error is orders of magnitude below the first's.
        bottom.semilogy(trial.t[: len(trial.error)], np.maximum(np.abs(trial.error), 1e-16), color=color, lw=0.9,
                        label=f"trial {trial.index}{what} (rms {trial.rms_error:.3g} {m_})")
    low = min(float(np.percentile(np.abs(t.error[np.abs(t.error) > 0]), 5)) if np.any(np.abs(t.error) > 0) else 1e-16 for t in shown)
    bottom.set_ylim(bottom=max(low, 1e-16))
    bottom.set_xlabel("time [s]")
    bottom.set_ylabel(f"|error| [{m_}]")
    n = len(best.feedforward)
    force.plot(best.t[:n], best.feedforward, color="tab:green", lw=1.0, label=f"trial {best.index}: feedforward with the learned force")
    if learning.inverse_force is not None:
        force.plot(best.t[:n], learning.inverse_force[:n], "--", color="0.2", lw=0.9, label="the exact sampled inverse of the plant")
    force.set_xlabel("time [s]")
    force.set_ylabel(f"force [{n_}]")
    for ax in (top, rate, bottom, force):
        ax.grid(True, lw=0.4, alpha=0.6)
        entries = dict(zip(*ax.get_legend_handles_labels()[::-1]))  # one entry per label: a robot's joints are one line each, in one colour
        if entries:
            ax.legend(entries.values(), entries.keys(), fontsize=8, loc="best")
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)


def frf_figure(m: Any):
    """Bode diagrams (measured and model overlaid, log frequency), the coherence, and the Nyquist plot of L.

    Left: the plant P (magnitude in dB, phase in degrees), the sensitivities S, T and PS, the coherence.
    Right: the open loop L (magnitude, phase) with its margins, and its Nyquist plot with the
    modulus-margin circle (centre -1, radius min |1 + L|).
    """
    from ..analysis.frequency import phase_deg

    fr = m.frf
    f = fr.frequency_hz
    db = lambda h: 20 * np.log10(np.maximum(np.abs(h), 1e-300))  # noqa: E731
    fig = plt.figure(figsize=(13, 11), constrained_layout=True)
    grid = fig.add_gridspec(4, 2)
    o = m.excitation.options
    fig.suptitle(f"{m.name}: frequency responses, {o.kind} of {o.amplitude:g} N rms over {m.excitation.band[0]:g}-{m.excitation.band[1]:g} Hz, "
                 f"{m.excitation.duration:g} s measured; model: {m.model.source}"
                 + ("" if not getattr(m, "caveats", ()) else "\nNOT LINEAR, the measured margins are not the loop's: "
                    + "; ".join(c.cause + (f" (--amplitude {c.suggested_amplitude:g})" if c.suggested_amplitude is not None else "") for c in m.caveats)),
                 fontsize=9, color="black" if not getattr(m, "caveats", ()) else "firebrick")
    p_mag = fig.add_subplot(grid[0, 0])
    p_ph = fig.add_subplot(grid[1, 0], sharex=p_mag)
    sens = fig.add_subplot(grid[2, 0], sharex=p_mag)
    coh = fig.add_subplot(grid[3, 0], sharex=p_mag)
    l_mag = fig.add_subplot(grid[0, 1], sharex=p_mag)
    l_ph = fig.add_subplot(grid[1, 1], sharex=p_mag)
    nyq = fig.add_subplot(grid[2:, 1])
    model = fr.model
    for ax_m, ax_p, name, label in ((p_mag, p_ph, "plant", "plant P"), (l_mag, l_ph, "open_loop", "open loop L")):
        ax_m.semilogx(f, db(fr.responses[name]), color="tab:blue", lw=1.2, label=f"{label}, measured")
        ax_p.semilogx(f, phase_deg(fr.responses[name]), color="tab:blue", lw=1.2, label="measured")
        if name in model:
            ax_m.semilogx(f, db(model[name]), color="0.15", ls="--", lw=0.9, label=f"{label}, model")
            ax_p.semilogx(f, phase_deg(model[name]), color="0.15", ls="--", lw=0.9, label="model")
        ax_m.set_ylabel("magnitude [dB]")
        ax_p.set_ylabel("phase [deg]")
    l_mag.axhline(0.0, color="0.5", lw=0.6)
    l_ph.axhline(-180.0, color="0.5", lw=0.6)
    mg = m.margins
    if mg.bandwidth_hz is not None:
        l_mag.axvline(mg.bandwidth_hz, color="tab:green", lw=0.8, ls=":", label=f"bandwidth {mg.bandwidth_hz:.4g} Hz, PM {mg.phase_margin_deg:.3g} deg")
    if mg.phase_crossover_hz is not None:
        l_ph.axvline(mg.phase_crossover_hz, color="tab:red", lw=0.8, ls=":", label=f"phase crossover {mg.phase_crossover_hz:.4g} Hz, GM {mg.gain_margin_db:.3g} dB")
    for name, color, label in (("sensitivity", "tab:red", "S"), ("complementary", "tab:green", "T"), ("process_sensitivity", "tab:purple", "PS")):
        sens.semilogx(f, db(fr.responses[name]), color=color, lw=1.1, label=f"{label}, measured")
        if name in model:
            sens.semilogx(f, db(model[name]), color=color, ls="--", lw=0.8, alpha=0.8, label=f"{label}, model")
    sens.set_ylabel("magnitude [dB]")
    coh.semilogx(f, fr.coherence, color="0.2", lw=1.0, label="coherence")
    coh.set_ylim(-0.02, 1.05)
    coh.set_ylabel("coherence")
    coh.set_xlabel("frequency [Hz]")
    l_ph.set_xlabel("frequency [Hz]")
    p_mag.set_title("plant P: from the actuator's command to the measured position", fontsize=8, loc="left")
    l_mag.set_title("open loop L: controller times plant, with its margins", fontsize=8, loc="left")
    sens.set_title("sensitivities S, T and PS", fontsize=8, loc="left")
    nyq.set_title("Nyquist plot of L", fontsize=8, loc="left")
    L = fr.responses["open_loop"]
    nyq.plot(L.real, L.imag, color="tab:blue", lw=1.1, label="L, measured")
    if "open_loop" in model:
        nyq.plot(model["open_loop"].real, model["open_loop"].imag, color="0.15", ls="--", lw=0.8, label="L, model")
    nyq.plot([-1], [0], "x", color="tab:red", ms=8, label="-1")
    if mg.modulus_margin is not None and math.isfinite(mg.modulus_margin):
        r = mg.modulus_margin
        th = np.linspace(0, 2 * math.pi, 200)
        nyq.plot(-1 + r * np.cos(th), r * np.sin(th), color="tab:red", lw=0.8, ls=":", label=f"modulus margin {r:.3g}")
    nyq.set_aspect("equal", adjustable="box")
    nyq.set_xlim(-3, 1.5)
    nyq.set_ylim(-2.5, 2.0)
    nyq.set_xlabel("Re L")
    nyq.set_ylabel("Im L")
    for ax in (p_mag, p_ph, sens, coh, l_mag, l_ph, nyq):
        ax.grid(True, lw=0.4, alpha=0.6)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
    return fig


def frf_channels_figure(ms: Any):
    """``ffbench frf`` on a plant of several channels (`ffbench.analysis.frequency.Measurements`): each channel's Bode
    diagrams in its own colour (measured solid, model dashed), its loop's margins, the coherences, and the coupling.

    Left: each channel's plant P_jj as its loop sees it (the others closed), magnitude and phase, and the coherence.
    Right: each channel's open loop L_j with its bandwidth, its phase, and |P_ij| / |P_jj| of the plant matrix.
    """
    from ..analysis.frequency import phase_deg

    db = lambda h: 20 * np.log10(np.maximum(np.abs(h), 1e-300))  # noqa: E731
    fig = plt.figure(figsize=(13, 11), constrained_layout=True)
    grid = fig.add_gridspec(3, 2)
    ex = ms.excitation
    bad = [m.joint for m in ms.channels if m.caveats]
    fig.suptitle(f"{ms.name}: frequency responses per joint, {ex.options.kind} over {ex.band[0]:g}-{ex.band[1]:g} Hz, one experiment per joint "
                 f"({sum(m.excitation.duration for m in ms.channels):g} s measured); model: {ms.channels[0].model.source}"
                 + ("" if not bad else f"\nNOT LINEAR on {', '.join(bad)}: the measured margins there are not the loop's (see the caveats)"),
                 fontsize=9, color="firebrick" if bad else "black")
    p_mag, l_mag = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])
    p_ph = fig.add_subplot(grid[1, 0], sharex=p_mag)
    l_ph = fig.add_subplot(grid[1, 1], sharex=p_mag)
    coh = fig.add_subplot(grid[2, 0], sharex=p_mag)
    cpl = fig.add_subplot(grid[2, 1], sharex=p_mag)
    for j, m in enumerate(ms.channels):
        fr, color = m.frf, f"C{j}"
        f = fr.frequency_hz
        for ax_m, ax_p, name in ((p_mag, p_ph, "plant"), (l_mag, l_ph, "open_loop")):
            ax_m.semilogx(f, db(fr.responses[name]), color=color, lw=1.1, label=f"{m.joint}, measured")
            ax_p.semilogx(f, phase_deg(fr.responses[name]), color=color, lw=1.1)
            if name in fr.model:
                ax_m.semilogx(f, db(fr.model[name]), color=color, ls="--", lw=0.8, label=f"{m.joint}, model")
                ax_p.semilogx(f, phase_deg(fr.model[name]), color=color, ls="--", lw=0.8)
        if m.margins.bandwidth_hz is not None:
            pm = m.margins.phase_margin_deg
            l_mag.axvline(m.margins.bandwidth_hz, color=color, lw=0.8, ls=":",
                          label=f"{m.joint}: bandwidth {m.margins.bandwidth_hz:.4g} Hz" + ("" if pm is None else f", PM {pm:.3g} deg"))
        coh.semilogx(f, fr.coherence, color=color, lw=1.0, label=m.joint)
    cp = ms.coupling
    with np.errstate(divide="ignore", invalid="ignore"):
        for j, b in enumerate(cp.joints):
            for i, a in enumerate(cp.joints):
                if i != j and np.any(np.abs(cp.plant[:, i, j]) > 0):
                    ratio = np.abs(cp.plant[:, i, j]) / np.abs(cp.plant[:, j, j])
                    cpl.semilogx(cp.frequency_hz, db(ratio), color=f"C{j}", lw=1.0, ls=("-", "-.", ":")[i % 3], label=f"{a} from {b}")
                if i != j and np.any(np.abs(cp.model_plant[:, i, j]) > 0):
                    model = np.abs(cp.model_plant[:, i, j]) / np.abs(cp.model_plant[:, j, j])
                    cpl.semilogx(cp.frequency_hz, db(model), color=f"C{j}", lw=0.7, ls="--", alpha=0.7, label=f"{a} from {b}, model")
    l_mag.axhline(0.0, color="0.5", lw=0.6)
    l_ph.axhline(-180.0, color="0.5", lw=0.6)
    for ax in (p_mag, l_mag, cpl):
        ax.set_ylabel("magnitude [dB]")
    for ax in (p_ph, l_ph):
        ax.set_ylabel("phase [deg]")
    coh.set_ylim(-0.02, 1.05)
    coh.set_ylabel("coherence")
    for ax in (coh, cpl):
        ax.set_xlabel("frequency [Hz]")
    p_mag.set_title("plant P_jj: joint j's command to its measured position (the other loops closed)", fontsize=8, loc="left")
    l_mag.set_title("open loop L_j: the loop broken at joint j's command, the others closed", fontsize=8, loc="left")
    coh.set_title("coherence of each joint's own experiment", fontsize=8, loc="left")
    cpl.set_title("coupling |P_ij| / |P_jj| of the plant matrix P = PS S^-1 (colour: the excited joint j)", fontsize=8, loc="left")
    for ax in (p_mag, p_ph, l_mag, l_ph, coh, cpl):
        ax.grid(True, which="both", lw=0.3, alpha=0.6)
        _legend_outside(ax)
    return fig


def save_frf(m: Any, path: Path, staged_for: Path | None = None) -> None:
    """Write `frf_figure` (`frf_channels_figure` for a measurement of several channels) as a PNG (as `save`)."""
    _write_png(frf_channels_figure(m) if hasattr(m, "channels") else frf_figure(m), path, staged_for)


def selection_figure(sel: Any):
    """The residual vibration of every shaper kind against the mode's frequency, with the threshold and the band."""
    from ..analysis.selection import vibration_curve

    md = sel.mode
    ratio = np.linspace(0.5, 1.5, 501)
    fig, ax = plt.subplots(figsize=(9, 5.5), constrained_layout=True)
    for i, c in enumerate(sel.candidates):
        if c.impulses is None:
            continue
        v = vibration_curve(c.impulses, md.frequency * ratio, md.damping)
        chosen = c.kind == sel.recommended
        ax.plot(md.frequency * ratio, 100 * v, lw=2.2 if chosen else 1.0, color=f"C{i}",
                label=f"{c.kind}: {c.duration:.3g} s" + (" (recommended)" if chosen else ""))
    ax.axhline(100 * sel.threshold, color="0.2", ls="--", lw=0.8, label=f"threshold {100 * sel.threshold:g} %")
    ax.axvspan(md.frequency * (1 - sel.band), md.frequency * (1 + sel.band), color="0.85", alpha=0.6, label=f"+-{100 * sel.band:g} % frequency error")
    ax.axvline(md.frequency, color="0.3", lw=0.6)
    ax.set_ylim(0, 100)
    ax.set_xlabel("mode frequency [Hz]")
    ax.set_ylabel("residual vibration [% of unshaped]")
    ax.set_title(f"shapers for the mode at {md.frequency:.4g} Hz, damping {md.damping:.3g} (from {md.source})", fontsize=9)
    ax.grid(True, lw=0.4, alpha=0.6)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.005, 1.0), frameon=False)
    return fig


def save_selection(sel: Any, path: Path, staged_for: Path | None = None) -> None:
    """Write `selection_figure` as a PNG (as `save`)."""
    _write_png(selection_figure(sel), path, staged_for)
