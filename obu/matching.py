"""Map matching of a reckoned position against the road database (pure: no I/O, no clock; time is passed in).

Input: the vehicle's **front bumper centre** ``(x_m, y_m)`` in the local metric frame (x east, y north, metres), its
heading (radians, counter-clockwise from +x), the 2x2 covariance of that point (m^2) and the time ``t_ns``.
Output: a :class:`MatchResult`: section, ``s_m`` along the section's reference line, lane, signed lateral offset
from the lane centre (left +), distance to the stop line, lane confidence.

Geometry
--------
* With a previous match the matcher first re-projects onto the same section (a Newton step from the last ``s``:
  a few microseconds) and only falls back to :meth:`RoadIndex.project` (all sections near the point) when the point
  has left it. Past a section's end it tries the section's connections: a continuation (empty path) leads straight
  onto the next section; a connection with a path is an **intersection movement**.
* **Inside an intersection box** the point is matched to the connection paths of the section it came from (or, with
  no history, of every connection whose path passes near the point), scored by lateral distance and heading
  difference, with a belief over the candidate movements so that a left turn and the straight movement from the same
  lane are told apart as they diverge. While on a connection the report stays on the **approach section**: its
  ``section_id`` and ``lane_id`` are the connection's ``from_section`` / ``from_lane``, ``s_m`` is the section's
  length plus the distance driven along the path (so ``distance_to_stop_line_m`` turns negative: past the stop
  line), ``lateral_offset_m`` is the offset from the path, ``in_intersection`` is set and ``connection`` names the
  movement. At the path's end the match moves onto ``to_section`` / ``to_lane``. (Position streams are keyed by
  section: a vehicle crossing the box keeps publishing on its approach until it enters the exit section.)
* **Lane drops**: only lanes that exist at ``s`` (``RoadIndex.lanes_at``) are candidates; the belief of a lane
  that has ended moves to the nearest remaining lane; a lane that opens starts with a small belief.

Lane belief (an HMM over the lanes of the current section)
----------------------------------------------------------
* Evidence of lane ``k``: the probability mass of its band ``[lo_k, hi_k]`` under the across-track Gaussian
  ``N(offset, sigma_across^2)`` (``sigma_across`` from the covariance, across the road heading).
* The evidence uses ``min(sigma_across, evidence_sigma_cap_m)``: when the covariance is wider than a lane, the
  lane containing the estimate is still the best guess (the reported ``lane_confidence`` then is at most the
  lane's band mass under the full sigma, i.e. honestly low).
* Consecutive reckoned positions are strongly correlated (they are not independent measurements), so evidence is
  tempered: raised to ``w = min(1, dt / evidence_corr_s)`` per update.
* Transition: a lane change to each neighbour with probability ``(1 - exp(-lane_change_rate_hz * dt)) / 2``.
* The **reported lane** is the lane whose band contains the estimate (the estimate is already the filtered
  position: smoothing it again through the belief would only make the reported lane lag a lane change), kept
  until the estimate is ``lane_hysteresis_m`` beyond the lane's edge, so that it does not flicker when the vehicle
  drives on a lane line. ``lane_confidence`` is the reported lane's posterior (capped by its honest band mass when
  the evidence sigma was capped), or its honest band mass while the belief has not followed yet;
  ``in_lane_probability`` is the total band mass (small when the position is off every lane). Inside an
  intersection the connection with the best posterior is reported, changed only when another one's posterior
  exceeds it by ``hysteresis``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from obu.matching_lanes import LaneSet, band_masses, lane_change
from obu.matching_model import (
    MatchConfig,
    MatchResult,
    containing_lane,
    front_bumper_cov,
    lane_band_mass,
    normalised,
    sigma_across_m,
)
from obu.matching_model import sigma_along_m as sigma_along_m  # re-exported (obu.tracker)
from obu.matching_search import BoxGrid, refine, segment_boxes
from obu.reckoning.types import ReckonedState, wrap_angle_rad
from obu.vehicle import VehicleGeometry
from road_db.geometry import Polyline
from road_db.index import RoadIndex
from road_db.models import Connection, Lane

__all__ = ["MapMatcher", "MatchConfig", "MatchResult", "front_bumper_cov", "lane_band_mass", "sigma_across_m"]

_EPS = 1e-9


@dataclass(slots=True)
class _ConnGeom:
    conn: Connection
    line: Polyline
    box: tuple[float, float, float, float]


@dataclass(slots=True)
class _Track:
    """The matcher's memory: where the last match was and the belief over lanes (or connections)."""

    section_id: str | None = None
    s_m: float = 0.0
    conn: _ConnGeom | None = None
    conn_s_m: float = 0.0
    conn_belief: dict[int, float] = field(default_factory=dict)  # id(conn) -> posterior
    belief: dict[str, float] = field(default_factory=dict)  # lane id -> posterior
    reported_lane: str | None = None
    t_ns: int | None = None


