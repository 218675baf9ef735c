"""Markers tracked in 3D: each marker is a track with a motion model and an identity.

Every frame, for all tracks at once (arrays over tracks):

- **predict**: a track measured last frame moves on with its velocity
  (constant velocity, alpha-beta filtered: ``v += beta * residual / dt``);
  one that is coasting (missed for ``age`` frames) is predicted from its
  rigid partners when two or more were seen last frame -- tracks whose
  distance to it stayed within ``rigid_mm`` while both were seen (in the
  current and the previous block of ``rigid_window_s``) -- by the
  rigid motion that keeps its offsets from three of them, or the point at
  its distances from two nearest where their offsets carry it; else it
  keeps its velocity for ``hold_s`` and then holds still, in a gate that
  widens with the time it has coasted.
- **assign**: the frame's 3D points are assigned to the tracks by one gated
  global assignment minimising ``sum(d^2 / s^2 + 6 ln s)`` (twice the
  negative log-likelihood of an isotropic Gaussian of spread ``s`` =
  gate / 3), less a bonus for each rigid partner whose distance the point
  keeps: a fresh track's tight gate beats a coasting track's wide one for
  the same point, so a track that lost its marker does not steal a
  neighbour's. A pair is not allowed when the point breaks a distance to a
  rigid partner, when its blob in some camera is a merged one (``merge_ratio``
  times the track's usual area there), or when a track that missed the
  last frame and has no partner to ask would take a two-camera point
  (unless the point lies within ``WEAK_REFIND * gate_mm`` of a prediction
  no older than ``hold_s``).
  After the assignment, a track whose distances to its matched partners
  are more often wrong than right is unmatched again.
- **update** the matched tracks; a track coasting for longer than
  ``coast_s`` dies.
- **birth**: a point no track takes starts a tentative track; it is
  confirmed once its evidence reaches ``birth_evidence``, each frame
  counting the point's cameras minus one (at most 3), and no sooner than
  its ``BIRTH_FRAMES``-th frame: a point seen by four cameras is confirmed
  on its third frame, as is a two-camera one with three consistent frames.
  Tentative tracks that miss a frame die, unwritten.

Identities: a confirmed track gets an output column. A column is a label
(from a labelled POI the track's point used, see :meth:`Tracks3D.label`),
or ``M001``, ``M002``, ... in order of first appearance (in one frame, in the
order of their POIs). When a track dies
its column is remembered with its rigid partners and its distances to
them. A new track (counted from its second frame) that keeps those
distances for ``reid_frames`` frames in a row (or, for a track still
coasting, stays in its gate around where it is predicted or where its last
velocity takes it) takes the column back once it is confirmed -- so a
marker that reappears after an occlusion keeps its name -- and until that
is settled it writes nothing, rather than start a column it would leave a
few frames later. A column is created only for a confirmed track seen in
that frame, so every column has samples.

The per-frame work (prediction from partners, candidate pairs and their
costs, the rigid check, the update, the pair statistics, the candidates
for taking a name back) runs in compiled kernels
(:mod:`~openmocap.tracking.tracks3d_kernels`) over the packed state
arrays; Python handles the rare events (births, deaths, names).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from openmocap.reconstruction.correspondence import Points3D
from openmocap.settings import TracksSettings
from openmocap.tracking import tracks3d_kernels as kernels
from openmocap.tracking.assignment import gated_assignment

BIRTH_FRAMES = 3
"""A new track is confirmed no sooner than its third frame, however many cameras see it: a
blob's chance match or a marker glimpsed for a frame or two never becomes a column."""
N_PARTNERS = 6
"""A track's rigid partners are its steadiest six."""
CLICKED = np.iinfo(np.int64).min // 2
"""When a track that a label names got its column (:attr:`Tracks3D.since`): never lately, so
it is never taken for another that was lost (a column given otherwise, even a label taken
back, is for twice ``coast_s``)."""
WEAK_REFIND = 0.5
"""A coasting track with no partner to ask re-finds its marker from a two-camera point only
within this fraction of ``gate_mm`` of a fresh prediction (coasted no longer than
``hold_s``)."""
_PACKED = ("partners", "distance", "spread", "area", "position", "predicted", "coasting",
           "reach")
"""What :meth:`Tracks3D._continuations` packs of each record."""
SHORT_LIVED_S = 1.0
"""Live: an unnamed track seen for less than this leaves no lost record (its column is
free at once)."""
ALIASES_KEPT = 256
"""Live: continuations remembered before the old ones are looked at for forgetting."""


