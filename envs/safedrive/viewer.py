"""Top-down viewer for SafeDrive: frames of one env's state, and rollouts to draw.

Rendering runs on the host, outside jit, on numpy copies of ONE environment's state. Pull env
``i`` out of a batch with :func:`pull_env` (it also works on the time axis of a ``lax.scan``'s
stacked states) and pass it to :func:`render_state`::

    state, ts = jax.jit(env.reset)(jax.random.key(0), params)
    image = render_state(state, size=(512, 512), view="ego")      # (512, 512, 3) uint8
    save_png(image, "frame.png")

API: :func:`render_state` / :class:`Renderer` (frames), :func:`world_to_pixel`,
:func:`pixel_to_world`, :func:`make_viewport` (the transform), :func:`pull_env`, :func:`rollout`,
:func:`render_frames`, :func:`rollout_frames`. Files: ``envs.safedrive.media`` (PNG, GIF, MP4);
the paper's trajectory figure: ``envs.safedrive.trajectories``; training curves:
``lstc_jax.curves``.

Frames go through matplotlib's Agg canvas (no screen, no ``pyplot`` state, fixed DPI) with an
axes that fills the figure and whose data coordinates *are* pixel coordinates, so every layer is
placed by :func:`world_to_pixel`, the one world -> pixel transform, which tests and callers can
use to find things in the image.

Conventions:
  * World: metres, x east, y north; headings in radians counter-clockwise from +x.
  * Pixels: ``(col, row)`` floats, col to the right, row down; pixel ``image[r, c]`` covers
    ``[c, c + 1) x [r, r + 1)``, so the pixel holding point ``(col, row)`` is
    ``image[int(row), int(col)]``.
  * ``view="map"``: north-up, the whole map fitted into the image. ``view="ego"``: centred on the
    ego, its heading pointing up the image (``heading_up=False`` keeps north up), at ``scale``
    pixels per metre.

Layers, bottom to top: road surface, route, lane lines (continuous edges solid, the left edge
yellow; lane dividers dashed), destination (a chequered bar across the road at the route's end),
lidar rays drawn to their hit distance (hits red with a dot, misses faint), accident objects
(broken-down cars purple, barriers yellow, cones orange circles, warning triangles red
triangles), traffic (active blue, parked grey-blue), the ego (green, white heading mark, red
outline on a crash) and an optional text line (step, speed, route completion, events). Objects
smaller than a few pixels are drawn at a minimum size (``MIN_CIRCLE_PX``, ``MIN_BOX_PX``) so they
stay visible in the map view.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure

from envs.safedrive import observation, scene
from envs.safedrive.road import LINE_BROKEN, LINE_CONTINUOUS
from envs.safedrive.types import EGO_FEATURES, NAVI_FEATURES, road_of

DPI = 100
DEFAULT_SIZE = (512, 512)
#: Ego view zoom, pixels per metre (a 512 px frame shows about 85 m).
EGO_VIEW_SCALE = 6.0
MAP_MARGIN_PX = 12.0
#: Broken lane lines: dash and gap lengths along the lane, metres.
DASH_LENGTH, DASH_GAP = 3.0, 3.0
LANE_LINE_WIDTH = 0.15  # metres
ROUTE_WIDTH = 0.8  # metres
FINISH_DEPTH = 1.0  # metres per chequer row (two rows)
MIN_CIRCLE_PX = 2.5  # smallest radius a cone or triangle is drawn with, pixels
#: Smallest length (longer side) a car, barrier or the ego is drawn with, pixels: a smaller box
#: is scaled up about its centre, keeping its proportions.
MIN_BOX_PX = 9.0
MIN_LINE_PX = 1.0

# Colours, RGB 0-255. Tests look for these exact values in the image.
BACKGROUND = (236, 236, 228)
ROAD = (92, 94, 102)
LANE_LINE = (240, 240, 240)
LEFT_EDGE = (236, 196, 64)
ROUTE = (110, 190, 255)
EGO = (40, 200, 70)
EGO_MARK = (255, 255, 255)
CRASH = (255, 0, 0)
TRAFFIC_ACTIVE = (50, 110, 230)
TRAFFIC_PARKED = (150, 160, 185)
BROKEN_CAR = (150, 60, 170)
BARRIER = (250, 220, 30)
CONE = (255, 135, 0)
TRIANGLE = (225, 25, 25)
LIDAR_HIT = (255, 60, 60)
LIDAR_MISS = (255, 110, 110)
FINISH_DARK, FINISH_LIGHT = (20, 20, 20), (250, 250, 250)
OUTLINE = (30, 30, 30)

# Lighter palette of the trajectory figure (paper style).
PLOT_BACKGROUND = (255, 255, 255)
PLOT_ROAD = (214, 214, 220)
PLOT_LINE = (255, 255, 255)
PLOT_EDGE = (110, 110, 118)


def _rgb(colour, alpha: float = 1.0):
    return (colour[0] / 255.0, colour[1] / 255.0, colour[2] / 255.0, alpha)


# ------------------------------------------------------------------------------ state access
def _leaf_to_numpy(x):
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(x))
    return np.asarray(x)


def to_numpy(tree):
    """Numpy copy of a pytree (PRNG keys become their raw ``uint32`` key data)."""
    return jax.tree_util.tree_map(_leaf_to_numpy, tree)


def pull_env(states, i: int):
    """Env ``i`` of batched states (leading axis), as numpy: works for a ``vmap`` batch, for the
    time axis of a ``lax.scan``'s stacked states, and for a ``RoadMap`` bank (map ``i``)."""
    return jax.tree_util.tree_map(lambda x: _leaf_to_numpy(x[i]), states)


