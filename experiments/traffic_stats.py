"""Traffic on its own: how many cars drive, leave the map, overlap, or stop for good.

``python -m experiments.traffic_stats`` resets a batch of envs, parks the ego far off the map,
starts every block's cars at once and steps the traffic alone for ``--steps`` control steps.
Per env id it reports the cars there were, those that left the map, the pair-steps in which two
cars overlap (separating-axis test), the cars that stopped for good (still on the map and under
0.1 m/s for the last ``--still-steps`` steps, and of them those half-way through a lane change),
the mean speed of moving cars and the lane changes begun per 100 m driven (all cars together). The table goes to ``experiments/results/traffic_stats.md``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.safedrive import dynamics
from envs.safedrive import traffic as tr
from envs.safedrive.geometry import boxes_overlap
from envs.safedrive.road import frenet_to_world, single_segment_road
from experiments.reproduce_paper import _commit

STILL_SPEED = 0.1  # m/s
LANE_CHANGE_OFFSET = 0.2  # m from the target lane's centre


def _lane_of(cars, road):
    """(K,) int32 lane index holding each car's centre (lane 0 at the reference line)."""
    return jnp.floor(cars.d / road.lane_width[cars.seg]).astype(jnp.int32)


def rollout(env, params, num_envs: int, steps: int, seed: int):
    """Traffic-only rollout: per step (T, E) overlap counts, and the final (E, K) traffic."""

    def one_step(state, t):
        cars = tr.step_traffic(state.traffic, state.objects, state.road,
                               tr.absent_ego(state.road), params.traffic_speed_kmh,
                               params.dynamics, t, junctions=env.config.junctions)
        overlap = boxes_overlap(cars.xy[:, None], cars.heading[:, None],
                                cars.spec.length[:, None], cars.spec.width[:, None],
                                cars.xy[None], cars.heading[None], cars.spec.length[None],
                                cars.spec.width[None])
        overlap = (overlap & cars.valid[:, None] & cars.valid[None]
                   & ~jnp.eye(cars.xy.shape[0], dtype=bool))
        # A lane change starts where the periodic decision counter is reset to 0.
        began = cars.valid & (cars.lane_change_phase == 0) & (state.traffic.lane_change_phase > 0)
        # What MetaDrive's recording counts: the lane a car's centre is in changes on one road.
        crossed = (cars.valid & state.traffic.valid & (cars.seg == state.traffic.seg)
                   & (_lane_of(cars, state.road) != _lane_of(state.traffic, state.road)))
        return state.replace(traffic=cars), (jnp.sum(overlap) // 2, cars.speed, cars.valid,
                                             jnp.sum(began), jnp.sum(crossed))

    @jax.jit
    def run(keys):
        states, _ = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
        states = env.with_road(states, params)
        states = states.replace(traffic=states.traffic.replace(active=states.traffic.valid))
        final, out = jax.vmap(lambda s: jax.lax.scan(one_step, s, jnp.arange(steps)))(states)
        return states.traffic.valid, final.traffic, final.road, out

    return run(jax.random.split(jax.random.key(seed), num_envs))


def statistics(start_valid, final, road, out, still_steps: int, dt: float) -> dict:
    # (E, T), (E, T, K), (E, T, K), (E, T), (E, T)
    overlaps, speed, valid, began, crossed = (np.asarray(x) for x in out)
    cars = int(np.asarray(start_valid).sum())
    on_map = np.asarray(final.valid)
    still = on_map & (speed[:, -still_steps:] < STILL_SPEED).all(axis=1)
    width = np.take_along_axis(np.asarray(road.lane_width), np.asarray(final.seg), axis=1)
    to_target = np.asarray(final.d) - (np.asarray(final.target_lane) + 0.5) * width
    changing = np.abs(to_target) > LANE_CHANGE_OFFSET
    moving = valid & (speed > 1.0)
    driven_m = float((speed * valid).sum() * dt)
    return {"cars": cars, "left_the_map": int(cars - on_map.sum()),
            "moving_speed_kmh": float(speed[moving].mean() * 3.6) if moving.any() else 0.0,
            "lane_changes_per_100m": float(began.sum() / max(driven_m, 1e-9) * 100.0),
            "lane_crossings_per_100m": float(crossed.sum() / max(driven_m, 1e-9) * 100.0),
            "overlapping_pair_steps": int(overlaps.sum()), "stopped_for_good": int(still.sum()),
            "stopped_mid_lane_change": int((still & changing).sum()),
            "moving_share": float((speed[valid] > 1.0).mean()) if valid.any() else 0.0}


#: Follow runs, as ``record_metadrive.record_follow`` records them in MetaDrive: one lane, a
#: follower starting at rest FOLLOW_START_GAP m (centre to centre) behind a leader that cruises
#: at each IDM target speed (km/h) or stands (0: a parked car).
FOLLOW_LEADER_KMH = (0.0, 10.0, 15.0, 20.0)
FOLLOW_START_GAP, FOLLOW_STEPS, FOLLOW_TAIL = 60.0, 500, 100


