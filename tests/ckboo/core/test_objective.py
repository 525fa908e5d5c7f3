import math

import numpy as np
import pytest

from ckboo.core.instance import Instance
from ckboo.core.objective import SequenceError, evaluate


def test_hand_computed_breakdown(tiny):
    b = evaluate(tiny, [1, 2])
    # L = max extent: x in [-1, 1], z in [0, 2] -> 2
    assert tiny.scale == 2.0
    legs_mm = math.sqrt(5) + math.sqrt(2) + math.sqrt(5)  # home->1->2->home
    assert b.arm_distance_mm == pytest.approx(legs_mm, rel=1e-15)
    assert b.distance == pytest.approx(legs_mm / 2, rel=1e-15)
    # f1 = (1*1 + 2*0.5) / (1*2) = 1 ; f2 = (1*1 + 2*2) / (1*4) = 1.25
    assert b.dose == pytest.approx(2.25, rel=1e-15)
    # beams 1 and 2 are 90 degrees apart: K / (1 - 0)
    assert b.spread == pytest.approx(0.5, rel=1e-15)
    assert b.total == pytest.approx(legs_mm / 2 + 2.75, rel=1e-15)
    assert b.feasible and b.n_nodes == 2


def test_opposite_beams_and_no_return(tiny_data):
    tiny_data["return_home"] = False
    inst = Instance.from_dict(tiny_data)
    b = evaluate(inst, [1, 3])
    assert b.spread == pytest.approx(0.25)  # cos = -1 -> K / 2
    assert b.distance == pytest.approx((math.sqrt(5) + 2.0) / 2)  # no return leg
    assert b.dose == pytest.approx(1.0 + 3.0 / 1.0)


def test_order_changes_distance_only(tiny):
    a, b = evaluate(tiny, [1, 2]), evaluate(tiny, [2, 1])
    assert a.dose == b.dose and a.spread == b.spread
    assert a.distance == pytest.approx(b.distance)  # symmetric tour with return


def test_forbidden_edge_is_infeasible(tiny_data):
    tiny_data["forbidden"] = [[2, 1]]
    inst = Instance.from_dict(tiny_data)
    b = evaluate(inst, [1, 2])
    assert not b.feasible and b.total == math.inf
    assert evaluate(inst, [1, 3]).feasible


@pytest.mark.parametrize("seq, msg", [
    ([1], "asks for n_beams = 2"),
    ([1, 1], "appears twice"),
    ([0, 1], "home node"),
    ([1, 9], "out of range"),
    ([1, 2.0], "not an integer"),
    ([1, True], "not an integer"),
])
def test_bad_sequences_are_named(tiny, seq, msg):
    with pytest.raises(SequenceError, match=msg):
        evaluate(tiny, seq)


def test_any_length_for_full_paths(tiny):
    b = evaluate(tiny, [1, 2, 3], full_length=False)
    assert b.n_nodes == 3
    assert b.spread == pytest.approx(0.5 + 0.25 + 0.5)


def test_matches_brute_force_on_random_instance(small_random):
    rng = np.random.default_rng(0)
    inst = small_random
    seq = rng.choice(inst.beam_nodes, inst.n_beams, replace=False)
    b = evaluate(inst, seq.tolist())
    path = [inst.home, *seq.tolist(), inst.home]
    legs = zip(path[:-1], path[1:], strict=True)
    dist = sum(np.linalg.norm(inst.coords[p] - inst.coords[q]) for p, q in legs)
    spread = 0.0
    for i in range(len(seq)):
        for j in range(i + 1, len(seq)):
            u = inst.coords[seq[i]] - inst.isocenter
            v = inst.coords[seq[j]] - inst.isocenter
            cos = u @ v / np.linalg.norm(u) / np.linalg.norm(v)
            spread += inst.spread_K / (1 - cos)
    dose = sum(sum(inst.dose[o][s] for o in inst.oars) / inst.dose["Target"][s] for s in seq)
    assert b.arm_distance_mm == pytest.approx(dist, rel=1e-12)
    assert b.distance == pytest.approx(dist / inst.scale, rel=1e-12)
    assert b.spread == pytest.approx(spread, rel=1e-9)
    assert b.dose == pytest.approx(dose, rel=1e-12)
