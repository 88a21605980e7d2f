"""Records MetaDrive's behaviour for SafeDrive to be checked against: the ego of
``SafeMetaDriveEnv`` driven into one object (the default), the lidar around static objects
(``--lidar-probes``), traffic driving alone and IDM follow gaps (``--traffic``), the continuous
lines of ramp blocks (``--ramp-lines``), full brakes (``--brakes``), and the braking lane keeper
driven into a cone taper (``--cone-taper``). Each mode writes one file of ``tests/data/metadrive``
(its README says what each holds).

The contact recording is the reference for SafeDrive's contact model. MetaDrive is never a dependency of this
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
    /path/to/md-venv/bin/python experiments/record_metadrive.py --traffic        # traffic.npz
    python experiments/record_metadrive.py --traffic --summary                # its statistics
    /path/to/md-venv/bin/python experiments/record_metadrive.py --ramp-lines     # ramp_lines.npz
    /path/to/md-venv/bin/python experiments/record_metadrive.py --brake-creep    # prints a table
    /path/to/md-venv/bin/python experiments/record_metadrive.py --brakes         # brakes.npz
    /path/to/md-venv/bin/python experiments/record_metadrive.py --cone-taper     # cone_taper.npz
    /path/to/md-venv/bin/python experiments/record_metadrive.py --cone-taper-brakes
                                                                       # cone_taper_brakes.npz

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
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: make experiments.* importable
    sys.path.insert(0, str(REPO))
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


def make_env(blocks: str = "SSS", lanes: int = NUM_LANES, vehicle_model: str | None = None,
             **overrides):
    """The probe env: a block sequence of ``lanes`` lanes, no traffic, no accidents, the
    30-laser lidar; ``vehicle_model`` a MetaDrive car class for the ego, ``overrides`` other
    config entries."""
    from metadrive.envs.safe_metadrive_env import SafeMetaDriveEnv

    vehicle = dict(lidar=dict(num_lasers=30, distance=50, num_others=0))
    if vehicle_model is not None:
        vehicle["vehicle_model"] = vehicle_model
    return SafeMetaDriveEnv(dict(
        use_render=False, log_level=50,
        map_config=dict(type="block_sequence", config=blocks, lane_num=lanes),
        num_scenarios=1, start_seed=0, traffic_density=0.0, accident_prob=0.0,
        vehicle_config=vehicle, **overrides,
    ))


def first_block_lane(env, lane: int):
    """Lane ``lane`` (0: leftmost) of the probe map's first Straight block."""
    return env.current_map.road_network.graph[">>>"]["1S0_0_"][lane]


def lane_y(env, lane: int) -> float:
    return float(first_block_lane(env, lane).position(OBJECT_X - 50.0, 0.0)[1])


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


#: Traffic recordings: MetaDrive's maps in the paper's setting, every block's cars started at
#: once, the ego parked far off the map (as ``experiments.traffic_stats`` does in SafeDrive).
TRAFFIC_START_SEED, TRAFFIC_MAPS, TRAFFIC_STEPS = 1000, 40, 1000
STILL_SPEED, STILL_STEPS, MOVING_SPEED = 0.1, 200, 1.0  # m/s, steps, m/s (traffic_stats' own)
#: Follow runs: a single-lane straight road, a leader ahead of a follower that starts at rest
#: FOLLOW_START_GAP m behind it (centre to centre); the leader cruises at each of these IDM
#: target speeds (km/h), or stands (0: a parked car that nothing steps).
FOLLOW_LEADER_KMH = (0.0, 10.0, 15.0, 20.0)
FOLLOW_START_GAP, FOLLOW_STEPS, FOLLOW_TAIL = 60.0, 500, 100


def make_paper_env(start_seed: int, num_maps: int):
    """``transfer_to_metadrive.make_env`` (the paper's setting), with the ego free to stand off
    the road (``out_of_road_done=False``)."""
    from experiments.transfer_to_metadrive import make_env as make_transfer_env

    return make_transfer_env(start_seed, num_maps, out_of_road_done=False)


def _start_every_block(env) -> None:
    """Trigger mode keeps a block's cars parked until the ego reaches it: start them all."""
    manager = env.engine.traffic_manager
    while manager.block_triggered_vehicles:
        block = manager.block_triggered_vehicles.pop()
        manager._traffic_vehicles += list(manager.get_objects(block.vehicles).values())


