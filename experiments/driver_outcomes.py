"""Outcome statistics of the obs-only scripted drivers in SafeDrive, beside MetaDrive's.

    python -m experiments.driver_outcomes --drivers lane_keeper fast no_brake
    /path/to/md-venv/bin/python experiments/transfer_to_metadrive.py --driver lane_keeper \
        --tag drivers_metadrive_lane_keeper

Each driver (``experiments.scripted_drivers``, the same code MetaDrive's loop runs with numpy)
drives ``groups x episodes`` episodes on SafeDrive-v1's unseen test maps, one env per episode
from its own reset, for at most 1000 steps, as the paper's protocol does for a policy. Per group:
success rate, episode cost, out-of-road rate, and the cost steps spent in contact with vehicles
and with objects; the table gives mean ± std over groups. Writes
``OUT/drivers_safedrive_table.md`` (command and commit) and a JSON file beside it. The same
drivers in MetaDrive: ``experiments/transfer_to_metadrive.py --driver NAME``, which writes the
same columns.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.scripted_drivers import (DRIVERS, ENCOUNTER_FIELDS, LONG_CONTACT_STEPS,
                                         clearance, ego_frame, encounter_line, front_distance,
                                         in_path, lane_offset_m, long_contact_line)

COLUMNS = ("success", "cost", "out_of_road", "vehicle_steps", "object_steps", "length",
           "vehicle_contacts", "object_contacts", "path_objects", "path_objects_touched")


def run_driver(env, params, driver, num_episodes: int, max_steps: int, seed: int) -> dict:
    """Per-episode arrays (num_episodes,) of every ``COLUMNS`` entry, ``map`` (the index of the
    episode's map in the bank), and ``exit_kind``: the
    block kind (``envs.safedrive.blocks``) of the segment where the episode left the road, -1
    where it did not. ``path_objects``: the cones and triangles that came into the ego's path
    (``scripted_drivers.in_path``) after some step of the episode, ``path_objects_touched``
    those of them whose ``scripted_drivers.clearance`` fell to 0 or less. ``encounters``: the
    ``scripted_drivers.ENCOUNTER_FIELDS`` of each object met, flat over the episodes."""
    from envs.safedrive.types import road_view

    def block_kind(state):
        road = road_view(params.maps, state.map_index)
        return road.block_kind[jnp.maximum(road.block[state.ego.seg], 0)]

    @jax.jit
    def rollout(keys):
        states, ts = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
        zeros = jnp.zeros(num_episodes)
        no_contact = jnp.zeros(num_episodes, bool)
        per_object = jnp.zeros(states.objects.circle_valid.shape)
        met0 = {"met": per_object > 0.0, "entry_speed_kmh": per_object,
                "entry_across_m": per_object, "entry_lane_offset_m": per_object,
                "entry_front_m": per_object, "min_clearance_m": per_object + jnp.inf}
        carry0 = (states, ts.obs, jnp.ones(num_episodes, bool), (no_contact, no_contact),
                  {k: zeros for k in COLUMNS if not k.startswith("path_objects")}
                  | {"exit_kind": jnp.full(num_episodes, -1)}, met0)

        def body(carry, _):
            state, obs, alive, (was_vehicle, was_object), acc, met = carry
            state, ts = jax.vmap(env.step, in_axes=(0, 0, None))(state, driver(obs, jnp), params)
            live = alive.astype(jnp.float32)
            info = ts.info
            done = ts.terminated | ts.truncated
            # A contact: a run of consecutive flagged steps.
            began_vehicle = info.crash_vehicle & ~was_vehicle
            began_object = info.crash_object & ~was_object
            acc = {
                "success": acc["success"] + live * info.arrive_dest,
                "cost": acc["cost"] + live * ts.cost,
                "out_of_road": acc["out_of_road"] + live * info.out_of_road,
                "vehicle_steps": acc["vehicle_steps"] + live * info.crash_vehicle,
                "object_steps": acc["object_steps"] + live * info.crash_object,
                "length": acc["length"] + live,
                "vehicle_contacts": acc["vehicle_contacts"] + live * began_vehicle,
                "object_contacts": acc["object_contacts"] + live * began_object,
                "exit_kind": jnp.where(alive & info.out_of_road, jax.vmap(block_kind)(state),
                                       acc["exit_kind"]),
            }
            kin, objects = state.ego.kin, state.objects
            dx = objects.circle_xy[..., 0] - kin.x[:, None]
            dy = objects.circle_xy[..., 1] - kin.y[:, None]
            heading = kin.heading[:, None]
            seen = in_path(dx, dy, heading, jnp) & objects.circle_valid & alive[:, None]
            first = seen & ~met["met"]
            gap = clearance(dx, dy, heading, objects.circle_radius, jnp)
            at_entry = {"entry_speed_kmh": kin.speed[:, None] * 3.6,
                        "entry_across_m": ego_frame(dx, dy, heading, jnp)[1],
                        "entry_lane_offset_m": lane_offset_m(ts.obs, jnp)[:, None],
                        "entry_front_m": front_distance(ts.obs, jnp)[:, None]}
            least = jnp.where(alive[:, None], jnp.minimum(met["min_clearance_m"], gap),
                              met["min_clearance_m"])
            met = ({name: jnp.where(first, value, met[name]) for name, value in at_entry.items()}
                   | {"met": met["met"] | seen, "min_clearance_m": least})
            flags = (info.crash_vehicle, info.crash_object)
            return (state, ts.obs, alive & ~done, flags, acc, met), None

        (_, _, _, _, acc, met), _ = jax.lax.scan(body, carry0, None, length=max_steps)
        touched = met["met"] & (met["min_clearance_m"] <= 0.0)
        return (acc | {"map": states.map_index,
                       "path_objects": jnp.sum(met["met"], axis=-1).astype(jnp.float32),
                       "path_objects_touched": jnp.sum(touched, axis=-1).astype(jnp.float32)},
                met | {"radius_m": jnp.broadcast_to(states.objects.circle_radius,
                                                    met["met"].shape)})

    keys = jax.random.split(jax.random.key(seed), num_episodes)
    columns, met = jax.tree.map(np.asarray, rollout(keys))
    encounters = {name: met[name][met["met"]].tolist() for name in ENCOUNTER_FIELDS}
    return columns | {"encounters": encounters}


def group_statistics(per_episode: dict, groups: int) -> dict:
    """(mean, std) over groups of each column's per-group mean."""
    out = {}
    for key, values in per_episode.items():
        per_group = np.asarray(values, float).reshape(groups, -1).mean(axis=1)
        out[key] = (float(per_group.mean()), float(per_group.std()))
    return out


def table_row(name: str, stats: dict) -> str:
    return f"| {name} | " + " | ".join(f"{stats[k][0]:.2f} ± {stats[k][1]:.2f}"
                                       for k in COLUMNS) + " |"


TABLE_HEADER = ("| driver | success | episode cost | out of road | vehicle contact steps | "
                "object contact steps | episode length | vehicle contacts | object contacts | "
                "cones and triangles in the path | of them touched |\n"
                "|---|---|---|---|---|---|---|---|---|---|---|")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.driver_outcomes",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--drivers", nargs="+", default=list(DRIVERS), choices=list(DRIVERS))
    parser.add_argument("--env", default="SafeDrive-v1")
    parser.add_argument("--groups", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=20, help="episodes per group")
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--maps", type=int, default=20,
                        help="unseen test maps the episodes draw from (seeds 1100 onwards)")
    parser.add_argument("--stray-lines", action="store_true",
                        help="end episodes on MetaDrive's misplaced ramp lines, as MetaDrive "
                             "does (EnvConfig.stray_lines)")
    parser.add_argument("--brake-onset", action="store_true",
                        help="with MetaDrive's brake-onset transient (EnvConfig.brake_onset, "
                             "as SafeDrive-BrakeOnset-v1 has; not the default)")
    parser.add_argument("--out", type=Path, default=Path("experiments/results"))
    args = parser.parse_args(argv)
    if min(args.groups, args.episodes, args.max_steps, args.maps) < 1:
        parser.error("--groups, --episodes, --max-steps and --maps must be at least 1")
    import envs
    from experiments.reproduce_paper import _commit

    env = envs.make(args.env, stray_lines=args.stray_lines, brake_onset=args.brake_onset,
                    num_test_maps=args.maps)
    started = time.perf_counter()
    from envs.safedrive.blocks import BLOCK_IDS

    results, exits, encounters, long_contacts, episode_steps = {}, {}, {}, {}, {}
    params = env.test_params
    for name in args.drivers:
        per_episode = run_driver(env, params, DRIVERS[name],
                                 args.groups * args.episodes, args.max_steps, args.seed)
        exit_kind = per_episode.pop("exit_kind")
        encounters[name] = per_episode.pop("encounters")
        maps = per_episode.pop("map")
        long_contacts[name] = {kind: long_contact_line(per_episode[f"{kind}_steps"], maps, kind)
                               for kind in ("object", "vehicle")}
        episode_steps[name] = {"map": maps.tolist(),
                               **{k: per_episode[k].tolist()
                                  for k in ("object_steps", "vehicle_steps", "cost")}}
        results[name] = group_statistics(per_episode, args.groups)
        exits[name] = {BLOCK_IDS[int(k)]: int((exit_kind == k).sum())
                       for k in np.unique(exit_kind[exit_kind >= 0])}
    command = "python -m experiments.driver_outcomes " + " ".join(
        argv if argv is not None else sys.argv[1:])
    lines = [f"# Scripted drivers in {args.env}"
             f"{' with stray ramp lines' if args.stray_lines else ''}"
             f"{', with the brake-onset transient' if args.brake_onset else ''} (unseen test maps)",
             "",
             f"`{command.strip()}` at commit `{_commit()}`; {args.groups} groups x "
             f"{args.episodes} episodes, mean ± std over groups; "
             f"{(time.perf_counter() - started) / 60:.1f} minutes.", "", TABLE_HEADER]
    lines += [table_row(name, stats) for name, stats in results.items()]
    lines += ["", "Exits by the block the ego left the road on (SafeDrive's block IDs: S straight, "
              "C curve, r / R in- / out-ramp, O roundabout, X / T intersections):"]
    lines += [f"- {name}: " + (", ".join(f"{b} {n}" for b, n in sorted(exits[name].items()))
                               or "none") for name in args.drivers]
    lines += ["", "Cones and triangles in the path (`scripted_drivers.in_path`; touched: their "
              "`scripted_drivers.clearance` fell to 0):"]
    lines += [f"- {name}: {encounter_line(encounters[name])}" for name in args.drivers]
    lines += ["", f"Long contacts (at least {LONG_CONTACT_STEPS} steps in one episode):"]
    lines += [f"- {name}: {long_contacts[name]['object']} {long_contacts[name]['vehicle']}"
              for name in args.drivers]
    args.out.mkdir(parents=True, exist_ok=True)
    stem = ("drivers_safedrive" + (f"_{args.maps}maps" if args.maps != 20 else "")
            + ("_stray_lines" if args.stray_lines else "")
            + ("_brake_onset" if args.brake_onset else ""))
    (args.out / f"{stem}_table.md").write_text("\n".join(lines) + "\n")
    (args.out / f"{stem}_results.json").write_text(
        json.dumps({"statistics": results, "exits_by_block": exits, "encounters": encounters,
                    "episodes": episode_steps}, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
