"""Which of a planning system's structures is which: DICOM ROI names -> the suite's roles.

The planning stack knows ten structures by role (:data:`ROLES`: the target, the GTV, the
organs of the lung SBRT protocol, the body). An RTSTRUCT names them as its planner did; the
names are matched, after folding case, spaces, ``_`` and ``-``, against TG-263 names and common
synonyms (:data:`SYNONYMS`). Several ROIs of one role are joined (``Trachea`` + ``Bronchus``);
a single ``Lungs`` is split at the body's mid-line into the right and left lung. Anything else
is left out and listed.

A small TOML file (``--structures map.toml``) overrides the matching and can name limits::

    protocol = "lung-sbrt-5fx"      # or "none"; default: lung SBRT where the PTV is in lung
    [structures]
    "PTV_5000" = "Target"
    "Cord PRV" = { role = "Spinal Cord", weight = 2.0 }
    "Duodenum" = "ignore"
    [[limits]]                      # added to the clinical check (any role)
    structure = "Spinal Cord"
    metric = "Dmax"
    max = 25.0

``weight`` is the structure's weight in the per-beam dose score of the instance.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROLES = ("Target", "GTV", "Right Lung", "Left Lung", "Ribs", "Heart", "Esophagus", "Spinal Cord",
         "Trachea", "Body")
PROTOCOLS = ("lung-sbrt-5fx", "none")
METRICS = ("Dmax", "Dmean", "D95", "D2", "D98", "V20Gy", "V5Gy")

# folded name (lower case, no spaces, '_' or '-') -> role; a pattern list for the rest
SYNONYMS: dict[str, str] = {
    **dict.fromkeys(["ptv", "ptvhigh", "ptvtotal", "target"], "Target"),
    **dict.fromkeys(["gtv", "itv", "igtv", "gtvtotal", "itvtotal"], "GTV"),
    **dict.fromkeys(["lungr", "rlung", "rightlung", "lungright", "lungrt", "rtlung"], "Right Lung"),
    **dict.fromkeys(["lungl", "llung", "leftlung", "lungleft", "lunglt", "ltlung"], "Left Lung"),
    **dict.fromkeys(["lungs", "lung", "totallung", "lungtotal", "lungsbilat", "lungbilat"], "Lungs"),
    **dict.fromkeys(["ribs", "rib", "chestwall", "chestwal", "cw", "ribsl", "ribsr"], "Ribs"),
    **dict.fromkeys(["heart", "pericardium", "heartpericardium"], "Heart"),
    **dict.fromkeys(["esophagus", "oesophagus", "esoph", "eso"], "Esophagus"),
    **dict.fromkeys(["spinalcord", "cord", "spinecord", "cordspinal"], "Spinal Cord"),
    **dict.fromkeys(["trachea", "bronchus", "bronchusprox", "proxbronchialtree", "pbt",
                     "bronchialtree", "bronchi", "tracheabronchus", "largebronchus"], "Trachea"),
    **dict.fromkeys(["body", "external", "skin", "outline", "bodycontour"], "Body"),
}
# prefixes planners add dose levels or numbers to: PTV_60, PTV1, GTV_lung, ITV_50
PREFIXES = (("ptv", "Target"), ("gtv", "GTV"), ("itv", "GTV"), ("igtv", "GTV"))


class StructureMapError(ValueError):
    pass


def fold(name: str) -> str:
    return re.sub(r"[\s_\-.]+", "", name.strip().lower())


def role_of(name: str, interpreted_type: str = "") -> str | None:
    """The role a ROI name matches, ``Lungs`` for a combined lung, None if none."""
    f = fold(name)
    if f in SYNONYMS:
        return SYNONYMS[f]
    for prefix, role in PREFIXES:
        if f.startswith(prefix) and not f.startswith(prefix + "eval") and "ring" not in f:
            return role
    if interpreted_type.upper() == "EXTERNAL":
        return "Body"
    return None


@dataclass(frozen=True)
class Limit:
    structure: str
    metric: str
    limit: float
    sense: str  # "<=" or ">="


@dataclass(frozen=True)
class StructureMap:
    """Overrides of the name matching, the protocol and extra limits (from ``--structures``)."""

    roles: dict[str, str] = field(default_factory=dict)  # ROI name -> role or "ignore"
    weights: dict[str, float] = field(default_factory=dict)  # role -> dose-score weight
    protocol: str | None = None
    limits: tuple[Limit, ...] = ()
    source: str = ""

    def role(self, name: str, interpreted_type: str = "") -> str | None:
        if name in self.roles:
            r = self.roles[name]
            return None if r == "ignore" else r
        return role_of(name, interpreted_type)

    @classmethod
    def load(cls, path: str | Path) -> StructureMap:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as exc:
            raise StructureMapError(f"{path}: cannot read: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise StructureMapError(f"{path}: not valid TOML: {exc}") from None
        unknown = set(data) - {"protocol", "structures", "limits"}
        if unknown:
            raise StructureMapError(f"{path}: unknown key(s) {sorted(unknown)}; "
                                    "expected protocol, structures, limits")
        protocol = data.get("protocol")
        if protocol is not None and protocol not in PROTOCOLS:
            raise StructureMapError(f"{path}: protocol {protocol!r} is not one of {PROTOCOLS}")
        roles, weights = {}, {}
        for name, v in (data.get("structures") or {}).items():
            spec = {"role": v} if isinstance(v, str) else v
            if not isinstance(spec, dict) or "role" not in spec:
                raise StructureMapError(f"{path}: structures.{name!r}: give a role "
                                        f"(one of {', '.join(ROLES)}, or 'ignore')")
            role = spec["role"]
            if role not in (*ROLES, "Lungs", "ignore"):
                raise StructureMapError(f"{path}: structures.{name!r}: role {role!r} is not one of "
                                        f"{', '.join(ROLES)}, Lungs, ignore")
            roles[name] = role
            if "weight" in spec:
                w = spec["weight"]
                if not isinstance(w, int | float) or isinstance(w, bool) or not w >= 0:
                    raise StructureMapError(f"{path}: structures.{name!r}.weight must be a "
                                            f"number >= 0 (value: {w!r})")
                weights[role] = float(w)
        limits = []
        for n, lim in enumerate(data.get("limits") or [], start=1):
            where = f"{path}: limits[{n}]"
            if not isinstance(lim, dict) or lim.get("structure") not in ROLES:
                raise StructureMapError(f"{where}: 'structure' must be one of {', '.join(ROLES)}")
            if lim.get("metric") not in METRICS:
                raise StructureMapError(f"{where}: 'metric' must be one of {', '.join(METRICS)} "
                                        f"(value: {lim.get('metric')!r})")
            bounds = [k for k in ("max", "min") if k in lim]
            if len(bounds) != 1 or not isinstance(lim[bounds[0]], int | float):
                raise StructureMapError(f"{where}: give exactly one number, 'max' or 'min'")
            limits.append(Limit(lim["structure"], lim["metric"], float(lim[bounds[0]]),
                                "<=" if bounds[0] == "max" else ">="))
        return cls(roles, weights, protocol, tuple(limits), source=str(path))