@dataclass
class _Lost:
    """A dead confirmed track, remembered so that its marker can take its column back."""

    column: int
    frame: int
    position: np.ndarray  # (3,) where it was last seen
    partners: np.ndarray  # (p,) track ids
    offsets: np.ndarray  # (p, 3) its position minus each partner's, when last seen
    distance: np.ndarray  # (p,) mean distance to each partner
    spread: np.ndarray  # (p,) standard deviation of that distance
    pairs: np.ndarray  # (3, 2, p) frames, sums of that distance and of its square, per block
    block: int  # the block of pairs[:, 1] (see Tracks3D.window)
    area: np.ndarray  # (C,) usual blob area in each camera
    track: int = -1  # the track's id
    predicted: np.ndarray | None = None  # (2, 3) where a coasting track may be now
    gate: float = np.inf  # how far from there, units


@dataclass
class TrackFrame:
    """What :meth:`Tracks3D.step` returns: per point, the track and column it went to."""

    track: np.ndarray  # (k,) int64 track id, -1 when none took it
    column: np.ndarray  # (k,) int64 output column, -1 for tentative or no track
    born: list[int] = field(default_factory=list)  # columns created this frame


class Tracks3D:
    """Tracks of 3D points with identities (see the module docstring).

    Parameters
    ----------
    dt : frame period, s.
    parameters : TracksSettings
    mm_per_unit : millimetres per unit of the points.
    first_frame : the take's index of the first frame the tracker is given (a time chunk's
        first frame): the rigid-pair statistics are kept over blocks of :attr:`window`
        frames counted from the take's frame 0.
    """

    def __init__(self, dt: float, parameters: TracksSettings | None = None,
                 mm_per_unit: float = 1.0, first_frame: int = 0) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be a positive frame period in seconds, got {dt}")
        self.dt = float(dt)
        self.p = parameters or TracksSettings()
        self.first_frame = int(first_frame)
        self.window = max(round(self.p.rigid_window_s / self.dt), self.p.rigid_frames)
        """Frames of a block of the rigid-pair statistics: those read are the previous
        block's and the current one's, so they forget what is older than two blocks."""
        self._block = self.first_frame // self.window  # the current block
        self.unit = 1.0 / mm_per_unit  # units per mm
        self.frame = -1
        self.columns: list[str] = []
        """Output column names, in order of creation."""
        self._owner: list[int] = []  # column -> track id holding it, -1 when none
        self._reserved: dict[str, int] = {}  # label -> column
        self._next_id = 0
        self._next_m = 1
        self.recycle = False
        """Live: a new unnamed track takes the column of an unnamed one given up on (dead,
        and its lost record forgotten, ``forget_s``) rather than a new column, so that the
        columns -- and a live file's width -- stay bounded however long a capture runs.
        Offline every marker-track keeps a column of its own (the naming pass joins them)."""
        self._spare: list[int] = []  # the columns _new_column made (M###), in order
        self._rigidity: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._streak: dict[tuple[int, int], int] = {}  # (track id, column) -> frames it fits
        self._alias: dict[int, int] = {}  # id of a track continued by another -> its id
        self._alias_at: dict[int, int] = {}  # ... and the frame it was continued (live)
        self._alias_table: tuple[np.ndarray, np.ndarray] | None = None  # _alias, sorted
        self.lost: list[_Lost] = []
        self._packed: dict[str, np.ndarray] | None = None  # lost as arrays, None: stale
        empty3 = np.empty((0, 3))
        self.id = np.empty(0, np.int64)
        self.x = empty3
        self.v = empty3
        self.age = np.empty(0, np.int64)
        self.evidence = np.empty(0, np.int64)
        self.hits = np.empty(0, np.int64)
        self.confirmed = np.empty(0, bool)
        self.column = np.empty(0, np.int64)
        self.since = np.empty(0, np.int64)  # frame each track got its column
        self.seen_by = np.empty(0, np.int64)  # cameras of its last point
        self.n_cameras = 0
        self.area = np.empty((0, 0))  # (T, C) usual blob area in each camera, px (NaN: unknown)
        self.offset = np.empty((0, 0, 3))  # (T, T, 3) x_i - x_j when i was last seen
        # (2, T, T) frames two tracks were seen together, sums of their distance and of its
        # square: [0] in the previous block, [1] in the current one.
        self.n_pair = np.empty((2, 0, 0))
        self.sum_d = np.empty((2, 0, 0))
        self.sum_d2 = np.empty((2, 0, 0))
        self._predicted = empty3
        self._gate = np.empty(0)
        self.hold = 0
        """Frames a confirmed new track waits, unwritten, before it gets an ``M###`` column:
        time for a marker-set model to give it its name instead (0: none)."""

    # --- names ------------------------------------------------------------------------------

    def reserve(self, names: list[str]) -> None:
        """Create label columns up front (a labels file's names), in this order."""
        for name in names:
            self._column_for(name)

    def _column_for(self, name: str) -> int:
        if name in self._reserved:
            return self._reserved[name]
        self.columns.append(name)
        self._owner.append(-1)
        self._reserved[name] = len(self.columns) - 1
        return len(self.columns) - 1

    def _new_column(self) -> int:
        if self.recycle and self._spare:
            spare = np.asarray(self._spare)
            free = spare[np.asarray(self._owner)[spare] < 0]
            if len(free) and self.lost:
                free = free[~np.isin(free, [lost.column for lost in self.lost])]
            if len(free):
                return int(free[0])
        while True:
            name = f"M{self._next_m:03d}"
            self._next_m += 1
            if name not in self._reserved:
                column = self._column_for(name)
                self._spare.append(column)
                return column

    def label(self, track_ids: np.ndarray, names: list[str]) -> None:
        """Give tracks ``track_ids`` the labels ``names`` (their columns from now on).

        A label held by another track moves here; the track's previous
        unlabelled column is retired.
        """
        for tid, name in zip(np.asarray(track_ids).tolist(), names, strict=True):
            row = np.flatnonzero(self.id == tid)
            if len(row) == 0:
                continue
            row = int(row[0])
            column = self._column_for(name)
            holder = self._owner[column]
            if holder == tid:
                continue
            if holder >= 0:
                other = np.flatnonzero(self.id == holder)
                if len(other):
                    self.column[other[0]] = -1
            self.lost = [lost for lost in self.lost if lost.column != column]
            self._packed = None
            self._set_column(row, column)
            self.since[row] = CLICKED
            self.confirmed[row] = True
        # A confirmed track that lost its label to another gets a fresh column.
        for row in np.flatnonzero(self.confirmed & (self.column < 0)):
            self._give_column(row)

    def unlabel(self, track_ids: np.ndarray) -> None:
        """Take tracks ``track_ids`` off their columns (a name found wrong): each gets a
        fresh unnamed one, and its old column is free for the marker it belongs to."""
        for row in self.rows(track_ids).tolist():
            if row >= 0:
                self._give_column(row)

    def _give_column(self, row: int) -> int:
        column = self._new_column()
        self._set_column(row, column)
        return column

    def _set_column(self, row: int, column: int) -> None:
        old = int(self.column[row])
        if old >= 0 and self._owner[old] == self.id[row]:
            self._owner[old] = -1
        self.column[row] = column
        self._owner[column] = int(self.id[row])
        self.since[row] = self.frame

    # --- the frame step --------------------------------------------------------------------

    def predict(self) -> tuple[np.ndarray, np.ndarray]:
        """((T, 3) predicted positions, units; (T,) gates, mm) for the coming frame
        (:attr:`area` holds each track's usual blob areas)."""
        T = len(self.id)
        if T == 0:
            self._predicted, self._gate = np.empty((0, 3)), np.empty(0)
            return self._predicted, self._gate
        rigid, mean, spread = self.rigidity()
        self._predicted, self._gate = kernels.predict_tracks(
            self.x, self.v, self.age, self.confirmed, self.offset, rigid, mean, spread, self.dt,
            max(1, round(self.p.hold_s / self.dt)), float(self.p.gate_mm),
            self.p.coast_gate_mm_s * self.dt, float(self.p.max_gate_mm),
            self.p.gate_mm * self.unit, N_PARTNERS)
        return self._predicted, self._gate

    def step(self, points: Points3D, areas: np.ndarray | None = None) -> TrackFrame:
        """:meth:`associate` then :meth:`commit` (with no labels in between)."""
        return self.commit(points, self.associate(points, areas))

    def associate(self, points: Points3D, areas: np.ndarray | None = None) -> np.ndarray:
        """Assign this frame's points to the tracks, update them, bury the dead and start
        tentative tracks for the points left: (k,) the track id of each point.

        ``areas`` (k, C) are the blob areas of each point's POIs (NaN where a
        camera is unused): a point whose blob in some camera is more than
        ``merge_ratio`` times a track's usual one there is a merged blob and
        cannot be that track's. :meth:`predict` must have been called for
        this frame (it is, if not).
        """
        self.frame += 1
        if len(self._predicted) != len(self.id):
            self.predict()
        K = len(points)
        if areas is None:
            areas = np.full((K, self.n_cameras or points.pois.shape[1]), np.nan)
        self._ensure_cameras(points.pois.shape[1])
        gate = self._gate * self.unit
        rigid, mean, spread = self.rigidity()
        # Tentative tracks pay more: confirmed ones keep their points first. Each partner
        # that agrees makes the pair likelier: a chance agreement within a few mm is a few
        # percent likely, a likelihood ratio of e^4 (8 in these units, twice the NLL). A
        # partner's prediction over one frame is off by a few mm on a fast limb.
        extra = np.where(self.confirmed, 0.0, 3.0)
        miss = 9.0 + 6.0 * np.log(gate / 3.0) + extra + 1e-9
        track_of_point, n_cameras, dead = kernels.associate_points(
            self.id, self._predicted, gate, miss, points.xyz, points.pois,
            np.ascontiguousarray(areas, np.float64), self.area, self.p.merge_ratio, self.age,
            self.confirmed, rigid, mean, spread, (self.p.rigid_tolerance_mm + 5.0) * self.unit,
            self.p.gate_mm * self.unit, max(1, round(self.p.hold_s / self.dt)), WEAK_REFIND,
            extra, self.p.rigid_tolerance_mm * self.unit, self.x, self.v, self.seen_by,
            self.hits, self.evidence, self.offset, self.dt, self.p.beta,
            max(1, round(self.p.coast_s / self.dt)))
        self._bury(dead)
        free = np.flatnonzero(track_of_point < 0)  # points no track took
        if len(free):
            track_of_point[free] = self._spawn(points.xyz[free], n_cameras[free], areas[free])
        return track_of_point

    def skip(self, frames: int) -> None:
        """``frames`` frames pass unseen (a live pipeline that fell behind skips some): every
        track ages by them as through an occlusion, so that the next frame's predictions and
        gates are those of its time; a confirmed track unseen for longer than ``coast_s``
        dies, a tentative one for longer than ``hold_s`` (a skipped frame is no evidence
        against it, as a frame that does not show it is)."""
        frames = int(frames)
        if frames <= 0:
            return
        self.frame += frames
        self.age += frames
        coast = max(1, round(self.p.coast_s / self.dt))
        hold = max(1, round(self.p.hold_s / self.dt))
        self._bury(np.where(self.confirmed, self.age > coast, self.age > hold))
        self._predicted = np.empty((0, 3))

    def commit(self, points: Points3D, track_of_point: np.ndarray) -> TrackFrame:
        """Confirm tracks with enough evidence (giving them columns), update the rigid-pair
        statistics: the frame's :class:`TrackFrame`."""
        born = self._confirm(points.pois, track_of_point)
        self._update_pairs()
        self._predicted = np.empty((0, 3))
        column = kernels.point_columns(self._rows(track_of_point), self.column, self.confirmed)
        return TrackFrame(track_of_point, column, born)

    def _ensure_cameras(self, n: int) -> None:
        if self.n_cameras == 0:
            self.n_cameras = n
            self.area = np.full((len(self.id), n), np.nan)

    def rows(self, track_ids: np.ndarray) -> np.ndarray:
        """Row of each track id in the state arrays (``id``, ``confirmed``...), -1 for none."""
        return self._rows(np.asarray(track_ids, np.int64))

    def _rows(self, track_ids: np.ndarray) -> np.ndarray:
        """Row of each track id in the state arrays, -1 for -1 or a dead track."""
        if len(self.id) == 0 or len(track_ids) == 0:
            return np.full(len(track_ids), -1, np.int64)
        track_ids = np.ascontiguousarray(track_ids, np.int64)
        out = kernels.track_rows(self.id, track_ids)  # ids ascend (tracks are appended)
        order = ids = None
        if len(out) and out[0] == -2:  # they do not: sort them
            order = np.argsort(self.id)
            ids = self.id[order]
            pos = np.minimum(np.searchsorted(ids, track_ids), len(order) - 1)
            hit = ids[pos] == track_ids
            out = np.full(len(track_ids), -1, np.int64)
            out[hit] = order[pos[hit]]
        missing = np.flatnonzero((out < 0) & (track_ids >= 0)) if self._alias else []
        if len(missing):  # ids of tracks continued by others: follow them
            if order is None:
                order = np.argsort(self.id)
                ids = self.id[order]
            tid = self._resolve_all(track_ids[missing])
            j = np.minimum(np.searchsorted(ids, tid), len(ids) - 1)
            hit = ids[j] == tid
            out[missing[hit]] = order[j[hit]]
        return out

    def _forget_aliases(self) -> None:
        """Live: forget the continuations older than ``forget_s`` (no lost record that could
        name the old track as a partner is left), so that a capture's memory stays flat."""
        oldest = self.frame - self.p.forget_s / self.dt
        for track_id in [t for t, at in self._alias_at.items() if at < oldest]:
            del self._alias_at[track_id]
            del self._alias[track_id]
            self._alias_table = None

    def _resolve_all(self, track_ids: np.ndarray) -> np.ndarray:
        """The ids of the tracks that now continue ``track_ids`` (k,), through
        :attr:`_alias` (a track continued by one later continued by another...)."""
        if self._alias_table is None:
            keys = np.fromiter(self._alias.keys(), np.int64, len(self._alias))
            order = np.argsort(keys)
            self._alias_table = (keys[order], np.fromiter(
                self._alias.values(), np.int64, len(self._alias))[order])
        keys, targets = self._alias_table
        for _ in range(len(keys)):
            j = np.minimum(np.searchsorted(keys, track_ids), len(keys) - 1)
            hit = keys[j] == track_ids
            if not hit.any():
                break
            track_ids = np.where(hit, targets[j], track_ids)
        return track_ids

    def rigidity(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """((T, T) bool rigid partners, (T, T) mean distance, (T, T) its spread), units."""
        if self._rigidity is None or len(self._rigidity[0]) != len(self.id):
            self._rigidity = self._rigidity_now()
        return self._rigidity

    def _rigidity_now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return kernels.rigidity(self.n_pair, self.sum_d, self.sum_d2, float(self.p.rigid_frames),
                                self.p.rigid_mm * self.unit)

    def _bury(self, dead: np.ndarray) -> None:
        """Remove the tracks ``dead`` (T,) bool, remembering the confirmed ones' columns."""
        if not dead.any():
            return
        named = dead & (self.column >= 0)
        if named.any():
            for row in np.flatnonzero(named & self.confirmed):
                self._remember(int(row))
            for row in np.flatnonzero(named):
                self._owner[int(self.column[row])] = -1
        self._keep(~dead)

    def _remember(self, row: int) -> None:
        """Keep a dying track's column with its rigid partners, for :meth:`_reacquire`
        (live, not that of an unnamed track seen for less than ``SHORT_LIVED_S``: a ghost,
        a glimpse; its column is free for the next one at once)."""
        if (self.recycle and self.hits[row] < SHORT_LIVED_S / self.dt
                and int(self.column[row]) in self._spare):
            return
        record = self._record(row)
        if len(record.partners):
            self.lost.append(record)
            self._packed = None

    def _partners(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows of a track's rigid partners (the steadiest six), their mean distance and its
        spread (units)."""
        rigid, mean, spread = (a[row] for a in self.rigidity())
        rows = np.flatnonzero(rigid)
        order = np.argsort(spread[rows], kind="stable")[:N_PARTNERS]
        rows = rows[order]
        return rows, mean[rows], spread[rows]

    def _keep(self, keep: np.ndarray) -> None:
        if keep.all():
            return
        self._rigidity = None
        for name in ("id", "x", "v", "age", "evidence", "confirmed", "column", "hits",
                     "area", "since", "seen_by", "_predicted", "_gate"):
            value = getattr(self, name)
            if len(value) == len(keep):
                setattr(self, name, np.ascontiguousarray(value[keep]))
        self.offset, self.n_pair, self.sum_d, self.sum_d2 = kernels.keep_pairs(
            np.flatnonzero(keep), self.offset, self.n_pair, self.sum_d, self.sum_d2)

    def _spawn(self, xyz: np.ndarray, n_cameras: np.ndarray, areas: np.ndarray) -> np.ndarray:
        k = len(xyz)
        ids = np.arange(self._next_id, self._next_id + k, dtype=np.int64)
        self._next_id += k
        if k == 0:
            return ids
        T = len(self.id)
        self.id = np.concatenate([self.id, ids])
        self.x = np.concatenate([self.x, xyz])
        self.v = np.concatenate([self.v, np.zeros((k, 3))])
        self.age = np.concatenate([self.age, np.zeros(k, np.int64)])
        self.hits = np.concatenate([self.hits, np.ones(k, np.int64)])
        self.evidence = np.concatenate([self.evidence, _evidence(n_cameras)])
        self.confirmed = np.concatenate([self.confirmed, np.zeros(k, bool)])
        self.column = np.concatenate([self.column, np.full(k, -1, np.int64)])
        self.since = np.concatenate([self.since, np.full(k, self.frame, np.int64)])
        self.seen_by = np.concatenate([self.seen_by, np.asarray(n_cameras, np.int64)])
        if len(self._predicted) == T:  # keep this frame's predictions in step with the rows
            self._predicted = np.concatenate([self._predicted, xyz])
            self._gate = np.concatenate([self._gate, np.full(k, self.p.gate_mm)])
        self.area = np.concatenate([self.area, areas])
        self._rigidity = None
        self.offset, self.n_pair, self.sum_d, self.sum_d2 = kernels.grow_pairs(
            self.offset, self.n_pair, self.sum_d, self.sum_d2, self.x, self.age == 0)
        return ids

    def _confirm(self, pois: np.ndarray, track_of_point: np.ndarray) -> list[int]:
        """Confirm tentative tracks with enough evidence; let new tracks continue lost ones;
        give the others columns, in the order of the POIs of their points (``pois`` (k, C),
        the point of each track ``track_of_point`` (k,)). Returns the columns created."""
        # New tracks, and tracks that got a column lately (for twice coast_s, not from a click),
        # may turn out to continue a lost track: look again every frame while they are young
        # (from a track's second frame: most one-frame tracks are chance matches).
        candidates = kernels.confirm_tracks(
            self.evidence, self.hits, self.age, self.column, self.since,
            self.confirmed, self.frame, float(self.p.birth_evidence), BIRTH_FRAMES,
            max(1, round(2 * self.p.coast_s / self.dt)))
        replaced = self._reacquire(candidates) if len(candidates) else []
        # A new track that looks like a lost one waits (unwritten) until that is settled,
        # rather than starting a column it would leave a few frames later.
        waiting = {tid for tid, _ in self._streak}
        ready = self.confirmed & (self.column < 0) & (self.age == 0)
        if self.hold:  # a namer may still name it (TrackingReconstructor)
            ready &= self.hits >= BIRTH_FRAMES + self.hold
        new = [row for row in np.flatnonzero(ready).tolist()
               if int(self.id[row]) not in waiting]
        if len(new) > 1:  # not in the order of their rows (births since the tracker began):
            # a time chunk's tracker names them as the whole take's does.
            point = dict(zip(self._rows(track_of_point).tolist(), range(len(pois)), strict=True))
            new.sort(key=lambda row: pois[point[row]].tolist())
        born = [self._give_column(row) for row in new]
        if replaced:
            self._keep(~np.isin(self.id, replaced))
        return born

    def _reacquire(self, rows: np.ndarray) -> list[int]:
        """Give new tracks ``rows`` the column of a lost or coasting track they continue.

        A candidate is a dead track remembered in :attr:`lost`, or a confirmed
        track coasting now. A new track continues it when its distance to
        each of the candidate's rigid partners measured now is what it was,
        within three spreads plus
        ``rigid_tolerance_mm``; it lies inside a coasting candidate's gate, or
        no farther from where a dead one was last seen than ``max_speed_mm_s``
        allows; none of its blobs is a merged one (``merge_ratio`` times the
        candidate's usual area); and, with a single partner to check, its
        point was seen by three cameras or more or lies within ``gate_mm`` of
        the prediction of a candidate coasting for no longer than ``hold_s``
        (with no partner, only the latter will do). Ties are broken by one
        assignment over all new tracks and candidates, and a continuation is
        made once the same pair has won ``reid_frames`` frames in a row.
        Returns the ids of the coasting tracks continued (to be removed).
        """
        if self.lost:
            lost = self._lost_arrays()
            owner = np.asarray(self._owner)[lost["column"]]
            alive = ((self.frame - lost["frame"]) * self.dt <= self.p.forget_s) & (owner < 0)
            if not alive.all():
                self.lost = [self.lost[i] for i in np.flatnonzero(alive).tolist()]
                self._packed = None
        if self.recycle and len(self._alias_at) > ALIASES_KEPT:
            self._forget_aliases()
        if len(rows) == 0:
            self._streak = {}
            return []
        coasting = np.flatnonzero(self.confirmed & (self.age >= 2) & (self.column >= 0))
        records: list[_Lost] = []
        lost_rows = np.empty(0, np.int64)
        if self.lost:  # only those some new track could have reached are worth a closer look
            lost = self._lost_arrays()
            gap = np.linalg.norm(lost["position"][:, None, :] - self.x[rows][None], axis=2)
            lost_rows = np.flatnonzero((gap <= lost["reach"][:, None]).any(axis=1))
            records = [self.lost[i] for i in lost_rows.tolist()]
        near_rows = np.empty(0, np.int64)
        candidates = None
        if len(coasting) and len(self._predicted) == len(self.id):
            # Only coasting tracks some new track is near are worth a closer look: where
            # it is predicted (held still after hold_s), or where its velocity has taken it.
            rigid, mean, spread = self.rigidity()
            near_rows, *packed = kernels.coasting_candidates(
                coasting, rows, self.x, self.v, self.age, self._predicted, self._gate,
                self.area, self.dt, self.unit, rigid, mean, spread, N_PARTNERS)
            if len(near_rows):
                candidates = dict(zip(("partners", "distance", "spread", "area", "position",
                                       "predicted", "gate"), packed, strict=True))
                candidates["coasting"] = np.ones(len(near_rows), bool)
        # Records: the lost ones near, then the coasting ones near.
        columns = [record.column for record in records] + self.column[near_rows].tolist()
        if not columns:
            self._streak = {}
            return []
        # Partners seen now are where they were measured; missed for a frame or two, where
        # they are predicted to be.
        where_now = self.x.copy()
        recent = (self.age > 0) & (self.age <= 2)
        if len(self._predicted) == len(self.id):
            where_now[recent] = self._predicted[recent]
        else:
            recent[:] = False
        new, old, score = self._continuations(rows, lost_rows, candidates, where_now, recent)
        if len(new) == 0:
            self._streak = {}
            return []
        r, c = gated_assignment(new, old, score, np.full(len(rows), np.inf), len(rows),
                         len(columns))
        # A continuation must hold for reid_frames frames in a row: a marker passing by
        # where a lost one should be fits once, by chance; the lost one keeps fitting.
        streak = {}
        for i, j in zip(r.tolist(), c.tolist(), strict=True):
            key = (int(self.id[rows[i]]), columns[j])
            streak[key] = self._streak.get(key, 0) + 1
        self._streak = streak
        keep = [n >= self.p.reid_frames and bool(self.confirmed[rows[i]]) for i, n in (
            (i, streak[(int(self.id[rows[i]]), columns[j])])
            for i, j in zip(r.tolist(), c.tolist(), strict=True))]
        r, c = r[np.array(keep, bool)], c[np.array(keep, bool)]
        n_lost = len(records)
        chosen = [(int(rows[i]),
                   records[j] if j < n_lost else self._record(int(near_rows[j - n_lost])))
                  for i, j in zip(r.tolist(), c.tolist(), strict=True)]
        replaced = []
        for row, record in chosen:
            old = self._owner[record.column]
            if old >= 0:
                replaced.append(old)
            self._set_column(row, record.column)
            self._restore_pairs(row, record)
            # Records that name the old track as a partner now mean the new one.
            self._alias[record.track] = int(self.id[row])
            self._alias_table = None
            if self.recycle:
                self._alias_at[record.track] = self.frame
        taken = {columns[j] for j in c.tolist()}
        if taken:
            self.lost = [lost for lost in self.lost if lost.column not in taken]
            self._packed = None
        return replaced

    def _lost_arrays(self) -> dict[str, np.ndarray]:
        """:attr:`lost` packed as arrays (rebuilt when the list changes): partner ids
        (L, N_PARTNERS) (-1 pads), distance, spread, area (L, C), position (L, 3), frame,
        column, reach (L,) units (how far each may have moved by now)."""
        if self._packed is None:
            self._packed = _pack(self.lost, self.area.shape[1], N_PARTNERS)
        packed = self._packed
        packed["reach"] = (self.p.max_speed_mm_s * self.dt * (self.frame - packed["frame"])
                           + self.p.gate_mm) * self.unit
        return packed

    def _continuations(self, rows: np.ndarray, lost_rows: np.ndarray,
                       coasting: dict[str, np.ndarray] | None, where_now: np.ndarray,
                       recent: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The lost records ``lost_rows`` of :attr:`lost` and the coasting tracks after them
        (packed as :func:`_pack` does, with partner rows rather than ids, or None), for
        :func:`~.tracks3d_kernels.continuation_pairs`: its answer (indices into ``rows``
        and the records, scores)."""
        parts = []
        if len(lost_rows):
            lost = self._lost_arrays()
            part = {k: lost[k][lost_rows] for k in _PACKED}
            part["partners"] = self._rows(part["partners"].ravel()).reshape(
                len(lost_rows), N_PARTNERS)
            part["reach"] = lost["reach"][lost_rows]
            parts.append(part)
        if coasting is not None:
            parts.append(dict(coasting, reach=coasting["gate"]))
        packed = parts[0] if len(parts) == 1 else {
            k: np.concatenate([parts[0][k], parts[1][k]]) for k in _PACKED}
        usable = ((self.age == 0) | recent) & self.confirmed
        return kernels.continuation_pairs(
            np.ascontiguousarray(self.x[rows]), np.ascontiguousarray(self.area[rows]),
            self.seen_by[rows], packed["partners"], packed["distance"], packed["spread"],
            packed["area"], packed["position"], packed["reach"], packed["predicted"],
            packed["coasting"], where_now, usable, self.p.merge_ratio,
            self.p.rigid_tolerance_mm * self.unit, self.p.gate_mm * self.unit)

    def _record(self, row: int) -> _Lost:
        """A track's column, last position and rigid partners, as :attr:`lost` keeps them."""
        partners, distance, spread = self._partners(row)
        pairs = np.stack([m[:, row, partners] for m in (self.n_pair, self.sum_d, self.sum_d2)])
        return _Lost(int(self.column[row]), self.frame - int(self.age[row]), self.x[row].copy(),
                     self.id[partners], self.offset[row, partners], distance, spread, pairs,
                     self._block, self.area[row].copy(), int(self.id[row]))

    def _restore_pairs(self, row: int, record: _Lost) -> None:
        """Add a continued track's partner statistics to the track continuing it (the frames
        each was seen in), those of its blocks still kept."""
        self._rigidity = None
        partner_rows = self._rows(record.partners)
        ok = np.flatnonzero(partner_rows >= 0)
        rows = partner_rows[ok]
        shift = self._block - record.block
        for matrix, sums in zip((self.n_pair, self.sum_d, self.sum_d2), record.pairs,
                                strict=True):
            for block in range(shift, 2):
                matrix[block - shift, row, rows] += sums[block, ok]
                matrix[block - shift, rows, row] += sums[block, ok]

    def _update_pairs(self) -> None:
        """Accumulate the distance of every pair of confirmed tracks seen this frame (into a
        new block when this frame begins one)."""
        block = (self.first_frame + self.frame) // self.window
        if block != self._block:
            self._rigidity = None
            for matrix in (self.n_pair, self.sum_d, self.sum_d2):
                matrix[0] = matrix[1] if block == self._block + 1 else 0.0
                matrix[1] = 0.0
            self._block = block
        if kernels.accumulate_pairs(self.age, self.confirmed, self.x, self.n_pair, self.sum_d,
                                    self.sum_d2):
            self._rigidity = None

    # --- output -----------------------------------------------------------------------------

    def positions(self, points: Points3D, frame: TrackFrame) -> np.ndarray:
        """(n_columns,) row of ``points`` in each output column this frame, -1 when none."""
        out = np.full(len(self.columns), -1, np.int64)
        ok = frame.column >= 0
        out[frame.column[ok]] = np.flatnonzero(ok)
        return out


def _evidence(n_cameras: np.ndarray) -> np.ndarray:
    return np.minimum(np.asarray(n_cameras, np.int64) - 1, 3)


def _pack(records: list[_Lost], n_cameras: int, n_partners: int) -> dict[str, np.ndarray]:
    """Records as arrays, one row each (see :meth:`Tracks3D._lost_arrays`); coasting ones
    also with their two predictions (L, 2, 3) and gate (L,)."""
    L = len(records)
    out = {
        "partners": np.full((L, n_partners), -1, np.int64),
        "distance": np.zeros((L, n_partners)),
        "spread": np.zeros((L, n_partners)),
        "area": np.full((L, n_cameras), np.nan),
        "position": np.zeros((L, 3)),
        "predicted": np.zeros((L, 2, 3)),
        "gate": np.zeros(L),
        "coasting": np.zeros(L, bool),
        "frame": np.zeros(L, np.int64),
        "column": np.zeros(L, np.int64),
    }
    for j, rec in enumerate(records):
        k = len(rec.partners)
        out["partners"][j, :k] = rec.partners
        out["distance"][j, :k], out["spread"][j, :k] = rec.distance, rec.spread
        out["area"][j] = rec.area
        out["position"][j] = rec.position
        out["frame"][j], out["column"][j] = rec.frame, rec.column
        if rec.predicted is not None:
            out["coasting"][j] = True
            out["predicted"][j] = rec.predicted
            out["gate"][j] = rec.gate
    return out
