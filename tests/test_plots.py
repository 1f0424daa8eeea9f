"""The figures of `ffbench run --plot`: what they hold, read back through matplotlib's Figure API.

The references are the trace's own columns and the metrics' definitions
(metrics.py, README), recomputed here from the trace: a figure must draw the
signal the scenario is about and a line for every bound of its ``[expect]``.
"""

from __future__ import annotations

import subprocess
import sys
import threading

import matplotlib.colors
import matplotlib.image
import numpy as np
import pytest

import ffbench
from ffbench.outputs import plots
from ffbench.results.metrics import METRICS
from reference import SCENARIOS

_RUNS: dict[tuple, ffbench.Result] = {}


def run(name: str, *overrides: str) -> ffbench.Result:
    key = (name, overrides)
    if key not in _RUNS:
        _RUNS[key] = ffbench.run(ffbench.load(SCENARIOS / f"{name}.toml", list(overrides)))
    return _RUNS[key]


def axes_by_label(fig) -> dict[str, object]:
    return {ax.get_ylabel(): ax for ax in fig.axes}


def holds(ax, values: np.ndarray) -> bool:
    """Whether one of the axes' lines draws exactly these values."""
    return any(len(ln.get_ydata()) == len(values) and np.array_equal(np.asarray(ln.get_ydata(), float), values) for ln in ax.get_lines())


def bound_lines(fig) -> dict[str, object]:
    return {ln.get_gid(): ln for ax in fig.axes for ln in ax.get_lines() if (ln.get_gid() or "").startswith("bound:")}


def rest_window(tr) -> tuple[int, int]:
    """First moving tick and the first tick of the final rest (metrics.py's definition, recomputed)."""
    moving = np.flatnonzero(tr["phase"] != 0)
    return int(moving[0]), int(moving[-1]) + 1


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plots.plt.close("all")


@pytest.mark.parametrize("name", ["handbook-two-mass-k20-model", "flex-order4-model", "flex-order4-sampled"])
def test_target_b_figure_shows_the_load(name):
    res = run(name)
    tr = res.trace
    assert res.scenario.feedforward.target == "b" and res.scenario.feedforward.mode in ("model", "sampled")
    fig = plots.figure([res])
    ax = axes_by_label(fig)
    err, pos = ax["error of B (load) [m]"], ax["position [m]"]
    assert holds(err, tr["error_b"]), "the error panel must draw B's error"
    assert not holds(err, tr["error"]), "A's designed lead (r - x_a) must not share B's error panel"
    lines = {ln.get_label(): ln for ln in pos.get_lines()}
    np.testing.assert_array_equal(lines["mass B (load)"].get_ydata(), tr["position_b"])
    # A's error appears at all only where one of its metrics is bounded, in a panel of its own.
    a_bounded = any(m in res.scenario.expect for m in ("max_abs_error", "rms_error", "final_error", "max_abs_error_a"))
    others = [a for a in fig.axes if a is not err and holds(a, tr["error"])]
    assert len(others) == (1 if a_bounded else 0)
    if others:
        assert others[0].get_ylabel() == "error, other mass [m]"


def test_target_a_figure_shows_the_fed_back_mass():
    res = run("handbook-two-mass-k20-ff")  # rigid-body gains: the loop is about A
    err = axes_by_label(plots.figure([res]))["error [m]"]
    assert holds(err, res.trace["error"]) and holds(err, res.trace["error_b"])


def test_every_bounded_metric_has_its_line():
    # Bound every metric at once (values far from the measured ones, so that each line is told apart).
    # (The tool point's metrics are a robot's: a one-joint scenario may not bound them.)
    from ffbench.results.metrics import TIP_METRICS

    bounds = {m: 0.5 + 0.01 * i for i, m in enumerate(METRICS) if m not in TIP_METRICS}
    res = run("shaping-zv", *(f"expect.{m}={v}" for m, v in bounds.items()))
    tr, t = res.trace, res.trace.t
    lines = bound_lines(plots.figure([res]))
    applicable = {m for m in bounds if res.metrics[m] is not None}
    assert {gid.split(":", 1)[1] for gid in lines} == applicable
    first, end = rest_window(tr)
    for m in applicable:
        ln, b = lines[f"bound:{m}"], bounds[m]
        x, y = np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)
        assert f"{m} ≤ {b:.3g} {METRICS[m][0]}" in ln.get_label(), m
        if m in ("move_time", "shaper_duration", "settling_time"):
            expected = {"move_time": t[first] + b, "settling_time": t[end] + b,
                        "shaper_duration": t[end] - res.metrics["shaper_duration"] + b}[m]
            np.testing.assert_allclose(x, expected, rtol=0, atol=1e-12, err_msg=m)
        elif m == "overshoot":
            np.testing.assert_allclose(y, tr["setpoint"][-1] + b, err_msg=m)  # a move in +x
        elif m == "travel":
            np.testing.assert_allclose(np.sort(np.unique(y[np.isfinite(y)])), [tr["position"][0] - b, tr["position"][0] + b], err_msg=m)
        elif m == "residual_vibration":
            np.testing.assert_allclose(y, b, err_msg=m)
        else:  # +-bound on an error or a force
            assert np.nanmax(y) == b and np.nanmin(y) == -b, m
    # A phase bound is drawn only while the setpoint is in that phase.
    ln = lines["bound:max_abs_error_accelerating"]
    y = np.asarray(ln.get_ydata(), float)[: len(t)]
    np.testing.assert_array_equal(np.isfinite(y), tr["phase"] == 1)


