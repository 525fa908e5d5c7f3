"""Where the repository keeps its data: instance files, phantom patients, results."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
INSTANCES_DIR = REPO_ROOT / "instances"
PATIENTS_DIR = INSTANCES_DIR / "patients"
# The generator's dose pool: the patient instance files the fixed instance sets were drawn from.
# It is the patients of engine pb-1 until the sets are regenerated from the current patients
# (issue 15's last step), so that the committed sets keep regenerating bit for bit meanwhile.
POOL_DIR = INSTANCES_DIR / "pool"
RESULTS_DIR = REPO_ROOT / "results"


class UnsafeOutputPath(ValueError):
    """An output file name built from user data would land outside the output folder."""


_SAFE = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.+")
MAX_COMPONENT_CHARS = 120


def safe_component(name: str) -> str:
    """``name`` as one file-name component: characters other than letters, digits and
    ``-_.+`` become ``_``, leading dots are dropped (no ``..``, no hidden files), and a short
    hash of the original is appended whenever anything changed, so that two names that
    sanitize alike still get two files."""
    import hashlib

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
