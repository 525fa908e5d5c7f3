"""ckboo: CyberKnife beam-orientation and trajectory optimization, compared reproducibly."""

from ckboo.core.blas import pin_kernel

pin_kernel()  # before numpy loads its BLAS: see ckboo/core/blas.py

# ruff: noqa: E402

from ckboo.core.instance import Instance, InstanceError, load_instance, save_instance
from ckboo.core.objective import Breakdown, SequenceError, evaluate
from ckboo.core.solution import Solution

__all__ = [
    "Breakdown", "Instance", "InstanceError", "SequenceError", "Solution", "evaluate",
    "load_instance", "save_instance",
]
__version__ = "0.1.0"
