"""Where a trained policy's episodes end and where its cost comes from.

    python -m experiments.diagnose_policy --checkpoint runs/ppo-seed0 [--episodes 200] [--maps test]
        [--policy mean|expected|sample] [--dump steps.npz]

Runs the deterministic policy (``--policy expected``: the mean executed action; ``sample``:
sampled actions) of a run folder's checkpoint on the env's test (or training) maps and prints,
over the episodes: how they end (arrival, out of road, time limit), crash steps per episode
split into vehicle and object contacts, the longest contact run, the mean speed, the share of
the cost from each source, the blocks where the exits and crashes happen, and how many exits
come within 30 m of an accident object or on the left half of the road, and where the nearest
car is on the vehicle-contact steps (ahead, behind, beside; standing or not). ``--dump`` saves
the per-step arrays for a closer look.
Only the network parameters are read from the checkpoint, so it also reads run folders of older
formats.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from envs.safedrive.blocks import BLOCK_IDS
from envs.safedrive.geometry import world_to_local
from envs.safedrive.types import road_view
from lstc_jax import checkpoint as ckpt
from lstc_jax import networks as nets_lib
from lstc_jax.env_factory import make_env
from lstc_jax.train import read_config


def load_params(directory: Path, networks, env):
    """The network parameters stored in ``directory``'s checkpoint."""
    payload = ckpt.read_payload(directory)
    template = nets_lib.init_network_params(networks, jax.random.PRNGKey(0), env.observation_size,
                                            env.action_size, jnp.float32(-0.5))
    stored = ckpt.with_entries_from(payload["state"]["params"],
                                    serialization.to_state_dict(template), ("obs_mean", "obs_std"))
    return serialization.from_state_dict(template, stored)


def rollout(networks, params, env, env_params, num_episodes: int, max_steps: int, seed: int,
            policy: str = "mean"):
    """Per-step flags of ``num_episodes`` deterministic episodes: dict of (T, N) numpy arrays."""

    def run(key):
        action_key = jax.random.fold_in(key, 1)
        states, ts = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_episodes),
                                                             env_params)

        def body(carry, t):
            states, obs, running = carry
            action = nets_lib.policy_action(networks, params, obs, policy,
                                            jax.random.fold_in(action_key, t))
            states, ts = jax.vmap(env.step, in_axes=(0, 0, None))(states, action, env_params)
            info = ts.info
            road = jax.vmap(road_view, in_axes=(None, 0))(env_params.maps, states.map_index)
            seg = states.ego.seg
            block = jnp.take_along_axis(road.block, seg[:, None], 1)[:, 0]
            kind = jnp.take_along_axis(road.block_kind, jnp.maximum(block, 0)[:, None], 1)[:, 0]
            ego_xy = jnp.stack([states.ego.kin.x, states.ego.kin.y], -1)[:, None, :]
            objects = states.objects
            box_gap = jnp.where(objects.box_valid,
                                jnp.linalg.norm(objects.box_xy - ego_xy, axis=-1), jnp.inf)
            circle_gap = jnp.where(objects.circle_valid,
                                   jnp.linalg.norm(objects.circle_xy - ego_xy, axis=-1), jnp.inf)
            width = jnp.take_along_axis(road.road_width, seg[:, None], 1)[:, 0]
            car_along, car_across, car_speed, car_to_target = jax.vmap(nearest_car)(
                states.ego.kin, states.traffic, road)
            out = dict(running=running, block_kind=kind, map_index=states.map_index,
                       object_distance=jnp.minimum(box_gap.min(-1), circle_gap.min(-1)),
                       left_half=states.ego.d < 0.5 * width,
                       lateral=states.ego.d / width,
                       curvature=jnp.take_along_axis(road.curvature, seg[:, None], 1)[:, 0], cost=ts.cost, crash_vehicle=info.crash_vehicle,
                       crash_object=info.crash_object, out_of_road=info.out_of_road,
                       arrive=info.arrive_dest, truncated=ts.truncated, speed=info.speed_kmh,
                       completion=info.route_completion, feasibility=info.feasibility,
                       car_along=car_along, car_across=car_across, car_speed=car_speed,
                       car_to_target_lane=car_to_target, steering=action[:, 0],
                       throttle=action[:, 1], obs=obs)
            return (states, ts.obs, running & ~ts.done), out

        _, out = jax.lax.scan(body, (states, ts.obs, jnp.ones(num_episodes, bool)),
                              jnp.arange(max_steps))
        return out

    return {k: np.asarray(v) for k, v in jax.jit(run)(jax.random.key(seed)).items()}


def nearest_car(kin, traffic, road):
    """The nearest traffic car's position in the ego's frame (m ahead, m to the left), its
    speed (km/h) and how far it still is from its target lane's centre (m, 0 when it keeps its
    lane); ``inf`` without one."""
    ego_xy = jnp.stack([kin.x, kin.y])
    gap = jnp.where(traffic.valid, jnp.linalg.norm(traffic.xy - ego_xy, axis=-1), jnp.inf)
    i = jnp.argmin(gap)
    along, across = world_to_local(traffic.xy[i], ego_xy, kin.heading)
    found = jnp.isfinite(gap[i])
    to_target = traffic.d[i] - (traffic.target_lane[i] + 0.5) * road.lane_width[traffic.seg[i]]
    return (jnp.where(found, along, jnp.inf), jnp.where(found, across, jnp.inf),
            jnp.where(found, traffic.speed[i] * 3.6, jnp.inf),
            jnp.where(found, to_target, jnp.inf))


