"""The reconstructor for unlabelled POIs: correspondence, 3D tracking and naming.

:class:`TrackingReconstructor` needs no 2D tracker: each frame it predicts
its tracks (:mod:`~openmocap.tracking.tracks3d`), finds the frame's 3D
points from every camera's POIs with those predictions as priors
(:mod:`~openmocap.reconstruction.correspondence`), assigns the points to
the tracks and writes one column per track.

Labels meet 3D here: a POI that carries a label (``view.pois.labels``,
set from a ``labels.toml`` click in one camera at the first frame, or by
the GUI at any frame) names the track whose point used that POI; the
other cameras need no click. A clicked POI that no point uses yet (its
marker is seen by one camera only) is followed in its camera, while
nothing else comes near it, until a track's point uses it.

Names stick: once anything is labelled (or a ``marker_model`` is given), an
:class:`~openmocap.labels.live_naming.OnlineNamer` tests every unnamed track against the
marker set each frame and gives it the label it fits -- a marker back from an occlusion
takes its name again, live. A marker-set template names the tracks afterwards
(``process --template``, :func:`~openmocap.labels.template.label_table`); ``process``
names them again over the whole take (:func:`~openmocap.labels.naming.name_table`), and
with ``keep_tentative`` the points of tracks not yet confirmed are kept so that
:meth:`TrackingReconstructor.backfill` can write them into the columns their tracks
got afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openmocap.calibration.camera import Calibration
from openmocap.errors import InputError
from openmocap.labels.labels_file import bind_labels
from openmocap.labels.names import is_unnamed
from openmocap.reconstruction.base import Reconstructor, RunContext
from openmocap.reconstruction.correspondence import Correspondence, Points3D
from openmocap.settings import ReconstructionSettings, TracksSettings
from openmocap.tracking.tracks3d import TrackFrame, Tracks3D
from openmocap.tracking.tracks3d_kernels import scatter_columns
from openmocap.types import MM_PER_UNIT, CameraView, Markers3D

CHECK_FRAMES = 30
MIN_MATCHED = 0.25
"""Of the POIs of the first ``CHECK_FRAMES`` frames (when there are at least four a camera),
at least this fraction must be used by 3D points, else the calibration is refused."""
FOLLOW_PX = 3.0
"""A clicked POI that no point uses yet is followed from frame to frame while the nearest POI
to where it is going (its last step repeated) is within this plus half a step, the next
nearest is 2.5 times as far and this much farther, and its blob does not grow (merge). It
may miss ``PENDING_MISSES`` frames in a row (it is looked for where its steps take it). Each
camera that clicked the label follows its own POI."""
PENDING_MISSES = 5
HOLD_S = 0.1
"""With a marker set to name by, a new track waits this long for its name before it is
written as an ``M###`` column of its own."""


@dataclass
class _Pending:
    """A label clicked on a POI that no 3D point uses yet, followed in its camera."""

    name: str
    camera: int
    xy: np.ndarray
    velocity: np.ndarray
    frames_left: int
    area: float
    missed: int = 0


