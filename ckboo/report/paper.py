"""The seed paper's published numbers, copied as printed, for the report's side-by-side tables.

Source: ``../shared/seed/000_4b2769df2701014f.txt`` (Table 1; Table 2 = patient 1, Table A1 =
patient 2, Table A2 = patient 3). The paper's patients are real CT cases and ours are phantoms,
so only the derived comparisons (time reduction vs the clinical plan, objective vs the exact
solver) are meant to transfer; absolute values are shown for orientation.
"""

from __future__ import annotations

import math

# The paper's method names (Table 1), in its order; our solvers name theirs in ``paper_name``.
METHODS = ("DQN", "Gurobi", "Heuristic", "Random", "Clinical")
EXACT = "Gurobi"


def plan_name(method: str) -> str:
    """The paper's name for a method's plan in Tables 2, A1, A2: 'DQN-Plan', or 'Full-Plan'."""
    return "Full-Plan" if method == "Clinical" else f"{method}-Plan"
TABLE2_SOURCE = {"patient1": "Table 2", "patient2": "Table A1", "patient3": "Table A2"}

NA = math.nan
# (patient, method, objective, execution time s, nodes visited, arm distance mm, minutes)
TABLE1: tuple[tuple[str, str, float, float, int, float, float], ...] = (
    ("patient1", "DQN", 3.53, 1.09, 25, 5529, 35), ("patient1", "Gurobi", 3.27, 3600.0, 25, 6350, 37),
    ("patient1", "Heuristic", 4.50, 2.47, 25, 5494, 35), ("patient1", "Random", 4.65, 0.15, 25, 2696, 31),
    ("patient1", "Clinical", NA, NA, 100, 17726, 54),
    ("patient2", "DQN", 4.18, 1.08, 25, 4656, 35), ("patient2", "Gurobi", 3.18, 3600.0, 25, 4836, 36),
    ("patient2", "Heuristic", 4.26, 2.89, 25, 4128, 34), ("patient2", "Random", 4.88, 0.24, 25, 6730, 39),
    ("patient2", "Clinical", NA, NA, 91, 12936, 51),
    ("patient3", "DQN", 1.80, 1.38, 25, 4068, 30), ("patient3", "Gurobi", 1.53, 3600.0, 25, 5851, 31),
    ("patient3", "Heuristic", 4.26, 1.26, 25, 3696, 29), ("patient3", "Random", 2.41, 0.09, 25, 8166, 35),
    ("patient3", "Clinical", NA, NA, 104, 22553, 50),
)
# the reductions of treatment time the paper states in the text (section 4.4), DQN vs clinical
STATED_TIME_REDUCTION_PCT = {"patient1": 35, "patient2": 33, "patient3": 40}

