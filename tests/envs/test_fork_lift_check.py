"""tools/fork_lift_check.py: snippets that start low and climb are counted, others not."""

import numpy as np
import pytest


def test_climbs_needs_a_low_start_and_a_rise_within_the_window(load_tool):
    t = load_tool("fork_lift_check")
    assert t.climbs(np.array([0.05, 0.06, 0.09, 0.14]), low=0.12, rise=0.03, frames=20) == (True, True)
    assert t.climbs(np.array([0.05, 0.05, 0.04, 0.02]), low=0.12, rise=0.03, frames=20) == (True, False)
    assert t.climbs(np.array([0.14, 0.20]), low=0.12, rise=0.03, frames=20) == (False, False)
    assert t.climbs(np.array([0.05, 0.05, 0.10]), low=0.12, rise=0.03, frames=2) == (True, False)  # rise too late
    # a lift that follows a grasp (the opening changes first) is not a retreat
    z, g = np.array([0.03, 0.03, 0.03, 0.08, 0.14]), np.array([0.0, 0.0, 0.4, 0.8, 0.8])
    assert t.climbs(z, low=0.12, rise=0.03, frames=20, gripper=g) == (True, False)
    assert t.climbs(z, low=0.12, rise=0.03, frames=20) == (True, True)


def test_count_reads_a_lerobot_dataset_and_uses_forward_kinematics(tmp_path, load_tool):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    from corevla.envs.langswitch import layout as L
    from corevla.geometry import pose_matrix
    from corevla.synth.arm import ArmModel

    t = load_tool("fork_lift_check")
    arm = ArmModel(base_pose=pose_matrix(np.array([L.ROBOT_BASE_X, 0.0, 0.0]), np.array([1.0, 0, 0, 0])))
    # joint 3 (xArm6 "joint3") raises the forearm: find two configurations 5 cm apart in TCP z
    q_low = np.array([0.0, 0.6, -0.6, 0.0, 1.5, 0.0, 0.0])
    q_high = q_low.copy()
    for d in np.linspace(0.0, 1.0, 101):
        q_high[2] = q_low[2] - d
        if t.tcp_heights(q_high[None], arm)[0] - t.tcp_heights(q_low[None], arm)[0] >= 0.05:
            break
    z_low = t.tcp_heights(q_low[None], arm)[0]
    assert t.tcp_heights(q_high[None], arm)[0] - z_low >= 0.05
    climb = [q_low + (q_high - q_low) * k / 9 for k in range(10)]
    stay = [q_low] * 10
    rows = [(e, f, s.astype(np.float32).tolist()) for e, ep in enumerate([climb, stay]) for f, s in enumerate(ep)]
    (tmp_path / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table({"episode_index": [r[0] for r in rows], "frame_index": [r[1] for r in rows],
                             "observation.state": [r[2] for r in rows]}), tmp_path / "data" / "chunk-000" / "file-000.parquet")
    c = t.count(str(tmp_path), arm, low=z_low + 0.01, rise=0.03, frames=20)
    assert c == dict(snippets=2, start_low=2, climb=1)
    with pytest.raises(SystemExit, match="no parquet"):
        t.count(str(tmp_path / "missing"), arm, 0.12, 0.03, 20)
