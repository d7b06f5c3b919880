"""How often a fork-snippet dataset's expert starts low and first climbs (issue 3 diagnosis).

A snippet starts where the policy was. If the scripted expert's first move from a lowered
TCP is a climb back to transit height, the labels teach the policy to back off near a
cube or a release spot, and it hovers. This counts, per dataset, the snippets that start
with the TCP below ``--low`` and climb at least ``--rise`` within ``--frames`` frames (TCP
by forward kinematics of the recorded joint state), counted only until the gripper first
opens or closes (a lift after a grasp or a release is not a retreat).

    .venv/bin/python tools/fork_lift_check.py /root/corevla-data/forks_r12 /root/corevla-data/forks_r14
"""

from __future__ import annotations

import argparse
import glob
import os

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402


def tcp_heights(states: np.ndarray, arm) -> np.ndarray:
    """TCP z (m) at each recorded 7-D state (FK with the xArm6 model)."""
    return np.array([arm.tcp_pose(q)[2, 3] for q in states])


def climbs(z: np.ndarray, low: float, rise: float, frames: int, gripper: np.ndarray | None = None) -> tuple[bool, bool]:
    """(starts below ``low``, climbs >= ``rise`` above its start within ``frames`` frames).

    With ``gripper`` (the recorded opening), the window also ends where the opening first
    changes by more than 0.1: the lift after a grasp or a release is not a retreat."""
    starts_low = bool(z[0] < low)
    n = min(frames, len(z))
    if gripper is not None:
        moved = np.flatnonzero(np.abs(np.asarray(gripper[:n]) - gripper[0]) > 0.1)
        n = int(moved[0]) if moved.size else n
    return starts_low, starts_low and n > 0 and bool(z[:n].max() - z[0] >= rise)


def count(root: str, arm, low: float, rise: float, frames: int) -> dict:
    import pyarrow.parquet as pq

    files = sorted(glob.glob(os.path.join(root, "data", "chunk-*", "*.parquet")))
    if not files:
        raise SystemExit(f"no parquet files under {root}/data: is it a LeRobot v3 dataset?")
    n = n_low = n_climb = 0
    for f in files:
        t = pq.read_table(f, columns=["episode_index", "frame_index", "observation.state"]).to_pandas()
        for _, g in t.groupby("episode_index"):
            s = np.stack(g.sort_values("frame_index")["observation.state"].to_numpy())[:frames]
            lo, up = climbs(tcp_heights(s, arm), low, rise, frames, gripper=s[:, 6])
            n, n_low, n_climb = n + 1, n_low + lo, n_climb + up
    return dict(snippets=n, start_low=n_low, climb=n_climb)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--low", type=float, default=0.12, help="start height (m) counted as lowered")
    ap.add_argument("--rise", type=float, default=0.03, help="climb (m) counted as backing off")
    ap.add_argument("--frames", type=int, default=20)
    a = ap.parse_args(argv)
    from corevla.envs.langswitch import layout as L
    from corevla.geometry import pose_matrix
    from corevla.synth.arm import ArmModel

    arm = ArmModel(base_pose=pose_matrix(np.array([L.ROBOT_BASE_X, 0.0, 0.0]), np.array([1.0, 0, 0, 0])))
    for root in a.datasets:
        c = count(root, arm, a.low, a.rise, a.frames)
        print(f"{root}: {c['snippets']} snippets, {c['start_low']} start below {a.low * 100:.0f} cm, "
              f"{c['climb']} of them climb >= {a.rise * 100:.0f} cm within {a.frames} frames, before the gripper moves")


if __name__ == "__main__":
    main()
