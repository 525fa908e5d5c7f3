"""Clinical acceptance of a lung SBRT plan: each limit with its published source.

The paper does not state its fractionation; its prescriptions (60 Gy, 60 Gy, 50 Gy) match the
5-fraction lung SBRT regimens of RTOG 0813, so the 5-fraction limits apply: AAPM TG-101
(Benedict et al., Med. Phys. 37:4078, 2010, Table III, maximum point doses) for the serial
organs and RTOG 0813 / RTOG 0915 for the lungs and the target.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Constraint:
    structure: str
    metric: str  # a key of the plan metrics: D95, Dmax, V20Gy, ...
    limit: float  # Gy, % of volume, or a multiple of Rx when ``relative``
    sense: str  # "<=" or ">="
    source: str
    relative: bool = False  # limit is a fraction of the prescription

    @property
    def name(self) -> str:
        unit = "% Rx" if self.relative else ("%" if self.metric.startswith("V") else " Gy")
        shown = self.limit * 100 if self.relative else self.limit
        return f"{self.structure} {self.metric} {self.sense} {shown:g}{unit}"


LUNG_SBRT_5FX: tuple[Constraint, ...] = (
    Constraint("Target", "D95", 1.0, ">=", "RTOG 0813: 95 % of the PTV receives the prescription",
               relative=True),
    Constraint("Target", "Dmax", 1.67, "<=", "RTOG 0813: prescription isodose >= 60 % of the maximum",
               relative=True),
    Constraint("Spinal Cord", "Dmax", 30.0, "<=", "AAPM TG-101, 5 fx: spinal cord max 30 Gy"),
    Constraint("Esophagus", "Dmax", 35.0, "<=", "AAPM TG-101, 5 fx: esophagus max 35 Gy"),
    Constraint("Heart", "Dmax", 38.0, "<=", "AAPM TG-101, 5 fx: heart/pericardium max 38 Gy"),
    Constraint("Trachea", "Dmax", 40.0, "<=", "AAPM TG-101, 5 fx: trachea/large bronchus max 40 Gy"),
    Constraint("Ribs", "Dmax", 43.0, "<=", "AAPM TG-101, 5 fx: rib max 43 Gy"),
    Constraint("Lungs-GTV", "V20Gy", 10.0, "<=", "RTOG 0813/0915: lungs minus GTV V20 < 10 %"),
)


@dataclass(frozen=True)
class CheckRow:
    constraint: str
    structure: str
    limit: float  # in Gy or %, absolute
    value: float
    passed: bool
    source: str


def check_plan(metrics: dict[tuple[str, str], float], prescription_gy: float,
               constraints: tuple[Constraint, ...] = LUNG_SBRT_5FX) -> list[CheckRow]:
    rows = []
    tol = 1e-6 * prescription_gy  # D95 is normalized to Rx exactly, up to float rounding
    for c in constraints:
        value = metrics[c.structure, c.metric]
        limit = c.limit * prescription_gy if c.relative else c.limit
        ok = value >= limit - tol if c.sense == ">=" else value <= limit + tol
        rows.append(CheckRow(c.name, c.structure, limit, float(value), bool(ok), c.source))
    return rows
