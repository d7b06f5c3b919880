"""Forward-kinematic arm rendering (App. "Observation Synthesis Details", Arm rendering).

The arm is drawn at any joint configuration from the robot's URDF and meshes: a
pinocchio forward-kinematics chain places every link, and a deterministic compiled
rasteriser (:mod:`corevla.synth.raster`) draws the meshes for any calibrated camera,
giving RGB, depth and a per-link segmentation mask. Meshes are decimated once at load
(fast-simplification) and cached on disk. The Robotiq 2F-85 gripper is driven by one
opening value through its mimic law. A wrist-camera pose follows from FK of a mount
link plus a fixed offset.

Robot files come from ``$COREVLA_XARM6_DIR`` (default: the shared ManiSkill-XArm6 copy).
An optional pyrender backend (:class:`PyrenderArmRenderer`) sets ``PYOPENGL_PLATFORM``.
"""

from __future__ import annotations

import hashlib
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from corevla.synth.errors import SynthesisError, SynthesisInputError
from corevla.synth.raster import rasterize, rasterize_numpy
from corevla.synth.splat import check_camera

DEFAULT_XARM6_DIR = "/work/shared/assets/maniskill/robots/xarm6"
XARM6_URDF = "xarm6_robotiq.urdf"
# Active-joint order of the ManiSkill/SAPIEN articulation (= SceneState.qpos order).
MANISKILL_XARM6_ROBOTIQ_JOINTS = (
    "joint1",
    "joint2",
    "joint3",
    "joint4",
    "joint5",
    "joint6",
    "left_outer_knuckle_joint",
    "left_inner_knuckle_joint",
    "right_outer_knuckle_joint",
    "right_inner_knuckle_joint",
    "left_inner_finger_joint",
    "right_inner_finger_joint",
)
ARM_JOINTS = MANISKILL_XARM6_ROBOTIQ_JOINTS[:6]
DECIMATION_AGG = 2  # fast-simplification aggressiveness
# Robotiq 2F-85 closed-chain mimic law: joint = multiplier * outer-knuckle opening.
ROBOTIQ_MIMIC = {
    "left_outer_knuckle_joint": 1.0,
    "right_outer_knuckle_joint": 1.0,
    "left_inner_knuckle_joint": 1.0,
    "right_inner_knuckle_joint": 1.0,
    "left_inner_finger_joint": -1.0,
    "right_inner_finger_joint": -1.0,
}
# OpenCV camera axes (x right, y down, z forward) expressed in a SAPIEN camera frame
# (x forward, y left, z up).
SAPIEN_FROM_OPENCV = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def xarm6_dir() -> Path:
    """Robot directory: ``$COREVLA_XARM6_DIR`` or the shared ManiSkill-XArm6 copy."""
    d = Path(os.environ.get("COREVLA_XARM6_DIR", DEFAULT_XARM6_DIR))
    if not (d / XARM6_URDF).is_file():
        raise SynthesisError(
            f"xArm6 robot files not found: {d / XARM6_URDF} is missing. Set COREVLA_XARM6_DIR "
            "to a ManiSkill-XArm6 v0.1.1 folder (with xarm6_robotiq.urdf, visual/, meshes_robotiq/)."
        )
    return d


