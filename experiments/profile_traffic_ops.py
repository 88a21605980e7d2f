"""Which source lines of the traffic step the compiled program spends its operations on.

    python -m experiments.profile_traffic_ops                        # SafeDrive-v1, 4096 envs
    python -m experiments.profile_traffic_ops --env SafeDrive-v0 --top 30

Compiles ``jit(vmap(traffic.step_traffic))`` over a batch of states from a short random-action
rollout (as ``experiments.profile_step`` does), prints XLA's cost analysis (flops, bytes) and
the time of one call (best of ``--repeats``), then counts the elements every operation of the
optimised HLO produces (broadcasts, bitcasts, copies and parameters left out) and attributes
them to the source line in the HLO's metadata. A count, not a time: it says where the
arithmetic is, and it does not move with the machine's load, unlike the timings.
"""
from __future__ import annotations

import argparse
import collections
import re

import jax
import jax.numpy as jnp

from experiments.profile_step import _best, rolled_out_batch

_FREE_OPS = {"broadcast", "bitcast", "parameter", "fusion", "constant", "tuple",
             "get-tuple-element", "copy"}


def _table(lines: list[str], name: str) -> dict[int, str]:
    start = lines.index(name)
    table = {}
    for line in lines[start + 1:]:
        match = re.match(r"^(\d+) (.*)$", line)
        if not match:
            break
        table[int(match.group(1))] = match.group(2)
    return table


def element_ops_by_line(hlo_text: str) -> collections.Counter:
    """Elements produced per source location ``file:line function`` over the HLO's operations."""
    lines = hlo_text.split("\n")
    files, functions = _table(lines, "FileNames"), _table(lines, "FunctionNames")
    locations, frames = _table(lines, "FileLocations"), _table(lines, "StackFrames")

    def where(frame_id: int) -> str:
        location = locations[int(re.search(r"file_location_id=(\d+)", frames[frame_id]).group(1))]
        file_id = int(re.search(r"file_name_id=(\d+)", location).group(1))
        function_id = int(re.search(r"function_name_id=(\d+)", location).group(1))
        line = re.search(r"line=(\d+)", location).group(1)
        return f"{files[file_id].strip(chr(34)).split('/')[-1]}:{line} {functions[function_id].strip(chr(34))}"

    counts: collections.Counter = collections.Counter()
    for match in re.finditer(r"= \w+\[([\d,]+)\][^ ]* ([\w-]+)\(.*?stack_frame_id=(\d+)", hlo_text):
        shape, op, frame_id = match.groups()
        if op in _FREE_OPS:
            continue
        size = 1
        for dim in shape.split(","):
            size *= int(dim)
        counts[where(int(frame_id))] += size
    return counts


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.profile_traffic_ops")
    parser.add_argument("--env", default="SafeDrive-v1")
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--top", type=int, default=20)
    args = parser.parse_args(argv)

    import envs
    from envs.safedrive import traffic
    from envs.safedrive.types import road_view

    env = envs.make(args.env)
    p, c, B = env.default_params, env.config, args.num_envs
    states = rolled_out_batch(env, p, B).env

    def stage(st):
        road = road_view(p.maps, st.map_index)
        e = st.ego
        far = (jnp.zeros(road.length.shape), jnp.zeros(road.length.shape))
        ego = traffic.EgoOnRoad(route_pos=e.route_pos, seg=e.seg, s=e.s, d=e.d, frenet=far,
                                speed=e.kin.speed, length=e.spec.length, width=e.spec.width)
        return traffic.step_traffic(st.traffic, st.objects, road, ego, p.traffic_speed_kmh,
                                    p.dynamics, st.step, junctions=c.junctions,
                                    branching=c.branching)

    compiled = jax.jit(jax.vmap(stage)).lower(states).compile()
    best = _best(compiled, (states,), args.repeats)
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    counts = element_ops_by_line(compiled.as_text())
    total = sum(counts.values())
    cars, scenes = states.traffic.seg.shape[-1], states.objects.box_s.shape[-1]
    pairs = B * cars * (cars + 2 * scenes + 1)  # each car against every obstacle row
    print(f"{args.env}, {B} envs: traffic step {best * 1e3:.1f} ms (best of {args.repeats}); "
          f"XLA cost analysis {cost['flops']:.3g} flops, {cost['bytes accessed']:.3g} bytes; "
          f"{total:.3g} elements produced, {total / pairs:.0f} per (car, obstacle) pair")
    print("\n| share | source line |\n|---|---|")
    for where, count in counts.most_common(args.top):
        print(f"| {100 * count / total:.1f}% | `{where}` |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
