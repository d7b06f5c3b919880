"""The LeRobot dataset format v3.0 (LeRobot 0.6.1, `lerobot/datasets/`): paths, default
columns, feature specs and their parquet / HuggingFace `datasets` types.

Features are LeRobot-style dicts: name -> {"dtype", "shape", "names"[, "info"]}. Supported:
RGB cameras as "video" (mp4) or "image" (PNG bytes in the parquet), shape [H, W, 3]
channel-last; 1-D numeric vectors ("float32", "int64", ...), shape [D] ([1] = scalar column).
"""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np
import pyarrow as pa

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000  # max files per chunk folder
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
SOURCES_PATH = "meta/corevla_sources.jsonl"  # ours: episode_index -> staging id + extras
MASKS_FILE = "object_masks.npz"  # ours, beside meta/: object masks (`corevla data langswitch --object-masks`)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
STAGING_DIR = ".staging"
MARKER = "episode.json"
SPEC_FILE = "spec.json"
STAGING_FORMAT = "corevla-lerobot-v3-staging/1"

# Columns LeRobot adds to every frame (lerobot.utils.constants.DEFAULT_FEATURES), in its order.
DEFAULT_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
CAMERA_NAMES = ["height", "width", "channels"]
TIMESTAMP_TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance_s

_ARROW = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "int16": pa.int16(),
    "int8": pa.int8(),
    "uint8": pa.uint8(),
    "bool": pa.bool_(),
}
_IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


class DatasetFormatError(ValueError):
    """A directory does not match the LeRobot v3.0 schema (message names file and field)."""


# --------------------------------------------------------------------------- features


def video_feature(height: int, width: int) -> dict:
    """An RGB camera stored as mp4 video: LeRobot dtype "video", shape [H, W, 3]."""
    return {"dtype": "video", "shape": [height, width, 3], "names": list(CAMERA_NAMES)}


def image_feature(height: int, width: int) -> dict:
    """An RGB camera stored as PNG bytes inside the parquet: LeRobot dtype "image"."""
    return {"dtype": "image", "shape": [height, width, 3], "names": list(CAMERA_NAMES)}


def vector_feature(names: list[str], dtype: str = "float32") -> dict:
    """A 1-D numeric feature with one name per dimension."""
    return {"dtype": dtype, "shape": [len(names)], "names": list(names)}


XARM6_JOINTS = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6"]


def langswitch_features(height: int = 128, width: int = 128, storage: str = "video") -> dict:
    """LangSwitch demonstrations: base + wrist RGB, 7-D state (6 xArm6 joints + gripper), 7-D action."""
    cam = {"video": video_feature, "image": image_feature}[storage]
    return {
        "observation.images.base": cam(height, width),
        "observation.images.wrist": cam(height, width),
        "observation.state": vector_feature([f"{j}.pos" for j in XARM6_JOINTS] + ["gripper.pos"]),
        "action": vector_feature([f"{j}.target" for j in XARM6_JOINTS] + ["gripper.command"]),
    }


def normalize_features(features: Mapping[str, Mapping]) -> dict[str, dict]:
    """Check a feature spec and return it in info.json form (shapes as lists, camera names filled)."""
    if not isinstance(features, Mapping) or not features:
        raise ValueError("features must be a non-empty dict: name -> {'dtype', 'shape', 'names'}")
    out: dict[str, dict] = {}
    for key, ft in features.items():
        where = f"feature {key!r}"
        if not isinstance(key, str) or not key or "/" in key:
            raise ValueError(f"{where}: names must be non-empty strings without '/' (LeRobot rule)")
        if key in DEFAULT_FEATURES or key == "task":
            raise ValueError(f"{where}: {key!r} is added by the writer itself; remove it from the spec")
        if not isinstance(ft, Mapping) or "dtype" not in ft or "shape" not in ft:
            raise ValueError(f"{where}: needs 'dtype' and 'shape', got {ft!r}")
        dtype, shape = ft["dtype"], [int(s) for s in ft["shape"]]
        names = ft.get("names")
        if dtype in ("video", "image"):
            if len(shape) != 3 or shape[2] != 3 or min(shape) < 1:
                raise ValueError(f"{where}: cameras must have shape [H, W, 3] (RGB, channel last), got {shape}")
            if names is not None and list(names) != CAMERA_NAMES:
                raise ValueError(f"{where}: camera names must be {CAMERA_NAMES}, got {names}")
            if dtype == "video" and (shape[0] % 2 or shape[1] % 2):
                raise ValueError(f"{where}: yuv420p video needs even H and W, got {shape}; use dtype 'image'")
            entry = {"dtype": dtype, "shape": shape, "names": list(CAMERA_NAMES)}
            info = dict(ft.get("info") or {})
            if info.get("is_depth_map"):
                raise ValueError(f"{where}: depth maps are not supported, only RGB")
            entry["info"] = {**info, "is_depth_map": False} if dtype == "image" else info
            if dtype == "video" and not entry["info"]:
                del entry["info"]
        elif dtype in _ARROW:
            if len(shape) != 1 or shape[0] < 1:
                raise ValueError(f"{where}: numeric features must be 1-D, shape [D], got {shape}")
            if isinstance(names, list) and len(names) != shape[0]:
                raise ValueError(f"{where}: {len(names)} names for shape {shape}")
            entry = {"dtype": dtype, "shape": shape, "names": names}
        else:
            raise ValueError(f"{where}: dtype {dtype!r} not supported; use 'video', 'image' or {sorted(_ARROW)}")
        out[key] = entry
    return out