def test_residual_vibration_panel():
    res = run("shaping-zv")
    fig = plots.figure([res])
    after = axes_by_label(fig)["after the move [m]"]
    assert after.get_yscale() == "log"
    _, end = rest_window(res.trace)
    curve = next(ln for ln in after.get_lines() if ln.get_label().startswith("peak-to-peak"))
    load = res.trace["position_b"][end:]
    # Its value at the end of the move is the residual_vibration metric, recomputed from its definition.
    assert curve.get_ydata()[0] == pytest.approx(np.ptp(load), rel=1e-12)
    assert curve.get_ydata()[0] == pytest.approx(res.metrics["residual_vibration"], rel=1e-12)
    np.testing.assert_array_equal(curve.get_xdata(), res.trace.t[end:])
    # Zoomed to the vibration: its bottom is far below the move's scale (0.5 m).
    assert after.get_ylim()[0] < 1e-3 * res.metrics["residual_vibration"] * 10


def test_overlay_draws_each_variants_shaped_setpoint():
    names = ["shaping-none", "shaping-zv", "shaping-zvd"]
    results = [run(n) for n in names]
    fig = plots.figure(results)
    pos = axes_by_label(fig)["position [m]"]
    for res in results:
        assert holds(pos, res.trace["setpoint"]), f"{res.name}: its own setpoint"
    shaped = {res.name: res.trace["setpoint"] for res in results}
    assert not np.array_equal(shaped["shaping-none"], shaped["shaping-zv"])
    gids = set(bound_lines(fig))
    for res in results:
        for m in res.scenario.expect:
            assert f"bound:{res.name}:{m}" in gids
    # The same setpoint for every variant: drawn once.
    tuning = [run(n) for n in ["notes-friction-no-ff", "notes-friction-kfc", "notes-friction-full-ff"]]
    pos = axes_by_label(plots.figure(tuning))["position [m]"]
    assert sum(1 for ln in pos.get_lines() if np.array_equal(ln.get_ydata(), tuning[0].trace["setpoint"])) == 1


def test_overlay_of_target_b_variants_shows_their_loads():
    results = [run("flex-order4-model"), run("flex-order4-acc-ff")]
    err = axes_by_label(plots.figure(results))["error [m]"]
    assert holds(err, results[0].trace["error_b"]) and not holds(err, results[0].trace["error"])
    assert holds(err, results[1].trace["error"])  # rigid-body gains: about the fed-back mass A


@pytest.mark.parametrize("names", [["handbook-two-mass-k20-model"], ["shaping-none", "shaping-zv", "shaping-zvd"], ["scara-pd"],
                                   ["notes-friction-no-ff", "notes-friction-kfc", "notes-friction-kfc-kfv", "notes-friction-full-ff"]])
def test_legends_do_not_cover_the_data(names):
    fig = plots.figure([run(n) for n in names])
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    legends = 0
    for ax in fig.axes:
        legend = ax.get_legend()
        if legend is None:
            continue
        legends += 1
        box, plot = legend.get_window_extent(renderer), ax.get_window_extent(renderer)
        assert box.x0 >= plot.x1, f"{ax.get_ylabel()}: the legend overlaps the plot"
        assert box.x1 <= fig.bbox.x1 + 1, f"{ax.get_ylabel()}: the legend leaves the figure"
    assert legends == len(fig.axes)


def test_save_writes_whole_pngs(tmp_path):
    """Two writers of the same path: the file is always one whole figure, never a splice; no temporary file stays."""
    path = tmp_path / "same.png"
    a, b = [run("notes-pd-order1")], [run("notes-pd-order2")]
    plots.save(a, tmp_path / "a.png")
    plots.save(b, tmp_path / "b.png")
    whole = {(tmp_path / "a.png").read_bytes(), (tmp_path / "b.png").read_bytes()}
    errors = []

    def write(results):
        try:
            for _ in range(3):
                plots.save(results, path)
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(r,)) for r in (a, b)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    assert path.read_bytes() in whole
    assert matplotlib.image.imread(path).shape[2] in (3, 4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "b.png", "same.png"]


