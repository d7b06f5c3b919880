"""Reading a LeRobot v3 dataset back into numpy (used to train the bundled policy)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from corevla.data import stats as st
from corevla.data.schema import (
    CODEBASE_VERSION,
    INFO_PATH,
    SOURCES_PATH,
    STATS_PATH,
    TASKS_PATH,
    DatasetFormatError,
    _from_arrow,
)
from corevla.data.video import iter_rgb_frames

# --------------------------------------------------------------------------- reading


def _read_info(root: Path) -> dict:
    path = root / INFO_PATH
    if not path.is_file():
        raise DatasetFormatError(f"{INFO_PATH}: missing; {root} is not a LeRobot v3 dataset (run consolidate?)")
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise DatasetFormatError(f"{INFO_PATH}: not valid JSON ({e})") from e


def _episode_files(root: Path) -> list[Path]:
    return sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))


def _read_episodes(root: Path) -> pd.DataFrame:
    files = _episode_files(root)
    if not files:
        raise DatasetFormatError("meta/episodes/: no chunk-XXX/file-YYY.parquet file")
    cols = None
    tables = []
    for p in files:
        t = pq.read_table(p)
        cols = cols or [c for c in t.column_names if not c.startswith("stats/")]
        tables.append(t.select([c for c in cols if c in t.column_names]).to_pandas())
    return pd.concat(tables, ignore_index=True)


def _read_tasks(root: Path) -> list[str]:
    path = root / TASKS_PATH
    if not path.is_file():
        raise DatasetFormatError(f"{TASKS_PATH}: missing")
    df = pd.read_parquet(path)
    if "task_index" not in df.columns:
        raise DatasetFormatError(f"{TASKS_PATH}: no 'task_index' column")
    names = list(df.index) if "task" not in df.columns else list(df["task"])
    order = np.argsort(df["task_index"].to_numpy())
    return [str(names[j]) for j in order]


def read_sources(root: str | Path) -> dict[int, dict] | None:
    """Dataset episode index -> its recording's extras (skill, seed, takeover or fork
    fields), from ``meta/corevla_sources.jsonl``; None for a dataset without that file
    (not consolidated by corevla)."""
    path = Path(root) / SOURCES_PATH
    if not path.exists():
        return None
    return {int(r["episode_index"]): r.get("extra", {}) for r in map(json.loads, path.read_text().splitlines())}


def _read_stats(root: Path) -> dict[str, dict[str, np.ndarray]]:
    path = root / STATS_PATH
    if not path.is_file():
        return {}
    return {k: st.from_json(v) for k, v in json.loads(path.read_text()).items()}


@dataclass
class LoadedDataset:
    """A v3 dataset in memory: every column as one numpy array in global `index` order."""

    root: Path
    info: dict
    tasks: list[str]  # task_index -> instruction
    frames: dict[str, np.ndarray]  # column -> [N, ...]; cameras [N, H, W, 3] uint8
    episode_index: np.ndarray  # [E] int64 episode indices loaded
    episode_from: np.ndarray  # [E] row offsets into `frames`
    episode_to: np.ndarray  # [E]
    episode_task: list[str]
    stats: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def num_episodes(self) -> int:
        return int(len(self.episode_index))

    @property
    def num_frames(self) -> int:
        return int(self.episode_to[-1]) if len(self.episode_to) else 0

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Frames of the i-th loaded episode (views, not copies)."""
        a, b = int(self.episode_from[i]), int(self.episode_to[i])
        return {k: v[a:b] for k, v in self.frames.items()}


class _VideoCursor:
    """Sequential reader over one feature's video files (episodes are read in file order)."""

    def __init__(self, root: Path, info: dict, key: str):
        self.root, self.info, self.key = root, info, key
        self.h, self.w = info["features"][key]["shape"][:2]
        self.file: tuple[int, int] | None = None
        self.pos = 0
        self._it: Iterator[np.ndarray] | None = None
        self._buf = np.zeros((0, self.h, self.w, 3), np.uint8)

    def _open(self, cf: tuple[int, int]) -> None:
        path = self.root / self.info["video_path"].format(video_key=self.key, chunk_index=cf[0], file_index=cf[1])
        self.file, self.pos, self._it = cf, 0, iter_rgb_frames(path, self.h, self.w)
        self._buf = self._buf[:0]
        self._path = path

    def read(self, cf: tuple[int, int], start: int, n: int) -> np.ndarray:
        if self.file != cf or start < self.pos:
            self._open(cf)
        out = []
        need_skip = start - self.pos
        while n > 0:
            if len(self._buf) == 0:
                nxt = next(self._it, None)
                if nxt is None:
                    raise DatasetFormatError(
                        f"{self._path.relative_to(self.root)}: ends before frame {self.pos + n} of {self.key}"
                    )
                self._buf = nxt
            if need_skip > 0:
                k = min(need_skip, len(self._buf))
                self._buf, self.pos, need_skip = self._buf[k:], self.pos + k, need_skip - k
                continue
            k = min(n, len(self._buf))
            out.append(self._buf[:k])
            self._buf, self.pos, n = self._buf[k:], self.pos + k, n - k
        return np.concatenate(out) if out else np.zeros((0, self.h, self.w, 3), np.uint8)