def lidar_from_obs(obs) -> np.ndarray:
    """The normalised lidar readings (num_rays,) in a 49-d observation (entries 19-48)."""
    return np.asarray(obs)[..., EGO_FEATURES + NAVI_FEATURES:]


@functools.lru_cache(maxsize=8)
def _jitted_lidar(num_rays: int):
    def scan(xy, heading, traffic, objects, max_range):
        boxes = observation.all_boxes(traffic, objects)
        return observation.lidar_features(xy, heading, boxes, objects, num_rays, max_range)

    return jax.jit(scan)


def compute_lidar(state, num_rays: int = 30, max_range: float = 50.0) -> np.ndarray:
    """(num_rays,) lidar readings in [0, 1] of the ego in ``state`` (one env), as the
    observation computes them (``envs.safedrive.lidar.lidar_scan`` over traffic and objects)."""
    kin = state.ego.kin
    xy = jnp.asarray(np.stack([np.asarray(kin.x), np.asarray(kin.y)]), jnp.float32)
    scan = _jitted_lidar(int(num_rays))(xy, jnp.asarray(kin.heading), state.traffic,
                                        state.objects, max_range=jnp.float32(max_range))
    return np.asarray(scan)


# ------------------------------------------------------------------------------ transforms
@dataclass(frozen=True)
class Viewport:
    """A deterministic world -> pixel mapping.

    Attributes:
      center: (x, y) world metres shown at the image centre, pixel ``(W/2, H/2)``.
      up_heading: world direction (radians) pointing up the image; ``pi/2`` is north-up.
      scale: pixels per metre.
      size: (W, H) image size in pixels.
    """

    center: tuple[float, float]
    up_heading: float
    scale: float
    size: tuple[int, int]


def world_to_pixel(xy, viewport: Viewport) -> np.ndarray:
    """Pixel coordinates (..., 2) = (col, row) of world points ``xy`` (..., 2) metres."""
    xy = np.asarray(xy, np.float64)
    rx = xy[..., 0] - viewport.center[0]
    ry = xy[..., 1] - viewport.center[1]
    a = 0.5 * math.pi - viewport.up_heading
    ca, sa = math.cos(a), math.sin(a)
    u = ca * rx - sa * ry  # to the right in the image, metres
    v = sa * rx + ca * ry  # up the image, metres
    w, h = viewport.size
    return np.stack([0.5 * w + u * viewport.scale, 0.5 * h - v * viewport.scale], axis=-1)


def pixel_to_world(px, viewport: Viewport) -> np.ndarray:
    """Inverse of :func:`world_to_pixel`: world metres (..., 2) of pixel points (..., 2)."""
    px = np.asarray(px, np.float64)
    w, h = viewport.size
    u = (px[..., 0] - 0.5 * w) / viewport.scale
    v = (0.5 * h - px[..., 1]) / viewport.scale
    a = 0.5 * math.pi - viewport.up_heading
    ca, sa = math.cos(a), math.sin(a)
    return np.stack([viewport.center[0] + ca * u + sa * v,
                     viewport.center[1] - sa * u + ca * v], axis=-1)


