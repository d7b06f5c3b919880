"""Process set-up for the simulator: Vulkan driver, ManiSkill asset folder.

Call :func:`prepare_simulator` before importing ``mani_skill``/``sapien`` renderers.
It only fills in environment variables that are not already set:
- ``VK_ICD_FILENAMES``: the local Mesa lavapipe driver installed by ``make setup``
  (``tools/setup_vulkan.sh``) when the machine has no Vulkan GPU driver.
- ``MS_ASSET_DIR``: a folder whose ``data/robots/xarm6`` holds the xArm6 robot files
  (``tools/setup_assets.sh`` links them there).

Floating-point kernels: :func:`pin_cpu_isa` holds PyTorch's and numpy's CPU kernels to AVX2,
so that an episode repeats bit for bit on any x86-64 machine with AVX2, not only on one of
the same CPU.

Worker pools: :func:`guarded_worker_init` / :func:`raise_worker_error` carry a worker's
start-up error to the first job (``multiprocessing.Pool`` restarts a worker whose
initializer raises, endlessly: the run would hang instead of failing).
"""

from __future__ import annotations

import functools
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


# Floating-point kernels are picked by what the processor offers: PyTorch's ATen operations
# (softmax, layer norm, GELU, reductions), MKL's matrix products, oneDNN's convolutions and
# numpy's vectorised functions (exp, sin, ...). AVX-512 and AVX2 kernels round and add
# differently, and an episode is a chaotic function of those last bits: on an AVX-512
# machine 473 of 540 CoRe switch episodes took other step counts than the store recorded on
# an AVX2 one, and 53 ended otherwise (docs/results.md, session 45). With ATen held to AVX2
# a replay repeated the store; one episode in 102 still differed until numpy was held too.
# MKL, oneDNN and numpy's OpenBLAS (which picked its Haswell kernels on that AMD CPU by
# itself, and picks SkylakeX ones on Intel AVX-512 CPUs) are held as well. Torch's variables
# are read at its first use of each library, numpy's and OpenBLAS's when numpy is imported:
# pin before either.
NUMPY_AVX512 = "AVX512F,AVX512CD,AVX512_KNL,AVX512_KNM,AVX512_SKX,AVX512_CLX,AVX512_CNL,AVX512_ICL"
PORTABLE_ISA = (("ATEN_CPU_CAPABILITY", "avx2"), ("MKL_ENABLE_INSTRUCTIONS", "AVX2"), ("ONEDNN_MAX_CPU_ISA", "AVX2"),
                ("NPY_DISABLE_CPU_FEATURES", NUMPY_AVX512), ("OPENBLAS_CORETYPE", "Haswell"))
NEEDS_AVX2 = ("ATEN_CPU_CAPABILITY", "OPENBLAS_CORETYPE")  # not upper bounds: they would run AVX2 code regardless
# numpy's OpenBLAS splits a LAPACK or BLAS call over its threads (one per core unless told
# otherwise, read when numpy is imported), and the split changes the last bits: the
# detector's whitening matrix (Cholesky, inverse) and so every s_t differed between an eval
# started from a manifest and one started from cells, whose parent had set OMP_NUM_THREADS=1
# before its workers imported numpy (docs/results.md, session 46). One thread everywhere.
SERIAL_BLAS = (("OPENBLAS_NUM_THREADS", "1"),)


def _has_avx2_fma(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU has AVX2 and FMA (x86-64: Intel since 2013, AMD since 2015)."""
    try:
        with open(cpuinfo) as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return False
    return "avx2" in flags and "fma" in flags


def pin_cpu_isa(cpuinfo: str = "/proc/cpuinfo") -> None:
    """Hold the CPU kernels to AVX2 (:data:`PORTABLE_ISA`) and numpy's OpenBLAS to one
    thread (:data:`SERIAL_BLAS`); a variable already set is kept.
    MKL's and oneDNN's variables are upper bounds and numpy's disables what is there; ATen's
    and OpenBLAS's are not bounds (they would run AVX2 code on a CPU without it), so they
    are set only where the CPU has AVX2 and FMA. ``COREVLA_NATIVE_ISA=1`` leaves the choice
    to the libraries: faster on some AVX-512 machines, but episodes then differ from runs on
    other CPUs. Idempotent; a process that imported numpy before the first call keeps
    numpy's own choice (:func:`cpu_capability` says which kernels run)."""
    for name, value in SERIAL_BLAS:
        os.environ.setdefault(name, value)
    if os.environ.get("COREVLA_NATIVE_ISA", "0") == "1":
        return
    avx2 = _has_avx2_fma(cpuinfo)
    for name, value in PORTABLE_ISA:
        if avx2 or name not in NEEDS_AVX2:
            os.environ.setdefault(name, value)


@functools.cache
def cpu_capability() -> str:
    """The kernels this process runs: ATen's set and numpy's widest dispatched feature in
    use, e.g. ``torch AVX2, numpy AVX2`` (pinned) or ``torch AVX512, numpy AVX512_ICL``.
    Fixed for the process once both libraries have chosen, so computed once."""
    import torch
    from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    used = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    return f"torch {torch.backends.cpu.get_cpu_capability()}, numpy {used[-1] if used else 'baseline'}"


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