def iter_episodes(
    root: str | Path, keys: list[str] | None = None, episodes: list[int] | None = None, progress: bool = False
) -> Iterator[tuple[int, str, dict[str, np.ndarray]]]:
    """Yield (episode_index, task, frames) per episode, decoding videos lazily and in order.

    keys: feature/column names to load (default: all). episodes: episode indices (default: all).
    """
    root = Path(root)
    info = _read_info(root)
    features = info.get("features", {})
    keys = list(features) if keys is None else list(keys)
    unknown = [k for k in keys if k not in features]
    if unknown:
        raise KeyError(f"unknown features {unknown}; the dataset has {list(features)}")
    eps = _read_episodes(root).sort_values("episode_index").reset_index(drop=True)
    wanted = set(range(len(eps))) if episodes is None else {int(e) for e in episodes}
    bad = [e for e in wanted if e < 0 or e >= len(eps)]
    if bad:
        raise IndexError(f"episodes {sorted(bad)} out of range 0..{len(eps) - 1}")
    tasks = _read_tasks(root)
    video_keys = [k for k in keys if features[k]["dtype"] == "video"]
    tab_keys = [k for k in keys if features[k]["dtype"] != "video"]
    cursors = {k: _VideoCursor(root, info, k) for k in video_keys}
    fps = int(info["fps"])
    table_cache: tuple[tuple[int, int], pa.Table] | None = None
    for _, ep in tqdm(eps.iterrows(), total=len(eps), desc="load episodes", unit="ep", disable=not progress):
        i = int(ep["episode_index"])
        if i not in wanted:
            continue
        cf = (int(ep["data/chunk_index"]), int(ep["data/file_index"]))
        if table_cache is None or table_cache[0] != cf:
            path = root / info["data_path"].format(chunk_index=cf[0], file_index=cf[1])
            if not path.is_file():
                raise DatasetFormatError(f"{path.relative_to(root)}: missing (episode {i})")
            columns = list(dict.fromkeys(tab_keys + ["episode_index", "frame_index", "task_index"]))
            table_cache = (cf, pq.read_table(path, columns=columns))
        table = table_cache[1]
        rows = table.filter(pc.equal(table.column("episode_index"), i))
        order = np.argsort(rows.column("frame_index").to_numpy())
        n = int(ep["length"])
        if rows.num_rows != n:
            raise DatasetFormatError(
                f"{info['data_path']}: episode {i} has {rows.num_rows} rows, episodes table says {n}"
            )
        frames = {k: _from_arrow(rows.column(k), features[k])[order] for k in tab_keys}
        for k in frames:
            if list(features[k]["shape"]) == [1] and features[k]["dtype"] != "image":
                frames[k] = frames[k].reshape(n)
        for k in video_keys:
            vcf = (int(ep[f"videos/{k}/chunk_index"]), int(ep[f"videos/{k}/file_index"]))
            start = int(round(float(ep[f"videos/{k}/from_timestamp"]) * fps))
            frames[k] = cursors[k].read(vcf, start, n)
        yield i, tasks[int(rows.column("task_index")[0].as_py())], frames


def load_dataset(
    root: str | Path, keys: list[str] | None = None, episodes: list[int] | None = None, progress: bool = True
) -> LoadedDataset:
    """Load a LeRobot v3 dataset (ours or LeRobot's: RGB video/image and 1-D numeric features) into numpy.

    keys: columns to load (default all; e.g. skip cameras for a quick look at actions).
    episodes: episode indices to load (default all). Arrays are preallocated once.
    """
    root = Path(root)
    info = _read_info(root)
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise DatasetFormatError(f"{INFO_PATH}: codebase_version is {info.get('codebase_version')!r}, expected 'v3.0'")
    eps = _read_episodes(root).sort_values("episode_index")
    selected = eps if episodes is None else eps[eps["episode_index"].isin([int(e) for e in episodes])]
    total = int(selected["length"].sum())
    out: dict[str, np.ndarray] = {}
    ep_idx, ep_from, ep_task = [], [], []
    pos = 0
    for i, task, frames in iter_episodes(root, keys, episodes, progress=progress):
        n = len(next(iter(frames.values()))) if frames else 0
        for k, v in frames.items():
            if k not in out:
                out[k] = np.empty((total, *v.shape[1:]), dtype=v.dtype)
            out[k][pos : pos + n] = v
        ep_idx.append(i)
        ep_from.append(pos)
        ep_task.append(task)
        pos += n
    starts = np.asarray(ep_from, dtype=np.int64)
    return LoadedDataset(
        root=root,
        info=info,
        tasks=_read_tasks(root),
        frames=out,
        episode_index=np.asarray(ep_idx, dtype=np.int64),
        episode_from=starts,
        episode_to=np.append(starts[1:], pos).astype(np.int64) if len(starts) else starts,
        episode_task=ep_task,
        stats=_read_stats(root),
    )
