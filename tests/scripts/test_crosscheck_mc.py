"""The Monte Carlo cross-check's reductions, and its committed rows against today's engine.

The Monte Carlo step needs ompMC (the optional ``mc`` extra, GPL-3), which CI does not install;
everything after it reads the committed reference files, so the comparison itself is tested here.
"""

from __future__ import annotations

import importlib.util
import math
import os
import sys

import numpy as np
import pandas as pd
import pytest
from scipy.special import erf

from tests.conftest import REPO

spec = importlib.util.spec_from_file_location("crosscheck_mc", REPO / "scripts" / "crosscheck_mc.py")
mc = importlib.util.module_from_spec(spec)
sys.modules["crosscheck_mc"] = mc
spec.loader.exec_module(mc)


def test_penumbra_of_a_blurred_edge_is_1_683_sigma():
    x = np.arange(0.0, 60.0, 0.5)
    for sigma in (2.0, 3.5):
        prof = 0.5 * (1 - erf((x - 25.0) / (math.sqrt(2) * sigma)))
        assert mc.penumbra(x, prof) == pytest.approx(1.6832 * sigma, rel=0.01)


def test_bins_average_the_runs_and_take_their_spread_as_the_error():
    depth = np.arange(1.0, 80.0, 2.0)  # 40 voxels of 2 mm: four 20 mm bins
    runs = np.stack([depth * 2 + 1.0, depth * 2 - 1.0])  # two runs, 2 apart everywhere
    c, m, sd = mc.binned(depth, runs, 0.0, 80.0)
    assert list(c) == [10.0, 30.0, 50.0, 70.0]
    assert np.allclose(m, [20.0, 60.0, 100.0, 140.0])
    assert np.allclose(sd, np.std([1.0, -1.0], ddof=1) / np.sqrt(2))
    # one run (the engine): no spread
    assert np.all(mc.binned(depth, runs[:1], 0.0, 80.0)[2] == 0)


def test_spectrum_file_is_read_with_its_header(tmp_path):
    f = tmp_path / "x.spectrum"
    f.write_text("title\n  3 0.1 1\n 0.5 1\n 1.0 2\n 2.0 0.5\n")
    e, v, e_min, per_mev = mc.read_spectrum(f)
    assert list(e) == [0.5, 1.0, 2.0] and list(v) == [1.0, 2.0, 0.5]
    assert e_min == 0.1 and per_mev
    f.write_text("title\n  4 0.1 1\n 0.5 1\n 1.0 2\n")
    with pytest.raises(ValueError, match="header says 4"):
        mc.read_spectrum(f)


def test_reduction_folds_four_half_profiles_and_averages_the_central_square():
    case = mc.slab_cases(lung=False)[0]
    xb, zb = mc.lateral_bounds(case), mc.depth_bounds()
    xc, zc = 0.5 * (xb[1:] + xb[:-1]), 0.5 * (zb[1:] + zb[:-1])
    assert np.isclose(xc, 0.0).sum() == 1  # a voxel on the axis
    X, Y, Z = np.meshgrid(xc, xc, zc, indexing="ij")
    cube = np.exp(-(X**2 + Y**2) / 400.0) * (1 + Z / 100.0) * (1 + 0.1 * np.sign(X) * (X > 30))
    depth, central, offaxis, profile = mc.reduce_cube(case, cube)
    assert offaxis[0] == 0.0 and np.all(np.diff(offaxis) == 2.0)
    # the profile at 80 mm (voxels at 79 and 81 mm), across a band of three voxels, the +x and
    # -x halves folded (their asymmetry beyond 30 mm averages out with the y halves)
    band = np.exp(-np.array([4.0, 0.0, 4.0]) / 400.0).mean()
    expect = np.exp(-offaxis**2 / 400.0) * band * (1 + 80.0 / 100.0) * (1 + 0.025 * (offaxis > 30))
    assert np.allclose(profile, expect, rtol=1e-12)
    n = case.central_voxels()
    assert n % 2 == 1 and n >= 3
    side = xc[np.abs(xc) <= (n // 2) * 2.0 + 1e-9]
    sq = np.exp(-(side[:, None] ** 2 + side[None, :] ** 2) / 400.0).mean()
    assert np.allclose(central, sq * (1 + depth / 100.0), rtol=1e-12)


def test_committed_rows_are_todays_engine_against_the_committed_reference():
    """Every slab row of mc_crosscheck.csv recomputes from mc_reference.csv with the engine as
    it is now: a change to the engine that is not rerun here fails."""
    reference = mc.read_curves(mc.REFERENCE_CSV)
    committed = pd.read_csv(mc.OUT_CSV, keep_default_na=False)
    fresh = [{**r, "engine": "Monte Carlo"} for r in mc.commission_rows(reference)]
    curves: dict = {}
    rows = []
    for case in mc.slab_cases(lung=False) + mc.slab_cases(lung=True):
        rows += mc.compare_slab(case, reference[case.name], curves)
    rows += mc.heterogeneity_rows(curves)
    fresh += [{**r, "engine": mc.ENGINE_VERSION} for r in rows]
    assert len(fresh) > 40
    for r in fresh:
        old = committed[(committed["engine"] == r["engine"]) & (committed["case"] == r["case"])
                        & (committed["quantity"] == r["quantity"])]
        assert len(old) == 1, (r["engine"], r["case"], r["quantity"])
        if r["difference"] == r["difference"]:  # not NaN
            assert float(old["difference"].iloc[0]) == pytest.approx(r["difference"], rel=1e-3,
                                                                      abs=1e-3)
        assert str(old["met"].iloc[0]) == str(r["met"])


def test_monte_carlo_step_is_refused_without_ompmc_with_the_two_commands(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ompmc", None)  # import ompmc raises ImportError
    # main sets the transport's thread count: restored after the test
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))
    with pytest.raises(SystemExit, match=r"pip install '\.\[mc\]'"):
        mc.main(["--quick"])


def test_every_node_scores_give_the_rank_correlation_and_the_ils_replan():
    """With every node scored and Monte Carlo equal to the engine, the scores correlate
    perfectly and the re-plan on them is the same plan: all 25 beams shared, the same
    objective."""
    inst = mc.patient_instance("patient1")
    chosen = set(int(b) for b in inst.beam_nodes[:10])
    rows = [{"patient": "patient1", "node": int(b), "in_ils_plan": False,
             "detailed": int(b) in chosen, "structure": s, "pb": float(inst.dose[s][b]),
             "mc": float(inst.dose[s][b]), "mc_sigma": 0.0}
            for b in inst.beam_nodes for s in ("Target", "Right Lung", "Ribs", "Heart")]
    out = {r["quantity"]: r for r in mc.patient_summary(pd.DataFrame(rows))}
    every = out["Spearman rank correlation of the beam dose scores, every node"]
    assert every["ckboo"] == pytest.approx(1.0) and every["met"] is True
    shared = next(r for q, r in out.items() if q.startswith("ILS plan on the engine's scores"))
    assert shared["ckboo"] == inst.n_beams
    objective = next(r for q, r in out.items() if q.startswith("objective on the Monte Carlo"))
    assert objective["difference"] == pytest.approx(0.0, abs=1e-12)
