"""The lanes the map matcher weighs at one place of a section, with what it derives from them, computed once per set.

A :class:`LaneSet` is the list of lanes of a section that exist at some ``s`` (:meth:`RoadIndex.lane_set_at`, index
order; the section's lanes in database order when none exists there). It carries each lane's band ``[lo, hi]`` of
offsets from the section's reference line (metres, left +: ``centre_offset_m -+ width_m / 2``), the bands' outer
edges widened by a margin (the matcher's "near the lanes" test) and each lane's neighbours in the list (lane changes
of the HMM). The functions here compute band masses under a Gaussian and the lane-change transition exactly as the
matcher's formulas do, in the same floating-point operations and order (results are bit-identical), only sharing
the work: an edge that two adjacent lanes share is evaluated once. Pure: no I/O, no clock.
"""

from __future__ import annotations

import math

from road_db.models import Lane

__all__ = ["LaneSet", "band_masses", "lane_change"]

_SQRT2 = math.sqrt(2.0)


class LaneSet:
    """Lanes of a section at some ``s`` (see the module docstring); ``margin_m`` widens the outer edges
    (``fit_lo_m`` / ``fit_hi_m``: the lowest band edge minus it, the highest plus it). Read-only after construction."""

    __slots__ = ("bands", "edge_idx", "edges", "fit_hi_m", "fit_lo_m", "id_set", "ids", "lane_of", "lanes", "nbrs",
                 "stay_mult")

    def __init__(self, lanes: tuple[Lane, ...], margin_m: float) -> None:
        self.lanes = lanes
        self.ids: tuple[str, ...] = tuple(la.id for la in lanes)
        self.id_set: frozenset[str] = frozenset(self.ids)
        self.bands: dict[str, tuple[float, float]] = {
            la.id: (la.centre_offset_m - la.width_m / 2, la.centre_offset_m + la.width_m / 2) for la in lanes}
        self.lane_of: dict[str, Lane] = {}
        for la in lanes:
            self.lane_of.setdefault(la.id, la)
        self.fit_lo_m = min(la.centre_offset_m - la.width_m / 2 for la in lanes) - margin_m
        self.fit_hi_m = max(la.centre_offset_m + la.width_m / 2 for la in lanes) + margin_m
        # distinct edge values (bit for bit) and, per band in ``bands`` order, the indices of its (hi, lo) edges
        slot: dict[str, int] = {}
        edges: list[float] = []
        idx: list[tuple[int, int]] = []
        for lo, hi in self.bands.values():
            pair = []
            for e in (hi, lo):
                key = e.hex()
                if key not in slot:
                    slot[key] = len(edges)
                    edges.append(e)
                pair.append(slot[key])
            idx.append((pair[0], pair[1]))
        self.edges: tuple[float, ...] = tuple(edges)
        self.edge_idx: tuple[tuple[int, int], ...] = tuple(idx)
        n = len(lanes)
        # neighbours by position in ``lanes`` (i - 1, i + 1 where they exist) and the count of missing ones
        self.nbrs: tuple[tuple[int, ...], ...] = tuple(tuple(j for j in (i - 1, i + 1) if 0 <= j < n) for i in range(n))
        self.stay_mult: tuple[int, ...] = tuple(2 - len(nb) for nb in self.nbrs)


def band_masses(ls: LaneSet, offset_m: float, sigma_m: float) -> list[float]:
    """:func:`obu.matching.lane_band_mass` of every band of ``ls`` (in ``ls.bands`` order) for ``N(offset_m,
    sigma_m^2)``, bit-identical, each distinct edge's ``erf`` evaluated once."""
    k = 1.0 / (sigma_m * _SQRT2)
    erf = math.erf
    e = [erf((x - offset_m) * k) for x in ls.edges]
    return [0.5 * (e[h] - e[lo]) for h, lo in ls.edge_idx]


def lane_change(ls: LaneSet, probs: list[float], stay: float) -> list[float]:
    """One step of the lane-change transition over ``probs`` (by position in ``ls.lanes``): each lane keeps
    ``stay``, gives ``(1 - stay) / 2`` to each neighbour and keeps that of a missing neighbour. The additions are
    made in the matcher's original order (lane by lane), so the sums are bit-identical to it."""
    moved = [0.0] * len(probs)
    for i, p in enumerate(probs):
        moved[i] += p * stay
        nb = ls.nbrs[i]
        for j in nb:
            moved[j] += p * (1.0 - stay) / 2.0
        moved[i] += p * (1.0 - stay) / 2.0 * ls.stay_mult[i]
    return moved
