"""A lazy roadmap of the planning scene: the fast path between the straight line and OMPL.

In a fixed cell most hard queries go round the same few obstacles, so the planner keeps,
per :class:`CollisionChecker` (one model, one scene, one set of paddings), a roadmap of
``HUBS`` configurations drawn from a fixed seed (each at least ``HUB_CLEARANCE_M`` clear of
everything), each joined to its ``NEIGHBOURS`` nearest (joint-space distance). Edges are
checked only when a shortest path uses them (LazyPRM), and the verdict is kept: the roadmap
learns the cell as queries come, and the first queries pay for most of the checks. The
verdicts on the edges from the last few starts and goals to the hubs are kept too: the arm's
next start is usually the last goal.

A query joins start and goal to their nearest hubs and returns the shortest path whose
edges are all collision-free (certified motion checks), if one is at most ``DETOUR`` times
as long as the straight segment. That is a property of the roadmap and the query only, not
of what earlier queries checked: the answer is deterministic. With no such path the caller
falls back to OMPL.

The search is A* over the roadmap as dicts (``heapq``), with the straight distance to the
goal as its estimate: the same route as Dijkstra's, after a fraction of the nodes, where
building scipy's sparse matrix for each search cost more than the search itself.
"""

from __future__ import annotations

import heapq
import itertools
import weakref
from collections import OrderedDict

import numpy as np
from numpy.typing import NDArray

from services.planner.collision import CollisionChecker

__all__ = [
    "DETOUR",
    "END_NEIGHBOURS",
    "HUBS",
    "HUB_CLEARANCE_M",
    "NEIGHBOURS",
    "Roadmap",
    "roadmap_of",
]

_Array = NDArray[np.float64]
#: number of hub configurations
HUBS = 128
#: edges per hub
NEIGHBOURS = 10
#: edges from the start and from the goal to their nearest hubs
END_NEIGHBOURS = 16
#: a hub keeps at least this clearance (beyond the padding), metres
HUB_CLEARANCE_M = 0.01
#: the longest roadmap path taken, as a multiple of the straight start-goal distance
DETOUR = 6.0
#: the hubs' random seed: fixed, so the roadmap is a function of model and scene
HUB_SEED = 0x6D6F
#: configurations whose edges to the hubs are remembered (a goal is the next start)
REMEMBERED_ENDS = 8