def _rpy_matrix(rpy: list[float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _origin(el: ET.Element | None) -> np.ndarray:
    m = np.eye(4)
    if el is not None:
        m[:3, :3] = _rpy_matrix([float(x) for x in el.get("rpy", "0 0 0").split()])
        m[:3, 3] = [float(x) for x in el.get("xyz", "0 0 0").split()]
    return m


@dataclass(frozen=True)
class Visual:
    link: str
    origin: np.ndarray  # link-from-visual 4x4
    kind: str  # "mesh" | "box"
    filename: str = ""
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)


def parse_urdf_visuals(urdf_path: Path) -> list[Visual]:
    """Every <visual> of the URDF with its origin, geometry and material colour."""
    root = ET.parse(urdf_path).getroot()
    named = {}
    for m in root.findall("material"):
        c = m.find("color")
        if c is not None:
            named[m.get("name")] = tuple(float(x) for x in c.get("rgba").split())
    out = []
    for link in root.findall("link"):
        for vis in link.findall("visual"):
            geom = vis.find("geometry")
            rgba = (0.8, 0.8, 0.8, 1.0)
            mat = vis.find("material")
            if mat is not None:
                c = mat.find("color")
                rgba = (
                    tuple(float(x) for x in c.get("rgba").split())
                    if c is not None
                    else named.get(mat.get("name"), rgba)
                )
            origin = _origin(vis.find("origin"))
            mesh, box = geom.find("mesh"), geom.find("box")
            if mesh is not None:
                scale = tuple(float(x) for x in mesh.get("scale", "1 1 1").split())
                out.append(Visual(link.get("name"), origin, "mesh", mesh.get("filename"), scale, rgba=rgba))
            elif box is not None:
                size = tuple(float(x) for x in box.get("size").split())
                out.append(Visual(link.get("name"), origin, "box", size=size, rgba=rgba))
            else:
                raise SynthesisError(f"unsupported visual geometry in link {link.get('name')!r}")
    return out


def _cache_dir() -> Path:
    d = Path(os.environ.get("COREVLA_CACHE_DIR", Path.home() / ".cache" / "corevla")) / "arm_meshes"
    d.mkdir(parents=True, exist_ok=True)
    return d


def load_visual_mesh(visual: Visual, robot_dir: Path, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V,3] in the link frame, faces [F,3]) of one visual, decimated and cached."""
    import trimesh

    if visual.kind == "box":
        m = trimesh.creation.box(extents=visual.size)
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
    else:
        path = robot_dir / visual.filename
        if not path.is_file():
            raise SynthesisError(f"mesh {path} named by the URDF is missing")
        blob = path.read_bytes()
        tag = hashlib.sha256(blob + repr((visual.scale, max_faces, DECIMATION_AGG, 4)).encode()).hexdigest()[:20]
        cached = _cache_dir() / f"{path.stem}-{tag}.npz"
        if cached.is_file():
            z = np.load(cached)
            v, f = z["vertices"], z["faces"]
        else:
            m = trimesh.load(path, force="mesh", process=True)
            m.apply_scale(np.asarray(visual.scale))
            # weld by position only (texture seams would otherwise read as mesh borders)
            m = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=False)
            m.merge_vertices(merge_tex=True, merge_norm=True, digits_vertex=6)
            v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
            if len(f) > max_faces:
                import fast_simplification

                # agg=2: gentle collapses; the default (7) caves in CAD end caps (cones)
                v, f = fast_simplification.simplify(
                    v.astype(np.float32),
                    f.astype(np.int32),
                    target_reduction=1.0 - max_faces / len(f),
                    agg=DECIMATION_AGG,
                )
                v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
            tmp = cached.with_suffix(f".{os.getpid()}.tmp.npz")
            np.savez(tmp, vertices=v, faces=f)
            os.replace(tmp, cached)
    v = v @ visual.origin[:3, :3].T + visual.origin[:3, 3]
    return v, f


def _smooth_normals(
    v: np.ndarray, f: np.ndarray, crease_deg: float = 35.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split vertices at creases and return (vertices, faces, vertex normals)."""
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    m.fix_normals()
    s = m.smooth_shaded if crease_deg is None else trimesh.graph.smooth_shade(m, angle=np.deg2rad(crease_deg))
    return np.asarray(s.vertices), np.asarray(s.faces), np.asarray(s.vertex_normals)


@dataclass
class WristMount:
    """Wrist camera rigidly mounted on ``link`` at ``link_from_camera`` (OpenCV camera axes)."""

    link: str
    link_from_camera: np.ndarray  # 4x4

    @classmethod
    def from_sapien(cls, link: str, position, quaternion_wxyz) -> "WristMount":
        """Mount from a SAPIEN/ManiSkill ``CameraConfig(pose=..., mount=link)`` (x fwd, y left, z up)."""
        from corevla.geometry import pose_matrix

        return cls(
            link, pose_matrix(np.asarray(position, float), np.asarray(quaternion_wxyz, float)) @ SAPIEN_FROM_OPENCV
        )


# ManiSkill xarm6_robotiq_wristcam "hand_camera": pose p=[0,0,-0.05], q=[0.7071,0,0.7071,0] on camera_link.
MANISKILL_HAND_CAMERA = WristMount.from_sapien("camera_link", [0.0, 0.0, -0.05], [0.70710678, 0.0, 0.70710678, 0.0])


