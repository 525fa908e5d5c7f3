"""Where the suite's shipped data lies and how output files are named.

The instance sets, the phantom patients and the generator's pool ship inside the package
``instances`` (package data): in a checkout it is the top-level ``instances/`` folder, in an
installed wheel the same folder under site-packages, so every path below works from any folder.
"""

from __future__ import annotations

import hashlib
from importlib import resources
from pathlib import Path


def package_data(package: str, *parts: str) -> Path:
    """A folder or file shipped inside ``package``. A wheel installs its data unpacked, so this
    is a real file-system path (read-only, maybe: caches and outputs go elsewhere)."""
    return Path(str(resources.files(package).joinpath(*parts)))


INSTANCES_DIR = package_data("instances")
PATIENTS_DIR = INSTANCES_DIR / "patients"
# The generator's dose pool: the patient instance files the fixed instance sets were drawn from.
POOL_DIR = INSTANCES_DIR / "pool"
# What the tables' instance paths ("instances/validation/val-000.json") are relative to.
DATA_ROOT = INSTANCES_DIR.parent


def checkout_root() -> Path | None:
    """The git checkout the code runs from (the folder above the ``ckboo`` package), or None
    for an installed package."""
    root = package_data("ckboo").parent
    return root if (root / ".git").exists() else None


class UnsafeOutputPath(ValueError):
    """An output file name built from user data would land outside the output folder."""


_SAFE = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.+")
MAX_COMPONENT_CHARS = 120


def safe_component(name: str) -> str:
    """``name`` as one file-name component: characters other than letters, digits and
    ``-_.+`` become ``_``, leading dots are dropped (no ``..``, no hidden files), and a short
    hash of the original is appended whenever anything changed, so that two names that
    sanitize alike still get two files."""
    cleaned = "".join(ch if ch in _SAFE else "_" for ch in name).lstrip(".")
    if cleaned == name and 0 < len(name) <= MAX_COMPONENT_CHARS:
        return name
    digest = hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    return f"{cleaned[:MAX_COMPONENT_CHARS] or 'unnamed'}-{digest}"


def output_file(out_dir: Path, *parts: str, suffix: str) -> Path:
    """``out_dir/<part1>_<part2>...<suffix>``, each part sanitized by :func:`safe_component`,
    checked to resolve inside ``out_dir``."""
    path = Path(out_dir) / ("_".join(safe_component(p) for p in parts) + suffix)
    root = Path(out_dir).resolve()
    if path.resolve().parent != root:
        raise UnsafeOutputPath(f"output file {path} would be written outside {root}")
    return path