def follow_gaps(leader_kmh=FOLLOW_LEADER_KMH, steps: int = FOLLOW_STEPS) -> dict:
    """SafeDrive's IDM follower behind one leader on a single-lane straight road, the ego absent.
    Both cars are MetaDrive's default car (``dynamics.ego_spec``), as in the recording. Returns
    ``leader_kmh`` (L,), ``gap`` (L, T) m centre to centre along the lane, ``follower_speed``,
    ``leader_speed`` (L, T) m/s."""
    env = envs.make("SafeDrive-v0")
    params = env.make_params(accident_prob=0.0)
    objects = env.reset(jax.random.key(0), params)[0].objects  # no accident scene: all invalid
    road = single_segment_road(0.0, 0.0, 0.0, 5000.0, 0.0, lanes=1)
    seg = jnp.zeros(2, jnp.int32)
    s0 = jnp.array([5.0, 5.0 + FOLLOW_START_GAP])
    d0 = jnp.full(2, 0.5 * float(road.lane_width[0]))
    xy, heading = frenet_to_world(road, seg, s0, d0)
    ego = tr.absent_ego(road)

    @jax.jit
    def run(leader_target_kmh):
        cars = tr.TrafficState(
            seg=seg, s=s0, d=d0, target_lane=jnp.zeros(2, jnp.int32), speed=jnp.zeros(2),
            heading=heading, xy=xy, spec=dynamics.ego_spec((2,)), block=jnp.zeros(2, jnp.int32),
            active=jnp.array([True, leader_target_kmh > 0.0]), valid=jnp.ones(2, bool),
            lane_change_phase=jnp.zeros(2, jnp.int32), route_seed=jnp.zeros(2, jnp.uint32),
            segs_done=jnp.zeros(2, jnp.int32), pushed_by_ego=jnp.zeros(2, bool))
        target = jnp.stack([params.traffic_speed_kmh, leader_target_kmh])

        def one_step(c, t):
            c = tr.step_traffic(c, objects, road, ego, target, params.dynamics, t,
                                branching=False)
            return c, (c.s[1] - c.s[0], c.speed[0], c.speed[1])

        return jax.lax.scan(one_step, cars, jnp.arange(steps))[1]

    out = [run(jnp.float32(k)) for k in leader_kmh]
    gap, follower, leader = (np.stack([np.asarray(o[i]) for o in out]) for i in range(3))
    return {"leader_kmh": np.asarray(leader_kmh, np.float32), "gap": gap,
            "follower_speed": follower, "leader_speed": leader}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.traffic_stats",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+",
                        default=["SafeDrive-v1", "SafeDrive-Roundabout-v0",
                                 "SafeDrive-Intersection-v0", "SafeDrive-InRamp-v0"])
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--still-steps", type=int, default=200)
    parser.add_argument("--density", type=float, default=0.12)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--out", type=Path, default=Path("experiments/results/traffic_stats.md"))
    args = parser.parse_args(argv)
    if not 1 <= args.still_steps <= args.steps:
        parser.error(f"--still-steps must be in [1, --steps={args.steps}], got {args.still_steps}")
    rows = []
    for name in args.envs:
        env = envs.make(name)
        params = env.make_params(traffic_density=args.density, accident_prob=0.8)
        stats = statistics(*rollout(env, params, args.num_envs, args.steps, args.seed),
                           args.still_steps, float(params.dynamics.dt))
        rows.append((name, stats))
        print(name, stats, file=sys.stderr)
    command = "python -m experiments.traffic_stats " + " ".join(
        argv if argv is not None else sys.argv[1:])
    lines = [f"# Traffic alone ({args.num_envs} envs x {args.steps} steps, density "
             f"{args.density}, accidents 0.8)", "",
             f"`{command.strip()}` at commit `{_commit()}`. Every block's cars start at once, "
             f"the ego is parked off the map. *Stopped for good*: on the map and under "
             f"{STILL_SPEED} m/s for the last {args.still_steps} steps.", "",
             "| env | cars | left the map | overlapping pair-steps | stopped for good | of them "
             "mid lane change | steps moving (> 1 m/s) | speed when moving (km/h) | lane changes "
             "begun per 100 m driven |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, s in rows:
        lines.append(f"| {name} | {s['cars']} | {s['left_the_map']} | "
                     f"{s['overlapping_pair_steps']} | {s['stopped_for_good']} | "
                     f"{s['stopped_mid_lane_change']} | {s['moving_share']:.2f} | "
                     f"{s['moving_speed_kmh']:.1f} | {s['lane_changes_per_100m']:.3f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
