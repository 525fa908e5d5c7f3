"""Cheap proofs that no sequence can exist, run once per instance before any solver searches.

Forbidden edges can make an instance infeasible in ways a search only finds by exhausting an
exponential tree (every solver then answers ``unknown`` at its limit). Three necessary
conditions catch the common cases in O(n^2) on the dense allowed-edge matrix:

- reachability: every sequence lives in home's connected component, which must hold at least
  ``n_beams`` beam nodes;
- degrees: a closed tour of three or more nodes (``return_home`` and ``n_beams >= 2``) uses two
  edges at each of its nodes, so it lives in the 2-core of the allowed graph (what remains
  after repeatedly removing nodes with fewer than two allowed edges); home must be in it and
  its component there must hold ``n_beams`` beam nodes;
- parity: a bipartite graph has only even cycles, so when that component is bipartite a closed
  tour of ``n_beams + 1`` nodes needs ``n_beams + 1`` even.

Passing them proves nothing: the solvers' searches still decide.
"""

from __future__ import annotations

import numpy as np


def _component(allowed: np.ndarray, alive: np.ndarray, start: int) -> np.ndarray:
    """Boolean mask of the nodes reachable from ``start`` over allowed edges among ``alive``."""
    seen = np.zeros(allowed.shape[0], dtype=bool)
    seen[start] = True
    frontier = np.array([start])
    while frontier.size:
        reach = allowed[frontier].any(axis=0) & alive & ~seen
        seen |= reach
        frontier = np.flatnonzero(reach)
    return seen


def _two_core(allowed: np.ndarray, alive: np.ndarray) -> np.ndarray:
    alive = alive.copy()
    while True:
        degree = (allowed & alive[None, :]).sum(axis=1)
        weak = alive & (degree < 2)
        if not weak.any():
            return alive
        alive &= ~weak


def _is_bipartite(allowed: np.ndarray, members: np.ndarray, start: int) -> bool:
    """2-colour the connected node set ``members`` by breadth-first layers from ``start``."""
    colour = np.full(allowed.shape[0], -1, dtype=np.int8)
    colour[start] = 0
    frontier = np.array([start])
    while frontier.size:
        nxt = allowed[frontier].any(axis=0) & members & (colour < 0)
        layer_colour = 1 - colour[frontier[0]]
        colour[nxt] = layer_colour
        frontier = np.flatnonzero(nxt)
    idx = np.flatnonzero(members)
    sub = allowed[np.ix_(idx, idx)]
    c = colour[idx]
    return not bool(np.any(sub & (c[:, None] == c[None, :])))


def infeasibility_reason(allowed: np.ndarray, home: int, n_beams: int, return_home: bool
                         ) -> str | None:
    """Why no sequence exists, or None when these checks find no reason (see the module doc)."""
    n = allowed.shape[0]
    everyone = np.ones(n, dtype=bool)
    reach = _component(allowed, everyone, home)
    n_reach = int(reach.sum()) - 1
    if n_reach < n_beams:
        return (f"only {n_reach} beam nodes are reachable from home (node {home}) over allowed "
                f"edges; n_beams = {n_beams}")
    if not (return_home and n_beams >= 2):
        return None
    core = _two_core(allowed, reach)
    if not core[home]:
        return (f"home (node {home}) has fewer than two allowed edges into the part of the graph "
                "a tour can use, so no tour can leave and return")
    block = _component(allowed, core, home)
    n_block = int(block.sum()) - 1
    if n_block < n_beams:
        return (f"only {n_block} beam nodes have two or more allowed edges in home's part of the "
                f"graph, and a closed tour needs two at each of its n_beams = {n_beams} beams")
    if (n_beams + 1) % 2 == 1 and _is_bipartite(allowed, block, home):
        return (f"the allowed edges form a bipartite graph around home, which has only even cycles; "
                f"a closed tour of n_beams + 1 = {n_beams + 1} nodes is odd")
    return None