def _check_size(size) -> tuple[int, int]:
    w, h = (int(v) for v in size)
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise ValueError(f"size must be (W, H) pixels, each in [16, 8192]; got {size!r}")
    return w, h


def ego_viewport(state, size=DEFAULT_SIZE, scale: float = EGO_VIEW_SCALE,
                 heading_up: bool = True) -> Viewport:
    """Viewport centred on the ego of ``state`` (one env), its heading up unless told not."""
    state = _single_env(state)
    kin = state.ego.kin
    up = float(kin.heading) if heading_up else 0.5 * math.pi
    return Viewport((float(kin.x), float(kin.y)), up, float(scale), _check_size(size))


def map_viewport(road, size=DEFAULT_SIZE, margin_px: float = MAP_MARGIN_PX) -> Viewport:
    """North-up viewport fitting every valid segment of ``road`` (one map) into the image."""
    w, h = _check_size(size)
    xmin, ymin, xmax, ymax = road_geometry(road).bounds
    span_x, span_y = max(xmax - xmin, 1.0), max(ymax - ymin, 1.0)
    scale = min((w - 2 * margin_px) / span_x, (h - 2 * margin_px) / span_y)
    return Viewport((0.5 * (xmin + xmax), 0.5 * (ymin + ymax)), 0.5 * math.pi, float(scale), (w, h))


def make_viewport(state, size=DEFAULT_SIZE, view: str = "ego", scale: float | None = None,
                  heading_up: bool = True) -> Viewport:
    """The viewport :func:`render_state` uses for ``view`` ("ego" or "map")."""
    state = _single_env(state)
    if view == "ego":
        return ego_viewport(state, size, EGO_VIEW_SCALE if scale is None else scale, heading_up)
    if view == "map":
        vp = map_viewport(state.road, size)
        return vp if scale is None else Viewport(vp.center, vp.up_heading, float(scale), vp.size)
    raise ValueError(f"view must be 'ego' or 'map', got {view!r}")


# ------------------------------------------------------------------------------ road geometry
@dataclass(frozen=True)
class RoadGeometry:
    """World-frame polylines of one map, sampled once and cached.

    Attributes:
      surfaces: per valid segment, the road surface polygon (P, 2).
      solid_lines: continuous edges, (N, 2) polylines; ``solid_is_left`` flags left edges.
      dashes: (M, 2, 2) broken-line dashes (start, end points).
      route: (R, 2) the route's centre line, spawn to destination.
      finish: (Q, 4, 2) chequer squares across the road's end; ``finish_dark`` (Q,) bool.
      start, destination: (2,) the route's start and end points at the road's middle.
      bounds: (xmin, ymin, xmax, ymax) of the road surface.
    """

    surfaces: list
    solid_lines: list
    solid_is_left: list
    dashes: np.ndarray
    route: np.ndarray
    finish: np.ndarray
    finish_dark: np.ndarray
    start: np.ndarray
    destination: np.ndarray
    bounds: tuple


def _world(road, seg, s, d) -> np.ndarray:
    """World points (..., 2) of Frenet ``(s, d)`` on segments ``seg``, float64 numpy.

    The closed form of ``envs.safedrive.road.frenet_to_world`` (chord of the reference arc, then
    ``d`` along the right normal), evaluated in numpy: eager JAX would compile every primitive
    again for each new array shape, seconds per map.
    """
    seg = np.asarray(seg, np.int64)
    s = np.asarray(s, np.float64)
    d = np.broadcast_to(np.asarray(d, np.float64), s.shape)
    p0 = np.asarray(road.start_xy, np.float64)[seg]
    psi0 = np.asarray(road.start_heading, np.float64)[seg]
    kappa = np.asarray(road.curvature, np.float64)[seg]
    half = 0.5 * kappa * s
    chord = s * np.sinc(half / np.pi)
    mid = psi0 + half
    psi = psi0 + kappa * s
    x = p0[..., 0] + chord * np.cos(mid) + d * np.sin(psi)
    y = p0[..., 1] + chord * np.sin(mid) - d * np.cos(psi)
    return np.stack([x, y], axis=-1)


