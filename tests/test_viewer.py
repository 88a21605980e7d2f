"""envs.safedrive.viewer: frames checked pixel by pixel, GIF round trip, figure files.

Where a test looks for a layer, it computes the expected pixel with its own north-up / ego-frame
formula (not only through ``world_to_pixel``), so a wrong transform, a wrong scale or a missing
layer fails. Every env function used is the jitted one of ``env_fixtures`` (one compile each).
"""
from __future__ import annotations

import csv
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from envs.safedrive import media, trajectory_plot, viewer
from lstc_jax import curves
from envs.safedrive.road import frenet_to_world, world_to_frenet

from env_fixtures import EMPTY, ENV, keys, params, reset1, step1, tree_stack

SIZE = (400, 300)  # (W, H): not square, so a swapped axis shows
TOL = 14  # per channel, for antialiased interiors


def close(pixel, colour, tol=TOL) -> bool:
    return bool(np.all(np.abs(np.asarray(pixel, int) - np.asarray(colour, int)) <= tol))


def colour_mask(image, colour, tol=TOL) -> np.ndarray:
    return np.all(np.abs(image.astype(int) - np.asarray(colour, int)) <= tol, axis=-1)


@pytest.fixture(scope="module")
def busy():
    """(state, timestep) of a reset with a cone taper, a broken-down car or barrier and traffic."""
    p = params(accident_prob=1.0, traffic_density=0.2)
    for k in keys(7, 40):
        state, ts = reset1(k, p)
        s = viewer.to_numpy(ENV.with_road(state, p))
        small = s.objects.circle_valid & (s.objects.circle_radius < 0.3)
        if small.sum() >= 12 and s.objects.box_valid.any() and s.traffic.valid.sum() >= 3:
            return s, viewer.to_numpy(ts)
    pytest.fail("no reset among 40 keys had cones, a static box and traffic")


@pytest.fixture(scope="module")
def empty():
    """A reset state without traffic or accidents (numpy), its timestep, and the jax state."""
    state, ts = reset1(jax.random.key(3), params(**EMPTY))
    return viewer.to_numpy(ENV.with_road(state, params(**EMPTY))), viewer.to_numpy(ts), state


def test_shape_dtype_and_bad_input(busy):
    state, _ = busy
    for view in ("ego", "map"):
        image = viewer.render_state(state, SIZE, view, hud=True)
        assert image.shape == (SIZE[1], SIZE[0], 3) and image.dtype == np.uint8
    with pytest.raises(ValueError, match="view"):
        viewer.render_state(state, SIZE, "side")
    batched = tree_stack([state, state])
    with pytest.raises(ValueError, match="pull_env"):
        viewer.render_state(batched, SIZE)


