"""Second stage of the harness: each method's beams -> FMO -> DVH metrics and clinical check.

Runs for instances that are phantom patients (their dose matrices exist or are built and
cached). A method whose beams are all the nodes (the clinical reference) gives the paper's
Full-Plan (:meth:`PatientPlans.full_plan`). The figures of these plans are drawn in
:mod:`ckboo.report.plan_figures`. Writes the rows
of ``table2.csv`` (instance, method, structure, metric, value, unit) and ``clinical_check.csv``
(instance, method, constraint, limit, value, passed), and gives each plan's MU per fraction so
that the treatment-time model can use the real beam-on time.
"""

from __future__ import annotations

import hashlib
import sys
from dataclasses import dataclass, field, replace
from typing import Protocol

import pandas as pd
from tqdm import tqdm

from ckboo.core.code_version import cached_code_version
from ckboo.planning import dicom_import
from ckboo.planning.clinical_check import LUNG_SBRT_5FX, Constraint
from ckboo.planning.fmo import FluenceOptimizer, Plan
from ckboo.planning.patients import (
    OARS,
    PATIENTS,
    PatientData,
    PatientLayout,
    dose_cache_path,
    dose_file_hash,
    load_patient,
    patient_layout,
)

TABLE2_COLUMNS = ["instance", "method", "structure", "metric", "value", "unit"]
CHECK_COLUMNS = ["instance", "method", "constraint", "limit", "value", "passed", "source"]
DVH_STRUCTURES = ("Target", *OARS)


@dataclass
class PatientPlans:
    instance: str
    plans: dict[str, Plan]
    optimizer: FluenceOptimizer
    solved: int = 0  # plans optimized here; the others were read back from the plan store

    def full_plan(self) -> str | None:
        """The method whose plan uses every beam node (the paper's Full-Plan), if any."""
        n_beams = self.optimizer.patient.nodes.coords.shape[0] - 1
        return next((m for m, p in self.plans.items() if len(set(p.beams)) == n_beams), None)


@dataclass
class PatientSource:
    """A patient for plan quality: its layout (seconds), its dose matrix (a minute to build
    when not cached) and the clinical check it is judged by. A phantom patient, or an imported
    DICOM one (``dicom``: its instance file's source record, :mod:`ckboo.planning.dicom_import`),
    which is read again from its folder. Picklable, so that a worker process can build the
    dose matrix."""

    name: str
    dicom: dict | None = None
    progress: bool = True
    _cached: tuple | None = field(default=None, repr=False, compare=False)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_cached": None}  # a worker reads the patient again

    def _load(self) -> tuple[PatientLayout, tuple[Constraint, ...]]:
        if self._cached is None:
            if self.dicom is None:
                self._cached = (patient_layout(self.name), LUNG_SBRT_5FX)
            else:
                options = dicom_import.options_from_source(self.dicom)
                image, layout = dicom_import.imported_layout(self.dicom["folder"], options)
                self._cached = (layout, dicom_import.constraints_for(
                    image.protocol, options.structures.limits))
        return self._cached

    @classmethod
    def loaded(cls, name: str, dicom: dict | None, layout: PatientLayout,
               constraints: tuple[Constraint, ...], progress: bool = True) -> PatientSource:
        """A source whose patient is already read (a folder just imported): not read again
        in this process."""
        return cls(name, dicom=dicom, progress=progress, _cached=(layout, constraints))

    def layout(self) -> PatientLayout:
        return self._load()[0]

    @property
    def constraints(self) -> tuple[Constraint, ...]:
        return self._load()[1]

    def data(self, layout: PatientLayout | None = None) -> PatientData:
        return load_patient(self.name, layout=layout or self.layout(), progress=self.progress)

    def cached_dose_hash(self, layout: PatientLayout | None = None) -> str | None:
        return dose_file_hash(dose_cache_path(layout or self.layout()))


def source_for(name: str, extra: dict, progress: bool = True) -> PatientSource:
    src = (extra.get("patient") or {}).get("source") or {}
    return PatientSource(name, dicom=src if src.get("kind") == "dicom" else None,
                         progress=progress)


def phantom_source(name: str, progress: bool = True) -> PatientSource:
    return PatientSource(name, progress=progress)


class PlanCache(Protocol):
    """Where solved plans are kept between runs (the job store's plan half)."""

    def load(self, key: str) -> dict | None: ...

    def save(self, key: str, record: dict) -> None: ...


