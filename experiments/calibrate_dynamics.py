"""Calibrates ``envs.safedrive.dynamics`` against MetaDrive's recorded ego traces.

Usage::

    python -m experiments.calibrate_dynamics [--traces PATH] [--no-fit]   # from the repo root

1. The longitudinal constants are read straight off the traces: full-throttle acceleration,
   coasting deceleration, the full-brake deceleration, and how the distance of a step relates to
   the speeds at its two ends. The brake model (each class's knee, the slope past it and the cap)
   is fitted to MetaDrive's brake runs (``tests/data/metadrive/brakes.npz``, every vehicle class
   braked with seven brake forces) by least squares.
2. The constants that couple steering and speed (effective wheelbase, slip arm, understeer
   gradient, the three lags, the turn drag and the yaw inertia) are fitted by a damped Gauss-Newton (Levenberg-Marquardt) loop on the open-loop replay of every
   trace; the Jacobian comes from ``jax.jacfwd`` through the simulator itself.
3. Every trace is replayed open loop from rest at its first pose, and the per-trace RMS errors
   are printed as a Markdown table (speed m/s, heading rad, position m in the start frame).

Without ``--traces`` the traces vendored in the repository are used
(``tests/data/metadrive/metadrive_ego_traces.npz``, and ``steer_traces.npz``: steering doublets
at 10-20 m/s and the fast scripted driver's lane keeping at 60 km/h;
``tests/data/metadrive/README.md`` describes them).
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.safedrive import dynamics as dyn

REPO = Path(__file__).resolve().parents[1]
DEFAULT_TRACES = REPO / "tests" / "data" / "metadrive" / "metadrive_ego_traces.npz"
DEFAULT_BRAKES = REPO / "tests" / "data" / "metadrive" / "brakes.npz"
#: Steering at 10-20 m/s (``record_metadrive.py --steer-traces``), fitted beside the traces.
DEFAULT_STEER_TRACES = REPO / "tests" / "data" / "metadrive" / "steer_traces.npz"
#: ``vehicle_model`` of each kind in ``brakes.npz`` (KIND_EGO, S, M, L, XL).
BRAKE_MODELS = ("default", "s", "m", "l", "xl")

# Parameters fitted in step 2, each optimised as log(value) (they are all positive) except the
# understeer gradient, which is optimised as is.
FITTED = ("wheelbase_scale", "slip_arm_scale", "understeer_gradient", "steer_time_constant",
          "curvature_time_constant", "saturation_time_constant", "turn_drag", "yaw_inertia_scale")
LOG_FITTED = ("wheelbase_scale", "slip_arm_scale", "steer_time_constant", "curvature_time_constant",
              "saturation_time_constant", "turn_drag", "yaw_inertia_scale")
# Residual scales: the acceptance tolerances for speed and heading, and 2 m for position.
SPEED_SCALE, HEADING_SCALE, POSITION_SCALE = 0.5, 0.05, 2.0


def load_traces(*paths: Path) -> dict[str, dict[str, np.ndarray]]:
    """Returns {trace name: {field: array}} from npz files of ``<trace>/<field>`` keys."""
    traces: dict[str, dict[str, np.ndarray]] = {}
    for path in paths:
        with np.load(path) as data:
            for key in data.files:
                name, field = key.split("/", 1)
                traces.setdefault(name, {})[field] = data[key]
    return dict(sorted(traces.items()))


def replay(actions: jax.Array, start_pose: jax.Array, spec: dyn.VehicleSpec,
           params: dyn.DynamicsParams) -> dyn.Kinematics:
    """Open-loop replay from rest. actions (T, 2), start_pose (3,) = x, y, heading.

    Returns Kinematics with fields of shape (T + 1,): the start state then one per step.
    """
    start = dyn.initial_kinematics(start_pose[0], start_pose[1], start_pose[2])

    def body(kin, action):
        nxt = dyn.step_vehicle(kin, action, spec, params)
        return nxt, nxt

    _, states = jax.lax.scan(body, start, actions)
    return jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), start, states)


def trace_errors(trace: dict[str, np.ndarray], states: dyn.Kinematics):
    """Per-sample errors (T + 1,): speed (m/s), heading (rad, wrapped) and position distance (m),
    and the simulated and recorded displacements in the start frame (T + 1, 2)."""
    speed_err = states.speed - trace["speed"]
    heading_err = dyn.wrap_angle(states.heading - trace["heading"])
    h0 = trace["heading"][0]
    rot = jnp.array([[jnp.cos(h0), jnp.sin(h0)], [-jnp.sin(h0), jnp.cos(h0)]])
    sim = jnp.stack([states.x, states.y], -1) - trace["pos"][0]
    sim_local = sim @ rot.T
    ref_local = (trace["pos"] - trace["pos"][0]) @ rot.T
    position_err = jnp.linalg.norm(sim_local - ref_local, axis=-1)
    return speed_err, heading_err, position_err, sim_local, ref_local


def measure_longitudinal(traces) -> dict[str, float]:
    """Reads the longitudinal constants off the straight-line traces."""
    dt = 0.1
    full = traces["full_throttle"]
    dv = np.diff(full["speed"]) / dt
    engine_on = (full["action"][:, 1] == 1.0) & (full["speed"][:-1] < 80 / 3.6 - 0.05)
    max_accel = float(np.median(dv[engine_on]))

    coast = traces["coast_from_40kmh"]
    dv = np.diff(coast["speed"]) / dt
    coasting = (coast["action"][:, 1] == 0.0) & (coast["speed"][1:] > 0.2)
    idle_decel = float(-np.median(dv[coasting]))

    brake = traces["brake_from_60kmh"]
    dv = np.diff(brake["speed"]) / dt
    braking = (brake["action"][:, 1] == -1.0) & (brake["speed"][1:] > 0.5)
    brake_decel = float(-np.median(dv[braking]))

    blends = []
    for name in ("full_throttle", "half_throttle", "coast_from_40kmh"):
        tr = traces[name]
        dist = np.linalg.norm(np.diff(tr["pos"], axis=0), axis=1) / dt
        dv = np.diff(tr["speed"])
        ok = (np.abs(dv) > 0.02) & (tr["speed"][1:] > 0.5)
        blends.append((dist[ok] - tr["speed"][:-1][ok]) / dv[ok])
    blend = float(np.median(np.concatenate(blends)))

    mass = float(dyn._MASS[dyn.KIND_EGO])
    friction = float(dyn._WHEEL_FRICTION[dyn.KIND_EGO])
    return {
        "max_accel": max_accel,
        "engine_force": max_accel * mass / dyn.N_WHEELS,
        "idle_brake_decel": idle_decel,
        "idle_brake_decel_model": dyn.N_WHEELS * dyn.IDLE_BRAKE_IMPULSE / (mass * dyn.PHYSICS_STEP),
        "brake_decel": brake_decel,
        "brake_decel_over_friction_g": brake_decel / (friction * dyn.GRAVITY),
        "distance_blend": blend,
    }


def steady_brake_decels(brakes: dict) -> np.ndarray:
    """(R,) the median deceleration (m/s^2) of each brake run after its first step, while the
    car is above 1.5 m/s."""
    out = []
    for speed in brakes["speed"]:
        speed = speed[~np.isnan(speed)]
        decel = -np.diff(speed)[1:] / 0.1
        out.append(float(np.median(decel[speed[2:] > 1.5])))
    return np.asarray(out)


def _brake_run_specs(brakes: dict) -> tuple[jax.Array, dyn.VehicleSpec]:
    """Kind indices (R,) and the ``VehicleSpec`` of each brake run's class and brake force."""
    kind = jnp.asarray([BRAKE_MODELS.index(str(m)) for m in brakes["model"]], jnp.int32)
    spec = dyn._spec_from_kind(kind, jnp.full(kind.shape, dyn.EGO_ENGINE_FORCE),
                               jnp.asarray(brakes["brake_force"], jnp.float32))
    return kind, spec