def test_transform_conventions(busy):
    state, _ = busy
    vp = viewer.make_viewport(state, SIZE, "map")
    assert vp.up_heading == pytest.approx(math.pi / 2)
    pts = np.array([[0.0, 0.0], [10.0, -3.0], [-7.5, 22.0]])
    px = viewer.world_to_pixel(pts, vp)
    # North up: +x right, +y up, scale px per metre, centre at the image centre.
    expect = np.stack([SIZE[0] / 2 + (pts[:, 0] - vp.center[0]) * vp.scale,
                       SIZE[1] / 2 - (pts[:, 1] - vp.center[1]) * vp.scale], -1)
    np.testing.assert_allclose(px, expect, atol=1e-9)
    np.testing.assert_allclose(viewer.pixel_to_world(px, vp), pts, atol=1e-9)
    # The viewer's numpy road sampler agrees with the env's frenet_to_world.
    road = state.road
    seg = np.repeat(np.flatnonzero(road.valid), 3)
    s = np.tile([0.0, 0.5, 1.0], seg.size // 3) * road.length[seg]
    d = np.tile([0.0, 4.0, 10.5], seg.size // 3).astype(np.float32)
    env_xy, _ = frenet_to_world(road, jnp.asarray(seg), jnp.asarray(s), jnp.asarray(d))
    np.testing.assert_allclose(viewer._world(road, seg, s, d), env_xy, atol=2e-3)
    # The map fits the image: every road point lands inside it.
    surfaces = np.concatenate(viewer.road_geometry(state.road).surfaces)
    inside = viewer.world_to_pixel(surfaces, vp)
    assert inside.min() >= 0 and (inside[:, 0] <= SIZE[0]).all() and (inside[:, 1] <= SIZE[1]).all()
    # Ego view, heading up: a point ahead of the ego is straight up the image, one to its left is
    # to the left.
    ego = viewer.ego_viewport(state, SIZE, scale=6.0)
    x, y, h = float(state.ego.kin.x), float(state.ego.kin.y), float(state.ego.kin.heading)
    ahead = [x + 10 * math.cos(h), y + 10 * math.sin(h)]
    left = [x - 4 * math.sin(h), y + 4 * math.cos(h)]
    np.testing.assert_allclose(viewer.world_to_pixel(ahead, ego), [200.0, 150.0 - 60.0], atol=1e-6)
    np.testing.assert_allclose(viewer.world_to_pixel(left, ego), [200.0 - 24.0, 150.0], atol=1e-6)


def test_ego_pixels_where_the_ego_is_map_view(busy):
    state, _ = busy
    image = viewer.render_state(state, SIZE, "map")
    vp = viewer.make_viewport(state, SIZE, "map")
    x, y = float(state.ego.kin.x), float(state.ego.kin.y)
    col = SIZE[0] / 2 + (x - vp.center[0]) * vp.scale
    row = SIZE[1] / 2 - (y - vp.center[1]) * vp.scale
    assert close(image[int(row), int(col)], viewer.EGO)
    rows, cols = np.nonzero(colour_mask(image, viewer.EGO))
    # Drawn to scale, or at the minimum size when that is smaller.
    length_px = max(float(state.ego.spec.length) * vp.scale, viewer.MIN_BOX_PX)
    width_px = length_px * float(state.ego.spec.width / state.ego.spec.length)
    assert np.hypot(rows + 0.5 - row, cols + 0.5 - col).max() <= 0.5 * length_px + 1.5
    assert 0.3 * length_px * width_px <= rows.size <= 1.1 * length_px * width_px


@pytest.mark.parametrize("heading_up", [True, False])
def test_ego_view_centred_with_heading_mark(empty, heading_up):
    state = empty[0]  # reset pose: heading 0 (east)
    assert abs(float(state.ego.kin.heading)) < 1e-6
    scale = 8.0
    image = viewer.render_state(state, SIZE, "ego", scale=scale, heading_up=heading_up)
    cx, cy = SIZE[0] // 2, SIZE[1] // 2
    assert close(image[cy, cx], viewer.EGO)
    rows, cols = np.nonzero(colour_mask(image, viewer.EGO))
    length, width = float(state.ego.spec.length) * scale, float(state.ego.spec.width) * scale
    along, across = (rows, cols) if heading_up else (cols, rows)
    assert abs(np.ptp(along) + 1 - length) <= 3 and abs(np.ptp(across) + 1 - width) <= 3
    # The white heading mark sits in the front half: up the image, or east with north up.
    box = np.zeros(image.shape[:2], bool)
    box[cy - 30:cy + 30, cx - 30:cx + 30] = True
    mr, mc = np.nonzero(colour_mask(image, viewer.EGO_MARK, tol=40) & box)
    assert mr.size > 0
    if heading_up:
        assert mr.mean() < cy - 0.1 * length
    else:
        assert mc.mean() > cx + 0.1 * length


def _zoom(center, scale=20.0):
    return viewer.Viewport((float(center[0]), float(center[1])), math.pi / 2, scale, SIZE)


def test_cone_box_and_traffic_where_they_are(busy):
    state, _ = busy
    objects = state.objects
    cone = int(np.flatnonzero(objects.circle_valid & (objects.circle_radius < 0.3))[0])
    cone_xy = objects.circle_xy[cone]
    kw = dict(show_lidar=False, show_route=False)
    centre = (SIZE[1] // 2, SIZE[0] // 2)
    zoom = _zoom(cone_xy)
    assert close(viewer.render_state(state, SIZE, viewport=zoom, **kw)[centre], viewer.CONE)
    # In the whole-map view too (drawn at least MIN_CIRCLE_PX wide).
    vp = viewer.make_viewport(state, SIZE, "map")
    c, r = viewer.world_to_pixel(cone_xy, vp)
    assert close(viewer.render_state(state, SIZE, "map", **kw)[int(r), int(c)], viewer.CONE)
    # The cone comes from the state: knocked away (invalid), it is gone.
    gone = state.replace(objects=objects.replace(
        circle_valid=objects.circle_valid & (np.arange(objects.circle_valid.size) != cone)))
    assert not close(viewer.render_state(gone, SIZE, viewport=zoom, **kw)[centre], viewer.CONE,
                     tol=40)

    b = int(np.flatnonzero(objects.box_valid)[0])
    box_colour = viewer.BROKEN_CAR if objects.box_is_vehicle[b] else viewer.BARRIER
    image = viewer.render_state(state, SIZE, viewport=_zoom(objects.box_xy[b], 40.0), **kw)
    assert close(image[centre], box_colour)

    car = int(np.flatnonzero(state.traffic.valid)[0])
    zoom = _zoom(state.traffic.xy[car])
    assert not state.traffic.active[car]
    assert close(viewer.render_state(state, SIZE, viewport=zoom, **kw)[centre],
                 viewer.TRAFFIC_PARKED)
    active = state.replace(traffic=state.traffic.replace(active=np.ones_like(state.traffic.active)))
    assert close(viewer.render_state(active, SIZE, viewport=zoom, **kw)[centre],
                 viewer.TRAFFIC_ACTIVE)


def test_road_and_background_colours(empty):
    state = empty[0]
    road = state.road
    image = viewer.render_state(state, SIZE, "map", show_route=False)
    vp = viewer.make_viewport(state, SIZE, "map")
    ego_seg = int(state.ego.seg)
    checked = 0
    for seg in np.flatnonzero(road.valid):
        if seg == ego_seg:
            continue
        # Lane 0's centre half-way along the segment, from the segment's own closed form.
        length, kappa = float(road.length[seg]), float(road.curvature[seg])
        psi0, s, d = float(road.start_heading[seg]), 0.5 * float(road.length[seg]), 1.75
        if abs(kappa) < 1e-9:
            ref = road.start_xy[seg] + s * np.array([math.cos(psi0), math.sin(psi0)])
        else:
            centre = road.start_xy[seg] + np.array([-math.sin(psi0), math.cos(psi0)]) / kappa
            psi = psi0 + kappa * s
            ref = centre + np.array([math.sin(psi), -math.cos(psi)]) / kappa
        psi = psi0 + kappa * s
        point = ref + d * np.array([math.sin(psi), -math.cos(psi)])
        c, r = viewer.world_to_pixel(point, vp)
        assert close(image[int(r), int(c)], viewer.ROAD), (seg, length)
        checked += 1
    assert checked >= 3
    # Background: pixels whose world point is at least 3 m from every segment's surface.
    rng = np.random.default_rng(0)
    found = 0
    for px in rng.uniform([0, 0], SIZE, size=(400, 2)):
        xy = viewer.pixel_to_world(px, vp)
        s, d = (np.asarray(a) for a in world_to_frenet(road, jnp.asarray(xy, jnp.float32)))
        near = (road.valid & (s > -3) & (s < road.length + 3) & (d > -3)
                & (d < road.num_lanes * road.lane_width + 3))
        if near.any():
            continue
        assert close(image[int(px[1]), int(px[0])], viewer.BACKGROUND, tol=2), px
        found += 1
        if found == 25:
            break
    assert found == 25


def test_lidar_rays_drawn_to_their_hit_distance(empty):
    state = empty[0]
    scale = 6.0
    kw = dict(view="ego", scale=scale, show_route=False)
    base = viewer.render_state(state, SIZE, show_lidar=False, **kw).astype(int)
    readings = np.ones(30)
    readings[0] = 0.2  # ray 0, straight ahead: a hit at 10 m of the 50 m range
    short = viewer.render_state(state, SIZE, lidar=readings, **kw).astype(int)
    long = viewer.render_state(state, SIZE, lidar=np.ones(30), **kw).astype(int)
    cx, cy = SIZE[0] // 2, SIZE[1] // 2

    def changed(image, metres_ahead):
        r = int(cy - metres_ahead * scale)
        return np.abs(image - base)[r - 1:r + 2, cx - 2:cx + 2].sum() > 20

    assert changed(short, 5) and changed(long, 5)
    assert not changed(short, 18) and changed(long, 18)
    hit = colour_mask(short, viewer.LIDAR_HIT, tol=30)
    r = int(cy - 10 * scale)
    assert hit[r - 2:r + 3, cx - 3:cx + 3].any()  # the hit dot


def test_recomputed_lidar_matches_the_observation(busy):
    state, ts = busy
    scan = viewer.compute_lidar(state, 30, 50.0)
    np.testing.assert_allclose(scan, viewer.lidar_from_obs(ts.obs), atol=1e-6)


def test_pull_env_episode_points_and_gif_frame_count(empty, tmp_path):
    state, ts, jax_state = empty
    p = params(**EMPTY)
    states, tss = [state], [ts]
    for _ in range(5):
        jax_state, step_ts = step1(jax_state, jnp.array([0.0, 1.0]), p)
        states.append(viewer.to_numpy(ENV.with_road(jax_state, p)))
        tss.append(viewer.to_numpy(step_ts))
    stacked, stacked_ts = viewer.to_numpy(tree_stack(states)), viewer.to_numpy(tree_stack(tss))
    one = viewer.pull_env(stacked, 3)
    assert float(one.ego.kin.x) == float(states[3].ego.kin.x) and int(one.step) == 3
    bank = viewer.pull_env(p.maps, 2)
    np.testing.assert_array_equal(bank.length, np.asarray(p.maps.length)[2])

    xy, crashes = trajectory_plot.episode_points(stacked, stacked_ts)
    assert xy.shape == (6, 2) and crashes.shape == (0, 2)
    np.testing.assert_allclose(xy[4], [states[4].ego.kin.x, states[4].ego.kin.y])
    hit = np.array([False, False, True, True, False, False])
    info = stacked_ts.info.replace(crash_object=hit)
    _, crashes = trajectory_plot.episode_points(stacked, stacked_ts.replace(info=info))
    np.testing.assert_allclose(crashes, xy[2:3])  # a held contact counts once

    frames = viewer.render_frames(stacked, (96, 80), "ego", hud=True)
    assert len(frames) == 6 and frames[0].shape == (80, 96, 3)
    path = media.save_gif(frames, tmp_path / "roll.gif", fps=10)
    with Image.open(path) as gif:
        assert gif.n_frames == 6
        assert gif.info["duration"] == 100
        gif.seek(5)
        last = np.asarray(gif.convert("RGB"))
    assert np.abs(last.astype(int) - frames[5].astype(int)).mean() < 3
    if not media.mp4_available():
        with pytest.raises(RuntimeError, match="imageio"):
            media.save_animation(frames, tmp_path / "roll.mp4")


def test_event_onsets():
    np.testing.assert_array_equal(trajectory_plot.event_onsets([0, 1, 1, 0, 1, 1]),
                                  [False, True, False, False, True, False])


def test_plot_trajectories_marks_crashes(empty, tmp_path):
    state = empty[0]
    route = viewer.road_geometry(state.road).route
    traj = [route[::2], route[1::3] + 1.0]
    crash = [np.array([route[len(route) // 2]]), np.zeros((0, 2))]
    with_crash = trajectory_plot.plot_trajectories(state.road, traj, crash, tmp_path / "t.png", dpi=80)
    without = trajectory_plot.plot_trajectories(state.road, traj, [np.zeros((0, 2))] * 2,
                                       tmp_path / "u.png", dpi=80)
    for path in (with_crash, without):
        assert path.stat().st_size > 1000
    red = [colour_mask(np.asarray(Image.open(p).convert("RGB")), viewer.CRASH, tol=25)
           for p in (with_crash, without)]
    # The legend shows the crash marker in both; the crash itself adds more red.
    assert red[0].sum() > red[1].sum() + 10


def _write_csv(path, columns: dict):
    names = list(columns)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for row in zip(*columns.values()):
            w.writerow(["" if isinstance(v, float) and math.isnan(v) else v for v in row])
    return path


def test_training_curves_two_seeds(tmp_path):
    steps = np.arange(1, 11) * 1000
    a = np.linspace(0.0, 9.0, 10)
    b = a + 2.0
    common = dict(iteration=np.arange(1, 11), env_steps=steps)
    f1 = _write_csv(tmp_path / "s1.csv", dict(common, episode_return=a, success_rate=a / 10,
                                               episode_cost=10 - a, feasible_state_rate=a / 20))
    f2 = _write_csv(tmp_path / "s2.csv", dict(common, episode_return=b, success_rate=b / 10,
                                               episode_cost=10 - b, feasible_state_rate=b / 20))
    out = tmp_path / "curves.png"
    res = curves.plot_training_curves([f1, f2], out)
    assert out.stat().st_size > 5000
    assert set(res) == {"episode_reward", "success_rate", "episode_cost", "feasible_rate"}
    reward = res["episode_reward"][""]
    np.testing.assert_allclose(reward["x"], steps)
    np.testing.assert_allclose(reward["mean"], a + 1.0)
    np.testing.assert_allclose(reward["low"], a)
    np.testing.assert_allclose(reward["high"], b)
    std = curves.plot_training_curves([f1, f2], out, band="std")["episode_cost"][""]
    np.testing.assert_allclose(std["high"] - std["mean"], 1.0)

    # A file without a key: skipped with a warning; the others still drawn.
    f3 = _write_csv(tmp_path / "s3.csv", dict(common, episode_return=a, success_rate=a / 10,
                                               episode_cost=10 - a))
    with pytest.warns(UserWarning, match="feasible_rate"):
        res = curves.plot_training_curves([f3], tmp_path / "partial.png")
    assert "feasible_rate" not in res and "episode_reward" in res
    assert (tmp_path / "partial.png").stat().st_size > 5000
    # Several algorithms, one colour each.
    res = curves.plot_training_curves({"lstc": [f1, f2], "ppo": [f3]}, tmp_path / "cmp.png")
    assert set(res["episode_reward"]) == {"lstc", "ppo"}
