"""The figures of `ffbench sweep` (histogram.png, sensitivity.png, grid.png), read back through matplotlib's Figure API.

The references are the sweep's own rows (samples.csv): each drawn value is recomputed from them here.
"""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest

import ffbench
from ffbench.outputs import plots
from ffbench import sweeps
from reference import SCENARIOS


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plots.plt.close("all")


def sweep_of(scenario, grid=(), vary=(), samples=None, combined_only=False):
    p = sweeps.plan(scenario, list(grid), list(vary), samples=samples)
    todo = [s for s in p.samples if s.group == "combined"] if combined_only else p.samples
    rows = sweeps.run_sweep(todo, None, progress=False, workers=1)
    return p, rows, sweeps.summarise(rows, p.grid, p.vary)


def legends_outside(fig) -> int:
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    n = 0
    for ax in fig.axes:
        legend = ax.get_legend()
        if legend is not None:
            n += 1
            assert legend.get_window_extent(renderer).x0 >= ax.get_window_extent(renderer).x1, f"{ax.get_title()}: the legend covers the plot"
    return n


GRID_SCENARIO = """\
name = "kp-kv-grid"
description = "a 3 x 2 grid of PD gains on the tuned friction case"
duration = 1.0

[plant]
model = "sliding_mass"
mass = 1.0
viscous = 1.0
coulomb = 0.5

[trajectory]
kind = "point_to_point"
order = 2
distance = 0.1
max_velocity = 0.2
max_acceleration = 0.4
start = 0.1

[controller]
kp = 40.0
kv = 8.0

[feedforward]
kfc = 0.5
kfv = 1.0
kfa = 1.0

[sweep.grid]
"controller.kp" = [20.0, 40.0, 80.0]
"controller.kv" = [4.0, 8.0]
"""


