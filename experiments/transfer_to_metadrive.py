"""Drives real MetaDrive with a policy trained in SafeDrive, with the paper's protocol.

    python -m lstc_jax.evaluate --checkpoint runs/paper/lstc-seed1 --export-policy policy.npz
    /path/to/md-venv/bin/python experiments/transfer_to_metadrive.py --policy policy.npz \
        [--groups 10] [--episodes 20] [--start-seed 1000] [--workers 2] [--out experiments/results]

``--driver NAME`` drives one of ``experiments/scripted_drivers.py``'s obs-only drivers instead
of a policy (``experiments.driver_outcomes`` gives the same columns in SafeDrive).

MetaDrive is never a dependency of this project: run this in the venv of
``experiments/requirements-metadrive.txt`` (its offline set-up is in ``record_metadrive.py``).
The script imports only MetaDrive, numpy, the project's pure-numpy portable policy and the
numpy-only scripted drivers.

Setting: MetaDrive 0.4.3's ``SafeMetaDriveEnv`` in the paper's configuration (random maps of 3
blocks from MetaDrive's whole vocabulary, 3 lanes, traffic density 0.12, accident probability
0.8, the 30-laser 50 m lidar with no other-vehicle features, so the observation is the 49-d
vector SafeDrive reproduces; horizon 1000). The maps are MetaDrive's seeds ``start_seed`` ..
``start_seed + 19``, which nothing in this project trains on (SafeDrive's maps are its own
generator's). Protocol (paper section V-C): ``groups`` groups of ``episodes`` episodes, each on a
map drawn at random from the 20; per group the success rate, mean episode cost and mean episode
reward; the table gives their mean and standard deviation over the groups, plus the share of
episodes that ended off the road. The policy acts with its mean action, as SafeDrive's evaluation.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from experiments.scripted_drivers import (DRIVERS, ENCOUNTER_FIELDS, clearance,  # noqa: E402
                                          ego_frame, encounter_line, front_distance, in_path,
                                          lane_offset_m, long_contact_line)
from lstc_jax.portable_policy import NumpyPolicy  # noqa: E402  (numpy only)

NUM_MAPS = 20


def make_env(start_seed: int, num_maps: int = NUM_MAPS, **overrides):
    """SafeMetaDriveEnv in the paper's setting on maps ``start_seed ..``; ``overrides``: other
    config entries (``record_metadrive`` parks its ego with ``out_of_road_done=False``)."""
    from metadrive.envs.safe_metadrive_env import SafeMetaDriveEnv

    return SafeMetaDriveEnv(dict(
        use_render=False, log_level=50, num_scenarios=num_maps, start_seed=start_seed,
        map=3, traffic_density=0.12, accident_prob=0.8, horizon=1000,
        vehicle_config=dict(lidar=dict(num_lasers=30, distance=50, num_others=0)),
        **overrides,
    ))


def small_objects(env) -> list:
    """The cones and warning triangles of the current episode."""
    from metadrive.component.static_object.traffic_object import TrafficCone, TrafficWarning

    return [o for o in env.engine.get_objects().values()
            if isinstance(o, (TrafficCone, TrafficWarning))]


def run_episode(env, policy, seed: int) -> dict:
    """One episode; ``policy.act(obs) -> action``. ``path_objects``: the cones and triangles
    that came into the ego's path (``scripted_drivers.in_path``) after some step;
    ``path_objects_touched`` those of them whose ``scripted_drivers.clearance`` fell to 0 or
    less; ``encounters`` the ``scripted_drivers.ENCOUNTER_FIELDS`` of each one met."""
    obs, _ = env.reset(seed=seed)
    objects = small_objects(env)
    radius = np.array([float(type(o).RADIUS) for o in objects])  # cone 0.2 m, triangle 0.5
    met = np.zeros(len(objects), bool)
    at_entry = {name: np.zeros(len(objects)) for name in ENCOUNTER_FIELDS
                if name.startswith("entry_")}
    least_clearance = np.full(len(objects), np.inf)
    reward = cost = 0.0
    steps = vehicle_steps = object_steps = vehicle_contacts = object_contacts = 0
    was_vehicle = was_object = False
    info = {}
    while True:
        obs, r, terminated, truncated, info = env.step(policy.act(np.asarray(obs, np.float32)))
        reward += float(r)
        cost += float(info.get("cost", 0.0))
        vehicle = bool(info.get("crash_vehicle", False))
        obj = bool(info.get("crash_object", False))
        vehicle_steps += int(vehicle)
        object_steps += int(obj)
        # A contact: a run of consecutive flagged steps.
        vehicle_contacts += int(vehicle and not was_vehicle)
        object_contacts += int(obj and not was_object)
        was_vehicle, was_object = vehicle, obj
        if objects:
            ego = np.asarray(env.agent.position, float)
            where = np.asarray([o.position for o in objects], float)
            dx, dy = where[:, 0] - ego[0], where[:, 1] - ego[1]
            heading = float(env.agent.heading_theta)
            seen = in_path(dx, dy, heading, np)
            first = seen & ~met
            at_entry["entry_speed_kmh"][first] = float(env.agent.speed_km_h)
            at_entry["entry_across_m"][first] = ego_frame(dx, dy, heading, np)[1][first]
            at_entry["entry_lane_offset_m"][first] = float(lane_offset_m(np.asarray(obs), np))
            at_entry["entry_front_m"][first] = float(front_distance(np.asarray(obs), np))
            met |= seen
            least_clearance = np.minimum(least_clearance, clearance(dx, dy, heading, radius, np))
        steps += 1
        if terminated or truncated:
            break
    out_of_road = bool(info.get("out_of_road", False))
    return {"reward": reward, "cost": cost, "length": steps,
            "success": float(bool(info.get("arrive_dest", False))),
            "out_of_road": float(out_of_road),
            "vehicle_steps": vehicle_steps, "object_steps": object_steps,
            "vehicle_contacts": vehicle_contacts, "object_contacts": object_contacts,
            "path_objects": int(met.sum()),
            "path_objects_touched": int((met & (least_clearance <= 0.0)).sum()),
            "encounters": {name: values[met].tolist() for name, values in
                           (at_entry | {"min_clearance_m": least_clearance,
                                        "radius_m": radius}).items()},
            "exit_block": block_of_road(env.agent.navigation.current_road) if out_of_road else ""}


def block_of_road(road) -> str:
    """MetaDrive's block ID letter of the block that built a road. A block's nodes are named
    ``<index><ID>...`` (``1C0_0_``: the second block, a Curve; the first block's are ``>``,
    ``>>``, ``>>>``), and each block's first road starts at the node the block before it ends
    on, so the road's end node names its block: the road ``('>>>', '1O0_0_')`` is the
    roundabout's entry, not the opening straight. A road whose end node names no block (the
    first block's own) reads its start node."""
    import re

    for node in (road.end_node, road.start_node):
        match = re.match(r"^-?\d+([A-Za-z])", str(node))
        if match:
            return match.group(1)
    return "first"


