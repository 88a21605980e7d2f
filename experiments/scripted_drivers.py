"""Scripted drivers that read only the 49-d observation, written once for both simulators.

Each driver is a function ``act(obs, xp) -> action``: ``obs`` (..., 49) in MetaDrive's
``LidarStateObservation`` layout (``envs.safedrive.observation``), ``xp`` the array module
(``numpy`` in MetaDrive's loop, ``jax.numpy`` inside SafeDrive's jitted rollout), the action
``[steering, throttle]`` in [-1, 1] (positive steering turns left). This module imports nothing
else, so MetaDrive's own venv can load it.

Drivers (``DRIVERS``):
  lane_keeper   keeps its lane centre at 30 km/h and brakes for what the front lidar rays see;
  fast          the same lane keeping at 60 km/h, braking only when nearly touching;
  no_brake      lane keeping at 30 km/h that never brakes (it runs into what is ahead).
"""
from __future__ import annotations

LANE_OFFSET, HEADING, SPEED, LIDAR = 8, 2, 3, 19
LANE_NORM, SPEED_NORM, LIDAR_RANGE = 4.5, 81.0, 50.0
#: lidar rays within about 18 degrees of straight ahead (ray i points at heading + 12 i deg)
FRONT_RAYS = (28, 29, 0, 1, 2)


def lane_offset_m(obs, xp):
    """Metres from the lane centre, positive to the right."""
    return (2.0 * obs[..., LANE_OFFSET] - 1.0) * LANE_NORM / 2.0


def heading_error(obs, xp):
    """Radians between the car's heading and its lane's, positive when heading to the right."""
    return xp.arcsin(xp.clip(2.0 * obs[..., HEADING] - 1.0, -1.0, 1.0))


def speed_kmh(obs, xp):
    return obs[..., SPEED] * SPEED_NORM - 1.0


def front_distance(obs, xp):
    """Metres to the nearest thing the front rays hit (50 when they hit nothing)."""
    rays = xp.stack([obs[..., LIDAR + i] for i in FRONT_RAYS], axis=-1)
    return xp.min(rays, axis=-1) * LIDAR_RANGE


def _lane_keeping(obs, xp, target_kmh, stop_m, slow_m):
    steer = xp.clip(0.3 * lane_offset_m(obs, xp) + 2.0 * heading_error(obs, xp), -1.0, 1.0)
    speed = speed_kmh(obs, xp)
    throttle = xp.clip((target_kmh - speed) / 10.0, -1.0, 1.0)
    gap = front_distance(obs, xp)
    # Slow down linearly between slow_m and stop_m ahead, brake fully inside stop_m.
    allowed = xp.clip((gap - stop_m) / max(slow_m - stop_m, 1e-3), 0.0, 1.0) * target_kmh
    throttle = xp.minimum(throttle, xp.clip((allowed - speed) / 5.0, -1.0, 1.0))
    return xp.stack([steer, throttle], axis=-1)


def lane_keeper(obs, xp):
    return _lane_keeping(obs, xp, 30.0, stop_m=6.0, slow_m=20.0)


def fast(obs, xp):
    return _lane_keeping(obs, xp, 60.0, stop_m=3.0, slow_m=4.0)


def no_brake(obs, xp):
    return _lane_keeping(obs, xp, 30.0, stop_m=-2.0, slow_m=-1.0)


DRIVERS = {"lane_keeper": lane_keeper, "fast": fast, "no_brake": no_brake}


#: A cone or warning triangle is "in the path" when it comes within ``PATH_AHEAD_M`` metres ahead
#: of the ego's centre and ``PATH_HALF_WIDTH_M`` of its centre line (the car is 1.85 m wide), in
#: the ego's own frame: the drivers' ``path_objects`` column, in both simulators.
PATH_AHEAD_M, PATH_HALF_WIDTH_M = 10.0, 1.0
#: Half the length and width of MetaDrive's default ego car (4.515 x 1.852 m), SafeDrive's too.
EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M = 4.515 / 2.0, 1.852 / 2.0


def ego_frame(dx, dy, heading, xp):
    """World offsets ``dx, dy`` (m) from the ego's centre as (ahead, across) in the frame of an
    ego heading ``heading`` (rad; across positive to the left); shapes broadcast."""
    ahead = dx * xp.cos(heading) + dy * xp.sin(heading)
    across = -dx * xp.sin(heading) + dy * xp.cos(heading)
    return ahead, across


