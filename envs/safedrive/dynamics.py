"""Vehicle dynamics shared by the ego car and the traffic cars.

:func:`step_vehicle` advances any number of vehicles (any leading shape, e.g. (B, K)) by one
0.1 s control step from MetaDrive's action ``[steering, throttle_brake]`` in [-1, 1]: a closed-form
longitudinal step (engine, idle brake, a brake whose wheels slide past a knee, no reverse), a
lateral model of two lagged states (wheel angle, path curvature) over substeps, and yaw-energy
conservation. Calibrated on recorded MetaDrive ego traces and brake runs
(``experiments/calibrate_dynamics.py``). Positive steering turns
left; non-finite actions count as 0. The model in full: ``docs/simulator.md``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

GRAVITY = 9.81  # m/s^2
KMH = 1.0 / 3.6  # m/s per km/h

# MetaDrive's Bullet car: how its per-wheel forces and impulses map onto accelerations.
N_WHEELS = 4
PHYSICS_STEP = 0.02  # s, one Bullet substep; brake values are impulse caps per substep (N*s)
IDLE_BRAKE_IMPULSE = 2.0  # N*s per wheel and substep, MetaDrive's brake when a1 >= 0

# Vehicle kinds, the index used by VehicleSpec.kind.
KIND_EGO, KIND_S, KIND_M, KIND_L, KIND_XL = 0, 1, 2, 3, 4
TRAFFIC_KINDS = (KIND_S, KIND_M, KIND_L, KIND_XL)
TRAFFIC_KIND_PROBS = (0.2, 0.3, 0.3, 0.2)  # MetaDrive's traffic mix over S/M/L/XL

# Per kind (EGO, S, M, L, XL), from MetaDrive 0.4.3's vehicle classes and parameter spaces.
_LENGTH = np.array([4.515, 4.3, 4.6, 4.87, 5.74])  # m
_WIDTH = np.array([1.852, 1.7, 1.85, 2.046, 2.3])  # m
_MASS = np.array([1100.0, 800.0, 1200.0, 1300.0, 1600.0])  # kg
_FRONT_AXLE = np.array([1.05234, 1.385, 1.285, 1.5301, 1.726])  # m ahead of the centre
_REAR_AXLE = np.array([1.4166, 1.11, 1.203, 1.218261, 1.075])  # m behind the centre
_MAX_STEER_DEG = np.array([40.0, 50.0, 45.0, 40.0, 35.0])
_WHEEL_FRICTION = np.array([0.9, 0.9, 0.75, 0.8, 0.7])
_ENGINE_FORCE_RANGE = np.array(  # N per wheel, resampled per vehicle
    [[750.0, 850.0], [350.0, 550.0], [650.0, 850.0], [450.0, 650.0], [500.0, 700.0]]
)
_BRAKE_FORCE_RANGE = np.array(  # N*s per wheel and substep (Bullet's brake impulse cap)
    [[80.0, 180.0], [35.0, 80.0], [60.0, 150.0], [60.0, 120.0], [50.0, 100.0]]
)

# The ego of the recorded traces is MetaDrive's car of seed 0: 2.762 m/s^2 at full throttle is its
# engine force of 759.5 N per wheel, and its brake force is 89.46 N*s (both drawn per seed from
# U(750, 850) and U(80, 180)).
EGO_ENGINE_FORCE = 759.5
EGO_BRAKE_FORCE = 89.46
# Braking (tests/data/metadrive/brakes.npz, each class braked with seven brake forces): the
# deceleration is the requested one, 4 B |a| / (m 0.02 s), up to a knee of each class (m/s^2),
# then grows by DynamicsParams.brake_slide_slope per m/s^2 asked for beyond it (the wheels
# slide), up to brake_cap_ratio * wheel_friction * g.
_BRAKE_KNEE = np.array([8.4187, 10.9165, 9.369, 10.7937, 10.0664])


@struct.dataclass
class Kinematics:
    """State of vehicles; all fields are float arrays of one common shape (...,).

    Attributes:
      x, y: position of the vehicle's centre, world frame, m.
      heading: yaw of the body, rad, counter-clockwise from +x, wrapped to [-pi, pi).
      speed: forward speed, m/s, >= 0.
      steer: applied front-wheel angle, rad, positive to the left (lags the command).
      curvature: path curvature of the centre, 1/m, positive to the left (lags the steer).
      yaw_rate: mean heading rate over the last step, rad/s (an output; not fed back).
      brake_history: (..., 3) the steady braking deceleration (m/s^2; 0 on a step without
        brake) of each of the last three steps, newest first: the memory of the brake-onset
        transient (``DynamicsParams.brake_onset_taps``).
    """

    x: jax.Array
    y: jax.Array
    heading: jax.Array
    speed: jax.Array
    steer: jax.Array
    curvature: jax.Array
    yaw_rate: jax.Array
    brake_history: jax.Array


@struct.dataclass
class VehicleSpec:
    """Per-vehicle constants; every field is an array of the vehicles' shape (...,).

    Attributes:
      kind: int32, KIND_EGO / KIND_S / KIND_M / KIND_L / KIND_XL.
      length: box length along the heading, m.
      width: box width across the heading, m.
      wheelbase: distance between the axles, m.
      rear_axle: distance from the centre back to the rear axle, m.
      max_steer: front-wheel angle at steering action 1, rad.
      max_accel: acceleration at full throttle, m/s^2 (``4 * engine_force / mass``).
      brake_gain: deceleration asked for per unit of brake action, m/s^2
        (``4 * brake_force / (mass * 0.02 s)``), given in full up to ``brake_knee``.
      brake_knee: deceleration past which the wheels slide (see ``longitudinal_accel``), m/s^2.
      idle_brake_decel: coasting deceleration at action 0 or with the engine cut, m/s^2
        (``4 * 2.0 / (mass * 0.02 s)``).
      wheel_friction: Bullet's friction slip of the wheels (dimensionless); it scales the
        braking and lateral friction limits.
    """

    kind: jax.Array
    length: jax.Array
    width: jax.Array
    wheelbase: jax.Array
    rear_axle: jax.Array
    max_steer: jax.Array
    max_accel: jax.Array
    brake_gain: jax.Array
    brake_knee: jax.Array
    idle_brake_decel: jax.Array
    wheel_friction: jax.Array


@struct.dataclass
class DynamicsParams:
    """Scalars shared by all vehicles; every field except ``n_substeps`` may be traced/vmapped.

    Attributes:
      dt: control step, s (MetaDrive: 5 x 0.02 s).
      n_substeps: static int, lateral integration substeps per control step.
      engine_cut_speed: speed above which throttle gives no engine force, m/s (80 km/h).
      distance_blend: the step's distance is ``dt * (v_old + blend * (v_new - v_old))``.
      brake_slide_slope: deceleration gained per m/s^2 of braking asked for beyond the knee.
      brake_cap_ratio: the most a brake gives, divided by ``wheel_friction * g``.
      lateral_friction_ratio: lateral-acceleration cap divided by ``wheel_friction * g``.
      wheelbase_scale: effective wheelbase of the curvature map divided by the axle distance.
      slip_arm_scale: distance from the centre to the no-sideslip point divided by
        ``VehicleSpec.rear_axle``.
      understeer_gradient: extra front-wheel angle per lateral acceleration, rad/(m/s^2).
      steer_time_constant: lag of the applied wheel angle behind the command, s.
      curvature_time_constant: lag of the path curvature behind its steady state, s.
      saturation_time_constant: extra lag of the path curvature when the wheel angle asks for
        more lateral acceleration than the tyres give, s: the lag is ``curvature_time_constant
        + saturation_time_constant * r^2 / (1 + r^2)``, ``r`` the asked lateral acceleration
        over the friction cap (MetaDrive's car takes 0.3-0.4 s to build a friction-limited
        turn at 60 km/h, a small one at once).
      turn_drag: deceleration per yaw rate while turning, (m/s^2)/(rad/s).
      brake_onset_taps: (3,) the brake-onset transient: on a braking step past the knee the
        deceleration gains ``sum_k taps[k] * (u[t-k] - u[t-k-1])`` (m/s^2), ``u`` the steady
        braking deceleration of each step (0 without brake), and on a step where that gain is
        positive it is at most ``brake_onset_cap_ratio * wheel_friction * g``. Zeros, the
        default, leave every step at its steady deceleration;
        ``with_metadrive_brake_onset`` sets MetaDrive's (see ``METADRIVE_BRAKE_ONSET_TAPS``).
      brake_onset_cap_ratio: that cap over ``wheel_friction * g``.
      yaw_inertia_scale: the yaw moment of inertia over the mass is this times that of a
        uniform box of the vehicle's size, ``(length^2 + width^2) / 12`` (m^2).
    """

    dt: jax.Array
    n_substeps: int = struct.field(pytree_node=False)
    engine_cut_speed: jax.Array
    distance_blend: jax.Array
    brake_slide_slope: jax.Array
    brake_cap_ratio: jax.Array
    lateral_friction_ratio: jax.Array
    wheelbase_scale: jax.Array
    slip_arm_scale: jax.Array
    understeer_gradient: jax.Array
    steer_time_constant: jax.Array
    curvature_time_constant: jax.Array
    saturation_time_constant: jax.Array
    turn_drag: jax.Array
    yaw_inertia_scale: jax.Array
    brake_onset_taps: jax.Array
    brake_onset_cap_ratio: jax.Array


def default_dynamics_params() -> DynamicsParams:
    """The values calibrated against MetaDrive's ego traces (see the module docstring)."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return DynamicsParams(
        dt=f(0.1),
        n_substeps=5,
        engine_cut_speed=f(80.0 * KMH),
        distance_blend=f(0.2),
        brake_slide_slope=f(0.3464),
        brake_cap_ratio=f(2.0073),
        lateral_friction_ratio=f(1.0),
        wheelbase_scale=f(1.0308),
        slip_arm_scale=f(0.8425),
        understeer_gradient=f(1.097e-4),
        steer_time_constant=f(0.0786),
        curvature_time_constant=f(1e-6),
        saturation_time_constant=f(0.2726),
        turn_drag=f(0.1021),
        yaw_inertia_scale=f(4.421),
        brake_onset_taps=f((0.0, 0.0, 0.0)),
        brake_onset_cap_ratio=f(METADRIVE_BRAKE_ONSET_CAP_RATIO),
    )