def record_traffic(start_seed: int = TRAFFIC_START_SEED, num_maps: int = TRAFFIC_MAPS,
                   steps: int = TRAFFIC_STEPS) -> dict:
    """Per traffic car (C cars over all maps): ``map_seed`` (C,) int; ``steps_present``,
    ``steps_moving`` (over MOVING_SPEED) (C,) int; ``moving_speed_sum`` (C,) m/s summed over the
    moving steps; ``driven_m`` (C,) m; ``lane_changes`` (C,) int, the steps on which the car's
    lane index changed within one road; ``left_map`` (C,) bool, removed at the map's end;
    ``stopped_for_good`` (C,) bool, still present and under STILL_SPEED for the last
    STILL_STEPS steps."""
    env = make_paper_env(start_seed, num_maps)
    rows = []
    try:
        for seed in range(start_seed, start_seed + num_maps):
            env.reset(seed=seed)
            _start_every_block(env)
            env.agent.set_position((-2000.0, -2000.0))
            cars = {v.name: dict(map_seed=seed, steps_present=0, steps_moving=0,
                                 moving_speed_sum=0.0, driven_m=0.0, lane_changes=0,
                                 left_map=False, recent=[], lane=None)
                    for v in env.engine.traffic_manager._traffic_vehicles}
            for _ in range(steps):
                env.step([0.0, 0.0])
                present = {v.name: v for v in env.engine.traffic_manager._traffic_vehicles}
                for name, c in cars.items():
                    v = present.get(name)
                    if v is None:
                        c["left_map"] = c["left_map"] or c["steps_present"] > 0
                        continue
                    speed = float(v.speed)
                    c["steps_present"] += 1
                    c["driven_m"] += speed * 0.1
                    if speed > MOVING_SPEED:
                        c["steps_moving"] += 1
                        c["moving_speed_sum"] += speed
                    lane = tuple(v.lane_index)
                    if c["lane"] is not None and lane[:2] == c["lane"][:2] and lane[2] != c["lane"][2]:
                        c["lane_changes"] += 1
                    c["lane"] = lane
                    c["recent"] = (c["recent"] + [speed])[-STILL_STEPS:]
            for name, c in cars.items():
                still = (name in {v.name for v in env.engine.traffic_manager._traffic_vehicles}
                         and len(c["recent"]) == STILL_STEPS and max(c["recent"]) < STILL_SPEED)
                rows.append(dict(map_seed=seed, steps_present=c["steps_present"],
                                 steps_moving=c["steps_moving"],
                                 moving_speed_sum=c["moving_speed_sum"], driven_m=c["driven_m"],
                                 lane_changes=c["lane_changes"], left_map=c["left_map"],
                                 stopped_for_good=still))
            print(f"map {seed}: {len(cars)} cars", flush=True)
    finally:
        env.close()
    return {key: np.asarray([r[key] for r in rows]) for key in rows[0]}


def record_follow(leader_kmh=FOLLOW_LEADER_KMH, steps: int = FOLLOW_STEPS) -> dict:
    """A follower driven by MetaDrive's ``IDMPolicy`` behind one leader on a single-lane straight
    road, the ego parked off the map. Per leader speed L: ``leader_kmh`` (L,);
    ``gap`` (L, T) centre distance leader - follower along the road (m); ``follower_speed``,
    ``leader_speed`` (L, T) m/s."""
    from metadrive.component.vehicle.vehicle_type import DefaultVehicle
    from metadrive.policy.idm_policy import IDMPolicy

    env = make_env("S" * 10, 1, out_of_road_done=False)
    out = dict(leader_kmh=np.asarray(leader_kmh, np.float32), gap=[], follower_speed=[],
               leader_speed=[])
    try:
        for kmh in leader_kmh:
            env.reset(seed=0)
            env.agent.set_position((-2000.0, -2000.0))
            manager = env.engine.traffic_manager
            lane = (">>>", "1S0_0_", 0)

            def spawn(longitude):
                return manager.spawn_object(DefaultVehicle, vehicle_config={
                    "spawn_lane_index": lane, "spawn_longitude": longitude,
                    "enable_reverse": False})

            follower = spawn(5.0)
            leader = spawn(5.0 + FOLLOW_START_GAP)
            manager.add_policy(follower.id, IDMPolicy, follower, 0)
            manager._traffic_vehicles.append(follower)
            if kmh > 0:
                slow = type("SlowIDM", (IDMPolicy,), {"NORMAL_SPEED": float(kmh)})
                manager.add_policy(leader.id, slow, leader, 1)
                manager._traffic_vehicles.append(leader)
            gap, fs, ls = [], [], []
            for _ in range(steps):
                env.step([0.0, 0.0])
                gap.append(float(leader.position[0] - follower.position[0]))
                fs.append(float(follower.speed))
                ls.append(float(leader.speed))
            out["gap"].append(gap)
            out["follower_speed"].append(fs)
            out["leader_speed"].append(ls)
            print(f"leader {kmh:.0f} km/h: steady gap {np.mean(gap[-FOLLOW_TAIL:]):.2f} m", flush=True)
    finally:
        env.close()
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


