"""Routes through the street grid, and how each session of a fleet revisits the first one.

Session 0 (``base``) drives a random walk through the town. The others revisit it as fleets
do: ``reverse`` drives the same streets the other way (in the opposite lane, as traffic does),
``lane`` the same way one lane further out, ``partial`` comes from streets the base never saw
and joins its route half-way through the session, ``repeat`` the same way in the same lane on
another day, at another speed, stopping elsewhere. Later sessions cycle through these again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from cvtstream.errors import InvalidArgumentError
from cvtstream.synth.motion import Drive, Path
from cvtstream.synth.town import ROAD_HALF_WIDTH, StreetGrid

__all__ = ["KINDS", "SessionKind", "SessionPlan", "plan_sessions", "session_kind"]

SessionKind = Literal["base", "reverse", "lane", "partial", "repeat", "route"]  # route: a real one
KINDS: tuple[SessionKind, ...] = ("base", "reverse", "lane", "partial", "repeat")  # random routes
Node = tuple[int, int]
_STEPS = ((1, 0), (0, 1), (-1, 0), (0, -1))  # east, north, west, south
_RIGHT_TURN_RADIUS = 6.0
_LEFT_TURN_RADIUS = 10.0


def session_kind(index: int) -> SessionKind:
    """The kind of session ``index``: base first, then reverse, lane, partial, repeat, ..."""
    return "base" if index == 0 else KINDS[1 + (index - 1) % (len(KINDS) - 1)]


@dataclass(frozen=True)
class SessionPlan:
    """Where and how one session drives."""

    index: int
    kind: SessionKind
    nodes: tuple[Node, ...]
    lane: int
    cruise: float
    drive: Drive


def _step(node: Node, direction: int) -> Node:
    dx, dy = _STEPS[direction]
    return node[0] + dx, node[1] + dy


def _direction(a: Node, b: Node) -> int:
    return _STEPS.index((b[0] - a[0], b[1] - a[1]))


def _walk(
    grid: StreetGrid,
    rng: np.random.Generator,
    nodes: list[Node],
    direction: int,
    length: float,
    avoid: int | None = None,
) -> list[Node]:
    """Extend ``nodes`` by a random walk of at least ``length`` metres: mostly straight on,
    sometimes turning, never a U-turn unless the grid leaves no other way."""
    out = list(nodes)
    d = direction
    total = 0.0
    while total < length:
        here = out[-1]
        options = [
            (d, 0.5),
            ((d + 1) % 4, 0.25),
            ((d + 3) % 4, 0.25),
        ]
        inside = [(o, w) for o, w in options if grid.inside(_step(here, o))]
        options = [(o, w) for o, w in inside if o != avoid] or inside
        avoid = None
        if not options:
            raise InvalidArgumentError("the street grid is too small to drive without U-turns")
        weights = np.array([w for _, w in options])
        d = options[int(rng.choice(len(options), p=weights / weights.sum()))][0]
        nxt = _step(here, d)
        a, b = grid.point(here), grid.point(nxt)
        total += math.hypot(b[0] - a[0], b[1] - a[1])
        out.append(nxt)
    return out


def lane_path(grid: StreetGrid, nodes: tuple[Node, ...], lane: int) -> Path:
    """The path of a vehicle keeping to lane ``lane`` (right-hand traffic) along ``nodes``."""
    pts = np.array([grid.point(n) for n in nodes], dtype=np.float64)
    seg = np.diff(pts, axis=0)
    unit = seg / np.hypot(seg[:, 0], seg[:, 1])[:, None]
    right = np.stack([unit[:, 1], -unit[:, 0]], axis=1)
    off = grid.lane_offset(lane)
    corners = [pts[0] + off * right[0]]
    radii = []
    for k in range(1, len(pts) - 1):
        n1, n2 = right[k - 1], right[k]
        corners.append(pts[k] + off * (n1 + n2) / (1.0 + float(n1 @ n2)))
        cross = unit[k - 1, 0] * unit[k, 1] - unit[k - 1, 1] * unit[k, 0]
        radii.append(_LEFT_TURN_RADIUS if cross > 0 else _RIGHT_TURN_RADIUS)
    corners.append(pts[-1] + off * right[-1])
    return Path.through(np.array(corners), np.array(radii))


def _node_arcs(grid: StreetGrid, nodes: tuple[Node, ...]) -> np.ndarray:
    pts = np.array([grid.point(n) for n in nodes], dtype=np.float64)
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])


def _drive(
    grid: StreetGrid,
    nodes: tuple[Node, ...],
    lane: int,
    cruise: float,
    rng: np.random.Generator,
    start: float,
) -> Drive:
    """Time the route from arc length ``start``: stop lines before about a third of the
    intersections crossed."""
    path = lane_path(grid, nodes, lane)
    arcs = _node_arcs(grid, nodes)[1:-1]
    chosen = arcs[rng.random(len(arcs)) < 0.3] - (ROAD_HALF_WIDTH + 4.0)
    chosen = chosen[(chosen > start + 20.0) & (chosen < path.total - 20.0)]
    dwell = rng.uniform(2.0, 8.0, len(chosen))
    return Drive.plan(path, cruise=cruise, stops=chosen, dwell=dwell, start=start)


def _nearest_arc(path: Path, point: tuple[float, float], upto: float) -> float:
    """Arc length in [0, upto] of the path point nearest to ``point``."""
    probe = np.arange(0.0, min(upto, path.total), 0.25)
    x, y, _, _ = path.at(probe)
    return float(probe[int(np.argmin(np.hypot(x - point[0], y - point[1])))])


def _covering(grid: StreetGrid, nodes: tuple[Node, ...], arc: float) -> tuple[Node, ...]:
    """The shortest prefix of ``nodes`` whose polyline reaches arc length ``arc``."""
    arcs = _node_arcs(grid, nodes)
    k = int(np.searchsorted(arcs, arc, side="left"))
    return nodes[: min(max(k, 1), len(nodes) - 1) + 1]


def plan_sessions(grid: StreetGrid, seed: int, sessions: int, duration: float) -> list[SessionPlan]:
    """Routes and timing of every session, each long enough to last ``duration`` seconds."""
    rng = np.random.default_rng([seed, 2])
    inner = [(i, j) for i in range(len(grid.xs)) for j in range(len(grid.ys))]
    inner = [n for n in inner if grid.inside(n)]
    origin = inner[int(rng.integers(len(inner)))]
    heading = [d for d in range(4) if grid.inside(_step(origin, d))]
    first = heading[int(rng.integers(len(heading)))]

    def timed(
        index: int,
        kind: SessionKind,
        nodes: list[Node],
        lane: int,
        cruise: float,
        start: float = 0.0,
    ) -> SessionPlan:
        """Plan, extending the route by a random walk until the drive lasts long enough."""
        srng = np.random.default_rng([seed, 3, index])
        while True:
            drive = _drive(grid, tuple(nodes), lane, cruise, srng, start)
            if drive.duration >= duration + 1.0:
                return SessionPlan(index, kind, tuple(nodes), lane, cruise, drive)
            last = _direction(nodes[-2], nodes[-1])
            nodes = _walk(grid, srng, nodes, last, cruise * (duration - drive.duration) + 200.0)

    plans: list[SessionPlan] = []
    for index in range(sessions):
        kind = session_kind(index)
        cruise = float(rng.uniform(8.0, 12.0))
        if kind == "base":
            nodes = _walk(grid, rng, [origin], first, cruise * duration * 1.1 + 200.0)
            plans.append(timed(index, kind, nodes, 0, cruise))
            continue
        base = plans[0]
        driven = float(base.drive.arc_at(duration))
        if kind == "reverse":
            # Back the way the base came, starting level with where the base stopped (on the
            # first street of the reversed route).
            nodes = list(reversed(_covering(grid, base.nodes, driven)))
            end_x, end_y, _ = base.drive.pose(duration)
            path = lane_path(grid, tuple(nodes), 0)
            first_street = float(_node_arcs(grid, tuple(nodes))[1])
            start = _nearest_arc(path, (float(end_x), float(end_y)), first_street)
            plans.append(timed(index, kind, nodes, 0, cruise, start))
        elif kind == "lane":
            plans.append(timed(index, kind, list(base.nodes), 1, cruise))
        elif kind == "partial":
            # New streets first, then onto the base's route at its start: about half of the
            # session overlaps the base, whatever the session length.
            d0 = _direction(base.nodes[0], base.nodes[1])
            approach = _walk(grid, rng, [base.nodes[0]], (d0 + 2) % 4, driven / 2 + 50.0)
            nodes = list(reversed(approach)) + list(base.nodes[1:])
            # Start so that the turn onto the base's route is done half-way through.
            on_route = float(_node_arcs(grid, tuple(nodes))[len(approach) - 1]) + 12.0
            start = max(on_route - driven / 2, 0.0)
            for _ in range(4):
                plan = timed(index, kind, nodes, 0, cruise, start)
                late = float(np.interp(on_route, plan.drive.s, plan.drive.t)) - duration / 2
                if abs(late) < 0.05 * duration or (start == 0.0 and late < 0):
                    break
                start = float(np.clip(start + late * cruise * 0.8, 0.0, on_route - 1.0))
            plans.append(plan)
        else:
            plans.append(timed(index, kind, list(base.nodes), 0, cruise))
    return plans
