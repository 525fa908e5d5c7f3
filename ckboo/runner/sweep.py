"""Sweeps as configuration: a TOML file names instances x solvers (with parameters and stops)
x seeds, and ``python compare.py --config sweep.toml`` runs it through the one runner.

    # sweep.toml
    instances = ["instances/validation"]   # files and folders; or: patients = "all"
    seeds = [0, 1, 2]
    fmo = false                             # fluence optimization (patients only)
    wall_cap_s = 600                        # safety cap on every work budget (seconds)

    [[solvers]]
    name = "ils"                            # default stop: the solver's own work budget

    [[solvers]]
    name = "cpsat"
    label = "cpsat-600s"                    # the method name in the tables
    params = { formulation = "circuit" }
    stops = [{ time_limit_s = 600 }]        # one or more; each a row per instance and seed

Stop fields: ``time_limit_s``, ``max_iterations``, ``max_stall``, ``deterministic_time``
(:mod:`ckboo.core.stop`). Every problem is reported with the file, the field and the value.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ckboo.core.registry import UnknownSolverError, make_solver, resolved_parameters
from ckboo.core.stop import Stop, StopError
from ckboo.runner.run import SolverSpec, instance_files, patient_files

TOP_KEYS = {"instances", "patients", "seeds", "fmo", "wall_cap_s", "solvers", "name"}
SOLVER_KEYS = {"name", "label", "params", "stops"}


class SweepError(ValueError):
    pass


@dataclass(frozen=True)
class Sweep:
    source: str
    instances: tuple[str, ...]
    patients: str | None
    solvers: tuple[SolverSpec, ...]
    seeds: tuple[int, ...]
    fmo: bool
    wall_cap_s: float | None

    def instance_files(self) -> list[Path]:
        """The instance files the sweep names: its files and folders, else its patients."""
        if self.instances:
            return instance_files(",".join(self.instances))
        return patient_files(self.patients or "all")


def load_sweep(path: str | Path) -> Sweep:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SweepError(f"{p}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{p}: not valid TOML ({exc})") from None
    return parse_sweep(data, str(p))


def parse_sweep(data: Mapping[str, Any], src: str = "<sweep>") -> Sweep:
    def err(field: str, problem: str, value: Any) -> SweepError:
        return SweepError(f"{src}: field {field!r}: {problem} (value: {value!r})")

    unknown = sorted(set(data) - TOP_KEYS)
    if unknown:
        raise err(unknown[0], f"unknown key; known: {sorted(TOP_KEYS)}", data[unknown[0]])
    inst = data.get("instances", [])
    if isinstance(inst, str):
        inst = [inst]
    if not isinstance(inst, list) or not all(isinstance(v, str) and v.strip() for v in inst):
        raise err("instances", "expected a list of paths", inst)
    patients = data.get("patients")
    if patients is not None and (not isinstance(patients, str) or not patients.strip()):
        raise err("patients", "expected 'all' or comma-separated names", patients)
    if inst and patients:
        raise err("patients", "give instances or patients, not both", patients)
    if not inst and not patients:
        patients = "all"
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in seeds):
        raise err("seeds", "expected a non-empty list of integers in [0, 2^31)", seeds)
    fmo = data.get("fmo", False)
    if not isinstance(fmo, bool):
        raise err("fmo", "expected true or false", fmo)
    cap = data.get("wall_cap_s")
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int | float) or not cap > 0
                            or cap == float("inf")):
        raise err("wall_cap_s", "expected a finite number of seconds > 0", cap)
    entries = data.get("solvers")
    if not isinstance(entries, list) or not entries:
        raise err("solvers", "expected one or more [[solvers]] tables", entries)
    specs = []
    for k, e in enumerate(entries):
        where = f"solvers[{k}]"
        if not isinstance(e, Mapping):
            raise err(where, "expected a table", e)
        bad = sorted(set(e) - SOLVER_KEYS)
        if bad:
            raise err(f"{where}.{bad[0]}", f"unknown key; known: {sorted(SOLVER_KEYS)}", e[bad[0]])
        name = e.get("name")
        params = e.get("params", {})
        if not isinstance(params, Mapping):
            raise err(f"{where}.params", "expected a table", params)
        try:
            resolved_parameters(str(name), dict(params))
            make_solver(str(name), **dict(params))  # the values too, before any work starts
        except (UnknownSolverError, ValueError) as exc:  # incl. a bad checkpoint file
            raise SweepError(f"{src}: field '{where}': {exc}") from None
        raw_stops = e.get("stops", [])
        if not isinstance(raw_stops, list):
            raise err(f"{where}.stops", "expected a list of tables", raw_stops)
        try:
            stops = tuple(Stop.from_dict(s, f"{src}: field '{where}.stops[{j}]'")
                          for j, s in enumerate(raw_stops))
        except StopError as exc:
            raise SweepError(str(exc)) from None
        label = e.get("label", "")
        if not isinstance(label, str):
            raise err(f"{where}.label", "expected a string", label)
        specs.append(SolverSpec(name=str(name), params=dict(params), stops=stops, label=label))
    labels = [s.label or s.name for s in specs]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise err("solvers", f"two entries share the label {dup[0]!r}; give each a distinct label",
                  dup[0])
    return Sweep(source=src, instances=tuple(inst), patients=patients, solvers=tuple(specs),
                 seeds=tuple(int(s) for s in seeds), fmo=fmo,
                 wall_cap_s=None if cap is None else float(cap))