#: Ramp lines: MetaDrive's maps in the paper's setting scanned for in-ramp ("r") and out-ramp
#: ("R") blocks.
RAMP_START_SEED, RAMP_MAPS = 1000, 300


def record_ramp_lines(start_seed: int = RAMP_START_SEED, num_maps: int = RAMP_MAPS) -> dict:
    """The continuous lines Bullet holds for every ramp block of MetaDrive's maps, with the pose
    the block starts from. Per ramp block (B): ``map_seed`` (B,) int; ``block_id`` (B,) str
    (``r`` / ``R``); ``start_xy`` (B, 2) m and ``start_heading`` (B,) rad, the end of the
    previous block's rightmost lane (MetaDrive's ``positive_basic_lane``); ``lane_width``,
    ``lanes`` (B,); ``length``, ``extension_length`` (B,) m, the block's sampled parameters;
    ``lines`` (B, N, 2, 2) m the end points of each continuous-line body of the block (a box
    ``LANE_LINE_WIDTH / 2`` wide), NaN padded; ``line_count`` (B,) int."""
    from metadrive.component.pg_space import Parameter

    env = make_paper_env(start_seed, num_maps)
    blocks = []
    try:
        for seed in range(start_seed, start_seed + num_maps):
            env.reset(seed=seed)
            for blk in env.current_map.blocks:
                if blk.ID not in ("r", "R"):
                    continue
                basic = blk.positive_basic_lane
                end = np.asarray(basic.position(basic.length, 0.0), float)
                segments = []
                for child in blk.lane_line_node_path.getChildren():
                    if "SOLID" not in child.node().getName():
                        continue
                    pos, h = child.getPos(), math.radians(child.getH())
                    half = child.node().getShape(0).getHalfExtentsWithMargin()[0]
                    u = np.array([math.cos(h), math.sin(h)]) * half
                    c = np.array([pos[0], pos[1]])
                    segments.append([c - u, c + u])
                config = blk.get_config()
                blocks.append(dict(
                    map_seed=seed, block_id=blk.ID, start_xy=end,
                    start_heading=float(basic.heading_theta_at(basic.length)),
                    lane_width=float(blk.lane_width), lanes=int(blk.positive_lane_num),
                    length=float(config[Parameter.length]),
                    extension_length=float(config[Parameter.extension_length]),
                    lines=np.asarray(segments, float)))
    finally:
        env.close()
    width = max(len(b["lines"]) for b in blocks)
    lines = np.full((len(blocks), width, 2, 2), np.nan)
    for i, b in enumerate(blocks):
        lines[i, :len(b["lines"])] = b["lines"]
    out = {key: np.asarray([b[key] for b in blocks]) for key in
           ("map_seed", "block_id", "start_xy", "start_heading", "lane_width", "lanes", "length",
            "extension_length")}
    out["block_id"] = out["block_id"].astype(str)
    out["lines"] = lines.astype(np.float32)
    out["line_count"] = np.asarray([len(b["lines"]) for b in blocks])
    return out


#: Brake-creep probe: the throttle held at rest after a stop, and the steps it is held.
CREEP_THROTTLES, CREEP_STEPS = (-1.0, -0.6, -0.3, -0.15, -0.05, 0.0), 360


