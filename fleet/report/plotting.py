"""Figures of simulation runs, drawn like the paper's Figures 2, 3, 5 and 6.

Rendering uses matplotlib's Agg canvas on a private :class:`~matplotlib.figure.Figure`,
never pyplot, so it needs no display and leaves pyplot's global state alone (safe to
call from the CLI, tests or threads).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from fleet.analysis.formation import Trajectories
    from fleet.analysis.sim import SimResult

__all__ = ["LEAD_IN_S", "demo_figure", "plot_demo", "plot_run"]

FloatArray = NDArray[np.float64]

_MAX_LINES = 100  # robots drawn one by one; a larger fleet shows a subset plus its envelope
_MAX_LEGEND = 12  # robots named in the legend; a larger fleet names its first 6
_MAX_ENVELOPES = 20  # per-robot Monte-Carlo envelopes only for small fleets
_FLAT = 1e-12  # an axis whose x and v never move by more than this is not drawn


def _moves(values: FloatArray) -> bool:
    finite = values[np.isfinite(values)]
    return bool(finite.size) and float(np.ptp(finite)) > _FLAT


def _colors(count: int) -> list[Any]:
    from matplotlib import colormaps

    if count <= 10:
        cmap = colormaps["tab10"]
        return [cmap(i) for i in range(count)]
    if count <= 20:
        cmap = colormaps["tab20"]
        return [cmap(i) for i in range(count)]
    cmap = colormaps["viridis"]
    return [cmap(i / max(count - 1, 1)) for i in range(count)]


def plot_run(result: SimResult, path: str | os.PathLike[str], title: str | None = None) -> None:
    """Draw x(t) and v(t) of every robot to a PNG at ``path``.

    One column per axis (x; y too unless the y positions and velocities stay
    constant), positions on top and velocities below, as in the paper. With several
    runs, run 0 is drawn solid and the range of the other runs is shaded. Fleets of
    more than 100 robots show 100 evenly chosen robots and a grey band for all.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = np.asarray(result.t, dtype=np.float64)
    x = np.asarray(result.x, dtype=np.float64)
    v = np.asarray(result.v, dtype=np.float64)
    ids = result.problem.ids
    n = len(ids)
    runs = x.shape[0]
    axes_drawn = [0] + ([1] if _moves(x[..., 1]) or _moves(v[..., 1]) else [])
    shown = (
        np.arange(n)
        if n <= _MAX_LINES
        else np.unique(np.linspace(0, n - 1, _MAX_LINES).round().astype(int))
    )
    colors = _colors(shown.size)
    ncols = len(axes_drawn)
    fig = Figure(figsize=(6.4 * ncols, 7.2), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(2, ncols, sharex=True, squeeze=False)
    names = ("x", "y")
    for col, a in enumerate(axes_drawn):
        ax_pos, ax_vel = grid[0, col], grid[1, col]
        for panel, data in ((ax_pos, x), (ax_vel, v)):
            series = data[..., a]  # (runs, T, n)
            if n > _MAX_LINES:
                with np.errstate(invalid="ignore"):
                    lo = np.nanmin(series[0], axis=1)
                    hi = np.nanmax(series[0], axis=1)
                panel.fill_between(t, lo, hi, color="0.85", lw=0, label=f"all {n} robots")
            named = _MAX_LEGEND if n <= _MAX_LEGEND else 6
            for k, i in enumerate(shown):
                label = ids[i] if k < named else None
                panel.plot(t, series[0, :, i], color=colors[k], lw=1.0, label=label)
                if runs > 1 and n <= _MAX_ENVELOPES:
                    with np.errstate(invalid="ignore"):
                        lo = np.nanmin(series[1:, :, i], axis=0)
                        hi = np.nanmax(series[1:, :, i], axis=0)
                    panel.fill_between(t, lo, hi, color=colors[k], alpha=0.2, lw=0)
            panel.grid(True, alpha=0.3)
        ax_pos.set_ylabel(f"position {names[a]} (m)")
        ax_vel.set_ylabel(f"velocity v_{names[a]} (m/s)")
        ax_vel.set_xlabel("time t (s)")
        ax_pos.set_title(f"{names[a]} axis")
    handles, labels = grid[0, 0].get_legend_handles_labels()
    if n > _MAX_LEGEND:
        labels[-1] = labels[-1] + f" (+{n - 6} more)"
    grid[0, 0].legend(handles, labels, fontsize="small", ncols=2 if len(labels) > 6 else 1)
    if title is None:
        noise = result.noise.mode
        title = (
            f"{n} robots, self_delay={result.problem.self_delay}, noise={noise}"
            + (f", {runs} runs" if runs > 1 else "")
            + (f", sampled at {result.sampled_rate_hz:g} Hz" if result.sampled_rate_hz else "")
        )
    fig.suptitle(title)
    fig.savefig(os.fspath(path), format="png", dpi=100)


LEAD_IN_S = 1.0  # the demo's plot starts this long before the first motion


def plot_demo(
    traj: Trajectories,
    offsets: FloatArray,
    room: tuple[tuple[float, float], tuple[float, float]],
    path: str | os.PathLike[str],
    *,
    title: str,
    model: tuple[FloatArray, FloatArray] | None = None,
) -> None:
    """Draw :func:`demo_figure` to a PNG at ``path``."""
    fig = demo_figure(traj, offsets, room, title=title, model=model)
    fig.savefig(os.fspath(path), format="png", dpi=100)


def demo_figure(
    traj: Trajectories,
    offsets: FloatArray,
    room: tuple[tuple[float, float], tuple[float, float]],
    *,
    title: str,
    model: tuple[FloatArray, FloatArray] | None = None,
) -> Figure:
    """A demo run: the paths in the room (start o, end x, the formation's final shape
    dotted) beside x(t), y(t), v_x(t), v_y(t) (the model's positions dashed if given),
    and below them the formation error and the velocity spread over time with the
    thresholds the demo judges convergence by. Time runs from the first motion; the
    idle start-up before it is cut to :data:`LEAD_IN_S`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    from fleet.analysis.formation import (
        FORMATION_TOL_M,
        VELOCITY_TOL_MPS,
        formation_error,
        velocity_spread,
    )

    fig = Figure(figsize=(15, 9.6))
    FigureCanvasAgg(fig)
    # Fixed margins, not constrained layout: that costs most of the save (1-3 s of the
    # demo's summary here) for a layout that is the same every run.
    grid = fig.add_gridspec(3, 3, left=0.05, right=0.985, bottom=0.06, top=0.93,
                            wspace=0.28, hspace=0.3, width_ratios=(1.0, 1.15, 1.15))
    room_ax = fig.add_subplot(grid[:, 0])
    ax = {
        ("x", 0): fig.add_subplot(grid[0, 1]),
        ("x", 1): fig.add_subplot(grid[0, 2]),
    }
    ax[("v", 0)] = fig.add_subplot(grid[1, 1], sharex=ax[("x", 0)])
    ax[("v", 1)] = fig.add_subplot(grid[1, 2], sharex=ax[("x", 1)])
    err_ax = fig.add_subplot(grid[2, 1], sharex=ax[("x", 0)])
    spread_ax = fig.add_subplot(grid[2, 2], sharex=ax[("x", 1)])
    n = len(traj.ids)
    colors = _colors(n)
    (x0, y0), (x1, y1) = room
    room_ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.5, color="0.3",
                                label="room"))
    t0 = traj.start_time()
    origin = t0 if t0 is not None else (float(traj.t[0]) if len(traj) else 0.0)
    # The start-up before the first motion (agents coming up, the fleet waiting for its
    # slowest member) is several seconds of flat lines: keep only a short lead-in.
    keep = traj.t >= origin - LEAD_IN_S
    t_rel = traj.t[keep] - origin
    pos = traj.pos[keep]
    vel = traj.vel[keep]
    named = _MAX_LEGEND if n <= _MAX_LEGEND else 6
    for i, rid in enumerate(traj.ids[:_MAX_LINES]):
        c = colors[i]
        label = rid if i < named else None
        if len(t_rel):
            p = pos[:, i]
            room_ax.plot(p[:, 0], p[:, 1], color=c, lw=1.0, label=label)
            room_ax.plot(*p[0], "o", color=c, ms=5)
            room_ax.plot(*p[-1], "x", color=c, ms=7)
            for a in (0, 1):
                ax[("x", a)].plot(t_rel, p[:, a], color=c, lw=1.0, label=label)
                ax[("v", a)].plot(t_rel, vel[:, i, a], color=c, lw=1.0, label=label)
        if model is not None:
            t_m, pos_m = model
            for a in (0, 1):
                ax[("x", a)].plot(
                    t_m - origin, pos_m[:, i, a], color=c, lw=1.0, ls="--", alpha=0.8,
                    label="fleet sim" if i == 0 else None,
                )
    if len(t_rel):
        final = pos[-1] - offsets
        centre = final.mean(axis=0)
        shape = np.vstack([offsets + centre, (offsets + centre)[:1]])
        room_ax.plot(shape[:, 0], shape[:, 1], ls=":", color="0.5", lw=1.0, label="formation")
        err_ax.plot(t_rel, formation_error(pos, offsets) * 100.0, color="C0", lw=1.0,
                    label="formation error (RMS)")
        spread_ax.plot(t_rel, velocity_spread(vel) * 100.0, color="C1", lw=1.0,
                       label="velocity spread (max)")
    err_ax.axhline(FORMATION_TOL_M * 100.0, color="0.4", ls="--", lw=1.0,
                   label=f"{FORMATION_TOL_M * 100:g} cm: converged below")
    spread_ax.axhline(VELOCITY_TOL_MPS * 100.0, color="0.4", ls="--", lw=1.0,
                      label=f"{VELOCITY_TOL_MPS * 100:g} cm/s: converged below")
    for panel, unit in ((err_ax, "formation error (cm)"), (spread_ax, "velocity spread (cm/s)")):
        panel.set_yscale("symlog", linthresh=1.0)
        panel.set_ylim(bottom=0.0)
        panel.set_ylabel(unit)
        panel.set_xlabel("time since the first motion (s)")
        panel.grid(True, alpha=0.3)
        panel.legend(fontsize="small", loc="upper right")
    room_ax.set_aspect("equal")
    room_ax.set_xlim(x0 - 0.2, x1 + 0.2)
    room_ax.set_ylim(y0 - 0.2, y1 + 0.2)
    room_ax.set_xlabel("x (m)")
    room_ax.set_ylabel("y (m)")
    room_ax.set_title("paths (o start, x end)")
    room_ax.legend(fontsize="small", loc="upper right")
    room_ax.grid(True, alpha=0.3)
    legend_cols = 2 if min(n, named) > 6 else 1
    for a, name in ((0, "x"), (1, "y")):
        ax[("x", a)].set_ylabel(f"position {name} (m)")
        ax[("x", a)].set_title(
            f"{name} axis" + (" (dashed: fleet sim, same starts and delays)" if model else "")
        )
        ax[("v", a)].set_ylabel(f"velocity v_{name} (m/s)")
        for k in ("x", "v"):
            ax[(k, a)].grid(True, alpha=0.3)
            if len(t_rel):
                ax[(k, a)].legend(fontsize="x-small", loc="upper right", ncols=legend_cols)
    fig.suptitle(title)
    return fig