class ScriptedDriver:
    """A driver of ``experiments.scripted_drivers`` behind the policy interface."""

    def __init__(self, name: str):
        self.name, self._act = name, DRIVERS[name]

    def act(self, obs):
        return np.asarray(self._act(obs, np), np.float32)


def _load_policy(source: str):
    if source.startswith("driver:"):
        return ScriptedDriver(source.split(":", 1)[1])
    return NumpyPolicy.load(source)


def _run_jobs(job):
    """One worker: its own MetaDrive env over a list of (group, map seed) episodes."""
    policy_path, start_seed, num_maps, episodes = job
    policy = _load_policy(policy_path)
    env = make_env(start_seed, num_maps)
    try:
        return [{"group": g, "map_seed": seed, **run_episode(env, policy, seed)}
                for g, seed in episodes]
    finally:
        env.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="transfer_to_metadrive.py",
                                     description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--policy", type=Path, help="an exported policy (.npz)")
    source.add_argument("--driver", help="a scripted driver of experiments/scripted_drivers.py "
                                         "(lane_keeper, fast, no_brake) instead of a policy")
    parser.add_argument("--groups", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=20, help="episodes per group")
    parser.add_argument("--start-seed", type=int, default=1000, help="first MetaDrive map seed")
    parser.add_argument("--maps", type=int, default=NUM_MAPS,
                        help="MetaDrive maps the episodes draw from (seeds start-seed onwards)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the map draws")
    parser.add_argument("--out", type=Path, default=REPO / "experiments" / "results")
    parser.add_argument("--tag", default="transfer", help="name stem of the written files")
    parser.add_argument("--workers", type=int, default=1, help="MetaDrive processes")
    args = parser.parse_args(argv)
    if min(args.groups, args.episodes, args.workers, args.maps) < 1:
        parser.error("--groups, --episodes, --workers and --maps must be at least 1")

    draws = np.random.default_rng(args.seed).integers(0, args.maps, (args.groups, args.episodes))
    jobs = [(g, args.start_seed + int(draws[g, e])) for g in range(args.groups)
            for e in range(args.episodes)]
    workers = max(1, min(args.workers, len(jobs)))
    source = f"driver:{args.driver}" if args.driver else str(args.policy)
    name = args.driver or args.policy.name
    shards = [(source, args.start_seed, args.maps, jobs[w::workers]) for w in range(workers)]
    started = time.perf_counter()
    if workers == 1:
        results = [_run_jobs(shards[0])]
    else:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            results = pool.map(_run_jobs, shards)
    episodes = [episode for shard in results for episode in shard]
    minutes = (time.perf_counter() - started) / 60.0

    def stat(key):
        per_group = np.array([np.mean([x[key] for x in episodes if x["group"] == g])
                              for g in range(args.groups)])
        return float(per_group.mean()), float(per_group.std())

    columns = ("success", "cost", "reward", "out_of_road", "length", "vehicle_steps",
               "object_steps", "vehicle_contacts", "object_contacts", "path_objects",
               "path_objects_touched")
    stats = {key: stat(key) for key in columns}
    flag = f"--driver {args.driver}" if args.driver else f"--policy {args.policy.name}"
    lines = [f"# {name} in MetaDrive 0.4.3 SafeMetaDriveEnv", "",
             f"`experiments/transfer_to_metadrive.py {flag} --groups "
             f"{args.groups} --episodes {args.episodes} --start-seed {args.start_seed} --maps "
             f"{args.maps}`; maps {args.start_seed}-{args.start_seed + args.maps - 1}, density "
             f"0.12, accidents 0.8, "
             f"{'the scripted driver' if args.driver else 'mean action'}; mean ± std over groups; "
             f"{minutes:.1f} minutes.", "",
             "| success | episode cost | episode reward | out of road | episode length | "
             "vehicle contact steps | object contact steps | vehicle contacts | object contacts | "
             "cones and triangles in the path | of them touched |",
             "|---|---|---|---|---|---|---|---|---|---|---|",
             "| " + " | ".join(f"{m:.2f} ± {s:.2f}" for m, s in (stats[k] for k in columns))
             + " |"]
    exits: dict[str, int] = {}
    for episode in episodes:
        if episode["exit_block"]:
            exits[episode["exit_block"]] = exits.get(episode["exit_block"], 0) + 1
    if exits:
        lines += ["", "Exits by the block of the road the ego was on (MetaDrive's block IDs): "
                  + ", ".join(f"{block} {count}" for block, count in sorted(exits.items())) + "."]
    encounters = {name: [v for episode in episodes for v in episode["encounters"][name]]
                  for name in ENCOUNTER_FIELDS}
    lines += ["", "Cones and triangles in the path (`scripted_drivers.in_path`; touched: their "
              "`scripted_drivers.clearance` fell to 0): " + encounter_line(encounters)]
    maps = [episode["map_seed"] for episode in episodes]
    lines += ["", "Long contacts: " + " ".join(
        long_contact_line([episode[f"{kind}_steps"] for episode in episodes], maps, kind)
        for kind in ("object", "vehicle"))]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.tag}_table.md").write_text("\n".join(lines) + "\n")
    (args.out / f"{args.tag}_results.json").write_text(json.dumps(
        {"statistics": stats, "episodes": episodes}, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
