"""The paper's figures from a flight log (§5, Figs. 5-9), with phases and failsafes marked.

* ``trajectory_3d``: 3-D trajectories of the drone and the pad (Figs. 5 and 6);
* ``motions``: positions and velocities of both, NED (Fig. 7), the phone's GPS fixes;
* ``line_of_sight``: u = p_a - p_m with its 1-sigma band, distance |u| and horizontal
  distance, and when the camera saw the tag (Fig. 8);
* ``attitude``: roll, pitch, yaw as flown and as commanded, and the thrust (Fig. 9);
* ``fusion``: the innovation test ratio of every measurement (> 1: refused by the gate).

Matplotlib's object API on the Agg canvas (no pyplot, no global state): safe in any
thread and without a display. Estimates are solid, the simulator's truth dashed.
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from app.frames import FloatArray
from app.report.data import FlightData

DPI = 110
"""Resolution of the PNG files [dots per inch]."""
DRONE = "tab:blue"
PAD = "tab:orange"
COMMAND = "tab:green"
FAILSAFE = "tab:red"
PHASE_COLOURS = (
    "#e8eef7",
    "#f7efe3",
    "#e6f4ea",
    "#f6e6ef",
    "#efeaf7",
    "#f4f4e1",
    "#e3f3f5",
    "#f2e8e3",
)
KIND_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:cyan")
"""Measurement kinds in the fusion figure (red is the gate's and the failsafes')."""
AXIS_NAMES = ("north", "east", "down")
FIGURE_NAMES = ("trajectory_3d", "motions", "line_of_sight", "attitude", "fusion")


def _rel(t: FloatArray, data: FlightData) -> FloatArray:
    return np.asarray(t - data.t0_s)


def phase_colours(data: FlightData) -> dict[str, str]:
    """One background colour per mission state, in order of first appearance."""
    out: dict[str, str] = {}
    for ph in data.phases:
        if ph.state not in out:
            out[ph.state] = PHASE_COLOURS[len(out) % len(PHASE_COLOURS)]
    return out


def _t_end(data: FlightData) -> float:
    ends = [data.t_last_s, data.t0_s]
    if len(data.est_t_s):
        ends.append(float(data.est_t_s[-1]))
    return max(e for e in ends if not math.isnan(e))


def _mark_phases(ax: Axes, data: FlightData, colours: dict[str, str]) -> None:
    """Shade each mission phase and draw a dashed red line at each failsafe."""
    t_end = _t_end(data)
    for i, ph in enumerate(data.phases):
        t1 = data.phases[i + 1].t_s if i + 1 < len(data.phases) else t_end
        if t1 > ph.t_s:
            ax.axvspan(ph.t_s - data.t0_s, t1 - data.t0_s, color=colours[ph.state], zorder=0, lw=0)
    for ev in data.events:
        ax.axvline(ev.t_s - data.t0_s, color=FAILSAFE, ls="--", lw=1.0, zorder=1)


def _phase_legend(fig: Figure, data: FlightData, colours: dict[str, str]) -> None:
    handles = [Patch(facecolor=c, edgecolor="0.6", label=s) for s, c in colours.items()]
    if data.events:
        handles.append(Patch(facecolor=FAILSAFE, label="failsafe / error"))
    if handles:
        fig.legend(
            handles=handles,
            loc="lower center",
            ncol=min(len(handles), 6),
            fontsize="small",
            frameon=False,
        )


def _legend(ax: Axes, **kwargs: Any) -> None:
    """A legend when the axes have labelled artists."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def _no_data(ax: Axes, what: str) -> None:
    ax.set_title(f"no {what} in this log")


def trajectory_3d(data: FlightData) -> Figure:
    """Drone and pad in 3-D (east, north, up), estimated and, dashed, true."""
    fig = Figure(figsize=(8.0, 6.5), dpi=DPI)
    ax = fig.add_subplot(projection="3d")
    if len(data.est_t_s) == 0:
        _no_data(ax, "estimates")
        return fig
    for p, colour, label in ((data.p_m, DRONE, "drone"), (data.p_a, PAD, "pad")):
        ax.plot(p[:, 1], p[:, 0], -p[:, 2], color=colour, lw=1.6, label=f"{label} (estimate)")
        ax.scatter([p[0, 1]], [p[0, 0]], [-p[0, 2]], color=colour, marker="o", s=25)
        ax.scatter([p[-1, 1]], [p[-1, 0]], [-p[-1, 2]], color=colour, marker="x", s=40)
    if data.has_truth:
        for p, colour, label in ((data.truth_p_m, DRONE, "drone"), (data.truth_p_a, PAD, "pad")):
            ax.plot(
                p[:, 1], p[:, 0], -p[:, 2], color=colour, lw=0.9, ls="--", label=f"{label} (truth)"
            )
    for ph in data.phases:
        i = int(np.searchsorted(data.est_t_s, ph.t_s).clip(0, len(data.est_t_s) - 1))
        p = data.p_m[i]
        ax.scatter([p[1]], [p[0]], [-p[2]], color="k", s=8)
        ax.text(p[1], p[0], -p[2], f" {ph.state}", fontsize=7)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("up [m]")
    ax.set_title("Trajectories of the drone and the pad (o start, x end)")
    _legend(ax, loc="upper left", fontsize="small")
    return fig