def _hf_feature(ft: dict) -> dict:
    """The HuggingFace `datasets` (4.x) feature dict that LeRobot's parquet files carry."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if list(ft["shape"]) == [1]:
        return value
    return {"feature": value, "length": int(ft["shape"][0]), "_type": "List"}


def _arrow_type(ft: dict) -> pa.DataType:
    if ft["dtype"] == "image":
        return _IMAGE_STRUCT
    if list(ft["shape"]) == [1]:
        return _ARROW[ft["dtype"]]
    return pa.list_(_ARROW[ft["dtype"]], int(ft["shape"][0]))


def _schema(features: dict[str, dict]) -> pa.Schema:
    fields = [pa.field(k, _arrow_type(ft)) for k, ft in features.items()]
    meta = {"info": {"features": {k: _hf_feature(ft) for k, ft in features.items()}}}
    return pa.schema(fields, metadata={"huggingface": json.dumps(meta)})


def _to_arrow(values: np.ndarray, ft: dict) -> pa.Array:
    if ft["dtype"] == "image":
        return pa.array([{"bytes": _png(img), "path": None} for img in values], type=_IMAGE_STRUCT)
    arr = np.ascontiguousarray(values, dtype=np.dtype(ft["dtype"]))
    if list(ft["shape"]) == [1]:
        return pa.array(arr.reshape(-1), type=_ARROW[ft["dtype"]])
    d = int(ft["shape"][0])
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), type=_ARROW[ft["dtype"]]), d)


def _from_arrow(col: pa.ChunkedArray | pa.Array, ft: dict) -> np.ndarray:
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if ft["dtype"] == "image":
        return (
            np.stack([_unpng(b) for b in col.field("bytes").to_pylist()])
            if len(col)
            else np.zeros((0, *ft["shape"]), np.uint8)
        )
    dtype = np.dtype(ft["dtype"])
    if list(ft["shape"]) == [1] and not pa.types.is_list(col.type) and not pa.types.is_fixed_size_list(col.type):
        return col.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    return col.flatten().to_numpy(zero_copy_only=False).astype(dtype, copy=False).reshape(len(col), -1)


def _png(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    if not ok:
        raise RuntimeError("OpenCV failed to encode a PNG")
    return buf.tobytes()


def _unpng(data: bytes) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetFormatError("an image cell holds bytes that are not a decodable PNG/JPEG")
    return np.ascontiguousarray(img[..., ::-1])


def join_mask_rows(parts: list, sizes: list[int]) -> tuple[np.ndarray, np.ndarray] | None:
    """Join the object-mask rows of sources in order, the layout of ``MASKS_FILE``: each
    part is ``(maps [M_i, ...], index [n_i, ...])`` with ``index`` the row of ``maps`` of
    each (frame, camera, slot), -1 where unlabelled, or None for a source of ``sizes[i]``
    unlabelled frames. Back: one ``maps`` and one ``index`` (each part's rows offset by
    the maps before it), or None when every part is None."""
    labelled = [p for p in parts if p is not None]
    if not labelled:
        return None
    cell = labelled[0][1].shape[1:]
    maps, index, offset = [], [], 0
    for part, n in zip(parts, sizes):
        if part is None:
            index.append(np.full((n, *cell), -1, np.int64))
            continue
        m, ix = part
        if ix.shape[1:] != cell or len(ix) != n:
            raise ValueError(f"object masks indexed {tuple(ix.shape)} do not match {n} frames x {cell} "
                             "(cameras, slots) of the other sources; record the masks again for this dataset")
        maps.append(m)
        index.append(np.where(ix >= 0, ix.astype(np.int64) + offset, -1))
        offset += len(m)
    return np.concatenate(maps), np.concatenate(index)