def in_path(dx, dy, heading, xp):
    """Whether objects at world offsets ``dx, dy`` (m) from the ego's centre lie in the path of
    an ego heading ``heading`` (rad); shapes broadcast."""
    ahead, across = ego_frame(dx, dy, heading, xp)
    return (ahead > 0.0) & (ahead <= PATH_AHEAD_M) & (xp.abs(across) <= PATH_HALF_WIDTH_M)


def clearance(dx, dy, heading, radius, xp):
    """Metres between a disc of ``radius`` centred at world offsets ``dx, dy`` from the ego's
    centre and the ego's body (its ``EGO_HALF_LENGTH_M`` x ``EGO_HALF_WIDTH_M`` rectangle,
    heading ``heading``): the gap where they are apart, 0 or less where they touch (the same
    geometry in both simulators, so it compares trajectories, not contact models)."""
    ahead, across = ego_frame(dx, dy, heading, xp)
    out_ahead = xp.abs(ahead) - EGO_HALF_LENGTH_M
    out_across = xp.abs(across) - EGO_HALF_WIDTH_M
    outside = xp.sqrt(xp.maximum(out_ahead, 0.0) ** 2 + xp.maximum(out_across, 0.0) ** 2)
    return outside + xp.minimum(xp.maximum(out_ahead, out_across), 0.0) - radius


#: What the outcome files record of each cone or triangle an ego met (``in_path``), in both
#: simulators: on the first step it was in the path, the ego's speed, the object's ``across``
#: offset, the ego's ``lane_offset_m`` and the ``front_distance`` its lidar read (from the
#: observation, as the drivers read them); the least ``clearance`` over the episode; the
#: object's radius.
ENCOUNTER_FIELDS = ("entry_speed_kmh", "entry_across_m", "entry_lane_offset_m", "entry_front_m",
                    "min_clearance_m", "radius_m")


#: An episode with at least this many contact steps of one kind stood in contact (the car at
#: rest on what it touched) rather than brushing past: ``long_contact_line``.
LONG_CONTACT_STEPS = 300


def long_contact_line(contact_steps, maps=None, kind: str = "object") -> str:
    """One Markdown sentence on how much of the ``kind`` contact steps the episodes of at least
    ``LONG_CONTACT_STEPS`` of them carry. ``contact_steps`` (E,): per episode; ``maps`` (E,):
    each episode's map (seed or index), to count the maps those episodes were on."""
    import numpy as np

    steps = np.asarray(contact_steps, float)
    if not steps.size:
        return f"No episode, so no {kind} contact."
    long_ = steps >= LONG_CONTACT_STEPS
    total = steps.sum()
    share = steps[long_].sum() / total if total > 0 else 0.0
    rest = steps[~long_].mean() if (~long_).any() else 0.0
    on_maps = ""
    if maps is not None and long_.any():
        count = len(np.unique(np.asarray(maps)[long_]))
        on_maps = f" on {count} map{'' if count == 1 else 's'}"
    return (f"{int(long_.sum())} of {steps.size} episodes{on_maps} spent at least "
            f"{LONG_CONTACT_STEPS} steps in {kind} contact, carrying {share:.0%} of the "
            f"{int(total)} {kind} contact steps; the other episodes averaged {rest:.2f}.")


def encounter_line(encounters) -> str:
    """One Markdown sentence summarising ``encounters`` (lists named by ``ENCOUNTER_FIELDS``)."""
    import numpy as np

    enc = {name: np.asarray(encounters[name], float) for name in ENCOUNTER_FIELDS}
    touched = enc["min_clearance_m"] <= 0.0
    if not touched.size:
        return "No cone or triangle came into the path."

    def median(values):
        return f"{np.median(values):.1f}" if values.size else "-"

    return (f"{touched.size} cones and triangles came into the path, {int(touched.sum())} "
            f"touched ({touched.mean():.0%}); the ego's speed as one entered it, median "
            f"{median(enc['entry_speed_kmh'])} km/h (touched: "
            f"{median(enc['entry_speed_kmh'][touched])}); the object's offset from the ego's "
            f"centre line then, median {median(np.abs(enc['entry_across_m']))} m (touched: "
            f"{median(np.abs(enc['entry_across_m'][touched]))}); the least clearance of those "
            f"not touched, median {median(enc['min_clearance_m'][~touched])} m.")