def motions(data: FlightData) -> Figure:
    """Positions (left) and velocities (right) of drone and pad per NED axis (Fig. 7)."""
    fig = Figure(figsize=(12.0, 8.5), dpi=DPI)
    axes = fig.subplots(3, 2, sharex=True, squeeze=False)
    colours = phase_colours(data)
    t = _rel(data.est_t_s, data)
    tt = _rel(data.truth_t_s, data)
    for i in range(3):
        for j, (mine, pad, true_m, true_a, unit) in enumerate(
            (
                (data.p_m, data.p_a, data.truth_p_m, data.truth_p_a, "m"),
                (data.v_m, data.v_a, data.truth_v_m, data.truth_v_a, "m/s"),
            )
        ):
            ax = axes[i][j]
            _mark_phases(ax, data, colours)
            if len(t):
                ax.plot(t, mine[:, i], color=DRONE, lw=1.3, label="drone")
                ax.plot(t, pad[:, i], color=PAD, lw=1.3, label="pad")
            if data.has_truth:
                ax.plot(tt, true_m[:, i], color=DRONE, lw=0.8, ls="--", label="drone truth")
                ax.plot(tt, true_a[:, i], color=PAD, lw=0.8, ls="--", label="pad truth")
            if j == 0 and len(data.gps_ned):
                ax.plot(
                    _rel(data.gps_ned.t_s, data),
                    data.gps_ned.v[:, i],
                    ".",
                    color="0.35",
                    ms=3,
                    label="phone GPS",
                )
            kind = "position" if j == 0 else "velocity"
            ax.set_ylabel(f"{AXIS_NAMES[i]} {kind} [{unit}]")
            ax.grid(True, alpha=0.3)
    if len(t) == 0:
        _no_data(axes[0][0], "estimates")
    _legend(axes[0][0], loc="best", fontsize="x-small")
    for j in range(2):
        axes[2][j].set_xlabel("time [s]")
    axes[0][0].set_title("Positions (NED)")
    axes[0][1].set_title("Velocities (NED)")
    fig.suptitle("Motions of the drone and the pad")
    _phase_legend(fig, data, colours)
    fig.subplots_adjust(bottom=0.1, top=0.92, hspace=0.15)
    return fig


def line_of_sight(data: FlightData) -> Figure:
    """u = p_a - p_m per axis with 1-sigma, and the distance (Fig. 8)."""
    fig = Figure(figsize=(12.0, 7.5), dpi=DPI)
    ax_u, ax_d = fig.subplots(2, 1, sharex=True, squeeze=True)
    colours = phase_colours(data)
    for ax in (ax_u, ax_d):
        _mark_phases(ax, data, colours)
        ax.grid(True, alpha=0.3)
    t = _rel(data.est_t_s, data)
    u = data.u
    tt = _rel(data.truth_t_s, data)
    u_true = data.truth_p_a - data.truth_p_m
    axis_colours = ("tab:blue", "tab:orange", "tab:green")
    if len(t):
        for i in range(3):
            ax_u.plot(t, u[:, i], color=axis_colours[i], lw=1.3, label=f"u {AXIS_NAMES[i]}")
            sig = data.sigma_p_rel[:, i]
            if np.isfinite(sig).any():
                ax_u.fill_between(
                    t, u[:, i] - sig, u[:, i] + sig, color=axis_colours[i], alpha=0.15, lw=0
                )
        dist = np.linalg.norm(u, axis=1)
        ax_d.plot(t, dist, color="k", lw=1.4, label="distance |u|")
        ax_d.plot(t, np.hypot(u[:, 0], u[:, 1]), color="tab:purple", lw=1.1, label="horizontal")
    else:
        _no_data(ax_u, "estimates")
    if data.has_truth:
        for i in range(3):
            ax_u.plot(tt, u_true[:, i], color=axis_colours[i], lw=0.8, ls="--")
        ax_d.plot(tt, np.linalg.norm(u_true, axis=1), color="k", lw=0.8, ls="--", label="truth")
    if len(data.tag_t_s):
        ax_d.plot(
            _rel(data.tag_t_s, data),
            np.zeros(len(data.tag_t_s)),
            "|",
            color="tab:red",
            ms=8,
            label="tag seen",
        )
    ax_u.set_ylabel("line of sight u = p_a - p_m [m]")
    ax_d.set_ylabel("distance [m]")
    ax_d.set_xlabel("time [s]")
    _legend(ax_u, loc="best", fontsize="small")
    _legend(ax_d, loc="best", fontsize="small")
    fig.suptitle("Line of sight and distance (NED; shaded: 1 sigma)")
    _phase_legend(fig, data, colours)
    fig.subplots_adjust(bottom=0.12, top=0.93, hspace=0.1)
    return fig