#: MetaDrive's brake-onset transient, read off its full brakes from 40 km/h
#: (``tests/data/metadrive/brakes.npz``, the default car at 60-180 N*s: the first step decelerates
#: about 9% of the steady value more, the next three 5.4%, 3.5% and 1% less) and checked on the
#: lane keeper's pulsed braking into a cone taper (``cone_taper_brakes.npz``). Not the
#: default: LSTC trained with it paid nearly twice the test cost (README, *Does it learn?*).
METADRIVE_BRAKE_ONSET_TAPS = (0.09, -0.054, -0.035)
#: The most the first step of a brake gives, over ``wheel_friction * g`` (MetaDrive's first
#: steps level off at 15.4-15.6 m/s^2 from 155 N*s on).
METADRIVE_BRAKE_ONSET_CAP_RATIO = 1.76


def with_metadrive_brake_onset(params: DynamicsParams) -> DynamicsParams:
    """``params`` with MetaDrive's brake-onset transient switched on."""
    return params.replace(brake_onset_taps=jnp.asarray(METADRIVE_BRAKE_ONSET_TAPS, jnp.float32))


def _spec_from_kind(kind: jax.Array, engine_force: jax.Array, brake_force: jax.Array) -> VehicleSpec:
    """Builds a VehicleSpec from kind indices and per-wheel engine (N) / brake (N*s) forces."""
    kind = jnp.asarray(kind, jnp.int32)
    table = lambda values: jnp.asarray(values, jnp.float32)[kind]  # noqa: E731
    mass = table(_MASS)
    return VehicleSpec(
        kind=kind,
        length=table(_LENGTH),
        width=table(_WIDTH),
        wheelbase=table(_FRONT_AXLE + _REAR_AXLE),
        rear_axle=table(_REAR_AXLE),
        max_steer=table(np.deg2rad(_MAX_STEER_DEG)),
        max_accel=N_WHEELS * jnp.asarray(engine_force, jnp.float32) / mass,
        brake_gain=N_WHEELS * jnp.asarray(brake_force, jnp.float32) / (mass * PHYSICS_STEP),
        brake_knee=table(_BRAKE_KNEE),
        idle_brake_decel=N_WHEELS * IDLE_BRAKE_IMPULSE / (mass * PHYSICS_STEP),
        wheel_friction=table(_WHEEL_FRICTION),
    )


