"""Solvers, registered by name. Importing this package registers every solver below, then the
modules named in the environment variable ``CKBOO_PLUGINS`` (comma-separated, importable
module names): a user's own solvers register there without editing this package, and every
worker process (local or Dask) that imports ``solvers`` registers them too."""

import importlib
import os

from solvers import (  # noqa: F401  (registration)
    clinical,
    cpsat,
    dqn,
    heuristic,
    heuristic_ls,
    highs_mip,
    ils,
    nco,
    random_sampling,
    routing,
)

PLUGINS_ENV = "CKBOO_PLUGINS"

for _name in filter(None, (m.strip() for m in os.environ.get(PLUGINS_ENV, "").split(","))):
    try:
        importlib.import_module(_name)
    except ImportError as exc:
        raise ImportError(f"{PLUGINS_ENV}: cannot import solver module {_name!r}: {exc}") from None
