import numpy as np
import pytest

import solvers  # noqa: F401
from ckboo.core.objective import evaluate
from ckboo.core.registry import make_solver
from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, random_instance
from solvers.local_search import TourState, best_order, cheapest_insertion, polish
from tests.solvers.test_baselines import _with_forbidden


def _tour_state(seed: int, ret: bool, frac: float, forbid_seed: int):
    """A 40-node, 12-beam instance (a share ``frac`` of its edges forbidden) and the local
    search's state at its cheapest-insertion start (the heuristic's where insertion fails)."""
    inst = random_instance(seed, GeneratorConfig(n_beam_nodes=40, n_beams=12, return_home=ret))
    if frac:
        inst = _with_forbidden(inst, frac, seed=forbid_seed)
    start = cheapest_insertion(inst)
    if start is None:
        start = list(make_solver("heuristic").solve(inst, Stop(time_limit_s=5), 0).sequence)
    return inst, TourState(inst, start)


@pytest.mark.parametrize("ret", [True, False])
@pytest.mark.parametrize("frac", [0.0, 0.3])
def test_incremental_costs_match_the_evaluator(ret, frac):
    inst, st = _tour_state(21, ret, frac, forbid_seed=2)
    rng = np.random.default_rng(0)
    applied = {"exchange": 0, "relocate": 0, "2opt": 0, "oropt": 0}
    for _ in range(60):
        for move_fn in (st.best_exchange, st.best_two_opt, st.best_or_opt):
            delta, move = move_fn()
            if move[0] != "none":
                before = st.cost
                st._apply(move, delta)
                applied[move[0]] += 1
                b = evaluate(inst, st.seq)
                assert b.feasible and st.cost == pytest.approx(b.total, abs=1e-9)
                assert st.cost < before
        st.kick(rng, 3)
        assert st.cost == pytest.approx(evaluate(inst, st.seq).total, abs=1e-9)
    assert all(v > 0 for k, v in applied.items() if k != "relocate"), applied


def _or_opt_by_loop(st: TourState) -> tuple[float, tuple]:
    """The or-opt scan one segment at a time, as it was written before it was vectorized."""
    D, t = st.D, st.tour()
    N = len(st.seq)
    ea, eb = t[:-1], t[1:]
    base = D[ea, eb]
    best = (0.0, ("none",))
    k = np.arange(N + 1)
    for L in (2, 3):
        for i in range(1, N - L + 2):
            first, last = t[i], t[i + L - 1]
            a, b = t[i - 1], t[i + L]
            r = D[a, first] + D[last, b] - D[a, b]
            if not np.isfinite(r):
                continue
            with np.errstate(invalid="ignore"):
                fwd = np.nan_to_num(D[ea, first] + D[last, eb] - base, nan=np.inf)
                rev = np.nan_to_num(D[ea, last] + D[first, eb] - base, nan=np.inf)
            touching = (k >= i - 1) & (k <= i + L - 1)
            for vals, reverse in ((np.where(touching, np.inf, fwd), False),
                                  (np.where(touching, np.inf, rev), True)):
                kk = int(np.argmin(vals))
                d = vals[kk] - r
                if d < best[0] - 1e-12:
                    best = (float(d), ("oropt", i, L, kk, reverse))
    return best


@pytest.mark.parametrize("ret", [True, False])
@pytest.mark.parametrize("frac", [0.0, 0.3])
def test_or_opt_chooses_the_move_the_loop_chooses(ret, frac):
    """The same delta and the same move (segment, length, edge, direction) as the one-segment-
    at-a-time scan, ties and forbidden edges included, along a descent with kicks."""
    _, st = _tour_state(5, ret, frac, forbid_seed=4)
    rng = np.random.default_rng(1)
    taken = 0
    for _ in range(40):
        got, want = st.best_or_opt(), _or_opt_by_loop(st)
        assert got == want
        if got[1][0] != "none":
            st._apply(got[1], got[0])
            taken += 1
        else:
            st.kick(rng, 3)
    assert taken > 0


def test_never_worse_than_greedy_start_feasible_and_deterministic():
    for seed in range(4):
        inst = random_instance(30 + seed, GeneratorConfig(n_beam_nodes=50, n_beams=12))
        start = cheapest_insertion(inst)
        a = make_solver("ils").solve(inst, Stop(max_stall=50, time_limit_s=30), seed)
        b = make_solver("ils").solve(inst, Stop(max_stall=50, time_limit_s=30), seed)
        assert a.status == "feasible" and a.extras["stopped_by"] == "stall"
        assert a.objective <= evaluate(inst, start).total + 1e-12
        assert a.sequence == b.sequence