def vehicle_mass(spec: VehicleSpec) -> jax.Array:
    """Mass of each vehicle of ``spec`` (kg), by kind (MetaDrive's vehicle classes)."""
    return jnp.asarray(_MASS, jnp.float32)[spec.kind]


def ego_spec(
    shape: tuple[int, ...] = (),
    engine_force: float = EGO_ENGINE_FORCE,
    brake_force: float = EGO_BRAKE_FORCE,
) -> VehicleSpec:
    """MetaDrive's default ego car (4.515 x 1.852 m, 40 deg steering), broadcast to ``shape``.

    Args:
      shape: leading shape of every field.
      engine_force: N per wheel; the default gives the 2.762 m/s^2 of the calibration traces.
      brake_force: N*s per wheel and physics substep (Bullet's brake impulse cap).
    """
    kind = jnp.full(shape, KIND_EGO, jnp.int32)
    return _spec_from_kind(kind, jnp.full(shape, engine_force), jnp.full(shape, brake_force))


def _uniform_force(key: jax.Array, kind: jax.Array, ranges: np.ndarray) -> jax.Array:
    low = jnp.asarray(ranges[:, 0], jnp.float32)[kind]
    high = jnp.asarray(ranges[:, 1], jnp.float32)[kind]
    return low + (high - low) * jax.random.uniform(key, kind.shape)


