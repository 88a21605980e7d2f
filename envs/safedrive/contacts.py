"""The ego's contacts with traffic and accident objects, and MetaDrive's response to them.

Calibrated on MetaDrive 0.4.3's recorded contacts (``tests/data/metadrive/contacts.npz``,
``experiments/record_metadrive.py``):

* Cones, warning triangles and barriers (2-10 kg bodies in MetaDrive) barely slow the ego and do
  not move: it drives through them, and pays cost on every step of overlap.
* A car (traffic or broken down) ahead of the ego takes a nearly inelastic hit (restitution
  ``RESTITUTION``): momentum is shared, the ego keeps
  ``v_common - e M_c / (m_e + M_c) (v_e - v_c)`` with ``v_common = (m_e v_e + sum m_c v_c) /
  (m_e + M_c)`` (MetaDrive kept 0.41-0.46 of its speed against a standing 1200 kg car) and is
  held at its last pose, its steering going on so that it can turn away; the struck car leaves
  at ``v_common + e m_e / (m_e + M_c) (v_e - v_c)`` (MetaDrive: 0.47-0.53 of the ego's speed).
  A traffic car is shoved to at least that speed. A broken-down car is pushed ahead by the ego's
  attempted move and then rolls on along its heading, slowing at ``ROLL_DECELERATION`` (the
  recorded car rolled 3-15 m after a 10-40 km/h hit), so the ego that keeps its throttle does not
  stay in contact. A traffic car that runs into the ego from behind or from the
  side is held at its last pose and stopped (Bullet would keep the bodies apart; a kinematic car
  driven on would stay inside the ego), and the ego drives on. Nothing bounces back.
* A car whose body already overlapped the ego's before the step (a car crossing the ego's path
  at a junction drives through the held ego, as it follows its lane) is never held: it drives on
  out of the ego and does not yield to it meanwhile. Held, it stood inside the ego once its centre
  had passed the ego's, for 20-30 steps of cost. (MetaDrive stops both cars at such a hit, the
  crossing car keeping about half its speed, and presses them together while the car pushes:
  recorded by hand, not yet in the contact data.)
* A traffic car the ego ran into (ahead of it) is marked ``pushed_by_ego`` and, on the next
  step, does not yield to the ego: MetaDrive's IDM sees only objects localised on its own lanes,
  so a car whose side the ego's nose touches drives on while Bullet parts the bodies. SafeDrive's
  traffic also yields to an ego that merely protrudes into its lane, and at junctions it waits
  for the ego; without the mark a car waiting for the ego and an ego held by that car stood
  locked together, paying cost every step (up to 693 steps in one episode of a trained policy).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.safedrive import dynamics
from envs.safedrive.geometry import box_circle_overlap, boxes_overlap
from envs.safedrive.types import StaticObjects, TrafficState

#: Mass of a broken-down car (kg): the mean of MetaDrive's traffic mix (S/M/L/XL: 800, 1200, 1300,
#: 1600 kg with probabilities 0.2, 0.3, 0.3, 0.2).
BROKEN_CAR_MASS = 1230.0
#: Restitution of a car-car hit: the mean of (v_car - v_ego) / v_ego_before over MetaDrive's eight
#: recorded "release" hits on a standing car (0.01-0.12).
RESTITUTION = 0.07
#: Deceleration (m/s^2) of a struck broken-down car rolling on: 0.333 in every recorded hit.
ROLL_DECELERATION = 1.0 / 3.0


@struct.dataclass
class Contacts:
    """Which bodies the ego's box overlaps: ``car`` (K,) traffic cars, ``box`` (NB,) broken-down
    cars and barriers, ``circle`` (NC,) cones and triangles; ``box_is_vehicle`` (NB,)."""

    car: jax.Array
    box: jax.Array
    circle: jax.Array
    box_is_vehicle: jax.Array

    @property
    def crash_vehicle(self) -> jax.Array:
        return jnp.any(self.car) | jnp.any(self.box & self.box_is_vehicle)

    @property
    def crash_object(self) -> jax.Array:
        return jnp.any(self.box & ~self.box_is_vehicle) | jnp.any(self.circle)


def detect(kin: dynamics.Kinematics, spec: dynamics.VehicleSpec, cars: TrafficState,
           objects: StaticObjects) -> Contacts:
    """Contacts of the ego box at ``kin``."""
    centre = jnp.stack([kin.x, kin.y])
    car = boxes_overlap(centre, kin.heading, spec.length, spec.width, cars.xy, cars.heading,
                        cars.spec.length, cars.spec.width) & cars.valid
    box = boxes_overlap(centre, kin.heading, spec.length, spec.width, objects.box_xy,
                        objects.box_heading, objects.box_length, objects.box_width) & objects.box_valid
    circle = box_circle_overlap(centre, kin.heading, spec.length, spec.width, objects.circle_xy,
                                objects.circle_radius) & objects.circle_valid
    return Contacts(car, box, circle, objects.box_is_vehicle)


def respond(old: dynamics.Kinematics, new: dynamics.Kinematics, spec: dynamics.VehicleSpec,
            old_cars: TrafficState, cars: TrafficState, objects: StaticObjects, hit: Contacts):
    """The response to ``hit`` of the ego's move from ``old`` to ``new`` while the traffic moved
    from ``old_cars`` to ``cars``.

    Returns ``(kin, cars, objects, held)``: the ego's kinematics, the traffic and objects after
    the contact, and ``held`` (), whether the ego was held at its last pose.
    """
    new_xy = jnp.stack([new.x, new.y])
    forward = jnp.stack([jnp.cos(new.heading), jnp.sin(new.heading)])
    hit_ahead = hit.car & ((cars.xy - new_xy[None, :]) @ forward > 0.0)
    hit_box_car = hit.box & hit.box_is_vehicle
    car_mass = dynamics.vehicle_mass(cars.spec)
    car_along = jnp.maximum(cars.speed * jnp.cos(cars.heading - new.heading), 0.0)
    ego_mass = dynamics.vehicle_mass(spec)
    struck_mass = (jnp.sum(jnp.where(hit_ahead, car_mass, 0.0))
                   + jnp.sum(jnp.where(hit_box_car, BROKEN_CAR_MASS, 0.0)))
    box_along = jnp.maximum(objects.box_speed * jnp.cos(objects.box_heading - new.heading), 0.0)
    struck_momentum = (jnp.sum(jnp.where(hit_ahead, car_mass * car_along, 0.0))
                       + jnp.sum(jnp.where(hit_box_car, BROKEN_CAR_MASS * box_along, 0.0)))
    total_mass = ego_mass + struck_mass
    common_speed = jnp.minimum(new.speed, (ego_mass * new.speed + struck_momentum) / total_mass)
    closing = jnp.maximum(new.speed - struck_momentum / jnp.maximum(struck_mass, 1.0), 0.0)
    ego_after = jnp.maximum(common_speed - RESTITUTION * struck_mass / total_mass * closing, 0.0)
    struck_after = common_speed + RESTITUTION * ego_mass / total_mass * closing
    held = jnp.any(hit_ahead) | jnp.any(hit_box_car)
    kin = jax.tree_util.tree_map(lambda n, o: jnp.where(held, o, n), new, old)
    kin = kin.replace(speed=jnp.where(held, ego_after, new.speed), steer=new.steer,
                      curvature=new.curvature, brake_history=new.brake_history)
    # A car that already overlapped the ego before this step (it crossed the ego's path, or the
    # ego drove into its side) drives on out of the ego's body: holding it there would leave it
    # standing inside the ego (a crossing car frozen across the ego's nose for 20-30 steps).
    was_inside = boxes_overlap(jnp.stack([old.x, old.y]), old.heading, spec.length, spec.width,
                               old_cars.xy, old_cars.heading, old_cars.spec.length,
                               old_cars.spec.width) & old_cars.valid
    hit_by = hit.car & ~hit_ahead & ~was_inside
    back = lambda n, o: jnp.where(hit_by.reshape(hit_by.shape + (1,) * (n.ndim - 1)), o, n)  # noqa: E731
    cars = cars.replace(seg=back(cars.seg, old_cars.seg), s=back(cars.s, old_cars.s),
                        d=back(cars.d, old_cars.d), xy=back(cars.xy, old_cars.xy),
                        heading=back(cars.heading, old_cars.heading),
                        segs_done=back(cars.segs_done, old_cars.segs_done),
                        target_lane=back(cars.target_lane, old_cars.target_lane),
                        speed=jnp.where(hit_ahead, jnp.maximum(cars.speed, struck_after),
                                        jnp.where(hit_by, 0.0, cars.speed)),
                        pushed_by_ego=hit_ahead | (hit.car & was_inside))
    attempted = new_xy - jnp.stack([old.x, old.y])
    objects = objects.replace(
        box_xy=objects.box_xy + jnp.where(hit_box_car[:, None], attempted[None, :], 0.0),
        box_s=objects.box_s + jnp.where(hit_box_car, jnp.linalg.norm(attempted), 0.0),
        box_speed=jnp.where(hit_box_car, jnp.maximum(objects.box_speed, struck_after),
                            objects.box_speed))
    return kin, cars, objects, held


def roll(objects: StaticObjects, dt: jax.Array) -> StaticObjects:
    """Broken-down cars knocked rolling move on along their heading for ``dt`` seconds, slowing at
    ``ROLL_DECELERATION`` until they stand again."""
    speed = jnp.maximum(objects.box_speed - ROLL_DECELERATION * dt, 0.0)
    distance = 0.5 * dt * (objects.box_speed + speed)
    direction = jnp.stack([jnp.cos(objects.box_heading), jnp.sin(objects.box_heading)], axis=-1)
    return objects.replace(box_xy=objects.box_xy + distance[:, None] * direction,
                           box_s=objects.box_s + distance, box_speed=speed)
