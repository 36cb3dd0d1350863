"""How much of an action's nominal delta LIBERO's OSC_POSE controller executes per step:
a constant rotation (about x) and a constant translation (along x) command of a few sizes,
from the same reset, for ``--steps`` steps each; prints the achieved motion per step once
moving (the mean over the last half) against the nominal 0.5 rad / 0.05 m per unit.

    python benchmarks/libero_controller_gain.py --task libero_object:0
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="libero_object:0")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--commands", type=float, nargs="+", default=[0.2, 0.5, 1.0])
    args = ap.parse_args()

    from icwm.envs import make_env
    from icwm.envs.libero.env import MAX_POS_STEP, MAX_ROT_STEP
    from icwm.geometry import rot_from_quat, rotvec_from_rot

    env = make_env("libero", task=args.task, obs_mode="keypoints")
    half = args.steps // 2
    print(f"{args.task}, {args.steps} steps per command; per step once moving (last {half})")
    for cmd in args.commands:
        row = []
        for dim in (3, 0):  # rotation about x, translation along x
            env.reset(seed=0)
            rot0, pos0 = rot_from_quat(env.ee_pose()[3:]), env.ee_pose()[:3]
            action = np.zeros(7)
            action[dim], action[6] = cmd, -1.0
            done = []
            for _ in range(args.steps):
                env.step(action)
                pose = env.ee_pose()
                if dim == 3:
                    turn = rotvec_from_rot(rot_from_quat(pose[3:]) @ rot0.T)
                    done.append(float(np.degrees(np.linalg.norm(turn))))
                else:
                    done.append(100.0 * float(np.linalg.norm(pose[:3] - pos0)))
            per_step = (done[-1] - done[half - 1]) / (args.steps - half)
            nominal = np.degrees(cmd * MAX_ROT_STEP) if dim == 3 else 100 * cmd * MAX_POS_STEP
            unit = "deg" if dim == 3 else "cm"
            row.append(f"{per_step:.2f} / {nominal:.2f} {unit} ({per_step / nominal:.0%})")
        print(f"command {cmd:.2f}: rotation {row[0]}, translation {row[1]}")
    env.close()


if __name__ == "__main__":
    main()