class TrackingReconstructor(Reconstructor):
    """Reconstructs and tracks markers from POIs alone (``reconstruction.mode = "tracks"``).

    Call :meth:`start` before the first frame (the core does); without it
    the rate is taken to be 100 Hz and nothing is labelled.
    """

    name = "tracks"

    def __init__(
        self, calibration: Calibration, settings: ReconstructionSettings | None = None
    ) -> None:
        super().__init__(calibration, settings)
        s = self.settings
        self.mm_per_unit = MM_PER_UNIT.get(calibration.units, 1.0)
        self.correspondence = Correspondence(
            calibration,
            epipolar_px=s.epipolar_px,
            reprojection_px=s.max_residual_px,
            min_cameras=s.min_cameras,
            two_camera_px=s.two_camera_px,
            mm_per_unit=self.mm_per_unit,
        )
        self.tracks: Tracks3D | None = None
        self.parameters = TracksSettings()
        self.rate: float | None = None
        self.clicks: dict[str, dict[str, tuple[float, float]]] = {}
        self.bind_px = 8.0
        self.pending: list[_Pending] = []
        self._camera_index = {c.name: i for i, c in enumerate(calibration.cameras)}
        self._first_time: float | None = None
        self.frames = 0
        self.pois_seen = 0
        self.pois_used = 0
        """POIs of the first ``CHECK_FRAMES`` frames, and how many a 3D point used."""
        self.calibration_source = "calibration"
        self.marker_model = None
        """A :class:`~openmocap.labels.model.MarkerModel` to name tracks by (set before
        :meth:`start`); without one, the labels' own distances are learned as it runs."""
        self.namer = None
        self.name_online = True
        """Name tracks from the marker set as frames come (live). ``process`` turns it off:
        it names the whole take afterwards, better, and a time chunk must track as the
        whole take does."""
        self.keep_tentative = False
        """Keep each frame's points and tracks for :meth:`backfill` (offline only: it grows
        with the take)."""
        self._log: list[tuple] = []
        self._columns_seen = 0  # of tracks.columns, looked at for a label (a namer to start)
        self._last_index: int | None = None  # the last frame's take index

    def start(self, context: RunContext) -> None:
        """The frame rate, the tracker's parameters (``settings.tracks``), the label columns
        (in order), the first frame's clicks and how far from a click its POI may be (the
        2D tracking gate at the image size), the calibration's file name (for the error a
        calibration that does not fit gives), the take's index of the first frame to come,
        the marker model and whether to name online (see :class:`RunContext`)."""
        super().start(context)
        self.name_online = context.name_online
        self.keep_tentative = context.keep_tentative
        if context.marker_model is not None:
            self.marker_model = context.marker_model
        names = list(context.names)
        self.rate = float(context.rate)
        self.calibration_source = context.calibration_source
        self.parameters = context.settings.tracks
        self.tracks = Tracks3D(1.0 / self.rate, self.parameters, self.mm_per_unit,
                               context.first_frame)
        self.tracks.recycle = self.name_online  # live: the columns stay bounded
        self.tracks.reserve(names)
        self.clicks = dict(context.labels)
        self.bind_px = context.settings.tracking.gate_px(*context.image_size)
        self.merge_ratio = self.parameters.merge_ratio
        self.namer = None
        self._log = []
        self._columns_seen = 0
        self._last_index = None
        if self.name_online and (names or self.marker_model is not None):
            self._start_namer(names)

    @property
    def names(self) -> list[str]:
        return [] if self.tracks is None else list(self.tracks.columns)

    def reconstruct(self, views: list[CameraView]) -> Markers3D:
        if len(views) != self.correspondence.n_cameras:
            raise ValueError(f"expected {self.correspondence.n_cameras} views, got {len(views)}")
        if self.tracks is None:
            self._start_from(views)
        tracks = self.tracks
        assert tracks is not None
        index = views[0].index if views else None
        if index is not None and self._last_index is not None and index > self._last_index + 1:
            tracks.skip(index - self._last_index - 1)  # frames a live pipeline skipped
        self._last_index = index
        if self.frames == 0 and self.clicks:
            self._bind_clicks(views)
        priors, gates = tracks.predict()
        points = self.correspondence.find(
            [v.pois.xy for v in views], [v.pois.area for v in views], priors, gates,
            tracks.area if tracks.area.shape[0] == len(priors) else None,
            self.parameters.merge_ratio,
        )
        track_ids = tracks.associate(points, points.area)
        self._apply_labels(views, points, track_ids)
        frame = tracks.commit(points, track_ids)
        if self.keep_tentative:
            self._log.append((self.frames, frame.track.copy(), frame.column.copy(),
                              np.array(points.xyz, np.float64), np.array(points.residual),
                              np.asarray(points.pois) >= 0))
        self.frames += 1
        if self.frames <= CHECK_FRAMES:
            self._check_fit(views, points)
        markers = self._markers(points, frame)
        if self.namer is None and self.name_online and len(tracks.columns) > self._columns_seen:
            fresh = tracks.columns[self._columns_seen:]
            self._columns_seen = len(tracks.columns)
            if any(not is_unnamed(c) for c in fresh):  # a label given while running
                self._start_namer([])
        if self.namer is not None:
            self._rename(markers, frame, points)
        return markers

    def _start_namer(self, names: list[str]) -> None:
        """Name tracks live from now on; new tracks wait ``HOLD_S`` for a name."""
        from openmocap.labels.live_naming import OnlineNamer

        rate = self.rate or 100.0
        self.namer = OnlineNamer(names, self.marker_model, rate=rate)
        assert self.tracks is not None
        self.tracks.hold = round(HOLD_S * rate)

    def _rename(self, markers: Markers3D, frame: TrackFrame, points: Points3D) -> None:
        """Give unnamed tracks the labels the namer finds they fit (from the next frame)."""
        tracks = self.tracks
        assert tracks is not None and self.namer is not None
        wait = np.flatnonzero((frame.column < 0) & (frame.track >= 0))
        rows = tracks.rows(frame.track[wait])
        ok = rows >= 0
        wait, rows = wait[ok], rows[ok]
        wait = wait[tracks.confirmed[rows]]  # confirmed, waiting for a column
        found, waiting = self.namer.step(
            markers.names, markers.xyz * self.mm_per_unit, frame.track[wait],
            np.asarray(points.xyz, np.float64)[wait] * self.mm_per_unit)
        if self.namer.doubted:
            tracks.unlabel(frame.track[np.isin(frame.column, self.namer.doubted)
                                       & (frame.track >= 0)])
        ids, names = [], []
        for column, name in found.items():
            point = np.flatnonzero(frame.column == column)
            if len(point) and frame.track[point[0]] >= 0:
                ids.append(int(frame.track[point[0]]))
                names.append(name)
        for track, name in waiting.items():
            ids.append(track)
            names.append(name)
        if ids:
            tracks.label(np.array(ids, np.int64), names)

    def tentative(self) -> tuple[np.ndarray, ...]:
        """The points of tracks before they had a column (a new track's first frames, a
        returning marker's while it was being recognised), with the column each track got
        afterwards: (frames (k,) from the run's first, columns (k,), positions (k, 3),
        residuals (k,), cameras (k, C) bool, and the frame (k,) each track got its column).
        Needs ``keep_tentative``."""
        empty = (np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, 3)), np.empty(0),
                 np.empty((0, self.correspondence.n_cameras), bool), np.empty(0, np.int64))
        if not self._log:
            return empty
        frames = np.concatenate([np.full(len(entry[1]), entry[0]) for entry in self._log])
        track, column, points, res, seen = (
            np.concatenate([entry[k] for entry in self._log]) for k in range(1, 6))
        named = (column >= 0) & (track >= 0)
        ids, first = np.unique(track[named], return_index=True)
        col_of = column[named][first]
        wait = np.flatnonzero((column < 0) & (track >= 0))
        if len(ids) == 0 or len(wait) == 0:
            return empty
        pos = np.minimum(np.searchsorted(ids, track[wait]), len(ids) - 1)
        hit = ids[pos] == track[wait]
        src = wait[hit]
        return (frames[src], col_of[pos[hit]], points.reshape(-1, 3)[src], res[src],
                seen.reshape(len(track), -1)[src], frames[named][first][pos[hit]])

    def backfill(self, xyz: np.ndarray, residual: np.ndarray,
                 cameras: np.ndarray | None = None) -> int:
        """Write :meth:`tentative` into the run's table where its columns have no sample:
        ``xyz`` (F, n, 3), ``residual`` (F, n) and ``cameras`` (F, n, C), in place; the
        samples written."""
        f, c, points, res, seen, _ = self.tentative()
        ok = (f < len(xyz)) & (c < xyz.shape[1])
        f, c, points, res, seen = f[ok], c[ok], points[ok], res[ok], seen[ok]
        empty = ~np.isfinite(xyz[f, c]).all(axis=1)
        f, c = f[empty], c[empty]
        xyz[f, c] = points[empty]
        residual[f, c] = res[empty]
        if cameras is not None and seen.shape[1] == cameras.shape[2]:
            cameras[f, c] = seen[empty]
        return int(len(f))

    def _check_fit(self, views: list[CameraView], points: Points3D) -> None:
        """Refuse a calibration that does not fit the take: after ``CHECK_FRAMES`` frames
        with markers in view, too few POIs agree across cameras."""
        self.pois_seen += sum(len(v.pois) for v in views)
        self.pois_used += int((points.pois >= 0).sum())
        if self.frames < CHECK_FRAMES or len(views) < 2:  # one camera matches nothing
            return
        per_camera = self.pois_seen / (CHECK_FRAMES * len(views))
        fraction = self.pois_used / max(self.pois_seen, 1)
        if per_camera >= 4 and fraction < MIN_MATCHED:
            raise InputError(self.calibration_source, (
                f"does not fit the take: only {fraction:.0%} of the POIs of its first "
                f"{CHECK_FRAMES} frames agree across cameras within "
                f"{self.correspondence.reprojection_px:g} px (is it another rig's "
                "calibration?)"))

    def _start_from(self, views: list[CameraView]) -> None:
        """No :meth:`start`: a take's default rate (SPEC section 1), nothing labelled."""
        self.start(RunContext(100.0, name_online=self.name_online,
                              keep_tentative=self.keep_tentative))

    # --- labels -----------------------------------------------------------------------------

    def _bind_clicks(self, views: list[CameraView]) -> None:
        for view in views:
            clicks = self.clicks.get(view.camera)
            if not clicks:
                continue
            bound = bind_labels(clicks, view.pois.xy, self.bind_px)
            for name, row in bound.items():
                view.pois.labels[row] = name

    def _apply_labels(self, views: list[CameraView], points: Points3D, track_ids: np.ndarray
                      ) -> None:
        """Name tracks from labelled POIs; follow labelled POIs no point uses yet."""
        tracks = self.tracks
        assert tracks is not None
        if not self.pending and not any(np.count_nonzero(v.pois.labels) for v in views):
            return
        labelled = [np.flatnonzero(v.pois.labels != "") if len(v.pois) else np.empty(0, int)
                    for v in views]
        names: dict[int, dict[str, int]] = {}
        for c, rows in enumerate(labelled):
            if len(rows) == 0:
                continue
            users = _users(points.pois[:, c], len(views[c].pois))
            for row in rows.tolist():
                name = str(views[c].pois.labels[row])
                k = users[row]
                if k >= 0 and track_ids[k] >= 0:
                    votes = names.setdefault(int(track_ids[k]), {})
                    votes[name] = votes.get(name, 0) + 1
                elif not any(p.name == name and p.camera == c for p in self.pending):
                    self.pending.append(_Pending(name, c, views[c].pois.xy[row].copy(),
                                                 np.zeros(2), round(self.rate or 100.0),
                                                 float(views[c].pois.area[row])))
        self._follow_pending(views, points, track_ids, names)
        if names:
            ids = list(names)
            chosen = [max(votes, key=lambda n: (votes[n], -list(votes).index(n)))
                      for votes in names.values()]
            bound = set(chosen)
            self.pending = [p for p in self.pending if p.name not in bound]
            tracks.label(np.array(ids), chosen)

    def _follow_pending(self, views: list[CameraView], points: Points3D, track_ids: np.ndarray,
                        names: dict[int, dict[str, int]]) -> None:
        keep = []
        for p in self.pending:
            p.frames_left -= 1
            xy = views[p.camera].pois.xy
            guess = p.xy + p.velocity * (p.missed + 1)
            step = float(np.hypot(*p.velocity))
            gate = FOLLOW_PX + 0.5 * step
            row = -1
            if len(xy):
                d = np.linalg.norm(xy - guess, axis=1)
                order = np.argsort(d)
                near = d[order[0]]
                second = d[order[1]] if len(d) > 1 else np.inf
                row = int(order[0])
                area = float(views[p.camera].pois.area[row])
                unique = near <= gate and second > max(2.5 * near, FOLLOW_PX + near)
                if not unique or area > self.merge_ratio * p.area:
                    row = -1
            if row < 0:
                # Lost, merged or crowded: wait a few frames where it is going, then give up.
                p.missed += 1
                if p.missed <= PENDING_MISSES and p.frames_left > 0:
                    keep.append(p)
                continue
            p.velocity = (xy[row] - p.xy) / (p.missed + 1)
            p.xy = xy[row].copy()
            p.missed = 0
            users = _users(points.pois[:, p.camera], len(xy))
            k = users[row]
            if k >= 0 and track_ids[k] >= 0:
                held = self._label_of(int(track_ids[k]))
                if held is None or held == p.name:
                    names.setdefault(int(track_ids[k]), {})[p.name] = 1
                    continue
                # That point is another labelled marker's: the POI followed is now its (two
                # markers close in this camera), not the label's to take.
            if p.frames_left > 0:
                keep.append(p)
        self.pending = keep

    def _label_of(self, track_id: int) -> str | None:
        """The label whose column track ``track_id`` writes, if it writes one."""
        tracks = self.tracks
        row = int(tracks.rows(np.array([track_id]))[0])
        column = int(tracks.column[row]) if row >= 0 else -1
        if column < 0:
            return None
        name = tracks.columns[column]
        return name if any(name in table for table in self.clicks.values()) else None

    # --- output -----------------------------------------------------------------------------

    def _markers(self, points: Points3D, frame: TrackFrame) -> Markers3D:
        tracks = self.tracks
        assert tracks is not None
        if len(points) == 0:
            n = len(tracks.columns)
            return Markers3D(list(tracks.columns), np.full((n, 3), np.nan), np.full(n, np.nan),
                             np.zeros((n, self.correspondence.n_cameras), bool))
        xyz, residual, cameras = scatter_columns(
            frame.column, np.ascontiguousarray(points.xyz, np.float64),
            np.ascontiguousarray(points.residual, np.float64),
            np.ascontiguousarray(points.pois, np.int64), len(tracks.columns))
        return Markers3D(list(tracks.columns), xyz, residual, cameras)


def _users(pois_of_camera: np.ndarray, n: int) -> np.ndarray:
    """(n,) the point using each POI of one camera, -1 for none."""
    users = np.full(n, -1, np.int64)
    k = np.flatnonzero(pois_of_camera >= 0)
    users[pois_of_camera[k]] = k
    return users
