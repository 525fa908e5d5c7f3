"""Does a rerun reproduce a results folder? ``compare.py --check-against results/``.

Row by row, against the reference folder's ``table1.csv``, ``table2.csv`` and
``clinical_check.csv``, for the instances the rerun has:

- Table 1: each method's sequence, objective and status exactly: the solvers run work budgets
  and the objective is one evaluator's sum. The objective's three terms within 1e-12 relative
  (an AVX-512 and an AVX2 machine once gave the DQN's spread term on patient1 one last bit
  apart, numpy summing in another order; the objective itself was the same). The treatment
  time and MU, which come from the fluence optimization, within 1 %.
- Table 2: doses within 1 Gy, volumes within 1 percentage point, ratios (R50, R100, the
  prescription isodose), MU and the normalization within 1 %. On x86-64 CPUs with AVX2 the
  fluence optimization runs the same BLAS kernel on one thread (:mod:`ckboo.core.blas`), so
  there the values are expected to be identical; the tolerance covers the other machines.
- The clinical check: the same verdict for every constraint.

Every compared value is a row of ``check_against.csv`` (identical, within tolerance, or
differing); the command exits 1 when any differs or a row is missing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

EXACT_TABLE1 = ("sequence", "objective", "status")
TERMS_TABLE1 = ("distance_term", "dose_term", "spread_term")
TOLERANCE_TERMS = 1e-12
RELATIVE_TABLE1 = ("treatment_time_min", "mu_per_fraction")
TOLERANCE_GY = 1.0
TOLERANCE_POINTS = 1.0
TOLERANCE_RELATIVE = 0.01
COLUMNS = ["table", "instance", "method", "item", "ours", "reference", "difference", "tolerance",
           "verdict"]


class ReferenceFolderError(ValueError):
    pass


@dataclass(frozen=True)
class Agreement:
    rows: pd.DataFrame  # one per compared value (COLUMNS)

    @property
    def differing(self) -> pd.DataFrame:
        return self.rows[self.rows["verdict"].isin(["differs", "missing"])]

    @property
    def agrees(self) -> bool:
        return len(self.differing) == 0

    def summary(self) -> str:
        lines = []
        for table, sub in self.rows.groupby("table", sort=False):
            counts = sub["verdict"].value_counts()
            parts = [f"{counts.get(v, 0)} {v}" for v in ("identical", "within tolerance",
                                                          "differs", "missing")]
            lines.append(f"{table}: {len(sub)} values: " + ", ".join(parts))
        return "\n".join(lines)


def _read(folder: Path, name: str, required: bool) -> pd.DataFrame | None:
    path = Path(folder) / name
    if not path.is_file():
        if required:
            raise ReferenceFolderError(f"--check-against {folder}: no {name} there")
        return None
    return pd.read_csv(path, keep_default_na=False)


def check_reference(folder: Path) -> None:
    """Before any work: the reference folder has a Table 1."""
    _read(folder, "table1.csv", required=True)


def _number(v: object) -> float:
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def _row(table, inst, method, item, ours, ref, tol_text, verdict, diff=math.nan) -> dict:
    return {"table": table, "instance": inst, "method": method, "item": item, "ours": ours,
            "reference": ref, "difference": diff, "tolerance": tol_text, "verdict": verdict}


def _numeric(table, inst, method, item, a, b, tol: float, relative: bool) -> dict:
    x, y = _number(a), _number(b)
    text = f"{tol:g} relative" if relative else f"{tol:g} absolute"
    if (math.isnan(x) and math.isnan(y)) or x == y:
        return _row(table, inst, method, item, a, b, text, "identical", 0.0)
    d = abs(x - y)
    limit = tol * max(abs(y), 1e-12) if relative else tol
    verdict = "within tolerance" if d <= limit else "differs"
    return _row(table, inst, method, item, a, b, text, verdict, d)


def _table1(ours: pd.DataFrame, ref: pd.DataFrame, instances: set[str]) -> list[dict]:
    out = []
    ref = ref[ref["instance"].isin(instances)]
    mine = {(r["instance"], r["method"]): r for _, r in ours.iterrows()}
    for _, r in ref.iterrows():
        key = (r["instance"], r["method"])
        if key not in mine:
            out.append(_row("table1", *key, "row", "", "present", "exact", "missing"))
            continue
        m = mine[key]
        for c in EXACT_TABLE1:
            if c not in ref.columns:
                continue
            a, b = str(m.get(c, "")), str(r[c])
            same = a == b or (_number(a) == _number(b))
            out.append(_row("table1", *key, c, a, b, "exact", "identical" if same else "differs"))
        for c in TERMS_TABLE1:
            if c in ref.columns and str(r[c]) != "":
                out.append(_numeric("table1", *key, c, m.get(c, ""), r[c], TOLERANCE_TERMS, True))
        for c in RELATIVE_TABLE1:
            if c in ref.columns and str(r[c]) != "":
                out.append(_numeric("table1", *key, c, m.get(c, ""), r[c], TOLERANCE_RELATIVE, True))
    return out


def _table2(ours: pd.DataFrame, ref: pd.DataFrame, instances: set[str]) -> list[dict]:
    out = []
    ref = ref[ref["instance"].isin(instances)]
    mine = {(r["instance"], r["method"], r["structure"], r["metric"]): r["value"]
            for _, r in ours.iterrows()}
    for _, r in ref.iterrows():
        key = (r["instance"], r["method"], r["structure"], r["metric"])
        item = f"{r['structure']} {r['metric']}"
        if key not in mine:
            out.append(_row("table2", key[0], key[1], item, "", r["value"], "", "missing"))
            continue
        unit = str(r["unit"])
        if unit == "Gy":
            out.append(_numeric("table2", key[0], key[1], item, mine[key], r["value"],
                                TOLERANCE_GY, False))
        elif unit == "%":
            out.append(_numeric("table2", key[0], key[1], item, mine[key], r["value"],
                                TOLERANCE_POINTS, False))
        else:  # ratio, MU, factor
            out.append(_numeric("table2", key[0], key[1], item, mine[key], r["value"],
                                TOLERANCE_RELATIVE, True))
    return out


def _checks(ours: pd.DataFrame, ref: pd.DataFrame, instances: set[str]) -> list[dict]:
    out = []
    ref = ref[ref["instance"].isin(instances)]
    mine = {(r["instance"], r["method"], r["constraint"]): str(r["passed"])
            for _, r in ours.iterrows()}
    for _, r in ref.iterrows():
        key = (r["instance"], r["method"], r["constraint"])
        if key not in mine:
            out.append(_row("clinical_check", key[0], key[1], key[2], "", r["passed"], "", "missing"))
            continue
        same = mine[key] == str(r["passed"])
        out.append(_row("clinical_check", key[0], key[1], key[2], mine[key], str(r["passed"]),
                        "same verdict", "identical" if same else "differs"))
    return out


def compare_results(ours_dir: Path, reference_dir: Path) -> Agreement:
    """Every value of the reference's tables for the instances the rerun in ``ours_dir`` has."""
    ref1 = _read(reference_dir, "table1.csv", required=True)
    ours1 = _read(ours_dir, "table1.csv", required=True)
    instances = set(ours1["instance"])
    rows = _table1(ours1, ref1, instances)
    for name, fn in (("table2.csv", _table2), ("clinical_check.csv", _checks)):
        ref = _read(reference_dir, name, required=False)
        if ref is None:
            continue
        ours = _read(ours_dir, name, required=False)
        if ours is None:
            ours = ref.iloc[0:0]
        rows += fn(ours, ref, instances)
    return Agreement(pd.DataFrame(rows, columns=COLUMNS))
