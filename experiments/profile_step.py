"""Where one SafeDrive step's time goes: each stage compiled and timed on its own.

    python -m experiments.profile_step                       # SafeDrive-v1, 4096 envs
    python -m experiments.profile_step --env SafeDrive-v0 --num-envs 1024 --json

States come from a short random-action rollout (traffic triggered, some contacts). Each stage
of ``SafeDriveEnv.step`` is ``jit(vmap(stage))`` over the batch, fed the arrays the full step
would feed it, and timed as the best of ``--repeats`` calls (compile excluded). The stages run
apart, so their sum exceeds the fused step a little (each stage reads its inputs from memory and
re-gathers the map); the full step and the auto-reset refresh are timed too. Prints a Markdown
table (or one JSON object with ``--json``).
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp


def _best(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


def rolled_out_batch(env, params, num_envs: int):
    """The ``AutoResetBatch`` state of ``num_envs`` envs after 60 steps of random actions
    (throttle 0.6), so traffic is triggered and some contacts happen (``.env``: the env states)."""
    import envs

    batch = envs.AutoResetBatch(env, num_envs)
    bstate, _ = jax.jit(batch.reset)(jax.random.key(0), params)

    def warm(bs, key):
        def body(bs, k):
            a = jax.random.uniform(k, (num_envs, 2), minval=-1.0, maxval=1.0).at[:, 1].set(0.6)
            return batch.step(bs, a, params)[0], None
        return jax.lax.scan(body, bs, jax.random.split(key, 60))[0]

    return jax.jit(warm)(bstate, jax.random.key(1))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.profile_step")
    parser.add_argument("--env", default="SafeDrive-v1")
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    import envs
    from envs.safedrive import contacts, dynamics, feasibility, observation, traffic
    from envs.safedrive.road import localize, world_to_frenet
    from envs.safedrive.types import road_view

    env = envs.make(args.env)
    p = env.default_params
    B = args.num_envs
    batch = envs.AutoResetBatch(env, B)
    bstate = rolled_out_batch(env, p, B)
    states = bstate.env
    actions = jnp.tile(jnp.array([0.0, 0.6]), (B, 1))
    c = env.config

    def stage_dynamics(st, a):
        return dynamics.step_vehicle(st.ego.kin, a, st.ego.spec, p.dynamics)

    def stage_localise(st, a):
        road = road_view(p.maps, st.map_index)
        xy = jnp.stack([st.ego.kin.x, st.ego.kin.y])
        fr = world_to_frenet(road, xy)
        nxt = road.route[jnp.minimum(st.ego.route_pos + 1, road.route_length - 1)]
        return localize(road, xy, jnp.stack([st.ego.seg, nxt]), frenet=fr), fr

    def stage_traffic(st, a):
        road = road_view(p.maps, st.map_index)
        xy = jnp.stack([st.ego.kin.x, st.ego.kin.y])
        fr = world_to_frenet(road, xy)
        e = st.ego
        ego = traffic.EgoOnRoad(route_pos=e.route_pos, seg=e.seg, s=e.s, d=e.d, frenet=fr,
                                speed=e.kin.speed, length=e.spec.length, width=e.spec.width)
        return traffic.step_traffic(st.traffic, st.objects, road, ego, p.traffic_speed_kmh,
                                    p.dynamics, st.step, junctions=c.junctions)

    def stage_collisions(st, a):
        return contacts.detect(st.ego.kin, st.ego.spec, st.traffic, st.objects)

    def stage_lidar(st, a):
        xy = jnp.stack([st.ego.kin.x, st.ego.kin.y])
        boxes = observation.all_boxes(st.traffic, st.objects)
        return observation.lidar_features(xy, st.ego.kin.heading, boxes, st.objects,
                                          c.num_lidar_rays, p.lidar_range)

    def stage_ttc(st, a):
        o = st.objects
        return feasibility.min_ttc(observation.ego_box(st.ego), observation.all_boxes(st.traffic, o),
                                   o, p.lidar_range)

    def stage_observation(st, a):
        road = road_view(p.maps, st.map_index)
        e = st.ego
        xy = jnp.stack([e.kin.x, e.kin.y])
        return (observation.ego_features(road, e.seg, e.s, e.d, e.kin.heading, e.kin.speed,
                                         e.last_action, e.prev_heading),
                observation.navigation_features(road, e.route_pos, xy, e.kin.heading))

    def stage_reset(st, a):
        return env.reset(st.key, p)

    stages = {"dynamics": stage_dynamics, "localisation": stage_localise,
              "traffic (IDM, lane changes, junctions)": stage_traffic,
              "collisions": stage_collisions, "lidar": stage_lidar,
              "TTC / feasibility": stage_ttc, "observation (ego, navigation)": stage_observation}
    rows = {}
    for name, fn in stages.items():
        rows[name] = _best(jax.jit(jax.vmap(fn)), (states, actions), args.repeats)
    rows["reset (one per env)"] = _best(jax.jit(jax.vmap(stage_reset)), (states, actions),
                                        args.repeats)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None)))
    rows["full env step (fused)"] = _best(step, (states, actions, p), args.repeats)
    batch_step = jax.jit(batch.step)
    rows["auto-reset batch step (step + refresh)"] = _best(batch_step, (bstate, actions, p),
                                                          args.repeats)
    stale = bstate.replace(next_ready=jnp.zeros_like(bstate.next_ready))
    rows[f"refresh with every cache stale ({batch.large_slots} resets)"] = _best(
        jax.jit(batch.refresh), (stale, p), args.repeats)
    if args.json:
        print(json.dumps({"env": args.env, "num_envs": B, "backend": jax.default_backend(),
                          "ms": {k: round(1000 * v, 3) for k, v in rows.items()}}))
    else:
        full = rows["full env step (fused)"]
        print(f"| stage ({args.env}, {B} envs) | ms per batch step | share of the fused step |")
        print("|---|---|---|")
        for name, seconds in rows.items():
            print(f"| {name} | {1000 * seconds:.2f} | {seconds / full:.0%} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
