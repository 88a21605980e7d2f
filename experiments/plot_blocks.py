"""One map per MetaDrive block type and per named scenario: lane centre lines and edges.

Usage:
  python experiments/plot_blocks.py --out docs/blocks.png [--seed 0]

Each panel is a map of the full block vocabulary (``envs.safedrive.generator``): the First block,
a Straight, then the block of the panel, framed on that block; the scenario panels show whole maps
of the named scenario families. Road
surfaces are grey; edges and lines between lanes are drawn as MetaDrive draws them (continuous:
solid, broken: dashed, none: not drawn); lane centre lines are thin; the ego's route is blue, from
the green spawn point to the red destination.
"""
from __future__ import annotations

import argparse
import math
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from envs.safedrive import generator  # noqa: E402
from envs.safedrive.road import LINE_BROKEN, LINE_CONTINUOUS, frenet_to_world  # noqa: E402

PANELS = [
    ("Straight", "S"), ("Curve", "C"), ("InRamp", "r"), ("OutRamp", "R"),
    ("Roundabout", "O"), ("Intersection (X)", "X"), ("T-intersection", "T"),
]


def _points(m, seg, d, step=1.0):
    """(x, y) numpy arrays along segment ``seg`` of map dict ``m`` at lateral offset ``d``."""
    length = float(m["length"][seg])
    s = np.linspace(0.0, length, max(2, int(math.ceil(length / step)) + 1))
    xy, _ = frenet_to_world(SimpleNamespace(**m), np.full(s.shape, seg), s, np.full(s.shape, d))
    xy = np.asarray(xy)
    return xy[:, 0], xy[:, 1]


def _line(ax, m, seg, d, kind, colour="k", lw=0.9):
    if kind == LINE_CONTINUOUS:
        ax.plot(*_points(m, seg, d), color=colour, lw=lw, solid_capstyle="butt")
    elif kind == LINE_BROKEN:
        ax.plot(*_points(m, seg, d), color=colour, lw=lw * 0.8, ls=(0, (3, 3)))


def _zoom(ax, m, block, margin=12.0, min_ratio=0.5):
    """Frame the panel on ``block`` (at least ``min_ratio`` as tall as wide, or vice versa)."""
    pts = [np.stack(_points(m, seg, d), -1) for seg in np.flatnonzero(m["valid"])
           if m["block"][seg] == block
           for d in (0.0, float(m["num_lanes"][seg] * m["lane_width"][seg]))]
    pts = np.concatenate(pts)
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    size = hi - lo
    grow = np.maximum(min_ratio * size.max() - size, 0.0)
    lo, hi = lo - 0.5 * grow, hi + 0.5 * grow
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])


def draw_map(ax, m, title):
    n = int(m["valid"].sum())
    for seg in range(n):
        lanes, w = int(m["num_lanes"][seg]), float(m["lane_width"][seg])
        xl, yl = _points(m, seg, 0.0)
        xr, yr = _points(m, seg, lanes * w)
        ax.fill(np.concatenate([xl, xr[::-1]]), np.concatenate([yl, yr[::-1]]),
                color="0.85", lw=0, zorder=0)
    for seg in range(n):
        lanes, w = int(m["num_lanes"][seg]), float(m["lane_width"][seg])
        for j in range(lanes):
            ax.plot(*_points(m, seg, (j + 0.5) * w), color="0.55", lw=0.35, zorder=1)
        _line(ax, m, seg, 0.0, int(m["left_line"][seg]), colour="#b8860b")
        _line(ax, m, seg, lanes * w, int(m["right_line"][seg]))
        for j in range(1, lanes):
            _line(ax, m, seg, j * w, int(m["inner_line"][seg]), colour="0.3", lw=0.6)
    route = [int(r) for r in m["route"][: int(m["route_length"])]]
    for seg in route:
        ax.plot(*_points(m, seg, 0.5 * float(m["num_lanes"][seg] * m["lane_width"][seg])),
                color="tab:blue", lw=1.4, alpha=0.8, zorder=3)
    sx, sy = _points(m, route[0], 0.5 * float(m["num_lanes"][route[0]] * m["lane_width"][route[0]]))
    ex, ey = _points(m, route[-1], 0.5 * float(m["num_lanes"][route[-1]] * m["lane_width"][route[-1]]))
    ax.plot(sx[0], sy[0], "o", color="tab:green", ms=5, zorder=4)
    ax.plot(ex[-1], ey[-1], "s", color="tab:red", ms=5, zorder=4)
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="PNG path")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    panels = [(title, generator.MapSpec(2, 3, 3.5, block_sequence="S" + ids), 2)
              for title, ids in PANELS]
    panels += [(f"scenario: {name}", generator.scenario_spec(name), None)
               for name in generator.SCENARIOS]
    cols = 4
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows))
    for ax, (title, spec, block) in zip(axes.flat, panels):
        m = generator.generate_map(args.seed, spec)
        draw_map(ax, m, title)
        if block is not None:
            _zoom(ax, m, block)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(args.out, dpi=130)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
