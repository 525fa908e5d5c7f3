"""Random mutations of a valid instance file, for testing the loader against hostile input.

One mutator serves the property-based test (``tests/ckboo/test_fuzz.py``, where Hypothesis
supplies the ``random.Random`` and shrinks its choices) and the 10,000-file fuzz run
(``scripts/fuzz_instances.py``, a seeded ``random.Random``). A mutation edits the JSON tree
(replace, delete, duplicate or rescale a value anywhere, add a field) and sometimes the bytes of
the serialized text (truncate, flip a byte, re-encode, duplicate a key), so that every stage of
loading sees bad input: decoding, parsing, field validation and the derived matrices.
"""

from __future__ import annotations

import copy
import json
import math
import random
from typing import Any

# values a careless or hostile file might hold; each is tried in every position
ODD_VALUES: tuple[Any, ...] = (
    None, True, False, 0, -1, 1, 2, 3, 10**400, -(10**30), 0.0, -0.0, 5e-324, 1e-300, 1e308,
    -1e308, math.inf, -math.inf, math.nan, 0.5, 1e6, 1e12, 2**63, "", "x", "../../../x",
    "a/b\\c", "\x00\x1b[31m", "\u00e9\u4e2d\U0001F600", "1e3", "true", [], {}, [0], [[0, 0, 0]],
    [1.0, 2.0, 3.0], {"role": "oar", "weight": 1.0}, {"role": "target", "weight": 1.0},
    [[0, 1]], [0, 0], list(range(50)),
)

# a small valid instance that exercises every optional field (forbidden edges, a clinical
# order, a free-form extra field); solvers answer it in milliseconds
TINY: dict[str, Any] = {
    "format": "ck-boo-instance/1", "name": "tiny", "n_beams": 2, "home": 0,
    "isocenter_mm": [0.0, 0.0, 0.0],
    "coords_mm": [[0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0],
                  [0.0, -1.0, 0.5]],
    "structures": {"Target": {"role": "target", "weight": 1.0}, "A": {"role": "oar", "weight": 1.0}},
    "dose": {"Target": [0.0, 2.0, 4.0, 1.0, 3.0], "A": [0.0, 1.0, 1.0, 3.0, 0.5]},
    "spread_K": 0.5, "return_home": True, "forbidden": [[1, 3]], "clinical_order": [1, 2, 3, 4],
    "generator": {"seed": 1},
}


def _paths(tree: Any, prefix: tuple = ()) -> list[tuple]:
    """Every position in the JSON tree as a key path (the root is the empty path)."""
    out = [prefix]
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.extend(_paths(v, (*prefix, k)))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out.extend(_paths(v, (*prefix, i)))
    return out


def _get(tree: Any, path: tuple) -> Any:
    for k in path:
        tree = tree[k]
    return tree


def _scaled(v: float, factor: float) -> float:
    try:
        return v * factor
    except OverflowError:  # an integer beyond float64 (10**400) times a float
        return math.inf


def _odd_value(rng: random.Random, current: Any) -> Any:
    roll = rng.random()
    if roll < 0.55:
        return copy.deepcopy(rng.choice(ODD_VALUES))
    if isinstance(current, bool):
        return not current
    if isinstance(current, int | float) and roll < 0.85:
        if isinstance(current, float) and not math.isfinite(current):
            return current
        return _scaled(current, rng.choice((-1.0, 1e-300, 1e-12, 1e-3, 1e3, 1e12, 1e300)))
    if isinstance(current, int | float):
        return int(current) if isinstance(current, float) and math.isfinite(current) else float(current)
    depth = rng.randint(1, 60)
    nested: Any = 0
    for _ in range(depth):
        nested = [nested]
    return nested


def _plausible_edit(tree: dict, rng: random.Random) -> None:
    """An edit that often keeps the file valid, so that the solvers see odd but legal
    instances: forbidden edges (down to infeasible graphs), extreme N, K and doses."""
    n = len(tree.get("coords_mm", [])) if isinstance(tree.get("coords_mm"), list) else 0
    roll = rng.random()
    if roll < 0.35 and n >= 2:
        pairs = [[rng.randrange(n), rng.randrange(n)] for _ in range(rng.randint(1, 3 * n))]
        tree["forbidden"] = [e for e in pairs if e[0] != e[1]]
    elif roll < 0.55 and n >= 2:
        tree["n_beams"] = rng.choice((1, n - 1, rng.randint(1, n - 1)))
    elif roll < 0.7:
        tree["spread_K"] = rng.choice((0.0, 1e-9, 0.002, 1.0, 10.0))
    elif roll < 0.8:
        tree["return_home"] = not tree.get("return_home", True)
    elif isinstance(tree.get("dose"), dict) and tree["dose"]:
        k = rng.choice(sorted(tree["dose"]))
        if isinstance(tree["dose"][k], list):
            f = rng.choice((1e-6, 1e3, 1e6))
            tree["dose"][k] = [_scaled(v, f) if isinstance(v, int | float) else v
                               for v in tree["dose"][k]]


def mutate_tree(data: dict, rng: random.Random, n_mutations: int | None = None) -> Any:
    """A deep copy of ``data`` with 1-3 random edits (the root itself may be replaced)."""
    tree: Any = copy.deepcopy(data)
    for _ in range(n_mutations or rng.randint(1, 3)):
        if isinstance(tree, dict) and rng.random() < 0.4:
            _plausible_edit(tree, rng)
            continue
        paths = _paths(tree)
        path = rng.choice(paths)
        if not path:  # the root
            tree = _odd_value(rng, tree) if rng.random() < 0.5 else tree
            continue
        parent, key = _get(tree, path[:-1]), path[-1]
        op = rng.random()
        if op < 0.55:
            parent[key] = _odd_value(rng, parent[key])
        elif op < 0.75:
            del parent[key]
        elif op < 0.85 and isinstance(parent, list):
            parent.insert(key, copy.deepcopy(parent[key]))
        elif op < 0.92 and isinstance(parent, dict):
            parent[rng.choice(("extra", "n_beams ", "Target", "dose", "x" * 300))] = _odd_value(rng, None)
        elif isinstance(parent[key], list) and parent[key]:
            del parent[key][rng.randrange(len(parent[key])):]
        else:
            parent[key] = _odd_value(rng, parent[key])
    return tree


def mutate_bytes(text: str, rng: random.Random) -> bytes:
    """The serialized file, sometimes damaged at the byte level."""
    roll = rng.random()
    raw = text.encode("utf-8")
    if roll < 0.75:
        return raw
    if roll < 0.82:
        return raw[: rng.randrange(len(raw))]
    if roll < 0.88:
        pos = rng.randrange(len(raw))
        return raw[:pos] + bytes([rng.randrange(256)]) + raw[pos + 1:]
    if roll < 0.92:
        return text.replace('"name": "', '"name": "caf\u00e9 ').encode("latin-1", "replace")
    if roll < 0.96:
        return b"\xef\xbb\xbf" + raw  # a byte-order mark
    return raw.replace(b'"n_beams"', b'"n_beams": 1, "n_beams"', 1)  # a key given twice


def mutated_file(data: dict, rng: random.Random) -> bytes:
    """One hostile variant of the instance ``data``, as the bytes of a file."""
    tree = mutate_tree(data, rng)
    text = json.dumps(tree, ensure_ascii=rng.random() < 0.5, allow_nan=True)
    return mutate_bytes(text, rng)
