"""The same floating-point kernels on every x86-64 machine with AVX2, so that sums agree.

OpenBLAS picks its kernels by the CPU it finds (SkylakeX with AVX-512, Haswell with AVX2,
Sandybridge with AVX, ...), and each kernel adds a dot product's terms in its own order; numpy
likewise dispatches its own loops (sums, exp, ...) to the widest SIMD it finds. The fluence
optimization's L-BFGS-B is capped at a fixed number of iterations, so those last bits can grow
(``scripts/bench_reproducibility.py``: Sandybridge against Haswell kernels move a plan's voxel
doses by up to 0.0035 Gy); and between an AVX-512 and an AVX2 machine, one term of Table 1 (the
DQN's spread term on patient1) differed in its last bit.

So, before numpy is first imported, on an x86-64 Linux CPU with AVX2 and FMA (every Intel CPU
since 2013, AMD since 2017), ckboo sets ``OPENBLAS_CORETYPE=Haswell`` (numpy's and scipy's
OpenBLAS read it when they load) and ``NPY_DISABLE_CPU_FEATURES`` to numpy's AVX-512 targets
(so numpy runs its AVX2 loops), unless the user set either; and the fluence optimization runs
on one BLAS thread (:func:`ckboo.core.threads.blas_threads`). Measured here: with the pin, 1 or
2 BLAS threads give the plans bit for bit, and an AVX2 machine reproduces its own results; that
an AVX-512 machine under the pin gives the AVX2 bits is what the pin is for, not yet measured
(no AVX-512 machine here). Elsewhere (ARM, no AVX2, numpy imported before ckboo) the native
kernels run and Table 2 agrees within the tolerance that ``compare.py --check-against`` states;
``run.json`` records which BLAS kernel ran. ``CKBOO_KERNELS=native`` turns the pin off.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

PINNED_CORETYPE = "Haswell"
# numpy's dispatch targets above AVX2 (X86_V4: AVX-512 Skylake-X), by the names numpy 2.4 uses;
# an older numpy names them otherwise and keeps its native loops (ckboo does not guess)
NUMPY_AVX512 = "X86_V4 AVX512_ICL AVX512_SPR"
NUMPY_NAMES_FROM = (2, 4)


def _numpy_version() -> tuple[int, int]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        major, minor = version("numpy").split(".")[:2]
        return int(major), int(minor)
    except (PackageNotFoundError, ValueError):
        return (0, 0)


def _cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> set[str]:
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def pin_kernel() -> str | None:
    """Pin the kernels if that can still take effect; the BLAS core type set, or None."""
    if os.environ.get("CKBOO_KERNELS") == "native" or "numpy" in sys.modules:
        return None
    if platform.machine().lower() not in ("x86_64", "amd64") or not sys.platform.startswith("linux"):
        return None
    if not {"avx2", "fma"} <= _cpu_flags():
        return None
    if _numpy_version() >= NUMPY_NAMES_FROM:
        os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", NUMPY_AVX512)
    if "OPENBLAS_CORETYPE" in os.environ:
        return None
    os.environ["OPENBLAS_CORETYPE"] = PINNED_CORETYPE
    return PINNED_CORETYPE


def blas_kernels() -> list[dict[str, object]]:
    """The BLAS libraries loaded, their kernel and threads (for ``run.json``)."""
    from threadpoolctl import threadpool_info

    return [{"library": i.get("internal_api"), "file": Path(str(i.get("filepath"))).name,
             "kernel": i.get("architecture"), "threads": i.get("num_threads")}
            for i in threadpool_info() if i.get("user_api") == "blas"]
