"""The unified LangSwitch tabletop as a ManiSkill3 task ("LangSwitch-v1").

One scene admits all five skills: an xArm6 with a Robotiq gripper and a wrist camera,
four coloured cubes, two bins and two target markers on ManiSkill's table. The layout
(colours, poses) comes from :func:`layout.sample_layout` through ``reset(options=...)``;
the success predicate of the *current* instruction is evaluated at every control step
(``info["success"]``) and ``set_instruction`` switches which predicate counts.
"""

from __future__ import annotations

import warnings

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

from corevla.envs.langswitch import layout as L
from corevla.envs.langswitch.instructions import COLORS, SLOTS, Instruction
from corevla.envs.langswitch.skills import SceneView, success

CAMERA_NAMES = ("base_camera", "hand_camera")
BASE_CAMERA_EYE = (0.32, 0.0, 0.50)
BASE_CAMERA_TARGET = (-0.14, 0.0, 0.0)
BASE_CAMERA_FOV = 1.15


@register_env("LangSwitch-v1", max_episode_steps=1200)
class LangSwitchTask(BaseEnv):
    SUPPORTED_ROBOTS = ["xarm6_robotiq_wristcam", "xarm6_robotiq"]

    def __init__(self, *args, robot_uids="xarm6_robotiq_wristcam", camera_size=128, **kwargs):
        self.camera_size = int(camera_size)
        self.instruction: Instruction | None = None
        self.layout: L.Layout | None = None
        self.initial_xy = np.zeros((L.N_CUBES, 2))
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ scene
    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=BASE_CAMERA_EYE, target=BASE_CAMERA_TARGET)
        s = self.camera_size
        return [CameraConfig("base_camera", pose, s, s, BASE_CAMERA_FOV, 0.01, 10)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.45, 0.55, 0.55], [-0.15, 0.0, 0.05])
        return CameraConfig("render_camera", pose, 384, 384, 1.0, 0.01, 10)

    def _load_agent(self, options: dict):
        with warnings.catch_warnings():
            # the xArm6's passive gripper joints get a float64 gymnasium Box, which gymnasium
            # warns about at every agent load; nothing reads that action space
            warnings.filterwarnings("ignore", message=r".*Box (low|high)'s precision lowered", category=UserWarning)
            super()._load_agent(options, sapien.Pose(p=[L.ROBOT_BASE_X, 0, 0]))

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=0.0)
        self.table_scene.build()
        self.cubes = []
        for i in range(L.N_CUBES):
            b = self.scene.create_actor_builder()
            h = [L.CUBE_HALF] * 3
            b.add_box_collision(half_size=h)
            b.add_box_visual(half_size=h, material=sapien.render.RenderMaterial(base_color=[1, 1, 1, 1]))
            b.initial_pose = sapien.Pose(p=[0.3 * i, 1.0, L.CUBE_HALF])
            self.cubes.append(b.build(name=f"cube_{i}"))
        self.bins = {s: self._build_bin(s) for s in SLOTS}
        self.markers = {s: self._build_marker(s) for s in SLOTS}

    def _build_bin(self, slot: str):
        b = self.scene.create_actor_builder()
        mat = sapien.render.RenderMaterial(base_color=[0.55, 0.42, 0.30, 1])
        r, t, hgt = L.BIN_INNER_HALF, L.BIN_WALL, L.BIN_HEIGHT
        parts = [
            ([0, 0, t / 2], [r + t, r + t, t / 2]),  # floor
            ([r + t / 2, 0, hgt / 2], [t / 2, r + t, hgt / 2]),
            ([-r - t / 2, 0, hgt / 2], [t / 2, r + t, hgt / 2]),
            ([0, r + t / 2, hgt / 2], [r, t / 2, hgt / 2]),
            ([0, -r - t / 2, hgt / 2], [r, t / 2, hgt / 2]),
        ]
        for p, half in parts:
            b.add_box_collision(pose=sapien.Pose(p=p), half_size=half)
            b.add_box_visual(pose=sapien.Pose(p=p), half_size=half, material=mat)
        b.initial_pose = sapien.Pose(p=[*L.BIN_CENTER[slot], 0.0])
        return b.build_kinematic(name=f"bin_{slot}")

    def _build_marker(self, slot: str):
        b = self.scene.create_actor_builder()
        b.add_cylinder_visual(
            radius=L.MARKER_RADIUS,
            half_length=0.0015,
            pose=sapien.Pose(q=[0.7071068, 0, 0.7071068, 0]),
            material=sapien.render.RenderMaterial(base_color=[0.95, 0.95, 0.95, 1]),
        )
        b.add_cylinder_visual(
            radius=L.MARKER_RADIUS * 0.45,
            half_length=0.002,
            pose=sapien.Pose(q=[0.7071068, 0, 0.7071068, 0]),
            material=sapien.render.RenderMaterial(base_color=[0.1, 0.1, 0.1, 1]),
        )
        b.initial_pose = sapien.Pose(p=[*L.MARKER_CENTER[slot], 0.0015])
        return b.build_kinematic(name=f"marker_{slot}")

    # ---------------------------------------------------------------- episode
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        self.table_scene.initialize(env_idx)
        # ManiSkill's table scene does not know the wrist-camera xArm6: place it here.
        self.agent.reset(torch.as_tensor(self.agent.keyframes["rest"].qpos[None], dtype=torch.float32))
        self.agent.robot.set_pose(sapien.Pose([L.ROBOT_BASE_X, 0, 0]))
        lay: L.Layout = options.get("layout") or L.sample_layout(0)
        self.layout = lay
        for i, cube in enumerate(self.cubes):
            yaw = lay.cube_yaw[i]
            q = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
            cube.set_pose(Pose.create_from_pq(p=[*lay.cube_xy[i], L.CUBE_HALF], q=q))
            _set_color(cube, COLORS[lay.colors[i]])
        for s in SLOTS:
            self.bins[s].set_pose(Pose.create_from_pq(p=[*lay.bins[s], 0.0]))
            self.markers[s].set_pose(Pose.create_from_pq(p=[*lay.markers[s], 0.0015]))
        self.initial_xy = lay.cube_xy.copy()
        self.instruction = options.get("instruction")

    def set_instruction(self, instruction: Instruction | None) -> None:
        self.instruction = instruction

    # ------------------------------------------------------------- evaluation
    def scene_view(self) -> SceneView:
        """Numpy snapshot of what the success predicates read."""
        pos = np.stack([c.pose.p[0].cpu().numpy() for c in self.cubes]).astype(np.float64)
        quat = np.stack([c.pose.q[0].cpu().numpy() for c in self.cubes]).astype(np.float64)
        grasped = np.array([bool(self.agent.is_grasping(c)[0]) for c in self.cubes])
        lay = self.layout
        return SceneView(
            colors=lay.colors,
            cube_pos=pos,
            cube_quat=quat,
            grasped=grasped,
            initial_xy=self.initial_xy,
            bins={s: self.bins[s].pose.p[0, :2].cpu().numpy().astype(np.float64) for s in SLOTS},
            markers={s: self.markers[s].pose.p[0, :2].cpu().numpy().astype(np.float64) for s in SLOTS},
        )

    def evaluate(self):
        ok = False
        if self.instruction is not None and self.layout is not None:
            ok = success(self.instruction, self.scene_view())
        return {"success": torch.tensor([ok], dtype=torch.bool, device=self.device)}

    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.agent.tcp.pose.raw_pose)

    def compute_dense_reward(self, obs, action, info):
        return torch.zeros(1, device=self.device)

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info)


def _set_color(actor, rgb) -> None:
    """Recolour every visual shape of a cube (colours are drawn per episode)."""
    for obj in actor._objs:
        comp = obj.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in comp.render_shapes:
            for part in getattr(shape, "parts", [shape]):
                part.material.set_base_color([*rgb, 1.0])
