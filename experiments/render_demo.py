"""Viewer demo: a rendered frame, a short GIF and a trajectory figure of SafeDrive.

    python -m experiments.render_demo --out DIR

Writes, and prints the paths of:
  * ``frame_map.png``: the whole map of a reset state, north up (traffic parked, accident scenes);
  * ``frame_ego.png``: the ego view at the rollout step whose lidar sees the most;
  * ``rollout.gif``: ``--steps`` steps of the scripted lane keeper (``route_following_action`` at
    ``--speed`` m/s), ego view, real time (10 fps);
  * ``trajectories.png``: ``--episodes`` episodes of the lane keeper on the same map at speeds
    from 7 to 12 m/s, one point per step, crashes marked.

Accidents are on every eligible block (``accident_prob=1``) so the pictures show them; the
lane keeper never changes lanes, so it runs into whatever blocks its lane. CPU only, about a
minute (mostly compiling).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.safedrive import media, trajectory_plot, viewer
from envs.safedrive.controllers import route_following_action


def pick_scene(env, params, seed: int, candidates: int = 16):
    """Key and reset state of the first of ``candidates`` resets holding both a cone taper and
    a broken-down car or barrier (else the one with the most objects)."""
    keys = jax.random.split(jax.random.key(seed), candidates)
    states, _ = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    objects = viewer.to_numpy(states.objects)
    cones = objects.circle_valid.sum(axis=1)
    boxes = objects.box_valid.sum(axis=1)
    good = np.flatnonzero((cones >= 12) & (boxes >= 1))
    i = int(good[0]) if good.size else int(np.argmax(cones + 12 * boxes))
    return keys[i], env.with_road(viewer.pull_env(states, i), params)


def trajectory_episodes(env, params, map_index: int, episodes: int, steps: int, seed: int):
    """Ego positions and crash positions of ``episodes`` lane-keeper episodes on one map."""
    one_map = params.replace(maps=jax.tree_util.tree_map(
        lambda x: x[map_index:map_index + 1], params.maps))
    speeds = jnp.linspace(7.0, 12.0, episodes)

    def run(key, speed):
        state, _ = env.reset(key, one_map)

        def body(st, _):
            st, ts = env.step(st, route_following_action(st, one_map, speed), one_map)
            event = ts.info.crash_vehicle | ts.info.crash_object | ts.info.out_of_road
            xy = jnp.stack([st.ego.kin.x, st.ego.kin.y])
            return st, (xy, event, ts.terminated | ts.truncated)

        _, out = jax.lax.scan(body, state, None, length=steps)
        start = jnp.stack([state.ego.kin.x, state.ego.kin.y])
        return start, out

    keys = jax.random.split(jax.random.key(seed + 1), episodes)
    start, (xy, event, done) = jax.jit(jax.vmap(run))(keys, speeds)
    start, xy, event, done = (np.asarray(a) for a in (start, xy, event, done))
    trajectories, crashes = [], []
    for b in range(episodes):
        end = int(np.argmax(done[b])) + 1 if done[b].any() else steps
        trajectories.append(np.concatenate([start[b][None], xy[b, :end]]))
        crashes.append(xy[b, :end][trajectory_plot.event_onsets(event[b, :end])])
    return trajectories, crashes, np.asarray(speeds)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("render_demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=150, help="GIF length, env steps")
    parser.add_argument("--speed", type=float, default=8.0, help="lane keeper speed, m/s")
    parser.add_argument("--size", type=int, default=400, help="GIF frame size, pixels")
    parser.add_argument("--episodes", type=int, default=6, help="episodes in the trajectory plot")
    parser.add_argument("--episode-steps", type=int, default=700)
    args = parser.parse_args(argv)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    tick = time.perf_counter()

    env = envs.make("SafeDrive-v0")
    params = env.make_params(accident_prob=1.0)
    key, state = pick_scene(env, params, args.seed)
    written = [media.save_png(viewer.render_state(state, (720, 720), "map", hud=True),
                               out / "frame_map.png")]

    states, tss = viewer.rollout(env, params, key, steps=args.steps, target_speed=args.speed)
    lidar = viewer.lidar_from_obs(tss.obs)
    frames = viewer.render_frames(states, (args.size, args.size), "ego", lidar=lidar,
                                  lidar_range=float(params.lidar_range))
    written.append(media.save_gif(frames, out / "rollout.gif", fps=10))
    best = int(np.argmax((lidar < 1.0).sum(axis=1)))
    written.append(media.save_png(
        viewer.render_state(viewer.pull_env(states, best), (512, 512), "ego", lidar=lidar[best],
                            hud=True), out / "frame_ego.png"))

    map_index = int(state.map_index)
    trajectories, crashes, speeds = trajectory_episodes(env, params, map_index, args.episodes,
                                                        args.episode_steps, args.seed)
    written.append(trajectory_plot.plot_trajectories(
        state.road, trajectories, crashes, out / "trajectories.png",
        title=f"lane keeper at {speeds.min():.0f}-{speeds.max():.0f} m/s, training map "
              f"{map_index}, {args.episodes} episodes"))

    for path in written:
        print(path)
    print(f"{len(frames)} GIF frames; {time.perf_counter() - tick:.1f} s")


if __name__ == "__main__":
    main()