def attitude(data: FlightData) -> Figure:
    """Roll, pitch and yaw as flown and as commanded [deg], and the thrust (Fig. 9)."""
    fig = Figure(figsize=(12.0, 8.5), dpi=DPI)
    axes = fig.subplots(4, 1, sharex=True, squeeze=True)
    colours = phase_colours(data)
    flown, source = (data.attitude, "vehicle") if len(data.attitude) else (data.truth_att, "truth")
    for i, name in enumerate(("roll", "pitch", "yaw")):
        ax = axes[i]
        _mark_phases(ax, data, colours)
        if len(flown):
            ax.plot(
                _rel(flown.t_s, data),
                np.degrees(flown.v[:, i]),
                color=DRONE,
                lw=1.2,
                label=f"{name} ({source})",
            )
        if len(data.setpoint):
            ax.plot(
                _rel(data.setpoint.t_s, data),
                np.degrees(data.setpoint.v[:, i]),
                color=COMMAND,
                lw=0.9,
                label=f"{name} commanded",
            )
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(True, alpha=0.3)
        _legend(ax, loc="best", fontsize="x-small")
    ax = axes[3]
    _mark_phases(ax, data, colours)
    if len(data.setpoint):
        ax.plot(_rel(data.setpoint.t_s, data), data.setpoint.v[:, 3], color=COMMAND, lw=0.9)
    ax.set_ylabel("thrust [0..1]")
    ax.set_xlabel("time [s]")
    ax.grid(True, alpha=0.3)
    if not len(flown) and not len(data.setpoint):
        _no_data(axes[0], "attitude")
    fig.suptitle("Attitude of the drone")
    _phase_legend(fig, data, colours)
    fig.subplots_adjust(bottom=0.1, top=0.94, hspace=0.1)
    return fig


def fusion(data: FlightData) -> Figure:
    """Innovation test ratio of each measurement kind; refused ones marked (x)."""
    fig = Figure(figsize=(12.0, 5.0), dpi=DPI)
    ax = fig.add_subplot()
    colours = phase_colours(data)
    _mark_phases(ax, data, colours)
    plotted = False
    for n, (kind, s) in enumerate(sorted(data.fusion.items())):
        ratio = s.v[:, 0]
        ok = np.isfinite(ratio) & (ratio > 0)
        if not ok.any():
            continue
        plotted = True
        fused = s.v[:, 1] > 0.5
        t = _rel(s.t_s, data)
        colour = KIND_COLOURS[n % len(KIND_COLOURS)]
        ax.plot(t[ok & fused], ratio[ok & fused], ".", ms=2.5, color=colour, label=kind)
        bad = ok & ~fused
        if bad.any():
            ax.plot(t[bad], ratio[bad], "x", ms=5, color=colour)
    if plotted:
        ax.set_yscale("log")
        ax.axhline(1.0, color=FAILSAFE, lw=1.0, label="gate")
        _legend(ax, loc="best", fontsize="small", markerscale=3)
    else:
        _no_data(ax, "fusion statuses")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("NIS / gate")
    ax.grid(True, alpha=0.3)
    fig.suptitle("Innovation test ratios (x: refused)")
    _phase_legend(fig, data, colours)
    fig.subplots_adjust(bottom=0.2)
    return fig


def build_figures(data: FlightData) -> dict[str, Figure]:
    """Every figure of the report, by name (:data:`FIGURE_NAMES`)."""
    return {
        "trajectory_3d": trajectory_3d(data),
        "motions": motions(data),
        "line_of_sight": line_of_sight(data),
        "attitude": attitude(data),
        "fusion": fusion(data),
    }


def png_bytes(fig: Figure) -> bytes:
    """The figure as a PNG file's bytes."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    return buf.getvalue()


__all__ = ["FIGURE_NAMES", "build_figures", "png_bytes"]