def _full_brake_decel(kind, spec, params, knees) -> jax.Array:
    """(R,) ``dynamics.longitudinal_accel`` at full brake, each class's knee from ``knees``."""
    spec = spec.replace(brake_knee=jnp.asarray(knees, jnp.float32)[kind])
    return -dyn.longitudinal_accel(jnp.full(kind.shape, 10.0), jnp.full(kind.shape, -1.0), spec,
                                   params)


def model_brake_decels(brakes: dict, params: dyn.DynamicsParams, knees=None) -> np.ndarray:
    """(R,) the model's full-brake deceleration for each run's class and brake force (the
    classes' own knees unless ``knees`` (5,) is given)."""
    kind, spec = _brake_run_specs(brakes)
    knees = dyn._BRAKE_KNEE if knees is None else knees
    return np.asarray(_full_brake_decel(kind, spec, params, knees))


def fit_brakes(brakes: dict, params: dyn.DynamicsParams, steps: int = 3000):
    """Least squares (Adam on the five knees, the slide slope and the cap ratio) of
    ``model_brake_decels`` against ``steady_brake_decels``. Returns (knees (5,), params with the
    fitted slope and cap)."""
    import optax

    target = jnp.asarray(steady_brake_decels(brakes), jnp.float32)
    kind, spec = _brake_run_specs(brakes)

    def with_theta(theta):
        return dataclasses.replace(params, brake_slide_slope=theta[5], brake_cap_ratio=theta[6])

    def loss(theta):
        decel = _full_brake_decel(kind, spec, with_theta(theta), theta[:5])
        return jnp.mean(jnp.square(decel - target))

    opt = optax.adam(1e-2)

    @jax.jit
    def step(theta, state):
        updates, state = opt.update(jax.grad(loss)(theta), state, theta)
        return optax.apply_updates(theta, updates), state

    theta = jnp.concatenate([jnp.asarray(dyn._BRAKE_KNEE, jnp.float32),
                             jnp.stack([params.brake_slide_slope, params.brake_cap_ratio])])
    state = opt.init(theta)
    for _ in range(steps):
        theta, state = step(theta, state)
    return np.asarray(theta[:5]), with_theta(theta)