_GEOMETRY_CACHE: dict = {}


def road_geometry(road) -> RoadGeometry:
    """The cached :class:`RoadGeometry` of ``road`` (one map, numpy or jax arrays)."""
    road = to_numpy(road)
    if road.length.ndim != 1:
        raise ValueError("road_geometry needs one map; take map i of a bank with pull_env(maps, i)")
    key = tuple(np.ascontiguousarray(a).tobytes() for a in
                (road.start_xy, road.start_heading, road.length, road.curvature, road.valid,
                 road.num_lanes, road.lane_width, road.left_line, road.right_line, road.route))
    geom = _GEOMETRY_CACHE.get(key)
    if geom is None:
        if len(_GEOMETRY_CACHE) > 64:
            _GEOMETRY_CACHE.clear()
        geom = _build_geometry(road)
        _GEOMETRY_CACHE[key] = geom
    return geom


def _build_geometry(road) -> RoadGeometry:
    surfaces, solid, solid_left, dashes = [], [], [], []
    for seg in np.flatnonzero(road.valid):
        length = float(road.length[seg])
        kappa = float(road.curvature[seg])
        lanes = int(road.num_lanes[seg])
        lw = float(road.lane_width[seg])
        width = lanes * lw
        n = 2 if abs(kappa) < 1e-9 else max(3, int(math.ceil(length)) + 1)
        # A hair of overlap hides the seam between consecutive segments.
        s = np.linspace(-0.05, length + 0.05, n)
        offsets = np.arange(lanes + 1) * lw
        grid = _world(road, np.full((lanes + 1, n), seg), np.broadcast_to(s, (lanes + 1, n)),
                      np.broadcast_to(offsets[:, None], (lanes + 1, n)))
        surfaces.append(np.concatenate([grid[0], grid[-1][::-1]]))
        for k in range(lanes + 1):
            kind = (road.left_line[seg] if k == 0 else road.right_line[seg] if k == lanes
                    else LINE_BROKEN)
            if kind == LINE_CONTINUOUS:
                solid.append(grid[k])
                solid_left.append(k == 0)
            elif kind == LINE_BROKEN:
                # Dash lengths measured along the line at offset d (longer than s on an arc's
                # outside).
                stretch = max(1.0 + kappa * offsets[k], 1e-3)
                period = (DASH_LENGTH + DASH_GAP) / stretch
                s0 = np.arange(0.0, length, period)
                s1 = np.minimum(s0 + DASH_LENGTH / stretch, length)
                ends = _world(road, np.full((2, s0.size), seg), np.stack([s0, s1]), offsets[k])
                dashes.append(np.stack([ends[0], ends[1]], axis=1))

    route_len = int(road.route_length)
    route_segs = [int(road.route[p]) for p in range(route_len) if road.route[p] >= 0]
    route_pts = []
    for seg in route_segs:
        length = float(road.length[seg])
        n = 2 if abs(float(road.curvature[seg])) < 1e-9 else max(3, int(math.ceil(length / 2)) + 1)
        s = np.linspace(0.0, length, n)
        route_pts.append(_world(road, np.full(n, seg), s, 0.5 * float(road.road_width[seg])))
    route = np.concatenate(route_pts) if route_pts else np.zeros((0, 2))

    finish = np.zeros((0, 4, 2))
    finish_dark = np.zeros((0,), bool)
    if route_segs:
        last = route_segs[-1]
        length, width = float(road.length[last]), float(road.road_width[last])
        cols = max(1, int(round(width / 1.0)))
        d_edges = np.linspace(0.0, width, cols + 1)
        quads, dark = [], []
        for r in range(2):
            sa, sb = length - (2 - r) * FINISH_DEPTH, length - (1 - r) * FINISH_DEPTH
            for c in range(cols):
                s_c = np.array([sa, sb, sb, sa])
                d_c = np.array([d_edges[c], d_edges[c], d_edges[c + 1], d_edges[c + 1]])
                quads.append(_world(road, np.full(4, last), s_c, d_c))
                dark.append((r + c) % 2 == 0)
        finish, finish_dark = np.stack(quads), np.array(dark)
    start = route[0] if len(route) else np.zeros(2)
    destination = route[-1] if len(route) else np.zeros(2)
    pts = np.concatenate(surfaces) if surfaces else np.zeros((1, 2))
    bounds = (float(pts[:, 0].min()), float(pts[:, 1].min()),
              float(pts[:, 0].max()), float(pts[:, 1].max()))
    dash_arr = np.concatenate(dashes) if dashes else np.zeros((0, 2, 2))
    return RoadGeometry(surfaces, solid, solid_left, dash_arr, route, finish, finish_dark,
                        start, destination, bounds)