_T2_METRICS = ("D95", "D98", "Dmax")
_OAR_METRICS = ("Dmax", "Dmean", "V20Gy")
# patient -> plan -> (target D95, D98, Dmax), then per structure (Dmax, Dmean, V20Gy)
_TABLE2: dict[str, dict[str, tuple[tuple[float, ...], dict[str, tuple[float, ...]]]]] = {
    "patient1": {
        "DQN-Plan": ((60.0, 58.1, 81.3), {"Right Lung": (81.1, 5.1, 8.9), "Left Lung": (26.4, 2.2, 0.5),
                                          "Ribs": (73.9, 2.9, 2.8), "Heart": (24.4, 1.1, 0.2)}),
        "Gurobi-Plan": ((60.0, 58.2, 81.2), {"Right Lung": (80.5, 5.2, 7.8), "Left Lung": (26.6, 2.3, 0.4),
                                             "Ribs": (75.8, 3.2, 2.2), "Heart": (20.5, 1.2, 0.0)}),
        "Heuristic-Plan": ((60.0, 57.7, 85.7), {"Right Lung": (85.5, 5.0, 7.4),
                                                "Left Lung": (33.0, 2.3, 1.7),
                                                "Ribs": (79.3, 3.1, 2.8), "Heart": (19.3, 0.5, 0.0)}),
        "Random-Plan": ((60.0, 56.3, 97.5), {"Right Lung": (94.7, 5.2, 9.9), "Left Lung": (58.0, 2.2, 4.3),
                                             "Ribs": (79.1, 3.4, 6.5), "Heart": (62.7, 0.8, 1.5)}),
        "Full-Plan": ((60.0, 56.3, 85.8), {"Right Lung": (84.5, 4.8, 6.5), "Left Lung": (17.3, 2.0, 0.0),
                                           "Ribs": (72.4, 3.6, 2.8), "Heart": (20.5, 0.9, 0.0)}),
    },
    # Table A1 prints the five OAR rows under one label cell "Right Lung Left Lung Ribs Hearts
    # Esophagus"; the rows are taken in that order, as printed
    "patient2": {
        "DQN-Plan": ((60.00, 58.60, 80.98), {"Right Lung": (1.59, 0.01, 0.00),
                                             "Left Lung": (80.98, 5.87, 9.26),
                                             "Ribs": (61.83, 5.94, 11.45), "Heart": (0.06, 0.00, 0.00),
                                             "Esophagus": (1.88, 0.07, 0.00)}),
        "Gurobi-Plan": ((60.00, 58.50, 84.00), {"Right Lung": (6.94, 0.76, 0.00),
                                                "Left Lung": (84.00, 5.96, 8.69),
                                                "Ribs": (56.32, 5.48, 0.00), "Heart": (6.35, 0.22, 0.00),
                                                "Esophagus": (5.26, 0.88, 0.00)}),
        "Heuristic-Plan": ((60.00, 58.09, 84.35), {"Right Lung": (7.72, 0.65, 0.00),
                                                   "Left Lung": (84.35, 5.85, 8.70),
                                                   "Ribs": (57.71, 5.53, 10.75),
                                                   "Heart": (3.39, 6.43, 0.00),
                                                   "Esophagus": (9.43, 1.27, 0.00)}),
        "Random-Plan": ((60.00, 58.80, 87.60), {"Right Lung": (3.65, 0.07, 0.00),
                                                "Left Lung": (87.60, 6.45, 9.47),
                                                "Ribs": (58.27, 5.62, 10.46), "Heart": (4.04, 0.02, 0.00),
                                                "Esophagus": (4.55, 0.62, 0.00)}),
        "Full-Plan": ((60.00, 58.1, 86.32), {"Right Lung": (14.15, 0.54, 0.0),
                                             "Left Lung": (86.32, 5.46, 7.52),
                                             "Ribs": (38.92, 5.90, 3.86), "Heart": (4.39, 0.09, 0.00),
                                             "Esophagus": (6.47, 1.05, 0.00)}),
    },
    "patient3": {
        "DQN-Plan": ((50.0, 43.0, 90.2), {"Right Lung": (90.2, 13.05, 20.1), "Left Lung": (11.1, 0.04, 0.0),
                                          "Ribs": (86.9, 6.2, 14.7), "Heart": (57.4, 3.1, 4.9)}),
        "Gurobi-Plan": ((50.0, 45.5, 82.8), {"Right Lung": (82.1, 12.1, 23.7),
                                             "Left Lung": (22.4, 2.7, 0.6),
                                             "Ribs": (76.6, 6.9, 14.9), "Heart": (44.4, 3.1, 4.7)}),
        "Heuristic-Plan": ((50.0, 44.3, 84.6), {"Right Lung": (84.7, 12.3, 22.4),
                                                "Left Lung": (34.6, 2.6, 5.9),
                                                "Ribs": (76.5, 5.3, 9.9), "Heart": (54.4, 4.8, 10.8)}),
        "Random-Plan": ((50.0, 43.6, 86.0), {"Right Lung": (86.1, 13.7, 24.1), "Left Lung": (43.2, 3.3, 7.5),
                                             "Ribs": (82.2, 6.2, 11.2), "Heart": (69.4, 7.7, 15.7)}),
        "Full-Plan": ((50.0, 43.7, 99.1), {"Right Lung": (99.1, 9.5, 16.9), "Left Lung": (31.6, 0.8, 0.3),
                                           "Ribs": (87.9, 6.9, 11.0), "Heart": (55.2, 3.3, 4.88)}),
    },
}


def table1(patient: str, method: str | None) -> dict[str, float] | None:
    """The paper's Table 1 row for its ``method`` (e.g. 'DQN') on ``patient`` (None if none)."""
    for p, m, obj, ex, nodes, mm, minutes in TABLE1:
        if p == patient and m == method:
            return {"objective": obj, "exec_time_s": ex, "n_nodes": nodes, "arm_distance_mm": mm,
                    "treatment_time_min": minutes}
    return None


def table2_value(patient: str, method: str | None, structure: str, metric: str) -> float:
    """The paper's dose-volume value of its ``method``'s plan (NaN where it reports none)."""
    plan = _TABLE2.get(patient, {}).get(plan_name(method)) if method else None
    if plan is None:
        return NA
    target, oars = plan
    if structure == "Target":
        return target[_T2_METRICS.index(metric)] if metric in _T2_METRICS else NA
    vals = oars.get(structure)
    return vals[_OAR_METRICS.index(metric)] if vals is not None and metric in _OAR_METRICS else NA


def paper_structures(patient: str) -> list[str]:
    return ["Target", *_TABLE2.get(patient, {}).get("Full-Plan", ((), {}))[1]]


def time_reduction_pct(patient: str, method: str | None) -> float:
    """The paper's reduction of treatment time of ``method`` vs its clinical plan, from Table 1."""
    row, clin = table1(patient, method), table1(patient, "Clinical")
    if row is None or clin is None:
        return NA
    return 100.0 * (1.0 - row["treatment_time_min"] / clin["treatment_time_min"])


def objective_vs_exact_pct(patient: str, method: str | None) -> float:
    """The paper's objective of ``method`` relative to Gurobi's, from Table 1 (%)."""
    row, ex = table1(patient, method), table1(patient, EXACT)
    if row is None or ex is None or math.isnan(row["objective"]):
        return NA
    return 100.0 * (row["objective"] / ex["objective"] - 1.0)