class ArmModel:
    """URDF kinematics (pinocchio) plus decimated link meshes of the xArm6 + Robotiq arm.

    ``qpos`` follows ``joint_names`` (default: the ManiSkill articulation order); a 6- or
    7-vector means arm joints (+ gripper opening, the outer-knuckle angle in radians) and
    the gripper joints follow the Robotiq mimic law. ``base_pose`` is world-from-robot-base
    (LangSwitch mounts the base at x = ROBOT_BASE_X).
    """

    def __init__(
        self,
        urdf_path: str | os.PathLike | None = None,
        joint_names: tuple[str, ...] = MANISKILL_XARM6_ROBOTIQ_JOINTS,
        tcp_link: str = "eef",
        max_faces_per_mesh: int = 600,
        lod_faces: tuple[int, ...] = (),
        lod_pixels: tuple[float, ...] = (),
        base_pose: np.ndarray | None = None,
    ):
        import pinocchio as pin

        self._pin = pin
        self.urdf_path = Path(urdf_path) if urdf_path else xarm6_dir() / XARM6_URDF
        if not self.urdf_path.is_file():
            raise SynthesisError(f"URDF {self.urdf_path} not found")
        self.robot_dir = self.urdf_path.parent
        self.model = pin.buildModelFromUrdf(str(self.urdf_path))
        self.data = self.model.createData()
        self.joint_names = tuple(joint_names)
        missing = [j for j in self.joint_names if not self.model.existJointName(j)]
        if missing:
            raise SynthesisInputError(f"joints {missing} are not in {self.urdf_path.name}")
        self._q_index = np.array([self.model.idx_qs[self.model.getJointId(j)] for j in self.joint_names])
        if self.model.nq != len(self.joint_names):
            raise SynthesisInputError(
                f"{self.urdf_path.name} has {self.model.nq} joint coordinates but joint_names lists {len(self.joint_names)}"
            )
        self.tcp_link = tcp_link
        self.base_pose = np.eye(4) if base_pose is None else np.asarray(base_pose, np.float64)
        if self.base_pose.shape != (4, 4):
            raise SynthesisInputError(f"base_pose must be a 4x4 world-from-base pose, got {self.base_pose.shape}")
        self._frame_id = {}
        for fr in self.model.frames:
            self._frame_id.setdefault(fr.name, self.model.getFrameId(fr.name))
        if tcp_link not in self._frame_id:
            raise SynthesisInputError(f"TCP link {tcp_link!r} not in the URDF")
        if len(lod_faces) != len(lod_pixels):
            raise SynthesisInputError("lod_faces and lod_pixels must have the same length")
        self.lod_pixels = tuple(float(x) for x in lod_pixels)
        self._load_meshes(max_faces_per_mesh)
        self.lods = [self._link_meshes(max_faces_per_mesh)] + [self._link_meshes(n) for n in lod_faces]

    # ---------------------------------------------------------------- kinematics
    def full_qpos(self, qpos: np.ndarray) -> np.ndarray:
        """Expand 6 arm joints (+ optional gripper opening) to the full ``joint_names`` vector."""
        q = np.asarray(qpos, np.float64).reshape(-1)
        n = len(self.joint_names)
        if len(q) == n:
            return q
        if len(q) in (6, 7):
            full = np.zeros(n)
            full[:6] = q[:6]
            g = float(q[6]) if len(q) == 7 else 0.0
            for i, j in enumerate(self.joint_names[6:], start=6):
                full[i] = ROBOTIQ_MIMIC.get(j, 0.0) * g
            return full
        raise SynthesisInputError(f"qpos must have 6, 7 or {n} entries ({self.joint_names}), got {len(q)}")

    def link_poses(self, qpos: np.ndarray) -> dict[str, np.ndarray]:
        """World-from-link 4x4 of every URDF frame at ``qpos`` (robot base at ``base_pose``)."""
        pin = self._pin
        q = np.zeros(self.model.nq)
        q[self._q_index] = self.full_qpos(qpos)
        if not np.all(np.isfinite(q)):
            raise SynthesisInputError(f"qpos has non-finite entries: {qpos}")
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        b = self.base_pose
        return {name: b @ self.data.oMf[fid].homogeneous for name, fid in self._frame_id.items()}

    def tcp_pose(self, qpos: np.ndarray) -> np.ndarray:
        return self.link_poses(qpos)[self.tcp_link]

    def camera_pose(self, qpos: np.ndarray, mount: WristMount) -> np.ndarray:
        """cam2world (OpenCV) of a wrist camera at ``qpos``."""
        poses = self.link_poses(qpos)
        if mount.link not in poses:
            raise SynthesisInputError(f"wrist mount link {mount.link!r} not in the URDF")
        return poses[mount.link] @ np.asarray(mount.link_from_camera, np.float64)

    # ---------------------------------------------------------------- meshes
    def _load_meshes(self, max_faces: int) -> None:
        visuals = parse_urdf_visuals(self.urdf_path)
        self.link_names: list[str] = []
        verts, norms, faces, vlink, fcol, flink = [], [], [], [], [], []
        base = 0
        for vis in visuals:
            if vis.link not in self._frame_id:
                raise SynthesisError(f"visual link {vis.link!r} has no pinocchio frame")
            v, f = load_visual_mesh(vis, self.robot_dir, max_faces)
            v, f, n = _smooth_normals(v, f)
            if vis.link not in self.link_names:
                self.link_names.append(vis.link)
            li = self.link_names.index(vis.link)
            verts.append(v)
            norms.append(n)
            faces.append(f + base)
            vlink.append(np.full(len(v), li))
            fcol.append(np.tile(np.asarray(vis.rgba[:3], np.float32), (len(f), 1)))
            flink.append(np.full(len(f), li))
            base += len(v)
        vertices = np.concatenate(verts)
        normals = np.concatenate(norms)
        faces_all = np.concatenate(faces)
        vertex_link = np.concatenate(vlink)
        # vertices grouped by link, so posing is one small matmul per link
        order = np.argsort(vertex_link, kind="stable")
        inv = np.empty_like(order)
        inv[order] = np.arange(len(order))
        self.vertices = vertices[order].astype(np.float32)
        self.normals = normals[order].astype(np.float32)
        self.vertex_link = vertex_link[order]
        self.faces = inv[faces_all].astype(np.int64)
        self.face_albedo = np.concatenate(fcol)
        self.face_link = np.concatenate(flink).astype(np.int16)
        bounds = np.searchsorted(self.vertex_link, np.arange(len(self.link_names) + 1))
        self._link_ranges = [(int(bounds[i]), int(bounds[i + 1])) for i in range(len(self.link_names))]

    def _link_meshes(self, max_faces: int) -> list["LinkMesh"]:
        """One mesh per link (all its visuals merged) decimated to ``max_faces`` per visual."""
        per_link: dict[str, list] = {n: [] for n in self.link_names}
        for vis in parse_urdf_visuals(self.urdf_path):
            v, f = load_visual_mesh(vis, self.robot_dir, max_faces)
            v, f, n = _smooth_normals(v, f)
            per_link[vis.link].append((v, f, n, vis.rgba[:3]))
        out = []
        for name in self.link_names:
            vs, fs, ns, cs, base = [], [], [], [], 0
            for v, f, n, rgba in per_link[name]:
                vs.append(v)
                fs.append(f + base)
                ns.append(n)
                cs.append(np.tile(np.asarray(rgba, np.float32), (len(f), 1)))
                base += len(v)
            v = np.concatenate(vs).astype(np.float32)
            centre = 0.5 * (v.min(0) + v.max(0))
            out.append(
                LinkMesh(
                    v,
                    np.concatenate(ns).astype(np.float32),
                    np.concatenate(fs).astype(np.int64),
                    np.concatenate(cs),
                    centre,
                    float(np.linalg.norm(v - centre, axis=1).max()),
                )
            )
        return out

    def posed_vertices(
        self, qpos: np.ndarray, cam2world: np.ndarray | None = None
    ) -> tuple[np.ndarray, list[np.ndarray]]:
        """Vertices [V,3] float32 at ``qpos`` in the world frame (or the OpenCV frame of
        ``cam2world``), plus the world-from-link rotation of each link."""
        poses = self.link_poses(qpos)
        w2c = np.eye(4) if cam2world is None else np.linalg.inv(np.asarray(cam2world, np.float64))
        out = np.empty((len(self.vertices), 3), np.float32)
        rots = []
        for name, (s, e) in zip(self.link_names, self._link_ranges):
            t = w2c @ poses[name]
            rots.append(poses[name][:3, :3])
            out[s:e] = self.vertices[s:e] @ t[:3, :3].T.astype(np.float32) + t[:3, 3].astype(np.float32)
        return out, rots


