"""Per-user cache folders: what the suite recomputes on a miss (dose matrices, bounds).

``$CKBOO_CACHE_DIR/<kind>`` if set, else ``$XDG_CACHE_HOME/ckboo/<kind>`` (``~/.cache/ckboo``
by default): never inside the package, which an installed wheel may have read-only, and
shared by every checkout and environment of the same user (each entry is keyed by content).
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "CKBOO_CACHE_DIR"


def user_cache_dir(kind: str) -> Path:
    root = os.environ.get(CACHE_ENV)
    if root:
        return Path(root) / kind
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    return base / "ckboo" / kind