class Roadmap:
    """Hubs and the verdicts on their edges in one checker's scene (not thread-safe, like
    the checker)."""

    def __init__(self, checker: CollisionChecker) -> None:
        limits = checker.pm.limits
        rng = np.random.default_rng(HUB_SEED)
        hubs: list[_Array] = []
        for _ in range(200):  # a cell with no room at all gives up after 200 batches
            q = rng.uniform(limits.lower_rad, limits.upper_rad, (64, checker.pm.nq))
            hubs.extend(q[checker.clearances(q) > HUB_CLEARANCE_M])
            if len(hubs) >= HUBS:
                break
        self.hubs = np.array(hubs[:HUBS]).reshape(-1, checker.pm.nq)
        k = len(self.hubs)
        dist = np.linalg.norm(self.hubs[:, None] - self.hubs[None], axis=2)
        pairs: set[tuple[int, int]] = set()
        for i in range(k):
            for j in np.argsort(dist[i])[1 : NEIGHBOURS + 1]:
                pairs.add((min(i, int(j)), max(i, int(j))))
        # The hub graph as one dict of neighbours per hub (a graph of about 130 nodes and
        # 900 edges: a heap search over dicts costs less than building scipy's matrix for
        # it). A blocked edge is removed when found.
        self._adjacent: list[dict[int, float]] = [{} for _ in range(k)]
        for i, j in sorted(pairs):
            self._adjacent[i][j] = self._adjacent[j][i] = float(dist[i, j])
        self._edges: dict[tuple[int, int], bool] = {}
        # Verdicts on the edges from recent starts and goals to hubs, by configuration.
        self._ends: OrderedDict[bytes, dict[int, bool]] = OrderedDict()

    def _end_edges(self, q: _Array) -> dict[int, bool]:
        key = np.asarray(q, dtype=float).tobytes()
        edges = self._ends.pop(key, None)
        self._ends[key] = edges = {} if edges is None else edges
        while len(self._ends) > REMEMBERED_ENDS:
            self._ends.popitem(last=False)
        return edges

    def _block(self, hub_a: int, hub_b: int) -> None:
        self._adjacent[hub_a].pop(hub_b, None)
        self._adjacent[hub_b].pop(hub_a, None)

    def path(self, checker: CollisionChecker, q_start: _Array, q_goal: _Array) -> _Array | None:
        """The shortest collision-free roadmap path start -> hubs -> goal, or None."""
        k = len(self.hubs)
        if k == 0:
            return None
        start, goal = k, k + 1
        nodes = np.vstack([self.hubs, q_start, q_goal])
        ends = {start: self._end_edges(q_start), goal: self._end_edges(q_goal)}
        # The edges from start and goal to their nearest hubs not known to be blocked.
        links: dict[int, dict[int, float]] = {}
        for end in (start, goal):
            gaps = np.linalg.norm(self.hubs - nodes[end], axis=1)
            links[end] = {
                int(j): max(float(gaps[j]), 1e-12)
                for j in np.argsort(gaps)[:END_NEIGHBOURS]
                if ends[end].get(int(j)) is not False
            }
        longest = DETOUR * float(np.linalg.norm(q_goal - q_start))
        to_go = np.linalg.norm(self.hubs - q_goal, axis=1).tolist()
        while True:
            route = self._shortest(links, start, goal, longest, to_go)
            if route is None:
                return None
            for a, b in itertools.pairwise(route):
                hub, end = min(a, b), max(a, b)
                known = self._edges.get((hub, end)) if end < k else ends[end].get(hub)
                if known is None:
                    # One direction per edge, so a verdict never depends on which way it was
                    # asked.
                    known = checker.motion_valid(nodes[hub], nodes[end])
                    if end < k:
                        self._edges[(hub, end)] = known
                        if not known:
                            self._block(hub, end)
                    else:
                        ends[end][hub] = known
                if not known:
                    if end >= k:
                        links[end].pop(hub, None)
                    break
            else:
                return nodes[route]

    def _shortest(
        self,
        links: dict[int, dict[int, float]],
        start: int,
        goal: int,
        longest: float,
        to_go: list[float],
    ) -> list[int] | None:
        """A* from ``start`` over its ``links``, the open hub edges and the ``links`` of
        ``goal``, up to length ``longest``: the shortest route, or None. ``to_go[hub]`` is the
        straight distance from the hub to the goal, which no route undercuts (so the route
        is Dijkstra's, found after far fewer nodes)."""
        settled: set[int] = set()
        previous: dict[int, int] = {}
        to_goal = links[goal]
        heap = [
            (length + to_go[hub], length, hub, start)
            for hub, length in links[start].items()
            if length + to_go[hub] <= longest
        ]
        heapq.heapify(heap)
        while heap:
            _, d, node, before = heapq.heappop(heap)
            if node in settled:
                continue
            settled.add(node)
            previous[node] = before
            if node == goal:
                route = [goal]
                while route[-1] != start:
                    route.append(previous[route[-1]])
                return route[::-1]
            if node in to_goal and d + to_goal[node] <= longest:
                heapq.heappush(heap, (d + to_goal[node], d + to_goal[node], goal, node))
            for other, length in self._adjacent[node].items():
                if other not in settled and d + length + to_go[other] <= longest:
                    heapq.heappush(heap, (d + length + to_go[other], d + length, other, node))
        return None


_ROADMAPS: weakref.WeakKeyDictionary[CollisionChecker, Roadmap] = weakref.WeakKeyDictionary()


def roadmap_of(checker: CollisionChecker) -> Roadmap:
    """The checker's roadmap, built on first use and kept as long as the checker lives.

    Use it with that checker only: its edge verdicts are that checker's scene and paddings.
    """
    roadmap = _ROADMAPS.get(checker)
    if roadmap is None:
        roadmap = _ROADMAPS[checker] = Roadmap(checker)
    return roadmap