def test_cli_plot(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", SCENARIOS / "notes-friction-no-ff.toml", SCENARIOS / "notes-friction-full-ff.toml",
                           "--no-rrd", "--plot", tmp_path / "f.png"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", SCENARIOS / "notes-friction-no-ff.toml", "--no-rrd", "--plot", tmp_path / "f.jpg"],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 2 and "--plot" in proc.stderr


def test_overlay_draws_the_load_of_every_two_body_run():
    results = [run("shaping-none"), run("shaping-zvd")]
    assert "max_abs_error_b" in results[0].scenario.expect and "max_abs_error_b" not in results[1].scenario.expect
    fig = plots.figure(results)
    other = axes_by_label(fig)["error, other mass [m]"]
    for res, color in zip(results, plots.PALETTE):
        line = next((ln for ln in other.get_lines() if np.array_equal(ln.get_ydata(), res.trace["error_b"])), None)
        assert line is not None, f"{res.name}: B's error is drawn, bounded or not"
        assert matplotlib.colors.to_rgb(line.get_color()) == pytest.approx(tuple(c / 255 for c in color)), f"{res.name}: the variant's colour"
    assert other.get_title(loc="left"), "the panel says what it shows"


def test_run_figure_shows_the_disturbance():
    from ffbench.scenario import Disturbance

    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml")
    res = ffbench.run(s.replace(disturbance=(Disturbance(kind="step", force=0.3, start=1.0),)))
    d = res.trace["force_disturbance"]
    assert np.any(d != 0)
    force = axes_by_label(plots.figure([res]))["force [N]"]
    assert holds(force, d), "the disturbance force is drawn with the forces"
    assert any(ln.get_label() == "disturbance" for ln in force.get_lines())
    plain = axes_by_label(plots.figure([run("notes-pd-order2")]))["force [N]"]
    assert not any(ln.get_label() == "disturbance" for ln in plain.get_lines())


def test_robot_figure_one_axis_per_unit_and_a_colour_per_joint():
    res = run("scara-pd")
    tr = res.trace
    units = dict(zip(tr.joints, tr.units))
    assert set(units.values()) == {"rad", "m"}
    fig = plots.figure([res])
    ax = axes_by_label(fig)
    assert {"tool point error [m]", "angle [rad]", "position [m]", "error [rad]", "error [m]", "torque [N m]", "force [N]"} <= set(ax), sorted(ax)
    for label, base in (("angle [rad]", "position"), ("error [rad]", "error"), ("torque [N m]", "force")):
        other = label.replace("angle [rad]", "position [m]").replace("[rad]", "[m]").replace("torque [N m]", "force [N]")
        for j, u in units.items():
            on, off = (ax[label], ax[other]) if u == "rad" else (ax[other], ax[label])
            assert holds(on, tr[f"{base}_{j}"]), f"{j}'s {base} is drawn on its unit's axis"
            assert not holds(off, tr[f"{base}_{j}"]), f"{j}'s {base} is not drawn on the other unit's axis"
    errors = {j: next(ln for a in (ax["error [rad]"], ax["error [m]"]) for ln in a.get_lines() if np.array_equal(ln.get_ydata(), tr[f"error_{j}"]))
              for j in tr.joints}
    colors = {j: matplotlib.colors.to_rgb(ln.get_color()) for j, ln in errors.items()}
    assert len(set(colors.values())) == len(tr.joints), f"a colour per joint: {colors}"
    assert holds(ax["tool point error [m]"], tr["tip_error"])
    # Every bounded metric of the run has its line.
    bounded = {m for m in res.scenario.expect if res.metrics.get(m) is not None}
    assert {gid.split(":", 1)[1] for gid in bound_lines(fig)} == bounded
    for j in tr.joints:
        m = f"max_abs_error_{j}"
        if m in bounded:
            ln = bound_lines(fig)[f"bound:{m}"]
            assert np.nanmax(ln.get_ydata()) == res.scenario.expect[m] and f"{units[j]}" in ln.get_label()
            assert matplotlib.colors.to_rgb(ln.get_color()) == colors[j], "a joint's bound in the joint's colour"


def test_robot_overlay_a_colour_per_run_and_a_style_per_joint():
    results = [run("scara-pd"), run("scara-decentralised")]
    fig = plots.figure(results)
    err = axes_by_label(fig)["error [rad]"]
    seen = {}
    for res in results:
        for j in ("shoulder", "elbow"):
            ln = next(ln for ln in err.get_lines() if np.array_equal(ln.get_ydata(), res.trace[f"error_{j}"]))
            seen[(res.name, j)] = (matplotlib.colors.to_rgb(ln.get_color()), ln.get_linestyle())
    assert seen[("scara-pd", "shoulder")][0] == seen[("scara-pd", "elbow")][0] != seen[("scara-decentralised", "shoulder")][0]
    assert seen[("scara-pd", "shoulder")][1] != seen[("scara-pd", "elbow")][1]
    assert seen[("scara-pd", "shoulder")][1] == seen[("scara-decentralised", "shoulder")][1]


def test_frf_figure_labels_every_frequency_axis():
    from ffbench.analysis import frequency

    m = frequency.measure(ffbench.load(SCENARIOS / "frf-pd-delay.toml"), frequency.Options(period=1.0, periods=2, realisations=1))
    fig = plots.frf_figure(m)
    bode = [ax for ax in fig.axes if ax.get_xscale() == "log"]
    assert len(bode) == 6
    columns = {}
    for ax in bode:
        columns.setdefault(round(ax.get_position().x0, 2), []).append(ax)
    assert len(columns) == 2
    for axes in columns.values():
        lowest = min(axes, key=lambda a: a.get_position().y0)
        assert lowest.get_xlabel() == "frequency [Hz]", "each column of Bode plots names its frequency axis"