def probe_brake_creep(throttles=CREEP_THROTTLES, steps: int = CREEP_STEPS) -> dict:
    """How far MetaDrive's ego creeps while it holds a throttle <= 0 at rest: from rest it
    accelerates at full throttle to 10 km/h, brakes fully to under 0.3 m/s, then holds each
    throttle for ``steps`` steps. Returns {throttle: mean backward travel per step (m) after the
    first 20 held steps}."""
    env = make_env()
    out = {}
    try:
        for throttle in throttles:
            env.reset(seed=0)
            ego = env.agent
            ego.reset(position=(30.0, lane_y(env, OBJECT_LANE)), heading=0.0)
            phase, xs = 0, []
            while len(xs) < steps:
                if phase == 0:
                    action, phase = [0.0, 1.0], int(ego.speed > 10.0 / 3.6)
                elif phase == 1:
                    action, phase = [0.0, -1.0], 1 + int(ego.speed < 0.3)
                else:
                    action = [0.0, throttle]
                env.step(action)
                if phase == 2:
                    xs.append(float(ego.position[0]))
            out[throttle] = (xs[20] - xs[-1]) / (len(xs) - 21)
    finally:
        env.close()
    return out


#: Brake runs: MetaDrive's default car and its four traffic classes (``vehicle_model``), each
#: braked with these per-wheel brake forces (N*s, ``max_brake_force``) at full brake from
#: BRAKE_FROM_KMH.
BRAKE_CARS = ("default", "s", "m", "l", "xl")
BRAKE_FORCES = (10.0, 25.0, 45.0, 60.0, 90.0, 130.0, 180.0)
BRAKE_FROM_KMH, BRAKE_STEPS = 40.0, 60


def record_brakes() -> dict:
    """Deceleration under a full brake of an ego of each class of BRAKE_CARS with each brake
    force of BRAKE_FORCES (set in the car's config after the reset; MetaDrive reads it on every
    step): the ego cruises at BRAKE_FROM_KMH, then brakes with action [0, -1] for at most
    BRAKE_STEPS steps (until under 1 m/s). Per run (R): ``model`` (R,) str; ``mass``,
    ``wheel_friction``, ``brake_force`` (R,); ``speed`` (R, BRAKE_STEPS + 1) m/s from the step
    the brake starts on, NaN after it stops."""
    rows = []
    for model in BRAKE_CARS:
        for force in BRAKE_FORCES:
            env = make_env(vehicle_model=model)
            try:
                env.reset(seed=0)
                ego = env.agent
                ego.config["max_brake_force"] = force
                target = BRAKE_FROM_KMH / 3.6
                for t in range(400):
                    env.step([0.0, throttle_for(ego.speed, target)])
                    if t > 80 and abs(ego.speed - target) < 0.3:
                        break
                speed = [float(ego.speed)]
                while len(speed) <= BRAKE_STEPS and speed[-1] > 1.0:
                    env.step([0.0, -1.0])
                    speed.append(float(ego.speed))
                speed += [np.nan] * (BRAKE_STEPS + 1 - len(speed))
                rows.append(dict(model=model, mass=float(ego.MASS),
                                 wheel_friction=float(ego.config["wheel_friction"]),
                                 brake_force=force, speed=np.asarray(speed)))
                print(f"{model} mass {ego.MASS} friction {ego.config['wheel_friction']} brake "
                      f"{force:.0f}: {10 * (speed[1] - speed[3]) / 2:.2f} m/s^2", flush=True)
            finally:
                env.close()
    out = {key: np.asarray([r[key] for r in rows], np.float32) for key in rows[0] if key != "model"}
    out["model"] = np.asarray([r["model"] for r in rows]).astype(str)
    return out