@dataclass(frozen=True)
class LinkMesh:
    """A link's visual mesh in the link frame, with a bounding sphere."""

    vertices: np.ndarray  # [V,3] float32
    normals: np.ndarray  # [V,3] float32
    faces: np.ndarray  # [F,3] int64
    albedo: np.ndarray  # [F,3] float32
    centre: np.ndarray  # [3]
    radius: float


@dataclass(frozen=True)
class Lighting:
    """Lambert lighting in the world frame, linear albedo, gamma-encoded output.

    ``out = 255 * (albedo * (ambient + gain * sum_i I_i max(0, n . -d_i)))^(1/gamma)``.
    The defaults are ManiSkill's default scene lights (ambient 0.3; directional lights
    (1,1,-1) and (0,0,-1) of intensity 1) with the Lambert 1/pi and an sRGB-like gamma; a
    least-squares fit on SAPIEN renders of the xArm6 (LangSwitch, 26k arm pixels) gave
    ambient 0.30 and light gains 0.29 / 0.32, residual 3.4/255.
    """

    ambient: float = 0.3
    directional: tuple[tuple[tuple[float, float, float], float], ...] = (
        ((1.0, 1.0, -1.0), 1.0),
        ((0.0, 0.0, -1.0), 1.0),
    )
    gain: float = float(1.0 / np.pi)
    gamma: float = 2.2


