"""LangSwitch as an embodiment: observe, step, read/write scene state, switch instructions.

Physics runs every control step (20 Hz, ``pd_joint_pos``: 6 joint targets + gripper);
cameras are rendered only when :meth:`observe` asks for them (policy query ticks).
"""

from __future__ import annotations

import numpy as np

from corevla.runtime import prepare_simulator
from corevla.types import CameraFrame, ObjectPose, Observation, SceneState

prepare_simulator()

import gymnasium as gym  # noqa: E402
import sapien  # noqa: E402
import torch  # noqa: E402

from corevla.envs.langswitch import layout as L  # noqa: E402
from corevla.envs.langswitch import task as _task  # noqa: E402,F401  (registers LangSwitch-v1)
from corevla.envs.langswitch.instructions import Instruction, parse  # noqa: E402
from corevla.envs.langswitch.skills import SceneView, success  # noqa: E402

GRIPPER_OPEN = 0.0
GRIPPER_CLOSED = 0.81
ARM_DOF = 6
# OpenCV camera axes expressed in SAPIEN's camera frame (x forward, y left, z up).
_CV_FROM_SAPIEN = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
IMAGE_KEYS = {"base_camera": "base", "hand_camera": "wrist"}


class LangSwitchEnv:
    """One LangSwitch episode at a time, single (non-batched) CPU simulation."""

    def __init__(self, camera_size: int = 128, render: bool = True, human_render: bool = False):
        self.camera_size = camera_size
        kwargs = dict(
            obs_mode="state_dict",
            control_mode="pd_joint_pos",
            render_mode="rgb_array" if human_render else None,
            camera_size=camera_size,
            # the wrist camera's size comes from the agent's own config: override it too
            sensor_configs={"hand_camera": {"width": camera_size, "height": camera_size}},
            sim_backend="physx_cpu",
            render_backend="cpu",
        )
        if not render:
            kwargs["render_backend"] = "cpu"
        self.gym = gym.make("LangSwitch-v1", **kwargs)
        self.task: _task.LangSwitchTask = self.gym.unwrapped
        self.elapsed_steps = 0
        self.success_now = False
        self.ever_success = False
        self._seg_ids: dict[str, int] | None = None
        self.episode_seed: int | None = None  # the seed of the last reset; seeds the planner's RNGs
        self.resets = 0

    # ----------------------------------------------------------------- episode
    def reset(self, seed: int, instruction: Instruction | str | None = None) -> SceneView:
        """Start episode ``seed``: the same seed gives the same episode whatever ran before.

        The physics scene is rebuilt (ManiSkill ``reconfigure``, about 0.2 s): a reset that
        only re-poses the actors kept the solver's state from the previous episode, and the
        scripted expert's grasp at one seed then depended on which seed this process had
        played before (docs/results.md, session 37).
        """
        lay = L.sample_layout(seed)
        ins = parse(instruction) if isinstance(instruction, str) else instruction
        self.gym.reset(seed=seed, options={"layout": lay, "instruction": ins, "reconfigure": True})
        self._seg_ids = None  # a rebuilt scene may number its entities anew
        self.episode_seed, self.resets = int(seed), self.resets + 1
        self.elapsed_steps = 0
        self.success_now = self._eval()
        self.ever_success = False
        return self.view()

    @property
    def layout(self) -> L.Layout:
        return self.task.layout

    @property
    def instruction(self) -> Instruction | None:
        return self.task.instruction

    def set_instruction(self, instruction: Instruction | str) -> None:
        """Switch which success predicate counts (an online language switch)."""
        ins = parse(instruction) if isinstance(instruction, str) else instruction
        self.task.set_instruction(ins)
        self.success_now = self._eval()

    def step(self, action: np.ndarray) -> bool:
        """One control step; returns the current instruction's success predicate."""
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (ARM_DOF + 1,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 7 finite numbers (6 joint targets + gripper), got {a!r}")
        _, _, _, _, info = self.gym.step(a)
        self.elapsed_steps += 1
        self.success_now = bool(info["success"][0])
        self.ever_success |= self.success_now
        return self.success_now

    def _eval(self) -> bool:
        return bool(self.task.evaluate()["success"][0])

    # ------------------------------------------------------------------- state
    def view(self) -> SceneView:
        return self.task.scene_view()

    def success(self, instruction: Instruction) -> bool:
        return success(instruction, self.view())

    @property
    def robot(self):
        return self.task.agent.robot

    def qpos(self) -> np.ndarray:
        return self.robot.get_qpos()[0].cpu().numpy().astype(np.float64)

    def proprio(self) -> np.ndarray:
        """7-D state: 6 arm joints + the gripper's driven knuckle joint."""
        q = self.qpos()
        return np.concatenate([q[:ARM_DOF], [self.gripper_opening(q)]]).astype(np.float32)

    def gripper_opening(self, q: np.ndarray | None = None) -> float:
        q = self.qpos() if q is None else q
        names = [j.name for j in self.robot.get_active_joints()]
        return float(q[names.index("right_outer_knuckle_joint")])

    def tcp_pose(self) -> sapien.Pose:
        return self.task.agent.tcp.pose.sp

    def scene_state(self) -> SceneState:
        objs = {}
        for color, cube in zip(self.layout.colors, self.task.cubes):
            p = cube.pose
            objs[color] = ObjectPose(color, p.p[0].cpu().numpy().astype(np.float64), p.q[0].cpu().numpy().astype(np.float64))
        return SceneState(qpos=self.qpos(), objects=objs)

    def set_scene_state(self, state: SceneState) -> None:
        """Write arm configuration and object poses (zero velocities)."""
        from mani_skill.utils.structs.pose import Pose

        self.robot.set_qpos(torch.as_tensor(state.qpos[None], dtype=torch.float32))
        self.robot.set_qvel(torch.zeros_like(self.robot.get_qvel()))
        for color, op in state.objects.items():
            cube = self.task.cubes[self.layout.cube_index(color)]
            cube.set_pose(Pose.create_from_pq(p=op.position[None], q=op.quaternion[None]))
            cube.set_linear_velocity(torch.zeros((1, 3)))
            cube.set_angular_velocity(torch.zeros((1, 3)))
        self.task.agent.controller.reset()
        self.success_now = self._eval()

    def set_object_pose(self, color: str, position: np.ndarray, quaternion: np.ndarray) -> None:
        """Move one cube (zero velocities), leaving the arm and its controller as they are."""
        from mani_skill.utils.structs.pose import Pose

        cube = self.task.cubes[self.layout.cube_index(color)]
        cube.set_pose(Pose.create_from_pq(p=np.asarray(position)[None], q=np.asarray(quaternion)[None]))
        cube.set_linear_velocity(torch.zeros((1, 3)))
        cube.set_angular_velocity(torch.zeros((1, 3)))
        self.success_now = self._eval()

    def snapshot(self) -> dict:
        """The whole simulator state (every body's pose and velocity and the arm's joints,
        ManiSkill's ``get_state_dict``) and the episode's counters, for :meth:`restore`: a
        rollout forked from here and undone (per-query expert labels, demos.py)."""
        return dict(
            sim=_clone(self.task.get_state_dict()),
            elapsed=self.elapsed_steps,
            ms_elapsed=self.task._elapsed_steps.clone(),
            success=(self.success_now, self.ever_success),
        )

    def restore(self, snap: dict) -> None:
        """Go back to a :meth:`snapshot`; the next action sets the controller's targets anew."""
        self.task.set_state_dict(_clone(snap["sim"]))
        self.task._elapsed_steps = snap["ms_elapsed"].clone()
        self.elapsed_steps = snap["elapsed"]
        self.success_now, self.ever_success = snap["success"]

    # --------------------------------------------------------------- cameras
    def segmentation_ids(self) -> dict[str, int]:
        """Entity name -> segmentation id (cubes by colour, robot links by link name)."""
        if self._seg_ids is None:
            ids = {}
            for sid, obj in self.task.segmentation_id_map.items():
                ids[obj.name] = int(sid)
            self._seg_ids = ids
        colors = self.layout.colors
        out = {colors[i]: self._seg_ids[f"cube_{i}"] for i in range(L.N_CUBES)}
        out.update({k: v for k, v in self._seg_ids.items() if not k.startswith("cube_")})
        return out

    def render_frames(self) -> dict[str, CameraFrame]:
        """Render both cameras ("base", "wrist"): RGB, depth (m), instance segmentation, calibration."""
        t = self.task
        t.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        frames = {}
        for name, sensor in t.scene.sensors.items():
            sensor.capture()
            obs = sensor.get_obs(rgb=True, depth=True, segmentation=True, position=False)
            params = sensor.get_params()
            rgb = obs["rgb"][0].cpu().numpy().astype(np.uint8)
            depth = obs["depth"][0, ..., 0].cpu().numpy().astype(np.float32) / 1000.0
            seg = obs["segmentation"][0, ..., 0].cpu().numpy().astype(np.int32)
            cam2world_gl = params["cam2world_gl"][0].cpu().numpy().astype(np.float64)
            # cam2world_gl uses OpenGL axes (x right, y up, z backward): flip y and z.
            cam2world = cam2world_gl @ np.diag([1.0, -1.0, -1.0, 1.0])
            K = params["intrinsic_cv"][0].cpu().numpy().astype(np.float64)
            K[:2, 2] -= 0.5  # ManiSkill puts pixel centres at +0.5; OpenCV has them on integers
            frames[IMAGE_KEYS[name]] = CameraFrame(
                rgb=rgb,
                depth=depth,
                segmentation=seg,
                intrinsic=K,
                cam2world=cam2world,
            )
        return frames

    def observe(self, with_frames: bool = False) -> Observation:
        frames = self.render_frames()
        images = {k: f.rgb for k, f in frames.items()}
        return Observation(
            images=images,
            state=self.proprio(),
            frames=frames if with_frames else {},
            seg_ids=self.segmentation_ids() if with_frames else {},
        )

    def render_human(self) -> np.ndarray:
        return self.task.render()[0].cpu().numpy().astype(np.uint8)

    def close(self) -> None:
        self.gym.close()


def _clone(state):
    """A deep copy of a (nested) dict of tensors."""
    if isinstance(state, dict):
        return {k: _clone(v) for k, v in state.items()}
    return state.clone() if isinstance(state, torch.Tensor) else state
