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

import sys
from dataclasses import dataclass, replace

import pandas as pd
from tqdm import tqdm

from ckboo.planning.fmo import FluenceOptimizer, Plan
from ckboo.planning.patients import OARS, PATIENTS, load_patient

TABLE2_COLUMNS = ["instance", "method", "structure", "metric", "value", "unit"]
CHECK_COLUMNS = ["instance", "method", "constraint", "limit", "value", "passed", "source"]
DVH_STRUCTURES = ("Target", *OARS)


@dataclass
class PatientPlans:
    instance: str
    plans: dict[str, Plan]
    optimizer: FluenceOptimizer

    def full_plan(self) -> str | None:
        """The method whose plan uses every beam node (the paper's Full-Plan), if any."""
        n_beams = self.optimizer.patient.nodes.coords.shape[0] - 1
        return next((m for m, p in self.plans.items() if len(set(p.beams)) == n_beams), None)


def is_patient(instance_name: str, extra: dict) -> bool:
    return instance_name in PATIENTS and "patient" in extra


def plan_patient(name: str, sequences: dict[str, list[int]], progress: bool = True
                 ) -> PatientPlans:
    patient = load_patient(name, progress=progress)
    opt = FluenceOptimizer(patient)
    plans: dict[str, Plan] = {}
    by_beams: dict[frozenset[int], Plan] = {}  # FMO depends on the beam set, not the order
    for method, seq in tqdm(sequences.items(), desc=f"FMO {name}", unit="plan",
                            disable=not progress, leave=False, file=sys.stderr):
        key = frozenset(seq)
        if key not in by_beams:
            by_beams[key] = opt.solve(seq)
        plans[method] = replace(by_beams[key], beams=list(seq))
    return PatientPlans(name, plans, opt)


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