def test_grid_figure_draws_every_key(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text(GRID_SCENARIO)
    p, rows, _ = sweep_of(ffbench.load(path))
    assert len(rows) == 6
    fig = plots.grid_figure(rows, p.base, p.grid)
    (ax,) = [a for a in fig.axes if a.get_visible()]
    lines = {ln.get_gid(): ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith("grid:")}
    assert sorted(lines) == ["grid:4", "grid:8"], "one line per value of the second key"
    for kv in (4.0, 8.0):
        ln = lines[f"grid:{kv:g}"]
        np.testing.assert_array_equal(ln.get_xdata(), [20.0, 40.0, 80.0])
        expected = [next(r["max_abs_error"] for r in rows if r["controller.kp"] == kp and r["controller.kv"] == kv) for kp in (20.0, 40.0, 80.0)]
        np.testing.assert_allclose(ln.get_ydata(), expected, rtol=1e-12, err_msg=f"kv {kv}")
        assert f"controller.kv = {kv:g}" in ln.get_label()
    assert len(set(tuple(ln.get_ydata()) for ln in lines.values())) == 2, "the kv values are not pooled"
    assert lines["grid:4"].get_color() != lines["grid:8"].get_color()
    title = fig.get_suptitle()
    assert "kp-kv-grid" in title and "controller.kp" in title and "controller.kv" in title
    assert ax.get_xlabel() == "controller.kp" and ax.get_ylabel() == "max_abs_error [m]"
    assert legends_outside(fig) == 1


def test_grid_figure_facets_a_third_key(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text(GRID_SCENARIO.replace('"controller.kv" = [4.0, 8.0]', '"controller.kv" = [4.0, 8.0]\n"feedforward.kfa" = [0.9, 1.1]')
                    .replace("[20.0, 40.0, 80.0]", "[20.0, 80.0]"))
    p, rows, _ = sweep_of(ffbench.load(path))
    fig = plots.grid_figure(rows, p.base, p.grid)
    panels = [a for a in fig.axes if a.get_visible()]
    assert sorted(a.get_title() for a in panels) == ["feedforward.kfa = 0.9", "feedforward.kfa = 1.1"]
    for ax in panels:
        kfa = float(ax.get_title().split("= ")[1])
        ln = next(ln for ln in ax.get_lines() if ln.get_gid() == "grid:8")
        expected = [next(r["max_abs_error"] for r in rows if (r["controller.kp"], r["controller.kv"], r["feedforward.kfa"]) == (kp, 8.0, kfa)) for kp in (20.0, 80.0)]
        np.testing.assert_allclose(ln.get_ydata(), expected, rtol=1e-12)


def test_rotary_load_histogram_is_the_loads_in_rad():
    s = ffbench.load(SCENARIOS / "rotary-inverse.toml", ["duration=0.5"])
    assert s.feedforward.target == "b"
    p, rows, summary = sweep_of(s, vary=["plant.inertia_b=5%"], samples=4, combined_only=True)
    fig = plots.histogram_figure(rows, summary, p.base)
    (ax,) = fig.axes
    assert ax.get_xlabel() == "max_abs_error_b [rad]", "the load's metric, in the rotary plant's unit"
    assert "max_abs_error_b" in ax.get_title()
    assert sum(patch.get_height() for patch in ax.patches) == 4
    values = [r["max_abs_error_b"] for r in rows]
    lo, hi = min(patch.get_x() for patch in ax.patches), max(patch.get_x() + patch.get_width() for patch in ax.patches)
    assert lo == pytest.approx(min(values)) and hi == pytest.approx(max(values)), "the bars span the load's errors"
    assert max(values) < min(r["max_abs_error"] for r in rows), "(the motor's designed lead is larger: a different distribution)"


def test_robot_histogram_draws_only_the_histogrammed_metrics_bounds():
    s = ffbench.load(SCENARIOS / "scara-budget.toml")
    assert "max_tip_error" in s.expect and "p95_max_tip_error" in s.expect
    p, rows, summary = sweep_of(s, samples=3, combined_only=True)
    fig = plots.histogram_figure(rows, summary, p.base)
    (ax,) = fig.axes
    gids = {ln.get_gid() for ln in ax.get_lines()}
    assert "bound:p95_max_tip_error" in gids
    assert not any(g == "bound:max_tip_error" for g in gids), "the one-run bound is not a bound on the samples' distribution"
    bound = next(ln for ln in ax.get_lines() if ln.get_gid() == "bound:p95_max_tip_error")
    assert bound.get_xdata()[0] == s.expect["p95_max_tip_error"]
    measured = next(ln for ln in ax.get_lines() if ln.get_gid() == "measured:p95_max_tip_error")
    assert measured.get_xdata()[0] == pytest.approx(np.percentile([r["max_tip_error"] for r in rows], 95), rel=1e-12)
    assert ax.get_xlabel() == "max_tip_error [m]"
    assert legends_outside(fig) == 1


def test_sweep_figures_written_and_sensitivity_titled(tmp_path):
    s = ffbench.load(SCENARIOS / "study-friction-budget.toml", ["duration=1.5"])
    p, rows, summary = sweep_of(s, samples=4)
    written = plots.sweep_figures(tmp_path, rows, summary, p.base, p.grid)
    assert [w.name for w in written] == ["histogram.png", "sensitivity.png"]
    for w in written:
        assert matplotlib.image.imread(w).shape[2] in (3, 4)
    fig = plots.sensitivity_figure(summary, p.base, "max_abs_error")
    (ax,) = fig.axes
    assert "max_abs_error" in ax.get_title() and "[m]" in ax.get_title()
    assert sorted(t.get_text() for t in ax.get_yticklabels()) == sorted(v.key for v in p.vary)


def test_a_sweep_about_the_load_is_judged_by_the_loads_error_everywhere():
    """The headline (summary.json's per-point metric, the CLI's budget, every figure) is B's max error on a scenario about B."""
    s = ffbench.load(SCENARIOS / "rotary-inverse.toml", ["duration=0.5"])
    p, rows, summary = sweep_of(s, grid=["controller.kp=0.9,1.1"], vary=["plant.inertia_b=5%"], samples=2, combined_only=True)
    combined = [r for r in rows if r["group"] == "combined"]
    assert sweeps.headline(combined, p.base) == "max_abs_error_b"
    assert sweeps.headline(combined) == "max_abs_error", "without the scenario: the fed-back body's"
    summary = sweeps.summarise(rows, p.grid, p.vary, p.base)
    assert {point["metric"] for point in summary.grid} == {"max_abs_error_b"}
    for point in summary.grid:
        members = [r["max_abs_error_b"] for r in combined if r["controller.kp"] == point["point"]["controller.kp"]]
        assert point["max_abs_error_b"]["pmax"] == pytest.approx(max(members))
    a = ffbench.load(SCENARIOS / "rotary-pd.toml", ["duration=0.5"])
    pa, rows_a, _ = sweep_of(a, vary=["plant.inertia_b=5%"], samples=2, combined_only=True)
    assert sweeps.headline(rows_a, pa.base) == "max_abs_error", "a scenario about the motor side"
