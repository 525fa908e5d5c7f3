"""Solvers that break the rules, for the runner's watchdog tests (registered through
CKBOO_PLUGINS=tests.plugins.misbehaving, so that spawned worker processes have them too)."""

import os
import time

from ckboo.core.registry import Solver, register
from solvers.heuristic import NearestNHeuristic


@register
class IgnoresItsLimit(Solver):
    """Sleeps far past any wall limit, then answers like the heuristic."""

    name = "sleepy"

    def solve(self, instance, stop=None, seed=0):
        time.sleep(float(os.environ.get("CKBOO_SLEEPY_S", "60")))
        return NearestNHeuristic().solve(instance, seed=seed)


@register
class DiesHard(Solver):
    """Kills its own process, as a segfault or the OOM killer would."""

    name = "crasher"

    def solve(self, instance, stop=None, seed=0):
        os._exit(3)
