"""Records MetaDrive's contact response: the ego of ``SafeMetaDriveEnv`` driven into one object.

This is the reference for SafeDrive's contact model. MetaDrive is never a dependency of this
project: run the script in its own virtual environment, outside the repository::

    python3 -m venv /path/to/md-venv
    /path/to/md-venv/bin/pip install -r experiments/requirements-metadrive.txt

MetaDrive downloads its assets on first use, which fails offline. Physics-only use
(``use_render=False``) works once two stub files stand in for them, inside the venv's
``site-packages/metadrive`` folder: ``assets/version.txt`` containing ``0.4.3`` and an empty
``assets/textures/grass1/GroundGrassGreen002_COL_1K.jpg``. Then, from the repository root::

    /path/to/md-venv/bin/python experiments/record_metadrive.py            # record, print summary
    python experiments/record_metadrive.py --summary                      # summary of the saved file
    /path/to/md-venv/bin/python experiments/record_metadrive.py --lidar-probes   # lidar_probes.npz

``--summary`` only reads the saved file (numpy alone; MetaDrive is not imported).

Setting: MetaDrive 0.4.3 ``SafeMetaDriveEnv`` with its defaults (``static_traffic_object=True``,
``crash_*_done=False``, ``out_of_road_done=True``) except ``use_render=False``, a straight map of
three Straight blocks with five lanes per direction (``map="SSS"``, ``lane_num=5``, so that a
15-degree approach stays on the road), no traffic and no accidents, the 30-laser lidar. One step
is 0.1 s. The object is placed at x = 80 m on the middle lane's centre line (y = 7 m), heading
along the lane:

* ``car``: a parked ``MVehicle`` (4.6 x 1.85 m, 1200 kg) with no policy, spawned as MetaDrive's
  accident scene spawns its broken-down car (``vehicle_config`` with ``spawn_lane_index`` and
  ``spawn_longitude``; nothing ever steps it, so it only holds the small brake its reset applies);
* ``barrier``: a ``TrafficBarrier``; ``cone``: a ``TrafficCone``; both ``static`` as the accident
  scenes make them.

Approaches, each at 10, 20, 30 and 40 km/h:

* angle 0: the ego starts at rest on the middle lane far enough back, accelerates at full
  throttle, then a proportional throttle holds the speed (steering 0) until the first contact;
* angle 15: the ego is placed on the leftmost lane (y = 14 m) with heading -15 degrees (towards
  the object, from its left) and spawned moving at the target speed (``set_velocity``) on the line
  through the object's centre; the same proportional throttle holds the speed.

The first contact is the first step whose ``info`` has ``crash_vehicle`` or ``crash_object`` set.
From the next step on, for 30 steps, one of four variants: ``keep`` (the action of the contact
step again: the holding throttle keeps pushing), ``release`` (action [0, 0]), ``steer`` (full
left steering with throttle 0.3: [1.0, 0.3]) and ``push`` (full throttle, [0, 1]). An episode that terminates ends the run; the rest of its
window is padded (``valid`` False).

Saved (``--out``, one row per run, window index 10 = the contact step, window = steps from 10
before contact to 30 after; per-step values are the state after that step):

| key | shape | content |
|---|---|---|
| ``kind``, ``variant`` | (R,) str | ``car``/``barrier``/``cone``; ``keep``/``release``/``steer``/``push`` |
| ``speed_kmh``, ``angle_deg`` | (R,) | target approach speed and approach angle (ego heading vs lane) |
| ``contact_step`` | (R,) int | episode step (1-based) of the first contact |
| ``meta`` | (R,) str | one line describing the run |
| ``step`` | (W,) int | window offset from the contact step, -10..30 |
| ``valid`` | (R, W) bool | False after the episode terminated (padding) |
| ``ego_x``, ``ego_y``, ``ego_heading`` | (R, W) | ego centre (m) and heading (rad), world frame |
| ``ego_speed`` | (R, W) | ego speed (m/s, magnitude) |
| ``ego_v_long``, ``ego_v_lat`` | (R, W) | ego velocity along and across its own heading (m/s) |
| ``action`` | (R, W, 2) | action sent: [steering, throttle] |
| ``steering`` | (R, W) | ``info['steering']`` |
| ``crash_vehicle``, ``crash_object`` | (R, W) bool | ``info`` flags |
| ``cost`` | (R, W) | ``info['cost']`` |
| ``terminated``, ``out_of_road`` | (R, W) bool | the step's ``terminated`` and ``info['out_of_road']`` |
| ``obj_x``, ``obj_y``, ``obj_heading`` | (R, W) | the object's pose after the step |
| ``obj_x0``, ``obj_y0`` | (R,) | where the object was placed |
| ``ego_length``, ``ego_width``, ``obj_length``, ``obj_width`` | (R,) | MetaDrive's sizes (``LENGTH`` along the heading, ``WIDTH`` across; cone: radius) |
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "tests" / "data" / "metadrive" / "contacts.npz"

KINDS = ("car", "barrier", "cone")
SPEEDS_KMH = (10.0, 20.0, 30.0, 40.0)
ANGLES_DEG = (0.0, 15.0)
VARIANTS = ("keep", "release", "steer", "push")
BEFORE, AFTER = 10, 30
WINDOW = BEFORE + 1 + AFTER

OBJECT_X = 80.0
LANE_WIDTH = 3.5
NUM_LANES = 5
OBJECT_LANE = 2  # middle lane; lane 0 is the leftmost of the forward direction
ANGLED_START_LANE = 0

FULL_THROTTLE_ACCEL = 2.76  # m/s^2, MetaDrive's measured full-throttle acceleration
HOLD_FEEDFORWARD = 0.13  # throttle that about cancels the 0.36 m/s^2 coasting drag
HOLD_GAIN = 1.0  # throttle per m/s of speed error
MAX_STEPS = 400

FIELDS_FLOAT = ("ego_x", "ego_y", "ego_heading", "ego_speed", "ego_v_long", "ego_v_lat",
                "steering", "cost", "obj_x", "obj_y", "obj_heading")
FIELDS_BOOL = ("crash_vehicle", "crash_object", "terminated", "out_of_road")


def throttle_for(speed: float, target: float) -> float:
    if speed < target - 0.5:
        return 1.0
    return float(np.clip(HOLD_FEEDFORWARD + HOLD_GAIN * (target - speed), -1.0, 1.0))


def make_env():
    from metadrive.envs.safe_metadrive_env import SafeMetaDriveEnv

    return SafeMetaDriveEnv(dict(
        use_render=False, log_level=50,
        map_config=dict(type="block_sequence", config="SSS", lane_num=NUM_LANES),
        num_scenarios=1, start_seed=0, traffic_density=0.0, accident_prob=0.0,
        vehicle_config=dict(lidar=dict(num_lasers=30, distance=50, num_others=0)),
    ))


def lane_y(env, lane: int) -> float:
    road = env.current_map.road_network.graph[">>>"]["1S0_0_"]
    return float(road[lane].position(OBJECT_X - 50.0, 0.0)[1])


def spawn_object(env, kind: str, y: float):
    from metadrive.component.static_object.traffic_object import TrafficBarrier, TrafficCone
    from metadrive.component.vehicle.vehicle_type import MVehicle

    manager = env.engine.traffic_manager  # any manager: its objects are cleared on reset
    static = env.engine.global_config["static_traffic_object"]
    if kind == "car":
        obj = manager.spawn_object(MVehicle, vehicle_config={
            "spawn_lane_index": (">>>", "1S0_0_", OBJECT_LANE), "spawn_longitude": OBJECT_X - 50.0})
        obj.set_break_down()
        return obj, obj.LENGTH, obj.WIDTH
    if kind == "barrier":
        obj = manager.spawn_object(TrafficBarrier, position=(OBJECT_X, y), heading_theta=0.0,
                                   static=static)
        return obj, obj.WIDTH, obj.LENGTH  # its box: WIDTH along the heading, LENGTH across
    obj = manager.spawn_object(TrafficCone, position=(OBJECT_X, y), heading_theta=0.0, static=static)
    return obj, obj.RADIUS, obj.RADIUS


def run_one(env, kind: str, speed_kmh: float, angle_deg: float, variant: str) -> dict:
    env.reset(seed=0)
    ego = env.agent
    target = speed_kmh / 3.6
    y_obj = lane_y(env, OBJECT_LANE)
    if angle_deg == 0.0:
        # Room to reach the speed at full throttle plus 3 s of holding it, front bumper to object.
        run_up = target ** 2 / (2 * 2.5) + 3.0 * target + 5.0 + ego.LENGTH / 2
        ego.reset(position=(OBJECT_X - run_up, y_obj), heading=0.0)
    else:
        heading = -math.radians(angle_deg)
        dy = lane_y(env, ANGLED_START_LANE) - y_obj
        path = dy / math.sin(-heading)
        ego.reset(position=(OBJECT_X - path * math.cos(heading), y_obj + dy), heading=heading)
        ego.set_velocity([math.cos(heading), math.sin(heading)], value=target)
    obj, obj_length, obj_width = spawn_object(env, kind, y_obj)
    obj_x0, obj_y0 = (float(v) for v in obj.position)

    rows: list[dict] = []
    contact = None
    action = [0.0, 0.0]
    for t in range(1, MAX_STEPS + 1):
        if contact is None:
            action = [0.0, throttle_for(ego.speed, target)]
        elif variant == "release":
            action = [0.0, 0.0]
        elif variant == "steer":
            action = [1.0, 0.3]
        elif variant == "push":
            action = [0.0, 1.0]
        # "keep": the contact step's action stays.
        _, _, terminated, _, info = env.step(action)
        h = ego.heading_theta
        vel = np.asarray(ego.velocity, dtype=float)
        fwd = np.array([math.cos(h), math.sin(h)])
        left = np.array([-math.sin(h), math.cos(h)])
        rows.append(dict(
            ego_x=ego.position[0], ego_y=ego.position[1], ego_heading=h, ego_speed=ego.speed,
            ego_v_long=float(vel @ fwd), ego_v_lat=float(vel @ left), steering=info["steering"],
            cost=info["cost"], obj_x=obj.position[0], obj_y=obj.position[1],
            obj_heading=obj.heading_theta, crash_vehicle=info["crash_vehicle"],
            crash_object=info["crash_object"], terminated=terminated,
            out_of_road=info["out_of_road"], action=list(action)))
        if contact is None and (info["crash_vehicle"] or info["crash_object"]):
            contact = t
        if terminated or (contact is not None and t >= contact + AFTER):
            break
    if contact is None:
        raise RuntimeError(f"no contact: {kind} {speed_kmh} km/h {angle_deg} deg {variant}")
    window = rows[max(0, contact - 1 - BEFORE):]
    pad_front = BEFORE - (contact - 1 - max(0, contact - 1 - BEFORE))
    out = {}
    for name in FIELDS_FLOAT + FIELDS_BOOL:
        vals = [r[name] for r in window]
        fill = np.nan if name in FIELDS_FLOAT else False
        vals = [fill] * pad_front + vals + [fill] * (WINDOW - pad_front - len(vals))
        out[name] = np.asarray(vals, dtype=np.float32 if name in FIELDS_FLOAT else bool)
    acts = [r["action"] for r in window]
    acts = [[np.nan, np.nan]] * pad_front + acts + [[np.nan, np.nan]] * (WINDOW - pad_front - len(acts))
    out["action"] = np.asarray(acts, dtype=np.float32)
    valid = np.zeros(WINDOW, bool)
    valid[pad_front:pad_front + len(window)] = True
    out["valid"] = valid
    out.update(kind=kind, variant=variant, speed_kmh=speed_kmh, angle_deg=angle_deg,
               contact_step=contact, obj_x0=obj_x0, obj_y0=obj_y0, ego_length=ego.LENGTH,
               ego_width=ego.WIDTH, obj_length=obj_length, obj_width=obj_width,
               meta=(f"{kind} at {speed_kmh:.0f} km/h, approach {angle_deg:.0f} deg, {variant}; "
                     f"first contact at episode step {contact}; object {type(obj).__name__} at "
                     f"({obj_x0:.2f}, {obj_y0:.2f})"))
    return out


def record(out_path: Path) -> dict:
    env = make_env()
    runs = []
    try:
        for kind in KINDS:
            for speed in SPEEDS_KMH:
                for angle in ANGLES_DEG:
                    for variant in VARIANTS:
                        runs.append(run_one(env, kind, speed, angle, variant))
    finally:
        env.close()
    data = {key: np.stack([np.asarray(r[key]) for r in runs]) for key in runs[0]}
    data["step"] = np.arange(-BEFORE, AFTER + 1)
    for key in ("kind", "variant", "meta"):
        data[key] = data[key].astype(str)
    for key in ("speed_kmh", "angle_deg", "obj_x0", "obj_y0", "ego_length", "ego_width",
                "obj_length", "obj_width"):
        data[key] = data[key].astype(np.float32)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_path, **data)
    return data


# ------------------------------------------------------------------------------------------
# Analysis


def crash_flag(d, i):
    return d["crash_vehicle"][i] | d["crash_object"][i]


def run_stats(d, i) -> dict:
    c = BEFORE
    valid = d["valid"][i]
    flag = crash_flag(d, i)
    consecutive = 0
    for t in range(c, WINDOW):
        if not (valid[t] and flag[t]):
            break
        consecutive += 1
    h = d["ego_heading"][i, c]
    fwd = np.array([math.cos(h), math.sin(h)])
    rel = np.stack([d["ego_x"][i, c:] - d["ego_x"][i, c], d["ego_y"][i, c:] - d["ego_y"][i, c]], -1)
    along = rel @ fwd
    along = along[valid[c:]]
    # Backward motion: the largest drop of the along-heading position below its running maximum.
    back = float(np.max(np.maximum.accumulate(along) - along)) if along.size else 0.0
    obj_moved = np.hypot(d["obj_x"][i] - d["obj_x0"][i], d["obj_y"][i] - d["obj_y0"][i])
    last = int(np.nonzero(valid)[0][-1])
    term = d["terminated"][i][valid]
    return dict(
        v_before=float(d["ego_speed"][i, c - 1]),
        v_contact=float(d["ego_speed"][i, c]),
        v1=float(d["ego_speed"][i, c + 1]), v2=float(d["ego_speed"][i, c + 2]),
        v5=float(d["ego_speed"][i, c + 5]),
        vlong_min=float(np.nanmin(d["ego_v_long"][i, c:][valid[c:]])),
        back=back, forward=float(np.max(along)) if along.size else 0.0,
        consecutive=consecutive, total=int(np.sum(flag[c:] & valid[c:])),
        cost_total=float(np.nansum(d["cost"][i, c:])),
        obj_moved_5=float(obj_moved[c + 5]) if valid[c + 5] else float("nan"),
        obj_moved_end=float(obj_moved[last]),
        terminated=bool(term.any()),
        term_step=int(np.nonzero(d["terminated"][i])[0][0] - c) if term.any() else None,
        out_of_road=bool(d["out_of_road"][i][valid].any()),
    )


def contact_gap(d, i) -> float:
    """Centre distance along the ego heading at the first contact minus the half-lengths."""
    c = BEFORE
    h = d["ego_heading"][i, c - 1]
    dx = d["obj_x0"][i] - d["ego_x"][i, c - 1]
    dy = d["obj_y0"][i] - d["ego_y"][i, c - 1]
    along = dx * math.cos(h) + dy * math.sin(h)
    return float(along - d["ego_length"][i] / 2 - d["obj_length"][i] / 2)


def summary(d) -> str:
    index = {(str(k), float(s), float(a), str(v)): i for i, (k, s, a, v) in enumerate(
        zip(d["kind"], d["speed_kmh"], d["angle_deg"], d["variant"]))}
    variants = [v for v in VARIANTS if v in set(d["variant"].tolist())]
    tag = "/".join(v[0] for v in variants)
    lines = [
        "MetaDrive 0.4.3 contact response, 0.1 s steps; step 0 is the first step with a crash flag.",
        f"Variants after contact ({tag}): " + ", ".join(
            {"keep": "keep the contact step's action", "release": "action [0, 0]",
             "steer": "[1, 0.3] (full left, throttle 0.3)", "push": "[0, 1] (full throttle)"}[v]
            for v in variants) + ".",
        "thr: throttle of the contact step (the holding throttle, what 'keep' repeats; about 3e-5: any",
        "  throttle above 0 lifts MetaDrive's 2.0 rolling brake, so the speed holds without throttle).",
        "v-1: speed (m/s) the step before contact; v0, v+1, v+2, v+5: speed at those steps ('keep');",
        "  ratio: v+1 / v-1. p+1, p+5: speed at +1, +5 with full throttle ('push').",
        "vlong_min: lowest velocity along the ego's heading after contact, keep/release/push (< 0: bounces",
        "  back). back: largest backward travel along the contact heading after contact (m), same runs",
        "  (the steer runs are left out of both: turning away moves the car back along its old heading).",
        f"run {tag}: consecutive crash-flag steps from step 0; tot {tag}: flagged steps of the 31"
        " (cost 1 each).",
        "obj k/p: object displacement (m) at the end of the window, keep/push.",
        f"term {tag}: step after contact at which the episode terminated ('-' never); every"
        " termination here is out_of_road, never a crash.",
        "gap: centre distance along the heading the step before contact minus both half-lengths (m).",
        "",
        "| object | km/h | deg | thr | v-1 | v0 | v+1 | v+2 | v+5 | ratio | p+1 | p+5 | vlong_min | back "
        f"| run {tag} | tot {tag} | obj k/p | term {tag} | gap |",
        "|" + "---|" * 19,
    ]

    def term(x):
        return "-" if not x["terminated"] else str(x["term_step"])

    for kind in KINDS:
        for speed in SPEEDS_KMH:
            for angle in ANGLES_DEG:
                ids = {v: index.get((kind, speed, angle, v)) for v in variants}
                if any(i is None for i in ids.values()):
                    continue
                st = {v: run_stats(d, i) for v, i in ids.items()}
                k = st["keep"]
                p = st.get("push", k)
                thr = float(d["action"][ids["keep"], BEFORE, 1])
                lines.append(
                    f"| {kind} | {speed:.0f} | {angle:.0f} | {thr:.2f} | {k['v_before']:.2f} "
                    f"| {k['v_contact']:.2f} | {k['v1']:.2f} | {k['v2']:.2f} | {k['v5']:.2f} "
                    f"| {k['v1'] / k['v_before']:.2f} | {p['v1']:.2f} | {p['v5']:.2f} "
                    f"| {min(x['vlong_min'] for v, x in st.items() if v != 'steer'):.2f} "
                    f"| {max(x['back'] for v, x in st.items() if v != 'steer'):.2f} "
                    f"| {'/'.join(str(x['consecutive']) for x in st.values())} "
                    f"| {'/'.join(str(x['total']) for x in st.values())} "
                    f"| {k['obj_moved_end']:.2f}/{p['obj_moved_end']:.2f} "
                    f"| {'/'.join(term(x) for x in st.values())} | {contact_gap(d, ids['keep']):.2f} |")
    return "\n".join(lines)


#: Lidar probes: (kind, dx, dy) of one object relative to the ego's centre (ego heading 0, at
#: rest), metres; a cone 10 m ahead is placed beside it to show whether the rest stays visible.
LIDAR_PROBES = tuple(
    [("cone", dx, dy) for dx, dy in ((0.0, 0.0), (0.3, 0.0), (0.6, 0.0), (1.5, 0.0), (0.0, 0.6))]
    + [("triangle", dx, dy) for dx, dy in ((0.0, 0.0), (0.3, 0.0), (0.6, 0.0), (1.5, 0.0),
                                           (0.0, 0.6))]
    + [("barrier", dx, dy) for dx, dy in ((0.0, 0.0), (0.1, 0.5), (0.45, 0.0), (5.0, 0.0),
                                          (-0.25, -0.8))])
PROBE_CONE_AHEAD = 10.0


def record_lidar_probes(out_path: Path) -> dict:
    """Lidar readings with the ego beside or around one static object (``LIDAR_PROBES``): how
    MetaDrive's lidar treats an object that contains the ray origin. Saved keys (P probes):
    ``kind`` (P,) str; ``ego_xy`` (P, 2), ``ego_heading`` (P,); ``obj_xy`` (P, 2) and
    ``obj_heading`` (P,); ``cone_xy`` (P, 2), the cone 10 m ahead; ``lidar`` (P, 30) the
    normalised readings (``obs[19:49]``) after one step with action 0; ``crash_object`` (P,)."""
    from metadrive.component.static_object.traffic_object import (TrafficBarrier, TrafficCone,
                                                                  TrafficWarning)

    classes = {"cone": TrafficCone, "triangle": TrafficWarning, "barrier": TrafficBarrier}
    env = make_env()
    rows = []
    try:
        for kind, dx, dy in LIDAR_PROBES:
            env.reset(seed=0)
            ego = env.agent
            y = lane_y(env, OBJECT_LANE)
            ego.reset(position=(OBJECT_X, y), heading=0.0)
            static = env.engine.global_config["static_traffic_object"]
            spawn = env.engine.traffic_manager.spawn_object
            obj = spawn(classes[kind], position=(OBJECT_X + dx, y + dy), heading_theta=0.0,
                        static=static)
            cone = spawn(TrafficCone, position=(OBJECT_X + PROBE_CONE_AHEAD, y), heading_theta=0.0,
                         static=static)
            obs, _, _, _, info = env.step([0.0, 0.0])
            rows.append(dict(kind=kind, ego_xy=np.asarray(ego.position, float),
                             ego_heading=float(ego.heading_theta),
                             obj_xy=np.asarray(obj.position, float),
                             obj_heading=float(obj.heading_theta),
                             cone_xy=np.asarray(cone.position, float),
                             lidar=np.asarray(obs[19:49], np.float32),
                             crash_object=bool(info["crash_object"])))
    finally:
        env.close()
    data = {key: np.stack([np.asarray(r[key]) for r in rows]) for key in rows[0]}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_path, **data)
    return data


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help="npz to write (or to read with --summary); default %(default)s")
    parser.add_argument("--summary", action="store_true",
                        help="only print the analysis of an existing --out file (no MetaDrive)")
    parser.add_argument("--lidar-probes", action="store_true",
                        help="record the lidar probes instead (default out: lidar_probes.npz)")
    args = parser.parse_args(argv)
    if args.lidar_probes:
        out = args.out if args.out != DEFAULT_OUT else DEFAULT_OUT.with_name("lidar_probes.npz")
        data = record_lidar_probes(out)
        for i, kind in enumerate(data["kind"]):
            rel = data["obj_xy"][i] - data["ego_xy"][i]
            hits = {j: round(float(v) * 50, 2) for j, v in enumerate(data["lidar"][i]) if v < 0.999}
            print(f"{kind:8s} at ({rel[0]:+.2f}, {rel[1]:+.2f}) m, contact "
                  f"{bool(data['crash_object'][i])}: rays hit (m) {hits}")
        print(f"wrote {out}")
        return
    if args.summary:
        with np.load(args.out) as f:
            data = {k: f[k] for k in f.files}
    else:
        data = record(args.out)
        print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB, {len(data['kind'])} runs)")
    print(summary(data))


if __name__ == "__main__":
    main()