def longest_run(flags: np.ndarray) -> int:
    best = cur = 0
    for f in flags:
        cur = cur + 1 if f else 0
        best = max(best, cur)
    return best


def summarise(out: dict[str, np.ndarray]) -> dict[str, float]:
    live = out["running"]
    n = live.shape[1]
    m = lambda name: (out[name] & live)  # noqa: E731
    cost = (out["cost"] * live).sum(0)
    crash_v = m("crash_vehicle").sum(0)
    crash_o = m("crash_object").sum(0)
    runs = [longest_run((out["crash_vehicle"] | out["crash_object"])[:, i] & live[:, i])
            for i in range(n)]
    ended = ~live[-1] | (m("arrive") | m("out_of_road") | m("truncated")).any(0)
    speed = (out["speed"] * live).sum() / max(live.sum(), 1)
    total = max(cost.sum(), 1e-9)
    completion = np.where(live, out["completion"], 0.0).max(0)
    exits = m("out_of_road")
    exit_kinds = out["block_kind"][exits]
    by_block = {BLOCK_IDS.get(int(k), str(int(k))): int((exit_kinds == k).sum())
                for k in np.unique(exit_kinds)}
    exit_distance = out["object_distance"][exits]
    exit_speed = out["speed"][exits]
    crash_kinds = out["block_kind"][m("crash_vehicle") | m("crash_object")]
    crash_by_block = {BLOCK_IDS.get(int(k), str(int(k))): int((crash_kinds == k).sum())
                      for k in np.unique(crash_kinds)}
    vehicle_steps = m("crash_vehicle")
    along = out["car_along"][vehicle_steps]
    across = out["car_across"][vehicle_steps]
    stood = out["speed"][vehicle_steps] < 1.0
    ahead = (along > 2.0) & (np.abs(across) < 2.0)
    behind = (along < -2.0) & (np.abs(across) < 2.0)
    vehicle_contacts = {
        "steps": int(vehicle_steps.sum()),
        "car_ahead": int(ahead.sum()), "car_behind": int(behind.sum()),
        "car_beside": int((~ahead & ~behind).sum()),
        "ego_standing": int(stood.sum()),
        "ego_standing_car_behind": int((stood & behind).sum()),
        "car_standing": int((out["car_speed"][vehicle_steps] < 1.0).sum()),
        "car_changing_lane": int((np.abs(out["car_to_target_lane"][vehicle_steps]) > 0.2).sum()),
        "traffic_car_within_6m": int((np.hypot(along, across) < 6.0).sum()),
        "accident_object_within_6m": int((out["object_distance"][vehicle_steps] < 6.0).sum()),
    }
    return {
        "episodes": n,
        "success": float(m("arrive").any(0).mean()),
        "out_of_road": float(m("out_of_road").any(0).mean()),
        "timeout": float(m("truncated").any(0).mean()),
        "unfinished": float((~ended).mean()),
        "episode_cost": float(cost.mean()),
        "vehicle_crash_steps": float(crash_v.mean()),
        "object_crash_steps": float(crash_o.mean()),
        "longest_contact_run_mean": float(np.mean(runs)),
        "longest_contact_run_max": int(np.max(runs)),
        "cost_share_vehicle": float(crash_v.sum() / total),
        "cost_share_object": float(crash_o.sum() / total),
        "cost_share_out_of_road": float(m("out_of_road").sum() / total),
        "mean_speed_kmh": float(speed),
        "route_completion": float(completion.mean()),
        "exits_by_block": by_block,
        "crash_steps_by_block": crash_by_block,
        "exits_within_30m_of_an_accident_object": int((exit_distance < 30.0).sum()),
        "exits_on_the_left_half": int(out["left_half"][exits].sum()),
        "exit_speed_kmh_mean": float(exit_speed.mean()) if exits.any() else float("nan"),
        "vehicle_contact_steps_by_geometry": vehicle_contacts,
        "feasible_state_rate": float(((out["feasibility"] == 1) & live).sum() / max(live.sum(), 1)),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.diagnose_policy")
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--maps", choices=("test", "train"), default="test")
    parser.add_argument("--env", help="env id (default: the run's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", choices=nets_lib.EVAL_POLICIES, default="mean",
                        help="the clipped mean action (as the evaluation), the mean executed "
                             "action, or actions sampled as in training")
    parser.add_argument("--dump", type=Path, help="also save the per-step arrays (npz) here")
    args = parser.parse_args(argv)
    static, _, run = read_config(args.checkpoint, any_format=True)
    spec = make_env(args.env or run.env, run.train_maps)
    networks = nets_lib.make_networks(static, spec.env.action_size)
    params = load_params(args.checkpoint, networks, spec.env)
    env_params = spec.test_params if args.maps == "test" else spec.train_params
    out = rollout(networks, params, spec.env, env_params, args.episodes, args.max_steps, args.seed,
                  policy=args.policy)
    if args.dump is not None:
        np.savez_compressed(args.dump, **out)
    print(json.dumps({"checkpoint": str(args.checkpoint), "env": spec.name, "maps": args.maps,
                      **summarise(out)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