@dataclass
class ArmRender:
    """Arm-only image of one camera."""

    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32, 0 where no arm
    link: np.ndarray  # [H, W] int16 index into ``link_names``, -1 where no arm
    link_names: list[str] = field(default_factory=list)

    @property
    def mask(self) -> np.ndarray:
        return self.link >= 0


RASTERIZERS = {"numba": rasterize, "numpy": rasterize_numpy}


class ArmRenderer:
    """Render the arm at a joint configuration for any calibrated camera.

    ``rasterizer``: ``"numba"`` (the compiled default) or ``"numpy"`` (the vectorised
    reference, for side-by-side benchmarks; same pixels up to ties on big triangles)."""

    def __init__(self, model: ArmModel | None = None, lighting: Lighting = Lighting(), rasterizer: str = "numba"):
        self.model = model or ArmModel()
        self.lighting = lighting
        self.rasterizer = rasterizer

    @property
    def rasterizer(self) -> str:
        return self._rasterizer

    @rasterizer.setter
    def rasterizer(self, name: str) -> None:
        if name not in RASTERIZERS:
            raise SynthesisInputError(f"rasterizer must be one of {sorted(RASTERIZERS)}, got {name!r}")
        self._rasterizer = name
        self._rasterize = RASTERIZERS[name]

    def render(
        self, qpos: np.ndarray, intrinsic: np.ndarray, cam2world: np.ndarray, height: int, width: int
    ) -> ArmRender:
        check_camera(intrinsic, cam2world, height, width)
        m = self.model
        k = np.asarray(intrinsic, np.float64)
        c2w = np.asarray(cam2world, np.float64)
        w2c = np.linalg.inv(c2w)
        poses = m.link_poses(qpos)
        f_px = max(k[0, 0], k[1, 1])
        # frustum planes through the camera centre (inward normals), OpenCV camera frame
        planes = np.array(
            [
                [1.0, 0.0, k[0, 2] / k[0, 0]],
                [-1.0, 0.0, (width - 1 - k[0, 2]) / k[0, 0]],
                [0.0, 1.0, k[1, 2] / k[1, 1]],
                [0.0, -1.0, (height - 1 - k[1, 2]) / k[1, 1]],
            ]
        )
        planes /= np.linalg.norm(planes, axis=1, keepdims=True)
        vs, ns, fs, albedo, flink = [], [], [], [], []
        base = 0
        for li, name in enumerate(m.link_names):
            t = w2c @ poses[name]
            coarse = m.lods[-1][li]
            c = t[:3, :3] @ coarse.centre + t[:3, 3]
            r = coarse.radius
            if c[2] < -r or np.any(planes @ c < -r):
                continue  # link entirely outside the view frustum
            px = f_px * r / max(c[2] - r, 1e-3)
            lod = 0
            while lod < len(m.lod_pixels) and px < m.lod_pixels[lod]:
                lod += 1
            lm = m.lods[lod][li]
            vs.append(lm.vertices @ t[:3, :3].T.astype(np.float32) + t[:3, 3].astype(np.float32))
            ns.append(lm.normals)
            fs.append(lm.faces + base)
            albedo.append(lm.albedo)
            flink.append(np.full(len(lm.faces), li, np.int16))
            base += len(lm.vertices)
        link = np.full((height, width), -1, np.int16)
        rgb = np.zeros((height, width, 3), np.uint8)
        if not vs:
            return ArmRender(rgb, np.zeros((height, width), np.float32), link, list(m.link_names))
        vc, nl, faces = np.concatenate(vs), np.concatenate(ns), np.concatenate(fs)
        face_albedo, face_link = np.concatenate(albedo), np.concatenate(flink)
        ras = self._rasterize(vc, faces, intrinsic, height, width, near=1e-3)
        hit = ras.mask
        if hit.any():
            tri = ras.tri[hit]
            b = ras.bary[hit]
            fv = faces[tri]
            fl = face_link[tri]
            n_local = np.einsum("pk,pkj->pj", b, nl[fv])
            rot = np.stack([poses[nm][:3, :3] for nm in m.link_names]).astype(np.float32)[fl]
            n = np.einsum("pij,pj->pi", rot, n_local)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
            # two-sided shading: normals face the camera
            p_cam = np.einsum("pk,pkj->pj", b, vc[fv])
            view = p_cam @ c2w[:3, :3].T.astype(np.float32)
            flip = np.einsum("pi,pi->p", n, view) > 0
            n[flip] *= -1
            light = np.full(len(n), self.lighting.ambient, np.float32)
            for d, inten in self.lighting.directional:
                d = np.asarray(d, np.float32)
                d = d / np.linalg.norm(d)
                light += np.float32(self.lighting.gain * inten) * np.clip(n @ -d, 0.0, None)
            col = np.clip(face_albedo[tri] * light[:, None], 0.0, 1.0) ** np.float32(1.0 / self.lighting.gamma)
            rgb[hit] = np.clip(np.rint(col * 255.0), 0, 255).astype(np.uint8)
            link[hit] = fl
        return ArmRender(rgb, ras.depth, link, list(m.link_names))


