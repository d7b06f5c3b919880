"""Shared fixtures. Real-simulator fixtures are module-scoped: one ManiSkill env per module."""

import functools
import importlib.util
import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # the eval workers' kernels, before the first torch operation

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass

_ROOT = Path(__file__).resolve().parents[1]


def _load_script(folder: str, name: str):
    """``FOLDER/NAME.py`` (``benchmarks`` or ``tools``) as a module, loaded once and registered
    in ``sys.modules`` (dataclasses, and scripts that import a sibling, look it up there)."""
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, _ROOT / folder / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


@pytest.fixture
def load_benchmark():
    """A benchmark script as a module: ``load_benchmark("bench_detection")``."""
    return functools.partial(_load_script, "benchmarks")


@pytest.fixture
def load_tool():
    """A script of ``tools/`` as a module: ``load_tool("real_suite_table")``."""
    return functools.partial(_load_script, "tools")
