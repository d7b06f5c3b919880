"""runtime.pin_cpu_isa: PyTorch's and numpy's CPU kernels held to AVX2 unless told otherwise."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from corevla.runtime import PORTABLE_ISA, SERIAL_BLAS

PROBE = (
    "import json, os; from corevla.runtime import pin_cpu_isa, cpu_capability; pin_cpu_isa(); "
    "print(json.dumps(dict(cap=cpu_capability(), env={k: os.environ.get(k) for k in %r})))"
    % [n for n, _ in PORTABLE_ISA]
)


def _probe(**env) -> dict:
    clean = {k: v for k, v in os.environ.items() if k not in dict(PORTABLE_ISA) and k != "COREVLA_NATIVE_ISA"}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**clean, **env}, capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _native() -> str:
    out = subprocess.run([sys.executable, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"],
                         env={k: v for k, v in os.environ.items() if k not in dict(PORTABLE_ISA)},
                         capture_output=True, text=True, timeout=120, check=True)
    return out.stdout.strip()


def test_kernels_are_held_to_avx2_in_a_fresh_process():
    if _native() not in ("AVX2", "AVX512"):
        pytest.skip(f"this CPU's PyTorch kernels are {_native()}, not x86-64 AVX2 or better")
    got = _probe()
    assert got["cap"] == "torch AVX2, numpy AVX2"
    assert got["env"] == dict(PORTABLE_ISA)


def test_this_test_process_runs_the_eval_workers_kernels():
    """conftest.py pins before numpy and torch load: in-process simulator tests (the end-to-end
    episode) run what `corevla eval`'s workers run."""
    from corevla.runtime import cpu_capability

    if _native() not in ("AVX2", "AVX512"):
        pytest.skip(f"this CPU's PyTorch kernels are {_native()}, not x86-64 AVX2 or better")
    assert cpu_capability() == "torch AVX2, numpy AVX2"


def test_native_isa_and_a_variable_already_set_are_left_alone():
    native = _probe(COREVLA_NATIVE_ISA="1")
    assert native["env"] == {n: None for n, _ in PORTABLE_ISA}
    assert native["cap"].startswith(f"torch {_native()}, numpy ")
    kept = _probe(ATEN_CPU_CAPABILITY="default")
    assert kept["env"]["ATEN_CPU_CAPABILITY"] == "default" and kept["cap"] == "torch DEFAULT, numpy AVX2"
    assert kept["env"]["MKL_ENABLE_INSTRUCTIONS"] == "AVX2"


def test_aten_is_not_forced_to_avx2_on_a_cpu_without_it(tmp_path, monkeypatch):
    from corevla.runtime import pin_cpu_isa

    for n, _ in PORTABLE_ISA:
        monkeypatch.delenv(n, raising=False)
    monkeypatch.delenv("COREVLA_NATIVE_ISA", raising=False)
    old = tmp_path / "cpuinfo"
    old.write_text("processor\t: 0\nflags\t\t: fpu sse sse2 ssse3 sse4_1 sse4_2 avx\n")
    pin_cpu_isa(str(old))
    assert "ATEN_CPU_CAPABILITY" not in os.environ and "OPENBLAS_CORETYPE" not in os.environ
    assert os.environ["MKL_ENABLE_INSTRUCTIONS"] == "AVX2" and os.environ["ONEDNN_MAX_CPU_ISA"] == "AVX2"
    new = tmp_path / "cpuinfo2"
    new.write_text("processor\t: 0\nflags\t\t: fpu sse sse2 avx fma avx2 avx512f\n")
    pin_cpu_isa(str(new))
    assert os.environ["ATEN_CPU_CAPABILITY"] == "avx2" and os.environ["OPENBLAS_CORETYPE"] == "Haswell"


BANK = Path(__file__).resolve().parents[1] / "checkpoints" / "minivla_s33_robotface250" / "bank.npz"
SCORE_PROBE = (
    "import sys; from corevla.runtime import pin_cpu_isa; pin_cpu_isa(); import hashlib, numpy as np; "
    "from corevla.detect import Detector, load_bank; d = Detector(load_bank(sys.argv[1])); "
    "h = np.random.default_rng(0).normal(0.0, 0.3, size=(8, 128)).astype(np.float32); "
    "print({k: (repr(d.score(h, k)), hashlib.sha256(s.whiten.tobytes()).hexdigest()) for k, s in d.scorers.items()})"
)


def test_the_detector_score_does_not_depend_on_the_blas_threads_of_the_process():
    """s_t (Eq. 2) is one Cholesky, one inverse and one matrix-vector product in numpy's
    OpenBLAS, whose thread count is read at numpy's import: an eval started from a manifest
    and one started from cells (whose parent had set OMP_NUM_THREADS=1) scored differently
    in the last bits until pin_cpu_isa held OpenBLAS to one thread (session 46)."""
    def run(extra):
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", *dict(SERIAL_BLAS))}
        out = subprocess.run([sys.executable, "-c", SCORE_PROBE, str(BANK)], env={**env, **extra}, capture_output=True,
                             text=True, timeout=120, check=True)
        return out.stdout.strip()

    assert run({"OMP_NUM_THREADS": "2"}) == run({"OMP_NUM_THREADS": "1"})
