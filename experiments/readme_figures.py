"""The README's pictures of trained policies: a GIF, a trajectory figure and training curves.

    python -m lstc_jax.train --total-steps 1e6 --seed 0 --eval-groups 2 --out runs/readme-0
    python -m lstc_jax.train --total-steps 1e6 --seed 1 --eval-groups 2 --out runs/readme-1
    python -m experiments.readme_figures --runs runs/readme-0 runs/readme-1 --out docs

Writes ``OUT/policy.gif`` (the first run's deterministic policy on a test map, ego view),
``OUT/trajectories.png`` (episodes of it on one test map, crashes marked) and
``OUT/training_curves.png`` (mean and min-max band over the runs).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import jax

from envs.safedrive import media, trajectory_plot, viewer
from lstc_jax import curves
from lstc_jax.evaluate import load_run
from lstc_jax.networks import deterministic_action


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=Path, nargs="+", required=True, help="run folders (seeds)")
    p.add_argument("--out", type=Path, default=Path("docs"))
    p.add_argument("--steps", type=int, default=300, help="GIF length, env steps")
    p.add_argument("--size", type=int, default=320, help="GIF frame size, pixels")
    p.add_argument("--episodes", type=int, default=8, help="episodes in the trajectory figure")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    static, _, trainer, spec, state = load_run(args.runs[0])

    def policy(_state, obs):
        return deterministic_action(trainer.networks, state.params, obs[None])[0]

    params = spec.test_params
    frames = viewer.rollout_frames(spec.env, params, jax.random.key(0), policy, steps=args.steps,
                                   size=(args.size, args.size), every=2)
    print(media.save_gif(frames, args.out / "policy.gif", fps=5))
    one_map = params.replace(maps=jax.tree_util.tree_map(lambda x: x[:1], params.maps))
    trajectories, crashes = [], []
    for key in jax.random.split(jax.random.key(1), args.episodes):
        states, tss = viewer.rollout(spec.env, one_map, key, policy, steps=1000)
        xy, crash = trajectory_plot.episode_points(states, tss)
        trajectories.append(xy)
        crashes.append(crash)
    print(trajectory_plot.plot_trajectories(viewer.pull_env(one_map.maps, 0), trajectories, crashes,
                                   args.out / "trajectories.png",
                                   title=f"{static.algo}: {args.episodes} episodes, test map 0"))
    curves.plot_training_curves({static.algo: [r / "metrics.csv" for r in args.runs]},
                                args.out / "training_curves.png")
    print(args.out / "training_curves.png")


if __name__ == "__main__":
    main()