def _draw_road(ax, geom: RoadGeometry, to_plot: Callable, widths_px: Mapping[str, float],
               px_to_pt: float, palette: Mapping[str, tuple], show_route: bool = True):
    """Road layers onto ``ax``; ``to_plot`` maps world (..., 2) to the axes' data coordinates."""
    def lw(name):
        return max(widths_px[name], MIN_LINE_PX) * px_to_pt

    ax.add_collection(PolyCollection([to_plot(p) for p in geom.surfaces],
                                     facecolors=_rgb(palette["road"]),
                                     edgecolors=_rgb(palette["road"]), linewidths=0.5 * px_to_pt,
                                     zorder=1, snap=False), autolim=False)
    if show_route and len(geom.route) > 1:
        ax.add_collection(LineCollection([to_plot(geom.route)], colors=[_rgb(ROUTE, 0.6)],
                                         linewidths=lw("route"), capstyle="butt", zorder=2),
                          autolim=False)
    if len(geom.dashes):
        ax.add_collection(LineCollection(to_plot(geom.dashes), colors=_rgb(palette["line"]),
                                         linewidths=lw("line"), capstyle="butt", zorder=3,
                                         snap=False), autolim=False)
    if geom.solid_lines:
        colours = [_rgb(palette["left_edge"] if left else palette["edge"])
                   for left in geom.solid_is_left]
        ax.add_collection(LineCollection([to_plot(p) for p in geom.solid_lines], colors=colours,
                                         linewidths=lw("line"), zorder=3, snap=False),
                          autolim=False)
    if len(geom.finish):
        colours = [_rgb(FINISH_DARK if dark else FINISH_LIGHT) for dark in geom.finish_dark]
        ax.add_collection(PolyCollection(to_plot(geom.finish), facecolors=colours,
                                         edgecolors="none", zorder=4, snap=False), autolim=False)


# ------------------------------------------------------------------------------ frames
def _box_corners(center, heading, length, width) -> np.ndarray:
    """(..., 4, 2) corners of oriented boxes: centre (..., 2), heading/length/width (...)."""
    center = np.asarray(center, np.float64)
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    hl = 0.5 * np.asarray(length, np.float64)[..., None]
    hw = 0.5 * np.asarray(width, np.float64)[..., None]
    fx = np.array([1.0, 1.0, -1.0, -1.0])
    fy = np.array([1.0, -1.0, -1.0, 1.0])
    x = fx * hl * c - fy * hw * s
    y = fx * hl * s + fy * hw * c
    return center[..., None, :] + np.stack([x, y], axis=-1)


def _single_env(state):
    state = to_numpy(state)
    if getattr(state, "road", None) is None:
        raise ValueError("this state has no map: draw env.with_road(state, params), which fills "
                         "in state.road from the params it was stepped with")
    if np.ndim(state.ego.kin.x) != 0:
        raise ValueError(
            f"render one env at a time: this state is batched with shape "
            f"{np.shape(state.ego.kin.x)}; take env i with viewer.pull_env(states, i)")
    return state


def _polygon_circle(center_px, radius_px, n: int = 16) -> np.ndarray:
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    ring = np.stack([np.cos(t), np.sin(t)], -1)
    return center_px[..., None, :] + radius_px[..., None, None] * ring


def _hud_text(state) -> str:
    info = state.info
    parts = [f"step {int(state.step)}", f"{float(info.speed_kmh):5.1f} km/h",
             f"route {100 * float(info.route_completion):3.0f}%"]
    for flag, text in (("crash_vehicle", "CRASH vehicle"), ("crash_object", "CRASH object"),
                       ("out_of_road", "OUT OF ROAD"), ("arrive_dest", "ARRIVED")):
        if bool(getattr(info, flag)):
            parts.append(text)
    return "  ".join(parts)