#: Cone taper: the layout of MetaDrive's prohibit scene (``TrafficObjectManager.prohibit_scene``:
#: 12 cones 2 m apart along the lane, each 1 m further across, from the outer
#: edge line to 1.25 m past the lane centre, six in a row there, and back) on the rightmost lane of
#: a straight three-lane road. The lane keeper starts at rest TAPER_EGO_LON m along that lane; the
#: taper's middle lies TAPER_CENTRE + phase further on, one run per phase of TAPER_PHASES.
TAPER_LANES, TAPER_EGO_LON, TAPER_CENTRE, TAPER_STEPS = 3, 5.0, 70.0, 400
TAPER_PHASES = tuple(round(0.2 * i, 1) for i in range(20))
TAPER_CONE_ALONG = tuple(2.0 * k for k in range(-6, 6))  # m from the taper's middle
TAPER_CONE_ACROSS = tuple(1.75 - lat for lat in (0, 1, 2, 3, 3, 3, 3, 3, 3, 2, 1, 0))  # m, + outwards


def record_cone_taper(brake_force: float | None = None) -> dict:
    """MetaDrive's ego (the seed-0 car; with ``brake_force``, that car with its
    ``max_brake_force`` set to it, N*s) driven by ``scripted_drivers.lane_keeper`` into the cone
    taper, one run per phase. Per run (P) and step (T = TAPER_STEPS): ``speed`` (P, T) m/s,
    ``along`` (P, T) m along the lane from the start, ``throttle`` (P, T), ``crash_object``
    (P, T) bool, ``terminated`` (P,) bool; ``phase`` (P,); ``cone_along`` (P, 12) m from the
    ego's start, ``cone_across`` (12,) m from the lane centre, + towards the outer edge;
    ``brake_force`` () N*s of the ego."""
    from metadrive.component.static_object.traffic_object import TrafficCone

    from experiments.scripted_drivers import lane_keeper

    env = make_env("SSSS", lanes=TAPER_LANES)
    rows = []
    try:
        for phase in TAPER_PHASES:
            env.reset(seed=0)
            lane = first_block_lane(env, TAPER_LANES - 1)
            ego = env.agent
            if brake_force is not None:
                ego.config["max_brake_force"] = brake_force  # read on every step
            cone_along = [TAPER_CENTRE + phase + a for a in TAPER_CONE_ALONG]
            for along, across in zip(cone_along, TAPER_CONE_ACROSS):
                # MetaDrive's lateral coordinate grows towards the rightmost lane's outer edge.
                x, y = lane.position(along, across)
                env.engine.traffic_manager.spawn_object(
                    TrafficCone, position=(float(x), float(y)), static=True,
                    heading_theta=float(lane.heading_theta_at(along)))
            x, y = lane.position(TAPER_EGO_LON, 0.0)
            ego.reset(position=(float(x), float(y)), heading=float(lane.heading_theta_at(TAPER_EGO_LON)))
            obs, *_ = env.step([0.0, 0.0])
            run = dict(speed=[], along=[], throttle=[], crash_object=[])
            terminated = False
            for _ in range(TAPER_STEPS):
                action = lane_keeper(obs[None], np)[0]
                obs, _, terminated, _, info = env.step(action)
                run["speed"].append(float(ego.speed))
                run["along"].append(float(lane.local_coordinates(ego.position)[0]) - TAPER_EGO_LON)
                run["throttle"].append(float(action[1]))
                run["crash_object"].append(bool(info["crash_object"]))
                if terminated:
                    break
            pad = TAPER_STEPS - len(run["speed"])
            rows.append({k: np.asarray(v + [v[-1]] * pad) for k, v in run.items()}
                        | dict(terminated=terminated,
                               cone_along=np.asarray(cone_along) - TAPER_EGO_LON))
            print(f"phase {phase:.1f}: {int(np.sum(run['crash_object']))} contact steps, "
                  f"stopped {run['along'][-1]:.2f} m on", flush=True)
        brake_force = float(env.agent.config["max_brake_force"])
    finally:
        env.close()
    out = {key: np.stack([r[key] for r in rows]) for key in rows[0]}
    out = {k: v.astype(bool) if v.dtype == bool else v.astype(np.float32) for k, v in out.items()}
    out.update(phase=np.asarray(TAPER_PHASES, np.float32),
               cone_across=np.asarray(TAPER_CONE_ACROSS, np.float32),
               brake_force=np.float32(brake_force))
    return out