def sample_ego_spec(key: jax.Array, shape: tuple[int, ...] = ()) -> VehicleSpec:
    """The ego with MetaDrive's per-seed engine U(750, 850) N and brake U(80, 180) forces."""
    k_engine, k_brake = jax.random.split(key)
    kind = jnp.full(shape, KIND_EGO, jnp.int32)
    engine = _uniform_force(k_engine, kind, _ENGINE_FORCE_RANGE)
    brake = _uniform_force(k_brake, kind, _BRAKE_FORCE_RANGE)
    return _spec_from_kind(kind, engine, brake)


def sample_traffic_spec(
    key: jax.Array,
    shape: tuple[int, ...],
    kind_probs: tuple[float, float, float, float] = TRAFFIC_KIND_PROBS,
) -> VehicleSpec:
    """Random traffic cars: kind S/M/L/XL with probabilities ``kind_probs`` (MetaDrive's
    [0.2, 0.3, 0.3, 0.2]), and engine and brake forces uniform in each kind's MetaDrive range.

    Accelerations follow from the forces as for the ego: ``max_accel = 4 F / m`` (S 1.75-2.75,
    M 2.17-2.83, L 1.38-2.0, XL 1.25-1.75 m/s^2) and ``brake_gain = 4 B / (m * 0.02 s)``.
    """
    k_kind, k_engine, k_brake = jax.random.split(key, 3)
    logits = jnp.log(jnp.asarray(kind_probs, jnp.float32))
    kind = jnp.asarray(TRAFFIC_KINDS, jnp.int32)[jax.random.categorical(k_kind, logits, shape=shape)]
    engine = _uniform_force(k_engine, kind, _ENGINE_FORCE_RANGE)
    brake = _uniform_force(k_brake, kind, _BRAKE_FORCE_RANGE)
    return _spec_from_kind(kind, engine, brake)


def initial_kinematics(x, y, heading, speed=0.0) -> Kinematics:
    """Vehicles at (x, y) m with ``heading`` rad driving straight at ``speed`` m/s (default at
    rest), wheels straight. The arguments broadcast together."""
    as_f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    x, y, heading, speed = jnp.broadcast_arrays(as_f32(x), as_f32(y), as_f32(heading), as_f32(speed))
    zero = jnp.zeros_like(x)
    return Kinematics(x=x, y=y, heading=wrap_angle(heading), speed=jnp.maximum(speed, 0.0),
                      steer=zero, curvature=zero, yaw_rate=zero,
                      brake_history=jnp.zeros(x.shape + (3,), jnp.float32))


def rest_kinematics(x, y, heading) -> Kinematics:
    """Vehicles standing still at (x, y) m with ``heading`` rad (arguments broadcast)."""
    return initial_kinematics(x, y, heading, 0.0)


