"""ckboo: CyberKnife beam-orientation and trajectory optimization, compared reproducibly."""

from ckboo.instance import Instance, InstanceError, load_instance, save_instance
from ckboo.objective import Breakdown, SequenceError, evaluate
from ckboo.solution import Solution

__all__ = [
    "Breakdown", "Instance", "InstanceError", "SequenceError", "Solution", "evaluate",
    "load_instance", "save_instance",
]
__version__ = "0.1.0"