#: The brake forces of ``record_cone_taper_brakes`` (N*s): MetaDrive draws the ego's from
#: U(80, 180) per seed, and the seed-0 car of ``cone_taper.npz`` has 89.46, near the weak end.
TAPER_BRAKE_FORCES = (110.0, 130.0, 155.0, 180.0)


def record_cone_taper_brakes() -> dict:
    """``record_cone_taper`` once per brake force of TAPER_BRAKE_FORCES (F): every per-run array
    gains a leading (F,) axis, and ``brake_force`` is (F,)."""
    runs = [record_cone_taper(force) for force in TAPER_BRAKE_FORCES]
    out = {key: np.stack([r[key] for r in runs]) for key in runs[0]
           if key not in ("phase", "cone_across")}
    return out | {"phase": runs[0]["phase"], "cone_across": runs[0]["cone_across"]}


#: Steering at speed: (name, cruise speed m/s, steering amplitude, lateral start offset m).
#: ``doublet``: +amplitude for DOUBLET_STEPS steps, -amplitude for as many, then 0;
#: ``lane_keep``: the fast scripted driver's lane keeping from the offset, once at speed.
STEER_RUNS = (("doublet_0.08_at_10ms", 10.0, 0.08, 0.0), ("doublet_0.05_at_15ms", 15.0, 0.05, 0.0),
              ("doublet_0.03_at_20ms", 20.0, 0.03, 0.0), ("lane_keep_1m_at_17ms", 60 / 3.6, 0.0, 1.0))
DOUBLET_STEPS, STEER_HOLD_STEPS, STEER_AFTER_STEPS = 10, 10, 40


def record_steer_traces() -> dict:
    """Ego traces in the layout of ``metadrive_ego_traces.npz`` (``<name>/pos`` (T + 1, 2),
    ``/heading``, ``/speed`` (T + 1,), ``/action`` (T, 2); from rest) that steer at 10-20 m/s,
    where the vendored traces stop at 10 m/s: from rest on the middle lane of a straight
    five-lane road (its centre, or ``offset`` m to the right of it, heading along the lane) at
    full throttle up to the speed, held for 1 s, then the run's steering while the speed is held,
    for STEER_AFTER_STEPS steps. Leaving the road does not end these runs."""
    from experiments.scripted_drivers import fast

    env = make_env("SSSSSS", out_of_road_done=False, on_continuous_line_done=False)
    out = {}
    try:
        for name, speed, amplitude, offset in STEER_RUNS:
            env.reset(seed=0)
            ego = env.agent
            lane = first_block_lane(env, OBJECT_LANE)
            x, y = lane.position(5.0, offset)
            ego.reset(position=(float(x), float(y)), heading=float(lane.heading_theta_at(5.0)))
            obs, *_ = env.step([0.0, 0.0])
            pos, heading, speeds, actions = [list(ego.position)], [ego.heading_theta], [ego.speed], []
            cruising = None  # the step the speed was reached on
            steps_after_cruise = STEER_HOLD_STEPS + STEER_AFTER_STEPS
            while cruising is None or len(actions) < cruising + steps_after_cruise:
                if cruising is None and ego.speed >= speed - 0.3:
                    cruising = len(actions)
                throttle = 1.0 if cruising is None else throttle_for(ego.speed, speed)
                steer = 0.0
                k = -1 if cruising is None else len(actions) - cruising - STEER_HOLD_STEPS
                if k >= 0 and amplitude:
                    steer = amplitude if k < DOUBLET_STEPS else (
                        -amplitude if k < 2 * DOUBLET_STEPS else 0.0)
                elif k >= 0:
                    steer = float(fast(obs[None], np)[0, 0])
                action = [steer, throttle]
                obs, *_ = env.step(action)
                actions.append(action)
                pos.append(list(ego.position))
                heading.append(ego.heading_theta)
                speeds.append(ego.speed)
            out.update({f"{name}/pos": np.asarray(pos, np.float64),
                        f"{name}/heading": np.asarray(heading, np.float64),
                        f"{name}/speed": np.asarray(speeds, np.float64),
                        f"{name}/action": np.asarray(actions, np.float64)})
            print(f"{name}: {len(actions)} steps, lateral travel "
                  f"{np.ptp(np.asarray(pos)[:, 1]):.2f} m, peak heading "
                  f"{np.max(np.abs(heading)):.3f} rad", flush=True)
    finally:
        env.close()
    return out