def _pack(params: dyn.DynamicsParams) -> jax.Array:
    values = []
    for name in FITTED:
        v = getattr(params, name)
        values.append(jnp.log(v) if name in LOG_FITTED else v)
    return jnp.stack(values)


def _unpack(theta: jax.Array, base: dyn.DynamicsParams) -> dyn.DynamicsParams:
    updates = {}
    for i, name in enumerate(FITTED):
        updates[name] = jnp.exp(theta[i]) if name in LOG_FITTED else theta[i]
    return dataclasses.replace(base, **updates)


def make_residuals(traces, spec, base):
    """theta -> concatenated, per-trace normalised residuals (each trace weighs the same)."""
    arrays = [(jnp.asarray(tr["action"], jnp.float32),
               jnp.asarray([tr["pos"][0, 0], tr["pos"][0, 1], tr["heading"][0]], jnp.float32),
               tr) for tr in traces.values()]

    def residuals(theta):
        params = _unpack(theta, base)
        parts = []
        for actions, start, tr in arrays:
            states = replay(actions, start, spec, params)
            se, he, _, sim_local, ref_local = trace_errors(tr, states)
            w = 1.0 / np.sqrt(se.shape[0])
            # x and y separately: the gradient of a Euclidean norm is undefined at 0.
            pe = (sim_local - ref_local).reshape(-1)
            parts += [w * se / SPEED_SCALE, w * he / HEADING_SCALE, w * pe / POSITION_SCALE]
        return jnp.concatenate(parts)

    return residuals


def fit_lateral(traces, spec, base, iterations: int = 25):
    """Levenberg-Marquardt on the FITTED parameters; returns the fitted DynamicsParams."""
    residuals = jax.jit(make_residuals(traces, spec, base))
    jacobian = jax.jit(jax.jacfwd(make_residuals(traces, spec, base)))
    theta = _pack(base)
    r = residuals(theta)
    cost = float(r @ r)
    damping = 1e-2
    for it in range(iterations):
        jac = jacobian(theta)
        jtj = jac.T @ jac
        grad = jac.T @ r
        improved, relative = False, 0.0
        for _ in range(8):
            step = jnp.linalg.solve(jtj + damping * jnp.diag(jnp.diag(jtj) + 1e-9), -grad)
            r_new = residuals(theta + step)
            cost_new = float(r_new @ r_new)
            if np.isfinite(cost_new) and cost_new < cost:
                theta, r, damping, improved = theta + step, r_new, damping * 0.3, True
                relative = (cost - cost_new) / cost
                cost = cost_new
                break
            damping *= 10.0
        print(f"  iteration {it}: cost {cost:.5f}")
        if not improved or relative < 1e-6:
            break
    return _unpack(theta, base)