def wrap_angle(angle: jax.Array) -> jax.Array:
    """Wraps radians to [-pi, pi)."""
    return jnp.mod(angle + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def sanitize_action(action: jax.Array) -> jax.Array:
    """Non-finite entries become 0, then everything is clipped to [-1, 1]. Shape kept."""
    action = jnp.asarray(action, jnp.float32)
    return jnp.clip(jnp.where(jnp.isfinite(action), action, 0.0), -1.0, 1.0)


def longitudinal_accel(speed: jax.Array, throttle_brake: jax.Array, spec: VehicleSpec,
                       params: DynamicsParams) -> jax.Array:
    """Acceleration (m/s^2) held over one control step, from the speed at its start.

    ``throttle_brake`` must already be clipped to [-1, 1]. Shapes broadcast.
    """
    return _longitudinal(speed, throttle_brake, spec, params,
                         steady_brake_decel(throttle_brake, spec, params))


def steady_brake_decel(throttle_brake: jax.Array, spec: VehicleSpec,
                       params: DynamicsParams) -> jax.Array:
    """The steady deceleration (m/s^2) of a brake ``-throttle_brake`` (0 where it is not a
    brake): as asked up to the knee, sliding past it, within the friction cap."""
    brake = jnp.maximum(-throttle_brake, 0.0)
    asked = brake * spec.brake_gain
    sliding = spec.brake_knee + params.brake_slide_slope * (asked - spec.brake_knee)
    brake_cap = params.brake_cap_ratio * spec.wheel_friction * GRAVITY
    return jnp.where(brake > 0.0, jnp.minimum(jnp.minimum(asked, sliding), brake_cap), 0.0)


def brake_onset_gain(steady: jax.Array, history: jax.Array, throttle_brake: jax.Array,
                     spec: VehicleSpec, params: DynamicsParams) -> jax.Array:
    """The brake-onset transient's extra deceleration (m/s^2) on this step:
    ``DynamicsParams.brake_onset_taps`` over the changes of the steady deceleration, this
    step's ``steady`` (...,) and the last three, ``history`` (..., 3) newest first; 0 below the
    knee and off the brake."""
    steady_steps = jnp.concatenate([steady[..., None], history], axis=-1)
    changes = steady_steps[..., :-1] - steady_steps[..., 1:]
    gain = jnp.sum(params.brake_onset_taps * changes, axis=-1)
    past_knee = -throttle_brake * spec.brake_gain > spec.brake_knee
    return jnp.where(past_knee, gain, 0.0)


def onset_brake_decel(steady: jax.Array, onset_gain: jax.Array, spec: VehicleSpec,
                      params: DynamicsParams) -> jax.Array:
    """The braking deceleration (m/s^2) of a step: ``steady`` plus the ``onset_gain``
    (``brake_onset_gain``), at most ``brake_onset_cap_ratio * wheel_friction * g`` where the
    gain is positive."""
    onset_cap = params.brake_onset_cap_ratio * spec.wheel_friction * GRAVITY
    return jnp.where(onset_gain > 0.0, jnp.minimum(steady + onset_gain, onset_cap),
                     steady + onset_gain)


def _longitudinal(speed, throttle_brake, spec, params, brake_decel):
    """``longitudinal_accel`` with ``brake_decel`` (m/s^2) as the deceleration of a brake."""
    throttle = jnp.maximum(throttle_brake, 0.0)
    engine_on = (throttle > 0.0) & (speed <= params.engine_cut_speed)
    decel = jnp.where(throttle_brake < 0.0, brake_decel, spec.idle_brake_decel)
    return jnp.where(engine_on, throttle * spec.max_accel, -decel)


def asked_curvature(steer: jax.Array, speed: jax.Array, spec: VehicleSpec,
                    params: DynamicsParams) -> jax.Array:
    """Path curvature (1/m) of the centre that wheel angle ``steer`` (rad) asks for at ``speed``
    (m/s): bicycle geometry and understeer, before the lateral friction limit."""
    wheelbase = spec.wheelbase * params.wheelbase_scale
    slip_arm = spec.rear_axle * params.slip_arm_scale
    tan_steer = jnp.tan(steer)
    cos_beta = jax.lax.rsqrt(1.0 + jnp.square(slip_arm * tan_steer / wheelbase))
    return tan_steer * cos_beta / (wheelbase + params.understeer_gradient * jnp.square(speed))


def max_lateral_accel(spec: VehicleSpec, params: DynamicsParams) -> jax.Array:
    """The lateral friction cap, m/s^2."""
    return params.lateral_friction_ratio * spec.wheel_friction * GRAVITY


def steady_curvature(steer: jax.Array, speed: jax.Array, spec: VehicleSpec,
                     params: DynamicsParams) -> jax.Array:
    """Steady-state path curvature (1/m) of the centre at wheel angle ``steer`` (rad) and
    ``speed`` (m/s): ``asked_curvature`` within the lateral friction limit."""
    limit = max_lateral_accel(spec, params) / jnp.maximum(jnp.square(speed), 1e-3)
    return jnp.clip(asked_curvature(steer, speed, spec, params), -limit, limit)


def yaw_inertia_ratio(spec: VehicleSpec, params: DynamicsParams) -> jax.Array:
    """Yaw moment of inertia over mass, m^2, shape of the spec fields."""
    box = (jnp.square(spec.length) + jnp.square(spec.width)) / 12.0
    return params.yaw_inertia_scale * box


def step_vehicle(kin: Kinematics, action: jax.Array, spec: VehicleSpec,
                 params: DynamicsParams) -> Kinematics:
    """Advances vehicles by one control step of ``params.dt`` seconds.

    Args:
      kin: current state, fields of shape (...,).
      action: (..., 2) MetaDrive action [steering, throttle_brake]; clipped to [-1, 1],
        non-finite entries count as 0. Steering +1 is ``max_steer`` to the left.
      spec: per-vehicle constants, fields broadcastable to (...,).
      params: shared scalars.

    Returns:
      The state after the step, same shapes as ``kin`` (broadcast with ``spec``/``action``).
    """
    action = sanitize_action(action)
    steer_cmd = action[..., 0] * spec.max_steer
    throttle_brake = action[..., 1]

    speed0 = kin.speed
    yaw_rate0 = speed0 * kin.curvature
    steady = steady_brake_decel(throttle_brake, spec, params)
    onset_gain = brake_onset_gain(steady, kin.brake_history, throttle_brake, spec, params)
    brake_decel = onset_brake_decel(steady, onset_gain, spec, params)
    accel = _longitudinal(speed0, throttle_brake, spec, params, brake_decel) - (
        params.turn_drag * jnp.abs(yaw_rate0))
    speed1 = jnp.maximum(speed0 + accel * params.dt, 0.0)
    travel_speed = speed0 + params.distance_blend * (speed1 - speed0)  # m/s over this step

    n = params.n_substeps
    h = params.dt / n
    steer_gain = -jnp.expm1(-h / params.steer_time_constant)
    slip_arm = spec.rear_axle * params.slip_arm_scale
    max_lateral = max_lateral_accel(spec, params)
    step_distance = travel_speed * h

    x, y, heading, steer, curvature = kin.x, kin.y, kin.heading, kin.steer, kin.curvature
    heading_change = jnp.zeros_like(heading)
    for i in range(n):
        # Move with the current curvature, then let the wheel angle and the curvature respond.
        d_heading = step_distance * curvature
        beta = jnp.arctan(slip_arm * curvature)
        mid_heading = heading + 0.5 * d_heading + beta
        x = x + step_distance * jnp.cos(mid_heading)
        y = y + step_distance * jnp.sin(mid_heading)
        heading = heading + d_heading
        heading_change = heading_change + d_heading
        sub_speed = speed0 + (speed1 - speed0) * ((i + 1) / n)
        steer = steer + steer_gain * (steer_cmd - steer)
        asked = asked_curvature(steer, sub_speed, spec, params)
        sub_speed_sq = jnp.square(sub_speed)
        limit = max_lateral / jnp.maximum(sub_speed_sq, 1e-3)
        excess_sq = jnp.square(asked * sub_speed_sq / max_lateral)
        time_constant = (params.curvature_time_constant
                         + params.saturation_time_constant * excess_sq / (1.0 + excess_sq))
        curvature_gain = -jnp.expm1(-h / time_constant)
        curvature = curvature + curvature_gain * (jnp.clip(asked, -limit, limit) - curvature)

    # Kinetic energy moves between translation and yaw: v^2 + k w^2 is kept, w = v * curvature.
    k = yaw_inertia_ratio(spec, params)
    speed_sq = (jnp.square(speed1) + k * jnp.square(yaw_rate0)) / (1.0 + k * jnp.square(curvature))
    moving = speed1 > 0.0
    speed1 = jnp.where(moving, jnp.sqrt(jnp.where(moving, speed_sq, 1.0)), 0.0)
    return Kinematics(
        x=x,
        y=y,
        heading=wrap_angle(heading),
        speed=speed1,
        steer=steer,
        curvature=curvature,
        yaw_rate=heading_change / params.dt,
        brake_history=jnp.concatenate([steady[..., None], kin.brake_history[..., :-1]], axis=-1),
    )
