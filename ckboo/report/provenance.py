"""What ran where, for ``run.json``: the command, seeds, budgets, package versions, the git commit
(or the installed package's version), the CPU (model, family and SIMD width: floating-point
kernels depend on it) and the wall times."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from ckboo.core.blas import blas_kernels
from ckboo.core.paths import checkout_root

PACKAGES = ("numpy", "scipy", "pandas", "torch", "ortools", "cvxpy", "clarabel", "networkx",
            "matplotlib", "tqdm")
RUN_MARKER = "ckboo-run/1"  # run.json files this suite wrote carry it; cleanup trusts no other


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_identity(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict[str, str]:
    """Family / model / stepping and the widest SIMD the CPU offers. Why: a virtual machine may
    show only "AMD EPYC" as its model, and numpy's and scipy's floating-point kernels depend on
    the SIMD width. Two main runs of the same code with the same library versions, on two days,
    gave the same objective and sequence for every solver (work budgets) but Table 2 metrics up
    to 1.1 % apart (the iteration-capped L-BFGS-B of the FMO amplifies rounding differences);
    with the CPU recorded, such a difference can be traced to the host."""
    try:
        block = cpuinfo.read_text().split("\n\n", 1)[0]
    except OSError:
        return {}
    fields = {k.strip(): v.strip() for k, _, v in (line.partition(":") for line in block.splitlines())}
    flags = set(fields.get("flags", "").split())
    simd = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "")
    ident = "/".join(fields.get(k, "?") for k in ("cpu family", "model", "stepping"))
    return {"family_model_stepping": ident, "simd": simd}


def git_state(out_dir: Path | None = None) -> dict[str, Any]:
    """Commit and whether tracked files differ from it, the output folder aside (a run
    rewrites the tracked results/ itself)."""
    root = checkout_root()
    if root is None:
        return {"commit": None, "dirty": None}

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
    spec = ["--", "."]
    if out_dir is not None and root in Path(out_dir).resolve().parents:
        spec.append(f":(exclude){Path(out_dir).resolve().relative_to(root)}")
    try:
        return {"commit": git("rev-parse", "HEAD"),
                "dirty": bool(git("status", "--porcelain", "--untracked-files=no", *spec))}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def _version(name: str) -> str | None:
    """The installed version of a distribution, or None where it is not installed."""
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def run_info(*, command: str, seeds: Sequence[int], budgets: Mapping[str, Mapping[str, Any]],
             fmo: bool, wall_s: Mapping[str, float], files: Sequence[str], exit_code: int,
             out_dir: Path | None = None, execution: Mapping[str, Any] | None = None
             ) -> dict[str, Any]:
    versions = {"python": platform.python_version(), **{pkg: _version(pkg) for pkg in PACKAGES}}
    git = git_state(out_dir)
    return {"format": RUN_MARKER, "command": command,
            "seeds": list(seeds), "budgets": {k: dict(v) for k, v in budgets.items()},
            "execution": dict(execution or {}), "fmo": fmo, "git": git,
            "package": {"source": "git checkout" if git["commit"] else "installed package",
                        "version": _version("ckboo")},
            "versions": versions,
            "cpu": {"model": cpu_model(), **cpu_identity(), "logical_cores": os.cpu_count(),
                    "platform": platform.platform()},
            # the kernels the fluence optimization's sums ran on (ckboo/core/blas.py)
            "blas": blas_kernels(),
            "wall_s": {k: round(v, 2) for k, v in wall_s.items()}, "exit_code": exit_code,
            "files": sorted(files), "python_executable": sys.executable}