@dataclass(slots=True)  # not frozen: a frozen dataclass's __init__ costs a call per field (one per report)
class _OnSection:
    section_id: str
    s_m: float
    offset_m: float
    heading_rad: float  # the road's heading at s_m
    lanes: LaneSet  # at s_m clamped to the section
    line: Polyline  # the section's reference line


@dataclass(frozen=True, slots=True)
class _OnConnection:
    geoms: list[_ConnGeom]
    chosen: tuple[_ConnGeom, float, float]


_Found = _OnSection | _OnConnection | None


class MapMatcher:
    """Map matching with a section hint and a lane HMM (see the module docstring). One instance per vehicle."""

    def __init__(self, index: RoadIndex, config: MatchConfig | None = None) -> None:
        self.index = index
        self.config = config if config is not None else MatchConfig()
        self._track = _Track()
        self._conns_from: dict[str, list[_ConnGeom]] = {}
        self._continuations: dict[str, list[Connection]] = {}
        self._all_conns: list[_ConnGeom] = []
        self._boxes = BoxGrid(segment_boxes(index, 2.0 * self.config.max_distance_m + self.config.section_margin_m))
        self._off_at: tuple[float, float, float] | None = None
        self._lane_sets: dict[int, LaneSet] = {}  # id(lanes tuple) -> its LaneSet (which holds the tuple)
        self._all_lanes: dict[str, tuple[Lane, ...]] = {}  # section id -> its lanes, database order
        self._lines: dict[str, Polyline] = {}  # section id -> its reference line (RoadIndex.polyline)
        self._stops: dict[str, float | None] = {}  # section id -> its stop line's s, if any
        # sections whose lanes all span the whole section: the same lanes at every s in [0, length] (lane_set_at)
        self._uniform = frozenset(
            sid for sid in index.section_ids
            if all(la.start_s_m <= 0.0 and (la.end_s_m is None or la.end_s_m >= index.section_length_m(sid))
                   for la in index.section(sid).lanes))
        self._whole_lanes: dict[str, LaneSet] = {}  # uniform section id -> its LaneSet
        pad = self.config.max_connection_offset_m
        for inter in index.db.intersections:
            for conn in inter.connections:
                line = index.connection_polyline(conn)
                if line is None:
                    self._continuations.setdefault(conn.from_section, []).append(conn)
                    continue
                xs = [p[0] for p in conn.path]
                ys = [p[1] for p in conn.path]
                geom = _ConnGeom(conn, line, (min(xs) - pad, min(ys) - pad, max(xs) + pad, max(ys) + pad))
                self._conns_from.setdefault(conn.from_section, []).append(geom)
                self._all_conns.append(geom)
        self._conn_boxes = BoxGrid(np.asarray([g.box for g in self._all_conns], dtype=np.float64).reshape(-1, 4))

    # -- state ---------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous match (the next one searches the whole map)."""
        self._track = _Track()

    def set_hint(self, section_id: str, s_m: float, lane_id: str | None, t_ns: int | None = None) -> None:
        """Tell the matcher where the vehicle is (e.g. at a loop it was calibrated by): section, ``s_m``, and lane
        (belief ``config.hint_confidence`` in it)."""
        self.index.section(section_id)
        tr = _Track(section_id=section_id, s_m=s_m, t_ns=t_ns)
        if lane_id is not None:
            lanes = self.index.lanes_at(section_id, s_m) or self.index.section(section_id).lanes
            rest = (1.0 - self.config.hint_confidence) / max(len(lanes) - 1, 1)
            tr.belief = {la.id: (self.config.hint_confidence if la.id == lane_id else rest) for la in lanes}
            tr.reported_lane = lane_id
        self._track = tr

    # -- matching ------------------------------------------------------------------------------------------------
    def match(self, state: ReckonedState, geometry: VehicleGeometry) -> MatchResult:
        """Match a reckoned state: its front bumper centre, heading and covariance."""
        x_m, y_m = state.front_bumper_xy(geometry)
        return self.match_point(state.t_ns, x_m, y_m, state.heading_rad, front_bumper_cov(state, geometry))

    def match_point(
        self, t_ns: int, x_m: float, y_m: float, heading_rad: float, cov_xy: tuple[float, float, float]
    ) -> MatchResult:
        """Match a front-bumper point with its covariance ``(var_x, cov_xy, var_y)`` (m^2) at ``t_ns``."""
        tr = self._track
        dt_s = None if tr.t_ns is None else max((t_ns - tr.t_ns) * 1e-9, 0.0)
        found = self._locate(x_m, y_m, heading_rad)
        if found is None:
            self._track = _Track(t_ns=t_ns)
            return MatchResult(t_ns=t_ns, sigma_across_m=math.sqrt(max(cov_xy[0] + cov_xy[2], 0.0) / 2.0),
                               off_map=True)
        if isinstance(found, _OnSection):
            return self._on_section(t_ns, dt_s, found, cov_xy)
        return self._on_connection(t_ns, dt_s, x_m, y_m, heading_rad, found.geoms, found.chosen, cov_xy)

    # -- geometry search -----------------------------------------------------------------------------------------
    def _lanes(self, section_id: str, s_m: float) -> LaneSet:
        """The lanes at ``s_m`` (``RoadIndex.lanes_at``, or all the section's lanes where none exists)."""
        lanes = self.index.lane_set_at(section_id, s_m)
        if not lanes:
            lanes = self._all_lanes.get(section_id) or self._all_lanes.setdefault(
                section_id, tuple(self.index.section(section_id).lanes))
        found = self._lane_sets.get(id(lanes))
        if found is None:
            found = self._lane_sets[id(lanes)] = LaneSet(lanes, self.config.max_distance_m)
        return found

    def _section_fit(self, section_id: str, x_m: float, y_m: float, heading_rad: float,
                     s_guess: float) -> _OnSection | None:
        """The match if the point lies on the section (within its ends and near its lanes, same direction)."""
        return self._section_fit_s(section_id, x_m, y_m, heading_rad, s_guess)[1]

    def _section_fit_s(self, section_id: str, x_m: float, y_m: float, heading_rad: float,
                       s_guess: float) -> tuple[float, _OnSection | None]:
        """:meth:`_section_fit` with the projection's ``s`` (also when it does not fit)."""
        line = self._lines.get(section_id)
        if line is None:
            line = self._lines[section_id] = self.index.polyline(section_id)
        s_m, offset_m, road_h = refine(line, x_m, y_m, s_guess)
        cfg = self.config
        if not (-cfg.section_margin_m <= s_m <= line.length_m + cfg.section_margin_m):
            return s_m, None
        if math.cos(heading_rad - road_h) <= 0.0:
            return s_m, None
        lanes = self._whole_lanes.get(section_id)
        if lanes is None:
            lanes = self._lanes(section_id, min(max(s_m, 0.0), line.length_m))
            if section_id in self._uniform:
                self._whole_lanes[section_id] = lanes
        if lanes.fit_lo_m <= offset_m <= lanes.fit_hi_m:
            return s_m, _OnSection(section_id, s_m, offset_m, road_h, lanes, line)
        return s_m, None

    def _locate(self, x_m: float, y_m: float, heading_rad: float) -> _Found:
        tr = self._track
        if tr.conn is not None:
            found = self._from_connection(tr.conn, x_m, y_m, heading_rad)
            if found is not None:
                return found
        elif tr.section_id is not None:
            s_now, fit = self._section_fit_s(tr.section_id, x_m, y_m, heading_rad, tr.s_m)
            if fit is not None:
                return fit
            length = self.index.section_length_m(tr.section_id)
            if s_now > length:
                for conn in self._continuations.get(tr.section_id, ()):
                    fit = self._section_fit(conn.to_section, x_m, y_m, heading_rad, s_now - length)
                    if fit is not None:
                        return fit
                geoms = self._conns_from.get(tr.section_id, [])
                chosen = self._best_connection(geoms, x_m, y_m, heading_rad)
                if chosen is not None:
                    return _OnConnection(geoms, chosen)
        return self._global(x_m, y_m, heading_rad)

    def _from_connection(self, current: _ConnGeom, x_m: float, y_m: float,
                         heading_rad: float) -> _Found:
        geoms = self._conns_from.get(current.conn.from_section, [current])
        chosen = self._best_connection(geoms, x_m, y_m, heading_rad)
        if chosen is None:
            return None
        geom, s_c, _off = chosen
        if s_c > geom.line.length_m:  # left the box: onto the exit section
            conn = geom.conn
            fit = self._section_fit(conn.to_section, x_m, y_m, heading_rad, s_c - geom.line.length_m)
            if fit is not None:
                return fit
        return _OnConnection(geoms, chosen)

    def _best_connection(self, geoms: list[_ConnGeom], x_m: float, y_m: float,
                         heading_rad: float) -> tuple[_ConnGeom, float, float] | None:
        """The nearest plausible connection path: ``(geometry, s along it, offset from it)``."""
        best: tuple[float, _ConnGeom, float, float] | None = None
        cfg = self.config
        tr = self._track
        for geom in geoms:
            guess = tr.conn_s_m if tr.conn is geom else 0.0
            s_c, off, road_h = refine(geom.line, x_m, y_m, guess)
            if not (-cfg.section_margin_m <= s_c <= geom.line.length_m + cfg.max_distance_m):
                continue
            if abs(off) > cfg.max_connection_offset_m:
                continue
            dh = wrap_angle_rad(heading_rad - road_h)
            if math.cos(dh) <= 0.0:
                continue
            score = (off / cfg.connection_sigma_m) ** 2 + (dh / cfg.connection_heading_sigma_rad) ** 2
            if best is None or score < best[0]:
                best = (score, geom, s_c, off)
        return None if best is None else (best[1], best[2], best[3])

    def _global(self, x_m: float, y_m: float, heading_rad: float) -> _Found:
        """The whole map's best match. Two shortcuts with the same outcome: a point outside every centreline
        segment's box grown by its lanes, twice ``max_distance_m`` and ``section_margin_m`` is no section's (only
        the connections are searched); the point of the last off-map answer, while no connection is followed, is off
        the map again (a silent vehicle's pose stays put, and its reports come 10 times a second)."""
        cfg = self.config
        here = (x_m, y_m, heading_rad)
        if self._track.conn is None and here == self._off_at:
            return None
        near = bool(self._boxes.containing(x_m, y_m))
        proj = self.index.project(x_m, y_m, heading_rad, max_distance_m=cfg.max_distance_m) if near else None
        if proj is not None:
            fit = self._section_fit(proj.section_id, x_m, y_m, heading_rad, proj.s_m)
            if fit is not None:
                return fit
        geoms = [self._all_conns[k] for k in self._conn_boxes.containing(x_m, y_m)]
        chosen = self._best_connection(geoms, x_m, y_m, heading_rad)
        if chosen is None:
            self._off_at = here if self._track.conn is None else None
            return None
        # only the movements of the chosen one's approach compete from now on
        return _OnConnection(self._conns_from.get(chosen[0].conn.from_section, geoms), chosen)

    # -- beliefs -------------------------------------------------------------------------------------------------
    def _prior_for(self, section_id: str, ls: LaneSet, dt_s: float | None) -> dict[str, float] | None:
        """The belief carried into this update (None: no usable prior, start from the evidence alone)."""
        tr = self._track
        lanes, ids = ls.lanes, ls.id_set
        if tr.section_id == section_id and tr.conn is None and tr.belief:
            if tr.belief.keys() == ids:  # the same lanes as last time (the usual case): no lane ended or opened
                probs = [_EPS + tr.belief[k] for k in ls.ids]
                if dt_s:
                    probs = lane_change(ls, probs, math.exp(-self.config.lane_change_rate_hz * dt_s))
                return normalised(dict(zip(ls.ids, probs, strict=True)))
            prior = tr.belief
        elif tr.conn is not None and tr.conn.conn.to_section == section_id and tr.conn_belief:
            prior = {}
            for geom in self._conns_from.get(tr.conn.conn.from_section, []):
                p = tr.conn_belief.get(id(geom.conn), 0.0)
                if geom.conn.to_section == section_id:
                    prior[geom.conn.to_lane] = prior.get(geom.conn.to_lane, 0.0) + p
        elif tr.section_id is not None and tr.belief:  # a continuation: lanes mapped by their connections
            prior = {}
            for lane_id, p in tr.belief.items():
                for conn in self.index.connections_from_lane(lane_id):
                    if conn.to_section == section_id:
                        prior[conn.to_lane] = prior.get(conn.to_lane, 0.0) + p
        else:
            return None
        # ended lanes hand their belief to the nearest remaining lane; new lanes start small
        out = {la.id: _EPS for la in lanes}
        if not lanes:
            return None
        for lane_id, p in prior.items():
            if lane_id in ids:
                out[lane_id] += p
                continue
            try:
                gone = self.index.lane(lane_id)
            except LookupError:
                continue
            nearest = min(lanes, key=lambda la: abs(la.centre_offset_m - gone.centre_offset_m))
            out[nearest.id] += p
        if dt_s:
            moved = lane_change(ls, [out[k] for k in ls.ids], math.exp(-self.config.lane_change_rate_hz * dt_s))
            out = dict(zip(ls.ids, moved, strict=True))
        return normalised(out)

    def _weight(self, dt_s: float | None, had_prior: bool) -> float:
        if dt_s is None or not had_prior:
            return 1.0
        return min(1.0, dt_s / self.config.evidence_corr_s)

    def _on_section(self, t_ns: int, dt_s: float | None, found: _OnSection,
                    cov_xy: tuple[float, float, float]) -> MatchResult:
        index, cfg = self.index, self.config
        section_id, s_m, offset_m, ls = found.section_id, found.s_m, found.offset_m, found.lanes
        length = found.line.length_m
        s_c = min(max(s_m, 0.0), length)
        road_h = found.heading_rad if s_c == s_m else found.line.heading_at(s_c)
        sigma = max(sigma_across_m(cov_xy, road_h), cfg.min_sigma_across_m)
        bands, ids = ls.bands, ls.ids
        honest = dict(zip(ids, band_masses(ls, offset_m, sigma), strict=True))
        sig_ev = min(sigma, cfg.evidence_sigma_cap_m)
        evidence = honest if sig_ev == sigma else dict(zip(ids, band_masses(ls, offset_m, sig_ev), strict=True))
        in_lane = sum(honest.values())
        prior = self._prior_for(section_id, ls, dt_s)
        w = 1.0 if dt_s is None or prior is None else min(1.0, dt_s / cfg.evidence_corr_s)  # _weight
        post = normalised({k: (1.0 if prior is None else prior[k]) * max(e, _EPS) ** w for k, e in evidence.items()})
        tr = self._track
        prev = tr.reported_lane if tr.section_id == section_id and tr.conn is None else None
        if prev is None and prior is not None and tr.conn is not None:
            prev = max(prior, key=prior.__getitem__)
        best = max(post, key=post.__getitem__)
        lane_id = containing_lane(bands, offset_m)
        if prev in bands and lane_id != prev:
            lo, hi = bands[prev]
            if lo - cfg.lane_hysteresis_m <= offset_m <= hi + cfg.lane_hysteresis_m:
                lane_id = prev
        lane = ls.lane_of[lane_id]
        if lane_id == best:
            confidence = min(post[lane_id], max(honest[lane_id], _EPS)) if sig_ev < sigma else post[lane_id]
        else:
            confidence = honest[lane_id]
        self._track = _Track(section_id, s_m, None, 0.0, {}, post, lane_id, t_ns)
        stops = self._stops  # RoadIndex.distance_to_stop_line_m, the stop line cached
        if section_id not in stops:
            stops[section_id] = index.section(section_id).stop_line_s_m
        stop = stops[section_id]
        return MatchResult(
            t_ns=t_ns,
            section_id=section_id,
            s_m=s_m,
            offset_m=offset_m,
            lane_id=lane_id,
            lateral_offset_m=offset_m - lane.centre_offset_m,
            lane_confidence=confidence,
            lane_probabilities=tuple(zip(ids, map(post.__getitem__, ids), strict=True)),
            in_lane_probability=min(in_lane, 1.0),
            distance_to_stop_line_m=None if stop is None else stop - s_m,
            road_heading_rad=road_h,
            sigma_across_m=sigma,
        )

    def _on_connection(self, t_ns: int, dt_s: float | None, x_m: float, y_m: float, heading_rad: float,
                       geoms: list[_ConnGeom], chosen: tuple[_ConnGeom, float, float],
                       cov_xy: tuple[float, float, float]) -> MatchResult:
        cfg, tr = self.config, self._track
        fits: dict[int, tuple[_ConnGeom, float, float, float]] = {}
        for geom in geoms:
            guess = tr.conn_s_m if tr.conn is geom else chosen[1]
            s_c, off, road_h = refine(geom.line, x_m, y_m, guess)
            s_in = min(max(s_c, 0.0), geom.line.length_m)
            if s_in != s_c:
                road_h = geom.line.heading_at(s_in)
            sig = math.hypot(max(sigma_across_m(cov_xy, road_h), cfg.min_sigma_across_m), cfg.connection_sigma_m)
            dh = wrap_angle_rad(heading_rad - road_h)
            beyond = max(-s_c, s_c - geom.line.length_m, 0.0)
            loglik = -0.5 * ((off / sig) ** 2 + (dh / cfg.connection_heading_sigma_rad) ** 2 + (beyond / sig) ** 2)
            fits[id(geom.conn)] = (geom, s_c, off, loglik)
        if tr.conn is not None and tr.conn_belief:
            prior = {k: tr.conn_belief.get(k, _EPS) for k in fits}
        elif tr.section_id is not None and tr.belief:
            prior = {k: tr.belief.get(f[0].conn.from_lane, 0.0) + _EPS for k, f in fits.items()}
        else:
            prior = None
        w = self._weight(dt_s, prior is not None)
        top = max(f[3] for f in fits.values())
        post = normalised({k: (1.0 if prior is None else prior[k]) * math.exp(w * (f[3] - top))
                            for k, f in fits.items()})
        best_key = max(post, key=post.__getitem__)
        cur = None if tr.conn is None else id(tr.conn.conn)
        if cur is not None and cur in post and post[cur] >= post[best_key] - cfg.hysteresis:
            best_key = cur
        geom, s_c, off, _ = fits[best_key]
        conn = geom.conn
        from_lanes: dict[str, float] = {}
        for k, p in post.items():
            fl = fits[k][0].conn.from_lane
            from_lanes[fl] = from_lanes.get(fl, 0.0) + p
        s_sec = self.index.section_length_m(conn.from_section) + max(s_c, 0.0)
        road_h = geom.line.heading_at(min(max(s_c, 0.0), geom.line.length_m))
        sigma = max(sigma_across_m(cov_xy, road_h), cfg.min_sigma_across_m)
        lane = self.index.lane(conn.from_lane)
        self._track = _Track(section_id=conn.from_section, s_m=s_sec, conn=geom, conn_s_m=s_c, conn_belief=post,
                             reported_lane=conn.from_lane, t_ns=t_ns)
        return MatchResult(
            t_ns=t_ns,
            section_id=conn.from_section,
            s_m=s_sec,
            offset_m=off,
            lane_id=conn.from_lane,
            lateral_offset_m=off,
            lane_confidence=from_lanes[conn.from_lane],
            lane_probabilities=tuple(sorted(from_lanes.items())),
            in_lane_probability=min(lane_band_mass(off, sigma, -lane.width_m / 2, lane.width_m / 2), 1.0),
            distance_to_stop_line_m=self.index.distance_to_stop_line_m(conn.from_section, s_sec),
            road_heading_rad=road_h,
            sigma_across_m=sigma,
            in_intersection=True,
            connection=conn,
        )
