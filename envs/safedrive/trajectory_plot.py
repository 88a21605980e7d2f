"""The paper's trajectory figure: a map's episodes drawn one point per step, crashes marked."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from envs.safedrive.media import save_figure
from envs.safedrive.viewer import (CRASH, PLOT_BACKGROUND, PLOT_EDGE, PLOT_LINE, PLOT_ROAD,
                                   _draw_road, _rgb, road_geometry, to_numpy)


def event_onsets(flags) -> np.ndarray:
    """(T,) bool: the steps where ``flags`` (T,) turns on (a contact held over several steps,
    e.g. the ego pressed against a stopped car, counts once)."""
    flags = np.asarray(flags, bool).reshape(-1)
    return flags & ~np.concatenate([[False], flags[:-1]])


def episode_points(states, timesteps) -> tuple[np.ndarray, np.ndarray]:
    """Ego positions and crash positions of one episode from stacked plain ``env.step`` output.

    Args: ``states``/``timesteps`` with a leading time axis (as :func:`rollout` returns them;
      not from an auto-reset batch, whose state after the last step is already the next
      episode's).
    Returns: ``(xy (T', 2), crashes (N, 2))`` metres: positions up to the first step that ends the
      episode, and where a vehicle or object crash or leaving the road began among them.
    """
    kin = to_numpy(states.ego.kin)
    xy = np.stack([kin.x, kin.y], axis=-1).reshape(-1, 2)
    info = to_numpy(timesteps.info)
    done = np.asarray(to_numpy(timesteps.terminated) | to_numpy(timesteps.truncated)).reshape(-1)
    end = int(np.argmax(done)) + 1 if done.any() else len(done)
    event = (np.asarray(info.crash_vehicle) | np.asarray(info.crash_object)
             | np.asarray(info.out_of_road)).reshape(-1)[:end]
    return xy[:end], xy[:end][event_onsets(event)]


def plot_trajectories(road, trajectories: Sequence, crash_points: Sequence, path, *,
                      title: str | None = None, figsize=None, dpi: int = 150,
                      point_size: float = 2.0) -> Path:
    """The paper's trajectory figure: episodes of one map drawn as one point per step.

    Args:
      road: ``RoadMap`` of one map (take map i of a bank with ``pull_env(params.maps, i)``).
      trajectories: per episode, (T_i, 2) ego positions in metres (points crowd where the car
        is slow or stopped).
      crash_points: per episode, (N_i, 2) positions of crashes, marked with red crosses (see
        :func:`episode_points` and :func:`event_onsets`).
      path: PNG to write. Returns the path.
      figsize: inches; default 9 wide and as tall as the map's aspect asks.
    """
    geom = road_geometry(road)
    xmin, ymin, xmax, ymax = geom.bounds
    pad = 5.0
    if figsize is None:
        aspect = (ymax - ymin + 2 * pad) / max(xmax - xmin + 2 * pad, 1.0)
        figsize = (9.0, float(np.clip(9.0 * aspect + 1.2, 3.5, 12.0)))
    fig = Figure(figsize=figsize, dpi=dpi, facecolor=_rgb(PLOT_BACKGROUND))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_facecolor(_rgb(PLOT_BACKGROUND))
    identity = lambda p: np.asarray(p)  # noqa: E731 (world coordinates are the data coordinates)
    palette = {"road": PLOT_ROAD, "line": PLOT_LINE, "edge": PLOT_EDGE, "left_edge": PLOT_EDGE}
    _draw_road(ax, geom, identity, {"line": 1.0, "route": 1.0}, 72.0 / dpi, palette,
               show_route=False)
    cmap = matplotlib.colormaps["tab10"]
    for i, traj in enumerate(trajectories):
        traj = np.asarray(traj, np.float64).reshape(-1, 2)
        if len(traj):
            ax.scatter(traj[:, 0], traj[:, 1], s=point_size, color=cmap(i % 10), alpha=0.8,
                       linewidths=0, zorder=5)
    crashes = [np.asarray(c, np.float64).reshape(-1, 2) for c in crash_points]
    crashes = np.concatenate(crashes) if crashes else np.zeros((0, 2))
    if len(crashes):
        ax.scatter(crashes[:, 0], crashes[:, 1], marker="x", s=40, color=_rgb(CRASH),
                   linewidths=1.5, zorder=7)
    ax.plot(*geom.start, marker="o", color="k", markersize=6, zorder=6)
    ax.plot(*geom.destination, marker="*", color=_rgb((255, 190, 0)), markeredgecolor="k",
            markersize=14, zorder=6)
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    handles = [Line2D([], [], marker="o", linestyle="none", color="0.35", markersize=3,
                      label=f"ego every step, one colour per episode ({len(trajectories)})"),
               Line2D([], [], marker="x", linestyle="none", color=_rgb(CRASH), markersize=7,
                      label=f"crash or out of road ({len(crashes)})"),
               Line2D([], [], marker="o", linestyle="none", color="k", label="start"),
               Line2D([], [], marker="*", linestyle="none", color=_rgb((255, 190, 0)),
                      markeredgecolor="k", markersize=10, label="destination")]
    ax.legend(handles=handles, loc="best", fontsize=8, framealpha=0.85)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)
