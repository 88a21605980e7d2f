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
from envs.safedrive import traffic as tr
from envs.safedrive.geometry import boxes_overlap
from experiments.reproduce_paper import _commit

STILL_SPEED = 0.1  # m/s
LANE_CHANGE_OFFSET = 0.2  # m from the target lane's centre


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
        return state.replace(traffic=cars), (jnp.sum(overlap) // 2, cars.speed, cars.valid,
                                             jnp.sum(began))

    @jax.jit
    def run(keys):
        states, _ = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
        states = env.with_road(states, params)
        states = states.replace(traffic=states.traffic.replace(active=states.traffic.valid))
        final, out = jax.vmap(lambda s: jax.lax.scan(one_step, s, jnp.arange(steps)))(states)
        return states.traffic.valid, final.traffic, final.road, out

    return run(jax.random.split(jax.random.key(seed), num_envs))


def statistics(start_valid, final, road, out, still_steps: int, dt: float) -> dict:
    overlaps, speed, valid, began = (np.asarray(x) for x in out)  # (E, T), (E, T, K) x 2, (E, T)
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
            "overlapping_pair_steps": int(overlaps.sum()), "stopped_for_good": int(still.sum()),
            "stopped_mid_lane_change": int((still & changing).sum()),
            "moving_share": float((speed[valid] > 1.0).mean()) if valid.any() else 0.0}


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
