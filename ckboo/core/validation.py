"""The instance file format (``"format": "ck-boo-instance/1"``) and its validation.

Every field is checked before an :class:`~ckboo.core.instance.Instance` exists, with one message
that names the file, the field and the value, so that a bad file never reaches a solver as a
silently wrong matrix. One validator per group of fields; :func:`validated_fields` runs them
in the order the fields depend on each other (node count before node indices, structures
before doses). The supported ranges below are the README's "Inputs".
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

FORMAT = "ck-boo-instance/1"
ROLES = ("target", "oar")
SPEC_FIELDS = (
    "format", "name", "n_beams", "home", "isocenter_mm", "coords_mm", "structures", "dose",
    "spread_K", "return_home", "forbidden", "clinical_order",
)
REQUIRED_FIELDS = tuple(f for f in SPEC_FIELDS if f not in ("forbidden", "clinical_order"))

# The supported input ranges. Outside them a file is refused with a message naming the limit:
# past them the solvers' memory grows as n^2 (2,000 nodes: 32 MB per dense matrix, ~0.3 GB in
# all for the largest solver) and float64 sums of the objective can overflow.
MAX_NODES = 2000  # nodes including home
MAX_FILE_BYTES = 64 * 2**20
MAX_NAME_CHARS = 200
MAX_STRUCTURES = 64
MAX_EXTRA_DEPTH = 32  # nesting depth of the free-form extra fields (e.g. "generator")
MAX_ABS_COORD_MM = 1e6  # coordinates and isocenter within +-1 km
MIN_EXTENT_MM = 1e-3  # the nodes must span at least a micrometre
MIN_ISO_DISTANCE = 1e-6  # every node at least this share of the extent away from the isocenter
MAX_WEIGHT = 1e6
MIN_TARGET_WEIGHT = 1e-6
MAX_DOSE = 1e12
MIN_TARGET_DOSE = 1e-12  # target dose of every beam node, in the file's own dose unit
MAX_BEAM_SCORE = 1e6  # weighted OAR dose / weighted target dose of one beam
MAX_SPREAD_K = 10.0  # 5,000 x the paper's K = 0.002
MIN_RAY_SEPARATION = 1e-12  # 1 - cos of the angle between two beams (K > 0 only)


class InstanceError(ValueError):
    """An instance file or dict that breaks the format; the message names file, field and value."""

    def __init__(self, source: str, field_name: str, problem: str, value: Any = None):
        shown = repr(value)
        if len(shown) > 120:
            shown = shown[:117] + "..."
        super().__init__(f"{source}: field '{field_name}': {problem} (value: {shown})")
        self.source = source
        self.field = field_name
        self.value = value


@dataclass(frozen=True)
class Structure:
    role: str
    weight: float


def read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def parse_json(text: str, src: str) -> Any:
    """JSON text to Python values, refusing what ``json.loads`` would take silently (a key
    given twice keeps only its last value) or fail on deep inside (nesting past the recursion
    limit)."""

    def no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in pairs:
            if k in out:
                raise InstanceError(src, k, "key given twice in one JSON object", v)
            out[k] = v
        return out

    try:
        return json.loads(text, object_pairs_hook=no_duplicates)
    except json.JSONDecodeError as exc:
        raise InstanceError(src, "<file>", f"not valid JSON: {exc.msg} at line {exc.lineno}",
                            text[max(0, exc.pos - 20): exc.pos + 20]) from None
    except RecursionError:
        raise InstanceError(src, "<file>", "JSON nested too deeply to read",
                            text[:40]) from None


# ----- values ---------------------------------------------------------------------------------
def _is_int(v: Any) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


def _finite_float(src: str, fld: str, v: Any) -> float:
    if not _is_num(v):
        raise InstanceError(src, fld, "must be a number", v)
    try:
        f = float(v)
    except OverflowError:  # an integer literal beyond float64, e.g. 10**400
        f = math.inf
    if not math.isfinite(f):
        raise InstanceError(src, fld, "must be finite", v)
    return f


def _in_range(src: str, fld: str, v: float, lo: float, hi: float, what: str = "") -> float:
    if not lo <= v <= hi:
        raise InstanceError(src, fld, f"{what or 'must be'} within the supported range "
                            f"[{lo:g}, {hi:g}]", v)
    return v


def _vector(src: str, fld: str, v: Any, length: int | None) -> np.ndarray:
    if not isinstance(v, list | tuple | np.ndarray):
        raise InstanceError(src, fld, "must be a list of numbers", v)
    if length is not None and len(v) != length:
        raise InstanceError(src, fld, f"must have {length} entries, has {len(v)}", v)
    return np.array([_finite_float(src, f"{fld}[{i}]", x) for i, x in enumerate(v)], dtype=float)


def _depth(v: Any, limit: int) -> int:
    """Nesting depth of a JSON value, counted up to ``limit + 1`` (iterative: no recursion)."""
    stack, deepest = [(v, 1)], 0
    while stack:
        x, d = stack.pop()
        if d > limit:
            return d
        if isinstance(x, Mapping):
            stack.extend((y, d + 1) for y in x.values())
        elif isinstance(x, list | tuple):
            stack.extend((y, d + 1) for y in x)
        else:
            d -= 1
        deepest = max(deepest, d)
    return deepest


def _node_index(src: str, fld: str, v: Any, n: int) -> int:
    if not _is_int(v):
        raise InstanceError(src, fld, "must be an integer node index", v)
    if not 0 <= int(v) < n:
        raise InstanceError(src, fld, f"node index out of range 0..{n - 1}", v)
    return int(v)


# ----- one validator per group of fields -------------------------------------------------------
def _root(d: Any, src: str) -> None:
    if not isinstance(d, Mapping):
        raise InstanceError(src, "<root>", "must be a JSON object", type(d).__name__)
    if d.get("format") != FORMAT:
        raise InstanceError(src, "format", f"must be {FORMAT!r}", d.get("format"))
    for f in REQUIRED_FIELDS:
        if f not in d:
            raise InstanceError(src, f, "required field is missing", None)


def _name(name: Any, src: str) -> str:
    if not isinstance(name, str) or not name.strip():
        raise InstanceError(src, "name", "must be a non-empty string", name)
    if len(name) > MAX_NAME_CHARS:
        raise InstanceError(src, "name", f"longer than the supported {MAX_NAME_CHARS} characters",
                            name)
    if any(not ch.isprintable() for ch in name):
        raise InstanceError(src, "name", "must not contain control characters", name)
    return name


def _coordinates(d: Mapping[str, Any], src: str) -> tuple[np.ndarray, np.ndarray]:
    """The nodes and the isocenter, in mm, within the supported bounds."""
    coords_raw = d["coords_mm"]
    if not isinstance(coords_raw, list | tuple | np.ndarray) or len(coords_raw) < 2:
        raise InstanceError(src, "coords_mm", "must be a list of at least two [x, y, z] nodes",
                            coords_raw)
    if len(coords_raw) > MAX_NODES:
        raise InstanceError(src, "coords_mm", f"{len(coords_raw)} nodes; the supported maximum is "
                            f"{MAX_NODES} (home included)", len(coords_raw))
    coords = np.stack([_vector(src, f"coords_mm[{i}]", c, 3) for i, c in enumerate(coords_raw)])
    iso = _vector(src, "isocenter_mm", d["isocenter_mm"], 3)
    for fld, arr in (("coords_mm", coords), ("isocenter_mm", iso[None, :])):
        far = np.argwhere(np.abs(arr) > MAX_ABS_COORD_MM)
        if far.size:
            i, k = (int(v) for v in far[0])
            where = f"coords_mm[{i}][{k}]" if fld == "coords_mm" else f"isocenter_mm[{k}]"
            _in_range(src, where, float(arr[i, k]), -MAX_ABS_COORD_MM, MAX_ABS_COORD_MM,
                      "coordinate (mm) must be")
    return coords, iso


def _home_and_beams(d: Mapping[str, Any], src: str, n: int) -> tuple[int, int]:
    home = _node_index(src, "home", d["home"], n)
    nb = d["n_beams"]
    if not _is_int(nb):
        raise InstanceError(src, "n_beams", "must be an integer", nb)
    if not 1 <= int(nb) <= n - 1:
        raise InstanceError(src, "n_beams", f"must be between 1 and the {n - 1} beam nodes", nb)
    return home, int(nb)


def _geometry(coords: np.ndarray, iso: np.ndarray, coords_raw: Any, src: str) -> np.ndarray:
    """No duplicate nodes, no node at the isocenter; returns each node's distance to it."""
    extent = float(np.max(coords.max(axis=0) - coords.min(axis=0)))
    if extent <= 0:
        raise InstanceError(src, "coords_mm", "all nodes coincide", coords_raw[0])
    if extent < MIN_EXTENT_MM:
        raise InstanceError(src, "coords_mm", f"the nodes span {extent:.3g} mm, below the "
                            f"supported {MIN_EXTENT_MM:g} mm", extent)
    _, first, counts = np.unique(coords, axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup_row = coords[first[np.argmax(counts > 1)]]
        dups = np.flatnonzero(np.all(coords == dup_row, axis=1)).tolist()
        raise InstanceError(src, "coords_mm", f"duplicate nodes {dups}", dup_row.tolist())
    radii = np.linalg.norm(coords - iso, axis=1)
    i = int(np.argmin(radii))
    if radii[i] <= MIN_ISO_DISTANCE * extent:
        raise InstanceError(src, f"coords_mm[{i}]", f"node lies at the isocenter (closer than "
                            f"{MIN_ISO_DISTANCE:g} x the nodes' extent)", coords[i].tolist())
    return radii


def _structures(structures_raw: Any, src: str) -> tuple[dict[str, Structure], str]:
    """The structures and the name of their one target."""
    if not isinstance(structures_raw, Mapping) or not structures_raw:
        raise InstanceError(src, "structures", "must be a non-empty object", structures_raw)
    if len(structures_raw) > MAX_STRUCTURES:
        raise InstanceError(src, "structures", f"{len(structures_raw)} structures; the supported "
                            f"maximum is {MAX_STRUCTURES}", sorted(structures_raw)[:5])
    structures: dict[str, Structure] = {}
    for sname, spec in structures_raw.items():
        fld = f"structures.{sname}"
        if not isinstance(spec, Mapping):
            raise InstanceError(src, fld, "must be an object with 'role' and 'weight'", spec)
        role = spec.get("role")
        if role not in ROLES:
            raise InstanceError(src, f"{fld}.role", f"unknown role, expected one of {ROLES}", role)
        w = _finite_float(src, f"{fld}.weight", spec.get("weight"))
        if w < 0:
            raise InstanceError(src, f"{fld}.weight", "must be >= 0", w)
        _in_range(src, f"{fld}.weight", w, 0.0, MAX_WEIGHT)
        structures[str(sname)] = Structure(role=role, weight=w)
    targets = [k for k, s in structures.items() if s.role == "target"]
    if len(targets) != 1:
        raise InstanceError(src, "structures", f"must have exactly one target, found {len(targets)}",
                            targets)
    if structures[targets[0]].weight <= 0:
        raise InstanceError(src, f"structures.{targets[0]}.weight", "target weight must be > 0",
                            structures[targets[0]].weight)
    _in_range(src, f"structures.{targets[0]}.weight", structures[targets[0]].weight,
              MIN_TARGET_WEIGHT, MAX_WEIGHT, "target weight must be")
    return structures, targets[0]


def _doses(dose_raw: Any, structures: Mapping[str, Structure], src: str, n: int
           ) -> dict[str, np.ndarray]:
    """One non-negative dose per node for each structure, and no other."""
    if not isinstance(dose_raw, Mapping):
        raise InstanceError(src, "dose", "must be an object {structure: [dose per node]}", dose_raw)
    missing = [k for k in structures if k not in dose_raw]
    if missing:
        raise InstanceError(src, "dose", f"no dose for structure(s) {missing}", sorted(dose_raw))
    unknown = [k for k in dose_raw if k not in structures]
    if unknown:
        raise InstanceError(src, "dose", f"dose for unknown structure(s) {unknown}",
                            sorted(structures))
    dose: dict[str, np.ndarray] = {}
    for sname in structures:
        arr = _vector(src, f"dose.{sname}", dose_raw[sname], n)
        neg = np.flatnonzero(arr < 0)
        if neg.size:
            raise InstanceError(src, f"dose.{sname}[{int(neg[0])}]", "dose must be >= 0",
                                float(arr[neg[0]]))
        big = np.flatnonzero(arr > MAX_DOSE)
        if big.size:
            _in_range(src, f"dose.{sname}[{int(big[0])}]", float(arr[big[0]]), 0.0, MAX_DOSE,
                      "dose must be")
        dose[sname] = read_only(arr)
    return dose


def _beam_scores(dose: Mapping[str, np.ndarray], structures: Mapping[str, Structure], target: str,
                 home: int, src: str) -> None:
    """Every beam reaches the target, and no beam's score (weighted OAR dose over weighted
    target dose) leaves the supported range."""
    tgt = dose[target]
    n = len(tgt)
    zero = [i for i in range(n) if i != home and tgt[i] < MIN_TARGET_DOSE]
    if zero:
        raise InstanceError(src, f"dose.{target}[{zero[0]}]",
                            f"target dose must be >= {MIN_TARGET_DOSE:g} for every beam node",
                            float(tgt[zero[0]]))
    oar_sum = np.zeros(n)
    for sname, st in structures.items():
        if st.role == "oar":
            oar_sum += st.weight * dose[sname]
    score = oar_sum / (structures[target].weight * np.where(tgt > 0, tgt, 1.0))
    score[home] = 0.0
    worst = int(np.argmax(score))
    if score[worst] > MAX_BEAM_SCORE:
        raise InstanceError(src, f"dose.{target}[{worst}]",
                            f"beam score (weighted OAR dose / weighted target dose) "
                            f"{score[worst]:.3g} is above the supported {MAX_BEAM_SCORE:g}: "
                            "a target dose far too small or an OAR dose or weight far too large",
                            float(tgt[worst]))


def _spread_k(d: Mapping[str, Any], coords: np.ndarray, iso: np.ndarray, radii: np.ndarray,
              home: int, src: str) -> float:
    """K in range; with K > 0, no two beams on one ray (their penalty would be infinite)."""
    K = _finite_float(src, "spread_K", d["spread_K"])
    if K < 0:
        raise InstanceError(src, "spread_K", "must be >= 0", K)
    _in_range(src, "spread_K", K, 0.0, MAX_SPREAD_K)
    if K > 0:
        dirs = (coords - iso) / radii[:, None]
        beams = [i for i in range(len(coords)) if i != home]
        cos = dirs[beams] @ dirs[beams].T
        np.fill_diagonal(cos, -1.0)
        if np.max(cos) >= 1.0 - MIN_RAY_SEPARATION:
            a, b = np.unravel_index(int(np.argmax(cos)), cos.shape)
            raise InstanceError(src, "coords_mm",
                                f"beam nodes {beams[a]} and {beams[b]} lie on one ray from the "
                                "isocenter (infinite spread penalty)", [beams[a], beams[b]])
    return K


def _return_home(rh: Any, src: str) -> bool:
    if not isinstance(rh, bool):
        raise InstanceError(src, "return_home", "must be true or false", rh)
    return rh


def _forbidden(forbidden_raw: Any, src: str, n: int) -> tuple[tuple[int, int], ...]:
    if not isinstance(forbidden_raw, list | tuple):
        raise InstanceError(src, "forbidden", "must be a list of [i, j] pairs", forbidden_raw)
    edges: set[tuple[int, int]] = set()
    for k, e in enumerate(forbidden_raw):
        if not isinstance(e, list | tuple) or len(e) != 2:
            raise InstanceError(src, f"forbidden[{k}]", "must be a pair [i, j]", e)
        i = _node_index(src, f"forbidden[{k}][0]", e[0], n)
        j = _node_index(src, f"forbidden[{k}][1]", e[1], n)
        if i == j:
            raise InstanceError(src, f"forbidden[{k}]", "an edge needs two different nodes", e)
        edges.add((min(i, j), max(i, j)))
    return tuple(sorted(edges))


def _clinical_order(order: Any, src: str, n: int, home: int) -> tuple[int, ...] | None:
    """None, or every beam node exactly once (home not among them)."""
    if order is None:
        return None
    if not isinstance(order, list | tuple):
        raise InstanceError(src, "clinical_order", "must be a list of node indices", order)
    idx = [_node_index(src, f"clinical_order[{k}]", v, n) for k, v in enumerate(order)]
    if home in idx:
        raise InstanceError(src, "clinical_order", "must not contain home", home)
    if len(set(idx)) != len(idx):
        dup = next(v for v in idx if idx.count(v) > 1)
        raise InstanceError(src, "clinical_order", "duplicate node", dup)
    if len(idx) != n - 1:
        missed = sorted(set(range(n)) - set(idx) - {home})
        raise InstanceError(src, "clinical_order",
                            f"must visit all {n - 1} beam nodes; missing {missed[:10]}", len(idx))
    return tuple(idx)


def _extra(d: Mapping[str, Any], src: str) -> dict[str, Any]:
    """The fields beyond the format's, kept as they are (within a nesting limit)."""
    extra = {k: v for k, v in d.items() if k not in SPEC_FIELDS}
    for k, v in extra.items():
        if _depth(v, MAX_EXTRA_DEPTH) > MAX_EXTRA_DEPTH:
            raise InstanceError(src, k, f"nested deeper than the supported {MAX_EXTRA_DEPTH} levels",
                                type(v).__name__)
    return extra


def validated_fields(d: Mapping[str, Any], src: str) -> dict[str, Any]:
    """The fields of an :class:`~ckboo.core.instance.Instance` from a file's JSON object, or the
    :class:`InstanceError` of the first field that breaks the format."""
    _root(d, src)
    name = _name(d["name"], src)
    coords, iso = _coordinates(d, src)
    n = coords.shape[0]
    home, n_beams = _home_and_beams(d, src, n)
    radii = _geometry(coords, iso, d["coords_mm"], src)
    structures, target = _structures(d["structures"], src)
    dose = _doses(d["dose"], structures, src, n)
    _beam_scores(dose, structures, target, home, src)
    K = _spread_k(d, coords, iso, radii, home, src)
    return {
        "name": name, "n_beams": n_beams, "home": home, "isocenter": read_only(iso),
        "coords": read_only(coords), "structures": structures, "dose": dose, "spread_K": K,
        "return_home": _return_home(d["return_home"], src),
        "forbidden": _forbidden(d.get("forbidden", []), src, n),
        "clinical_order": _clinical_order(d.get("clinical_order"), src, n, home),
        "extra": _extra(d, src),
    }