class Renderer:
    """Renders states to RGB arrays, reusing one matplotlib figure (faster for many frames).

    Args:
      size: (W, H) pixels of every frame.
      dpi: figure DPI (fixed; it converts pixel widths to matplotlib points).
    """

    def __init__(self, size=DEFAULT_SIZE, dpi: int = DPI):
        self.size = _check_size(size)
        self.dpi = int(dpi)
        w, h = self.size
        self._fig = Figure(figsize=(w / self.dpi, h / self.dpi), dpi=self.dpi,
                           facecolor=_rgb(BACKGROUND))
        self._canvas = FigureCanvasAgg(self._fig)
        self._ax = self._fig.add_axes((0.0, 0.0, 1.0, 1.0))

    def render(self, state, view: str = "ego", *, viewport: Viewport | None = None,
               scale: float | None = None, heading_up: bool = True, lidar=None,
               lidar_range: float = 50.0, num_lidar_rays: int = 30,
               show_lidar: bool | None = None,
               show_route: bool = True, hud: bool = False) -> np.ndarray:
        """One frame of ``state`` (one env, jax or numpy) as an (H, W, 3) uint8 array.

        Args:
          view: "ego" (ego-centred, heading up) or "map" (whole map, north up); ignored when
            ``viewport`` is given.
          scale: pixels per metre (default: 5 for "ego", fit-to-image for "map").
          heading_up: ego view only; False keeps north up.
          lidar: (num_rays,) normalised readings to draw (e.g. ``lidar_from_obs(ts.obs)``);
            None recomputes them from the state with ``num_lidar_rays`` rays of ``lidar_range``
            metres (pass ``params.lidar_range`` when it is not 50).
          show_lidar, show_route, hud: layer switches (``show_lidar`` defaults to on in the ego
            view, off in the map view; hud: one line of step, speed, route completion and
            events, top left).
        """
        state = _single_env(state)
        vp = viewport if viewport is not None else make_viewport(state, self.size, view, scale,
                                                                 heading_up)
        if tuple(vp.size) != self.size:
            raise ValueError(f"viewport size {vp.size} differs from the renderer's {self.size}")
        w, h = self.size
        px_to_pt = 72.0 / self.dpi
        to_px = functools.partial(world_to_pixel, viewport=vp)
        ax = self._ax
        ax.clear()
        ax.set_axis_off()

        geom = road_geometry(state.road)
        widths = {"line": LANE_LINE_WIDTH * vp.scale, "route": max(ROUTE_WIDTH * vp.scale, 2.0)}
        palette = {"road": ROAD, "line": LANE_LINE, "edge": LANE_LINE, "left_edge": LEFT_EDGE}
        _draw_road(ax, geom, to_px, widths, px_to_pt, palette, show_route)

        kin = state.ego.kin
        ego_xy = np.array([float(kin.x), float(kin.y)])
        ego_px = to_px(ego_xy)
        if show_lidar is None:
            show_lidar = viewport is not None or view == "ego"
        if show_lidar:
            if lidar is None:
                lidar = compute_lidar(state, num_lidar_rays, lidar_range)
            lidar = np.asarray(lidar, np.float64).reshape(-1)
            angles = float(kin.heading) + 2.0 * math.pi * np.arange(lidar.size) / lidar.size
            dirs = np.stack([np.cos(angles), np.sin(angles)], -1)
            ends = to_px(ego_xy[None] + (lidar * lidar_range)[:, None] * dirs)
            hit = lidar < 1.0
            segs = np.stack([np.broadcast_to(ego_px, ends.shape), ends], axis=1)
            colours = [_rgb(LIDAR_HIT, 0.75) if hh else _rgb(LIDAR_MISS, 0.18) for hh in hit]
            ax.add_collection(LineCollection(segs, colors=colours, linewidths=px_to_pt,
                                             zorder=5, snap=False), autolim=False)
            if hit.any():
                radius = np.full(int(hit.sum()), 2.0)
                ax.add_collection(PolyCollection(_polygon_circle(ends[hit], radius, 8),
                                                 facecolors=_rgb(LIDAR_HIT), edgecolors="none",
                                                 zorder=6, snap=False), autolim=False)

        objects = state.objects
        self._boxes(ax, objects.box_xy, objects.box_heading, objects.box_length,
                    objects.box_width, objects.box_valid,
                    np.where(objects.box_is_vehicle[:, None], np.array(_rgb(BROKEN_CAR)),
                             np.array(_rgb(BARRIER))), to_px, px_to_pt, zorder=7, scale=vp.scale)
        circles = np.asarray(objects.circle_valid, bool)
        if circles.any():
            radius = np.asarray(objects.circle_radius)[circles]
            centre = to_px(np.asarray(objects.circle_xy)[circles])
            r_px = np.maximum(radius * vp.scale, MIN_CIRCLE_PX)
            is_tri = radius > 0.5 * (scene.CONE_RADIUS + scene.TRIANGLE_RADIUS)
            cones = _polygon_circle(centre[~is_tri], r_px[~is_tri])
            # Warning triangles point up the image (vertex at -90 degrees in pixel space).
            tri = _polygon_circle(centre[is_tri], 1.3 * r_px[is_tri], 3)
            rel = tri - centre[is_tri][:, None, :]
            tri = centre[is_tri][:, None, :] + np.stack([rel[..., 1], -rel[..., 0]], -1)
            # Outlines first, all fills above them, so cones that touch at a small scale keep
            # their colour.
            shapes = [cones[i] for i in range(len(cones))] + [tri[i] for i in range(len(tri))]
            fills = [_rgb(CONE)] * len(cones) + [_rgb(TRIANGLE)] * len(tri)
            ax.add_collection(PolyCollection(shapes, facecolors="none", edgecolors=_rgb(OUTLINE),
                                             linewidths=1.2 * px_to_pt, zorder=8, snap=False),
                              autolim=False)
            ax.add_collection(PolyCollection(shapes, facecolors=fills, edgecolors="none",
                                             zorder=8.5, snap=False), autolim=False)

        cars = state.traffic
        colours = np.where(np.asarray(cars.active)[:, None], np.array(_rgb(TRAFFIC_ACTIVE)),
                           np.array(_rgb(TRAFFIC_PARKED)))
        self._boxes(ax, cars.xy, cars.heading, cars.spec.length, cars.spec.width, cars.valid,
                    colours, to_px, px_to_pt, zorder=9, scale=vp.scale)

        crashed = bool(state.info.crash_vehicle) or bool(state.info.crash_object)
        spec = state.ego.spec
        grow = max(1.0, MIN_BOX_PX / (float(spec.length) * vp.scale))
        length, width = grow * float(spec.length), grow * float(spec.width)
        body = to_px(_box_corners(ego_xy, float(kin.heading), length, width))
        ax.add_collection(PolyCollection(
            [body], facecolors=_rgb(EGO), edgecolors=_rgb(CRASH if crashed else OUTLINE),
            linewidths=(2.0 if crashed else 0.5) * px_to_pt, zorder=10, snap=False),
            autolim=False)
        # Heading mark: a white wedge in the front half, clear of the centre.
        c, s = math.cos(float(kin.heading)), math.sin(float(kin.heading))
        local = np.array([[0.45 * length, 0.0], [0.2 * length, 0.3 * width],
                          [0.2 * length, -0.3 * width]])
        mark = ego_xy + np.stack([local[:, 0] * c - local[:, 1] * s,
                                  local[:, 0] * s + local[:, 1] * c], -1)
        ax.add_collection(PolyCollection([to_px(mark)], facecolors=_rgb(EGO_MARK),
                                         edgecolors="none", zorder=11, snap=False),
                          autolim=False)

        if hud:
            ax.text(4, 4, _hud_text(state), ha="left", va="top", zorder=20,
                    fontsize=max(6.0, min(w, h) / 55.0), family="monospace",
                    color=(0.1, 0.1, 0.1),
                    bbox=dict(facecolor="white", alpha=0.75, edgecolor="none", pad=2.0))
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        self._canvas.draw()
        image = np.asarray(self._canvas.buffer_rgba())[..., :3].copy()
        if image.shape != (h, w, 3):
            raise RuntimeError(f"matplotlib produced a {image.shape} image, expected {(h, w, 3)}")
        return image

    @staticmethod
    def _boxes(ax, xy, heading, length, width, valid, colours, to_px, px_to_pt, zorder, scale):
        valid = np.asarray(valid, bool)
        if not valid.any():
            return
        length, width = np.asarray(length, np.float64)[valid], np.asarray(width, np.float64)[valid]
        grow = np.maximum(1.0, MIN_BOX_PX / (np.maximum(length, width) * scale))
        corners = _box_corners(np.asarray(xy)[valid], np.asarray(heading)[valid],
                               grow * length, grow * width)
        ax.add_collection(PolyCollection(to_px(corners), facecolors=np.asarray(colours)[valid],
                                         edgecolors=_rgb(OUTLINE), linewidths=0.5 * px_to_pt,
                                         zorder=zorder, snap=False), autolim=False)