def is_patient(instance_name: str, extra: dict) -> bool:
    """A phantom patient or an imported one (whose instance file says where it came from)."""
    if "patient" not in extra:
        return False
    source = (extra["patient"] or {}).get("source") or {}
    return instance_name in PATIENTS or source.get("kind") == "dicom"


def plan_key(dose_hash: str, beams: list[int], optimizer: FluenceOptimizer) -> str:
    """A stored plan is valid while the dose matrix (by content), the beam set, the protocol,
    the clinical check and the fluence code are all unchanged."""
    h = hashlib.sha256(repr((dose_hash, sorted(set(beams)), optimizer.rx, optimizer.protocol,
                             optimizer.constraints, cached_code_version(FluenceOptimizer.__module__)
                             )).encode())
    return h.hexdigest()[:24]


def plan_patient(source: PatientSource | str, sequences: dict[str, list[int]],
                 progress: bool = True, store: PlanCache | None = None) -> PatientPlans:
    """Every method's plan: read back from ``store`` where the same beams were optimized on the
    same dose matrix before, else optimized (the dose matrix is then loaded or built)."""
    src = phantom_source(source, progress) if isinstance(source, str) else source
    layout = src.layout()
    opt = FluenceOptimizer(layout, constraints=src.constraints)
    dose_hash = src.cached_dose_hash(layout) if store is not None else None
    plans: dict[str, Plan] = {}
    by_beams: dict[frozenset[int], Plan] = {}  # FMO depends on the beam set, not the order
    solved = 0

    def stored(seq: list[int]) -> tuple[str | None, Plan | None]:
        """The plan's key in the store (None when it cannot be keyed yet) and the stored plan."""
        if store is None or not dose_hash:
            return None, None
        key = plan_key(dose_hash, seq, opt)
        record = store.load(key)
        return key, opt.plan_from_record(record, seq) if record else None

    for method, seq in tqdm(sequences.items(), desc=f"FMO {src.name}", unit="plan",
                            disable=not progress, leave=False, file=sys.stderr):
        beams = frozenset(seq)
        if beams not in by_beams:
            key, plan = stored(list(seq))
            if plan is None and not opt.has_dose:
                # a matrix built just now has a hash now: another process may have stored it
                data = src.data(layout)
                opt.with_dose(data)
                dose_hash = data.dose_hash or dose_hash
                key, plan = stored(list(seq))
            if plan is None:
                plan = opt.solve(list(seq))
                solved += 1
                if store is not None and key:
                    store.save(key, opt.plan_record(plan))
            by_beams[beams] = plan
        plans[method] = replace(by_beams[beams], beams=list(seq))
    return PatientPlans(src.name, plans, opt, solved)


def table2_rows(pp: PatientPlans) -> list[dict]:
    rows = []
    for method, plan in pp.plans.items():
        m = pp.optimizer.metrics(plan.dose_gy)
        for (structure, metric), value in m.items():
            if structure == "Lungs-GTV":
                continue
            if structure == "Target" and metric in ("R100", "R50"):
                unit = "ratio"
            else:
                unit = "%" if metric.startswith("V") else "Gy"
            rows.append({"instance": pp.instance, "method": method, "structure": structure,
                         "metric": metric, "value": value, "unit": unit})
        rows.append({"instance": pp.instance, "method": method, "structure": "Plan",
                     "metric": "MU_per_fraction", "value": plan.total_mu, "unit": "MU"})
        rows.append({"instance": pp.instance, "method": method, "structure": "Plan",
                     "metric": "normalization", "value": plan.normalization, "unit": "factor"})
    return rows


def check_rows(pp: PatientPlans) -> list[dict]:
    return [{"instance": pp.instance, "method": method, "constraint": c.constraint,
             "limit": c.limit, "value": c.value, "passed": c.passed, "source": c.source}
            for method, plan in pp.plans.items() for c in plan.checks]


def format_table2(t2: pd.DataFrame) -> str:
    """The paper's Table 2 layout: structure and metric down, methods across."""
    out = []
    for name, sub in t2.groupby("instance", sort=False):
        piv = sub[sub["structure"] != "Plan"].pivot_table(
            index=["structure", "metric"], columns="method", values="value", sort=False)
        out.append(f"\n{name}: dose-volume parameters (Gy; V20Gy in %)")
        out.append(piv.to_string(float_format=lambda v: f"{v:8.2f}"))
    return "\n".join(out).lstrip("\n")