def error_table(traces, spec, params) -> str:
    """Markdown table of per-trace RMS errors of the open-loop replay."""
    replay_jit = jax.jit(replay)
    lines = ["| trace | steps | speed RMS (m/s) | heading RMS (rad) | position RMS (m) "
             "| final position error (m) | final distance (m) |",
             "|---|---|---|---|---|---|---|"]
    for name, tr in traces.items():
        start = jnp.asarray([tr["pos"][0, 0], tr["pos"][0, 1], tr["heading"][0]], jnp.float32)
        states = replay_jit(jnp.asarray(tr["action"], jnp.float32), start, spec, params)
        se, he, pe, _, ref_local = trace_errors(tr, states)
        rms = lambda e: float(jnp.sqrt(jnp.mean(jnp.square(e))))  # noqa: E731
        lines.append(f"| {name} | {tr['action'].shape[0]} | {rms(se):.3f} | {rms(he):.4f} | "
                     f"{rms(pe):.2f} | {float(pe[-1]):.2f} | "
                     f"{float(jnp.linalg.norm(ref_local[-1])):.1f} |")
    return "\n".join(lines)


def turn_radius_table(traces, spec, params) -> str:
    """Markdown table: steady turning radius of MetaDrive and of the model for the steer traces.

    MetaDrive's radius is distance over heading change in the last 10 steps before the car left
    the road; the model's is 1 / steady_curvature at the wheel angle and MetaDrive's speed.
    """
    lines = ["| trace | steering | speed (m/s) | MetaDrive radius (m) | model radius (m) |",
             "|---|---|---|---|---|"]
    for name, tr in traces.items():
        if not name.startswith("steer"):
            continue
        out = np.flatnonzero(tr["out"])
        end = int(out[0]) if out.size else tr["action"].shape[0]
        window = slice(end - 10, end)
        dist = np.linalg.norm(np.diff(tr["pos"], axis=0), axis=1)[window].sum()
        turn = np.diff(np.unwrap(tr["heading"]))[window].sum()
        speed = float(tr["speed"][window].mean())
        steer_action = float(tr["action"][end - 1, 0])
        curvature = dyn.steady_curvature(jnp.float32(steer_action) * spec.max_steer,
                                         jnp.float32(speed), spec, params)
        lines.append(f"| {name} | {steer_action:+.1f} | {speed:.2f} | {dist / abs(turn):.2f} | "
                     f"{1.0 / abs(float(curvature)):.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--traces", type=Path, nargs="+",
                        default=[DEFAULT_TRACES, DEFAULT_STEER_TRACES],
                        help="trace files (npz of <trace>/<field> keys); default: the ego traces "
                             "and the steering traces at speed")
    parser.add_argument("--brakes", type=Path, default=DEFAULT_BRAKES,
                        help="MetaDrive brake runs (npz, record_metadrive.py --brakes)")
    parser.add_argument("--no-fit", action="store_true", help="only print the table for the "
                        "current default_dynamics_params()")
    args = parser.parse_args()
    traces = load_traces(*args.traces)

    measured = measure_longitudinal(traces)
    print("## Longitudinal constants read off the traces\n")
    for key, value in measured.items():
        print(f"- {key}: {value:.4f}")

    spec = dyn.ego_spec()
    params = dyn.default_dynamics_params()
    with np.load(args.brakes) as f:
        brakes = {k: f[k] for k in f.files}
    knees = None
    if not args.no_fit:
        knees, params = fit_brakes(brakes, params)
        print("\n## Brake model fitted to the brake runs\n")
        print(f"- knees (ego, S, M, L, XL): {np.round(knees, 4).tolist()} m/s^2")
        print(f"- brake_slide_slope: {float(params.brake_slide_slope):.4f}")
        print(f"- brake_cap_ratio: {float(params.brake_cap_ratio):.4f}")
    error = model_brake_decels(brakes, params, knees) - steady_brake_decels(brakes)
    print(f"\nFull-brake deceleration against the {len(error)} brake runs: RMS "
          f"{np.sqrt(np.mean(error ** 2)):.3f} m/s^2, worst {np.max(np.abs(error)):.3f} m/s^2")
    if not args.no_fit:
        base = dataclasses.replace(
            params,
            distance_blend=jnp.float32(measured["distance_blend"]),
        )
        print("\n## Fitting the lateral constants\n")
        params = fit_lateral(traces, spec, base)
        print("\n## Fitted parameters\n")
        for name in FITTED:
            print(f"- {name}: {float(getattr(params, name)):.5g}")

    print("\n## Open-loop replay errors (ego spec, "
          f"{'fitted' if not args.no_fit else 'default'} parameters)\n")
    print(error_table(traces, spec, params))
    print("\n## Steady turning radius\n")
    print(turn_radius_table(traces, spec, params))


if __name__ == "__main__":
    main()