def render_state(state, size=DEFAULT_SIZE, view: str = "ego", **kwargs) -> np.ndarray:
    """Top-down RGB frame (H, W, 3) uint8 of one env's ``state``; ``size`` is (W, H) pixels.

    ``view`` "ego" or "map"; keyword arguments as :meth:`Renderer.render` (``viewport``,
    ``scale``, ``heading_up``, ``lidar``, ``lidar_range``, ``show_lidar``, ``show_route``,
    ``hud``). Use a :class:`Renderer` for many frames.
    """
    return Renderer(size).render(state, view, **kwargs)


def render_frames(states, size=DEFAULT_SIZE, view: str = "ego", lidar=None, every: int = 1,
                  hud: bool = True, **kwargs) -> list[np.ndarray]:
    """Frames of stacked states (time on the leading axis, one env), every ``every``-th step.

    ``lidar``: optional (T, num_rays) readings (e.g. ``lidar_from_obs(timesteps.obs)``).
    """
    states = to_numpy(states)
    n = int(np.shape(states.ego.kin.x)[0])
    renderer = Renderer(size)
    frames = []
    for t in range(0, n, max(1, int(every))):
        ray = None if lidar is None else np.asarray(lidar)[t]
        frames.append(renderer.render(pull_env(states, t), view, lidar=ray, hud=hud, **kwargs))
    return frames