def traffic_summary(d) -> dict:
    """The statistics ``experiments.traffic_stats`` reports, from per-car records."""
    moving_steps = d["steps_moving"].sum()
    follow = {f"steady_gap_m_leader_{k:.0f}kmh": float(np.mean(g[-FOLLOW_TAIL:]))
              for k, g in zip(d["leader_kmh"], d["gap"])}
    return dict(
        cars=int(d["steps_present"].size), left_map=int(d["left_map"].sum()),
        stopped_for_good=int(d["stopped_for_good"].sum()),
        moving_share=float(moving_steps / max(d["steps_present"].sum(), 1)),
        moving_speed_kmh=float(d["moving_speed_sum"].sum() / max(moving_steps, 1) * 3.6),
        lane_changes_per_100m=float(d["lane_changes"].sum() / max(d["driven_m"].sum(), 1e-9) * 100),
        **follow)


def _save(out: Path, data: dict) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **data)
    print(f"wrote {out}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help="npz to write (or to read with --summary); default %(default)s")
    parser.add_argument("--summary", action="store_true",
                        help="only print the analysis of an existing --out file (no MetaDrive)")
    parser.add_argument("--lidar-probes", action="store_true",
                        help="record the lidar probes instead (default out: lidar_probes.npz)")
    parser.add_argument("--traffic", action="store_true",
                        help="record traffic statistics and IDM follow gaps instead (default out: "
                             "traffic.npz); with --summary, print that file's statistics")
    parser.add_argument("--ramp-lines", action="store_true",
                        help="record the continuous lines of MetaDrive's ramp blocks instead "
                             "(default out: ramp_lines.npz)")
    parser.add_argument("--brake-creep", action="store_true",
                        help="print how far the ego creeps back at rest under each brake")
    parser.add_argument("--brakes", action="store_true",
                        help="record full-brake decelerations by mass, friction and brake force "
                             "instead (default out: brakes.npz)")
    parser.add_argument("--cone-taper", action="store_true",
                        help="record the lane keeper driving into MetaDrive's cone taper instead "
                             "(default out: cone_taper.npz)")
    parser.add_argument("--cone-taper-brakes", action="store_true",
                        help="the same with the ego's brake force set to each of "
                             "TAPER_BRAKE_FORCES (default out: cone_taper_brakes.npz)")
    parser.add_argument("--steer-traces", action="store_true",
                        help="record steering traces at 10-20 m/s instead (default out: "
                             "steer_traces.npz)")
    args = parser.parse_args(argv)
    # Modes that record one file and print only where it went: flag -> (default file, recorder).
    simple_modes = {"steer_traces": ("steer_traces.npz", record_steer_traces),
                    "cone_taper": ("cone_taper.npz", record_cone_taper),
                    "cone_taper_brakes": ("cone_taper_brakes.npz", record_cone_taper_brakes),
                    "brakes": ("brakes.npz", record_brakes)}
    for flag, (default_name, recorder) in simple_modes.items():
        if getattr(args, flag):
            out = args.out if args.out != DEFAULT_OUT else DEFAULT_OUT.with_name(default_name)
            _save(out, recorder())
            return
    if args.brake_creep:
        for throttle, back in probe_brake_creep().items():
            print(f"throttle {throttle:+.2f} held at rest: {1000 * back:+.2f} mm per step backwards")
        return
    if args.ramp_lines:
        out = args.out if args.out != DEFAULT_OUT else DEFAULT_OUT.with_name("ramp_lines.npz")
        data = record_ramp_lines()
        _save(out, data)
        print(f"{len(data['block_id'])} ramp blocks ({int((data['block_id'] == 'r').sum())} "
              f"in-ramps)")
        return
    if args.traffic:
        out = args.out if args.out != DEFAULT_OUT else DEFAULT_OUT.with_name("traffic.npz")
        if args.summary:
            with np.load(out) as f:
                data = {k: f[k] for k in f.files}
        else:
            data = {**record_traffic(), **record_follow()}
            _save(out, data)
        for key, value in traffic_summary(data).items():
            print(f"{key}: {value:.3f}" if isinstance(value, float) else f"{key}: {value}")
        return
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