def test_polish_any_solution_improves_random(small_random):
    rnd = make_solver("random").solve(small_random, Stop(time_limit_s=5), 0)
    seq, stats = polish(small_random, rnd.sequence, Stop().start(), kicks=False)
    assert evaluate(small_random, seq).total < rnd.objective
    assert stats["start_objective"] == pytest.approx(rnd.objective)


def test_ils_beats_heuristic_on_average():
    insts = [random_instance(50 + i, GeneratorConfig(n_beam_nodes=60, n_beams=15)) for i in range(3)]
    h = np.mean([make_solver("heuristic").solve(i, Stop(time_limit_s=5), 0).objective for i in insts])
    s = np.mean([make_solver("ils").solve(i, Stop(max_stall=30, time_limit_s=5), 0).objective
                 for i in insts])
    assert s < h


def test_ils_with_forbidden_edges_and_infeasible(tiny_data):
    inst = _with_forbidden(random_instance(77, GeneratorConfig(n_beam_nodes=30, n_beams=8)), 0.5, 3)
    s = make_solver("ils").solve(inst, Stop(max_stall=20, time_limit_s=5), 0)
    assert s.status == "feasible" and evaluate(inst, s.sequence).feasible
    from ckboo.core.instance import Instance
    tiny_data["forbidden"] = [[1, 2], [1, 3], [2, 3]]
    s = make_solver("ils").solve(Instance.from_dict(tiny_data), seed=0)
    assert s.status == "infeasible"


@pytest.mark.parametrize("ret", [True, False])
@pytest.mark.parametrize("frac", [0.0, 0.3])
def test_best_order_keeps_the_set_and_reaches_an_order_optimum(ret, frac):
    inst = random_instance(23, GeneratorConfig(n_beam_nodes=40, n_beams=12, return_home=ret))
    if frac:
        inst = _with_forbidden(inst, frac, seed=4)
    start = list(make_solver("heuristic").solve(inst, Stop(time_limit_s=5), 0).sequence)
    rng = np.random.default_rng(1)
    shuffled = [int(x) for x in rng.permutation(start)]
    if not evaluate(inst, shuffled).feasible:
        shuffled = start
    out = best_order(inst, shuffled)
    assert sorted(out) == sorted(shuffled)  # the same beams
    b, a = evaluate(inst, shuffled), evaluate(inst, out)
    assert a.feasible and a.total <= b.total + 1e-12
    assert a.dose == pytest.approx(b.dose) and a.spread == pytest.approx(b.spread)
    st = TourState(inst, out)  # no order move improves it
    assert st.best_two_opt()[1] == ("none",) and st.best_or_opt()[1] == ("none",)
    assert st.best_relocation()[1] == ("none",)
    assert best_order(inst, shuffled) == out  # deterministic
    multi = best_order(inst, shuffled, multistart=True)  # the same beams, never worse, order-optimal
    assert sorted(multi) == sorted(shuffled) and best_order(inst, shuffled, multistart=True) == multi
    m = evaluate(inst, multi)
    assert m.feasible and m.total <= a.total + 1e-12 and m.spread == pytest.approx(b.spread)
    st = TourState(inst, multi)
    assert {st.best_two_opt()[1], st.best_or_opt()[1], st.best_relocation()[1]} == {("none",)}


def test_order_descent_relocates_a_single_beam():
    """Relocation of one beam is an order move: the order-only descent must find a beam that
    sits at the wrong end of the path (2-opt and or-opt of 2-3 beams cannot move it alone)."""
    inst = random_instance(5, GeneratorConfig(n_beam_nodes=30, n_beams=8, return_home=False))
    order = best_order(inst, list(make_solver("heuristic").solve(inst, Stop(time_limit_s=5), 0).sequence))
    st = TourState(inst, order)
    for p in range(len(order)):  # move each beam elsewhere: the descent always repairs it
        for k in range(len(order)):
            moved = order[:p] + order[p + 1:]
            moved.insert(k, order[p])
            if evaluate(inst, moved).total <= evaluate(inst, order).total + 1e-12:
                continue
            st.set_sequence(moved)
            reloc = st.best_relocation()
            assert reloc[0] < 0 and reloc[1][0] == "relocate"