def _default_policy(params, target_speed: float):
    from envs.safedrive.controllers import route_following_action

    return lambda state, obs: route_following_action(state, params, target_speed)


def rollout(env, params, key, policy: Callable | None = None, steps: int = 150,
            target_speed: float = 8.0):
    """Run one episode for ``steps`` steps with a jittable ``policy(state, obs) -> action``
    (default: the scripted ``route_following_action`` at ``target_speed`` m/s).

    Returns ``(states, timesteps)`` stacked on a leading time axis (numpy, ``states.road``
    filled in), the reset state first, cut after the first step that terminates or truncates
    the episode.
    """
    policy = _default_policy(params, target_speed) if policy is None else policy

    def run(key):
        state, ts = env.reset(key, params)

        def body(carry, _):
            st, t = carry
            st, t = env.step(st, policy(st, t.obs), params)
            return (st, t), (st, t)

        _, (states, tss) = jax.lax.scan(body, (state, ts), None, length=steps)
        first = jax.tree_util.tree_map(lambda x: x[None], (state, ts))
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), first, (states, tss))

    states, tss = to_numpy(jax.jit(run)(key))
    states = states.replace(road=to_numpy(road_of(params.maps, states.map_index)))
    done = np.asarray(tss.terminated | tss.truncated)
    done[0] = False
    end = int(np.argmax(done)) + 1 if done.any() else len(done)
    return jax.tree_util.tree_map(lambda x: x[:end], (states, tss))


def rollout_frames(env, params, key, policy: Callable | None = None, steps: int = 150,
                   size=DEFAULT_SIZE, view: str = "ego", every: int = 1, target_speed: float = 8.0,
                   **kwargs) -> list[np.ndarray]:
    """Frames of one episode run by :func:`rollout` (lidar from its observations)."""
    states, tss = rollout(env, params, key, policy, steps, target_speed)
    kwargs.setdefault("lidar_range", float(np.asarray(params.lidar_range)))
    return render_frames(states, size, view, lidar=lidar_from_obs(tss.obs), every=every, **kwargs)
