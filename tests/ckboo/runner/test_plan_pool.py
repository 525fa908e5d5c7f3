"""The plan-quality stage in worker processes: dose matrices built beside the solving (the rest
queued until it ends), plans optimized per patient into the plan store, and read back the same."""

import shutil

import numpy as np

from ckboo.planning import plan_quality as pq
from ckboo.planning.dicom_import import ImportOptions, source_record
from ckboo.runner.plan_pool import PlanPool
from ckboo.runner.plan_store import PlanStore

MINI = {"n_nodes": 8, "node_phase": 0.3, "n_beams": 3, "grid_mm": 6.0}


def test_builds_queue_then_plans_are_stored(mini_dicom, tmp_path, monkeypatch):
    monkeypatch.setenv("CKBOO_CACHE_DIR", str(tmp_path / "cache"))
    sources = {}
    for name in ("mini_a", "mini_b"):
        folder = tmp_path / name
        shutil.copytree(mini_dicom, folder)
        rec = source_record(folder, ImportOptions(**MINI, name=name), {})
        sources[name] = pq.PatientSource(name, dicom=rec, progress=False)
    pool = PlanPool(2, busy=1)
    try:
        started = pool.start_dose_builds(sources)
        assert sorted(started) == ["mini_a", "mini_b"]
        assert len(pool._builds) == 1 and len(pool._queued) == 1  # one core is solving
        seqs = {n: {"ils": [5, 1, 3], "clinical": list(range(1, 9))} for n in sources}
        errors = pool.optimize(sources, seqs, tmp_path / "out")
    finally:
        pool.close()
    assert errors == {}
    store = PlanStore(tmp_path / "out")
    # two plans; the second patient is the same image, so the same dose matrix (by content) and
    # the same plans: they are stored once
    assert len(list(store.dir.glob("*.npz"))) == 2
    here = pq.plan_patient(sources["mini_a"], seqs["mini_a"], progress=False, store=store)
    assert here.solved == 0  # every plan read back
    again = pq.plan_patient(pq.PatientSource("mini_a", dicom=sources["mini_a"].dicom,
                                             progress=False), seqs["mini_a"], progress=False)
    assert np.array_equal(again.plans["ils"].dose_gy, here.plans["ils"].dose_gy)