class PyrenderArmRenderer:
    """Optional OpenGL backend (pyrender, EGL or OSMesa) with the same interface.

    Sets ``PYOPENGL_PLATFORM`` (default ``egl``) before importing pyrender. Slower than
    :class:`ArmRenderer` on CPU-only machines; kept as an independent cross-check.
    """

    def __init__(self, model: ArmModel | None = None, platform: str | None = None):
        os.environ["PYOPENGL_PLATFORM"] = platform or os.environ.get("PYOPENGL_PLATFORM", "egl")
        import pyrender
        import trimesh

        self._pr = pyrender
        self.model = model or ArmModel()
        m = self.model
        self.scene = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[0.3, 0.3, 0.3])
        self.nodes = {}
        for li, name in enumerate(m.link_names):
            vsel = m.vertex_link == li
            vid = np.flatnonzero(vsel)
            remap = -np.ones(len(m.vertices), np.int64)
            remap[vid] = np.arange(len(vid))
            fsel = m.face_link == li
            tm = trimesh.Trimesh(m.vertices[vid], remap[m.faces[fsel]], process=False)
            mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=list(m.face_albedo[fsel][0]) + [1.0])
            self.nodes[name] = self.scene.add(pyrender.Mesh.from_trimesh(tm, material=mat, smooth=False))
        self.seg_map = {node: (i + 1,) * 3 for i, node in enumerate(self.nodes.values())}
        self._renderers: dict[tuple[int, int], object] = {}
        self._cam_node = None

    def render(
        self, qpos: np.ndarray, intrinsic: np.ndarray, cam2world: np.ndarray, height: int, width: int
    ) -> ArmRender:
        pr = self._pr
        check_camera(intrinsic, cam2world, height, width)
        poses = self.model.link_poses(qpos)
        for name, node in self.nodes.items():
            self.scene.set_pose(node, poses[name])
        k = np.asarray(intrinsic, float)
        # pyrender pixel centres sit at +0.5; shift cx, cy to keep OpenCV centres
        cam = pr.IntrinsicsCamera(k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5, znear=1e-3, zfar=50.0)
        if self._cam_node is not None:
            self.scene.remove_node(self._cam_node)
        self._cam_node = self.scene.add(cam, pose=np.asarray(cam2world, float) @ np.diag([1.0, -1.0, -1.0, 1.0]))
        key = (int(height), int(width))
        if key not in self._renderers:
            self._renderers[key] = pr.OffscreenRenderer(width, height)
        r = self._renderers[key]
        seg, _ = r.render(self.scene, flags=pr.RenderFlags.SEG, seg_node_map=self.seg_map)
        rgb, depth = r.render(self.scene)
        link = seg[..., 0].astype(np.int16) - 1
        return ArmRender(
            np.ascontiguousarray(rgb[..., :3]), depth.astype(np.float32), link, list(self.model.link_names)
        )

    def close(self) -> None:
        for r in self._renderers.values():
            r.delete()
        self._renderers.clear()
