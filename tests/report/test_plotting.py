"""The demo's figure: what a control engineer looks for first is on it.

A synthetic run (an idle start-up, then four robots closing on a square
exponentially) drawn by :func:`fleet.report.plotting.demo_figure`, read back from the
figure's own artists rather than from pixels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fleet.analysis.formation import FORMATION_TOL_M, VELOCITY_TOL_MPS, Trajectories
from fleet.report.plotting import LEAD_IN_S, demo_figure, plot_demo

OFFSETS = np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.5], [0.0, 0.5]])
IDLE_S = 8.0  # agents coming up: nothing moves


def _run() -> Trajectories:
    t = np.arange(0.0, 30.0, 0.05)
    start = np.array([[1.0, 1.0], [2.5, 1.2], [2.2, 2.8], [0.8, 2.4]])
    target = OFFSETS + start.mean(axis=0) - OFFSETS.mean(axis=0)
    s = np.clip(t - IDLE_S, 0.0, None)[:, None, None]
    pos = target + (start - target) * np.exp(-s / 3.0)
    vel = np.gradient(pos, t, axis=0)
    return Trajectories(("r1", "r2", "r3", "r4"), t, pos, vel)


def test_the_figure_has_error_and_spread_over_time_with_legends_and_no_idle_lead_in() -> None:
    traj = _run()
    fig = demo_figure(traj, OFFSETS, ((0.0, 0.0), (4.0, 5.0)), title="t")
    axes = fig.axes
    assert len(axes) == 7  # the room, x(t), y(t), v_x(t), v_y(t), error, spread
    assert all(ax.get_legend() is not None for ax in axes), [ax.get_title() for ax in axes]
    by_label = {ax.get_ylabel(): ax for ax in axes}
    err = by_label["formation error (cm)"]
    spread = by_label["velocity spread (cm/s)"]
    # the thresholds the demo judges convergence by, as horizontal lines
    levels = {round(float(line.get_ydata()[0]), 6) for line in err.get_lines()[1:]}
    assert levels == {FORMATION_TOL_M * 100}
    levels = {round(float(line.get_ydata()[0]), 6) for line in spread.get_lines()[1:]}
    assert levels == {VELOCITY_TOL_MPS * 100}
    # the error curve starts where the robots start and falls below the line
    t, e = err.get_lines()[0].get_data()
    assert e[0] == pytest.approx(100 * np.sqrt(((
        traj.pos[0] - OFFSETS - (traj.pos[0] - OFFSETS).mean(axis=0)) ** 2).sum(1).mean()))
    assert e[-1] < FORMATION_TOL_M * 100
    # time runs from the first motion and the idle start-up is cut to the lead-in
    assert t.min() == pytest.approx(-LEAD_IN_S, abs=0.06)
    assert t.max() == pytest.approx(30.0 - IDLE_S, abs=0.1)
    for ax in axes[1:]:
        for line in ax.get_lines():
            xs = np.asarray(line.get_xdata(), dtype=float)
            if xs.size > 2:  # not the threshold lines
                assert xs.min() >= -LEAD_IN_S - 0.06


def test_plot_demo_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "plot.png"
    plot_demo(_run(), OFFSETS, ((0.0, 0.0), (4.0, 5.0)), out, title="t")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_run_where_nothing_moved_still_draws() -> None:
    traj = _run()
    still = Trajectories(traj.ids, traj.t, np.repeat(traj.pos[:1], len(traj.t), 0),
                         np.zeros_like(traj.vel))
    fig = demo_figure(still, OFFSETS, ((0.0, 0.0), (4.0, 5.0)), title="t")
    assert len(fig.axes) == 7
