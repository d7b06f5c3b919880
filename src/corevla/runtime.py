"""Process set-up for the simulator: Vulkan driver, ManiSkill asset folder.

Call :func:`prepare_simulator` before importing ``mani_skill``/``sapien`` renderers.
It only fills in environment variables that are not already set:
- ``VK_ICD_FILENAMES``: the local Mesa lavapipe driver installed by ``make setup``
  (``tools/setup_vulkan.sh``) when the machine has no Vulkan GPU driver.
- ``MS_ASSET_DIR``: a folder whose ``data/robots/xarm6`` holds the xArm6 robot files
  (``tools/setup_assets.sh`` links them there).

Worker pools: :func:`guarded_worker_init` / :func:`raise_worker_error` carry a worker's
start-up error to the first job (``multiprocessing.Pool`` restarts a worker whose
initializer raises, endlessly: the run would hang instead of failing).
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
CACHE = Path(os.environ.get("COREVLA_CACHE", REPO_ROOT / ".cache"))


class SetupError(RuntimeError):
    """The machine is missing something the simulator needs; the message says how to fix it."""


def prepare_simulator() -> None:
    icd = CACHE / "vulkan" / "lvp_icd.json"
    if "VK_ICD_FILENAMES" not in os.environ and icd.exists():
        os.environ["VK_ICD_FILENAMES"] = str(icd)
    os.environ.setdefault("MS_ASSET_DIR", str(CACHE / "maniskill"))
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    urdf = Path(os.environ["MS_ASSET_DIR"]) / "data" / "robots" / "xarm6" / "xarm6_robotiq.urdf"
    if not urdf.exists():
        raise SetupError(
            f"xArm6 robot files not found at {urdf.parent}. Run `make setup` (it links them from "
            "$COREVLA_XARM6_DIR, default ../shared/assets/maniskill/robots/xarm6, or downloads them "
            "with ManiSkill where the network allows), or set MS_ASSET_DIR to a folder containing "
            "data/robots/xarm6 (ManiSkill-XArm6 v0.1.1)."
        )
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def xarm6_dir() -> Path:
    prepare_simulator()
    return Path(os.environ["MS_ASSET_DIR"]) / "data" / "robots" / "xarm6"


_WORKER_ERROR: list[str] = []


def guarded_worker_init(init, *args) -> None:
    """Pool initializer: run ``init(*args)``, keeping its error for :func:`raise_worker_error`."""
    try:
        init(*args)
    except Exception as e:  # noqa: BLE001 - reported by the worker's first job
        _WORKER_ERROR.append(f"{type(e).__name__}: {e}")


def raise_worker_error() -> None:
    """Call first in every pool job: re-raise the worker's start-up error in the parent."""
    if _WORKER_ERROR:
        raise RuntimeError(f"a worker process could not start: {_WORKER_ERROR[0]}")
