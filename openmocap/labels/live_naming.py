"""Names that stick, live: :class:`OnlineNamer` gives returning tracks their names as
frames come (the application, ``openmocap capture``), by the tests of
:mod:`~openmocap.labels.fit`."""

from __future__ import annotations

import numpy as np

from openmocap.labels.fit import Expectation, candidate_scores, choose
from openmocap.labels.model import MarkerModel
from openmocap.labels.names import UNNAMED
from openmocap.labels.naming import LASTING_S, SAMPLE_FRAMES
from openmocap.labels.recover import match_expectation

RECOVER_S = 1.0
"""Seconds between two tries at naming from nothing (:meth:`OnlineNamer._recover`; one
costs tens of milliseconds)."""
DOUBT_FRAMES = 10
"""Frames running a named marker must misfit most of its rigid partners (two or more) for
its name to be taken off it (:meth:`OnlineNamer._doubt`): the track took another marker."""
STUCK_FRACTION = 0.25
"""Fewer of the labels in view than this (or than 3) and the namer is stuck: nothing to
name the others by."""


class OnlineNamer:
    """Re-identification while a take runs: unnamed columns take a model name once they fit.

    Each frame (:meth:`step`) it is given every output column's position; it keeps a window
    of the named markers' positions (every ``every``-th frame, the last ``window``) to learn
    the take's distances from, as :func:`name_table` does, over a ``prior`` model if any,
    and for each unnamed column seen, its last ``SAMPLE_FRAMES`` samples beside the named
    markers of the same frames. A column whose samples fit one free name (:func:`choose`)
    is returned to be named.
    """

    def __init__(self, names: list[str], prior: MarkerModel | None = None, *,
                 every: int = 5, window: int = 200, refresh: int = 100,
                 rate: float = 100.0) -> None:
        self.names = list(names)
        if prior is not None:
            self.names += [n for n in prior.names if n not in self.names]
        self.index = {n: k for k, n in enumerate(self.names)}
        self.prior = None if prior is None else prior.reindexed(self.names)
        K = len(self.names)
        self.history = np.full((window, K, 3), np.nan)
        self.every, self.refresh = every, refresh
        self.frame = 0
        self.kept = 0
        self.expect: Expectation | None = None
        self.samples: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray]]] = {}
        self.age: dict[tuple[int, int], int] = {}
        self.lasting = max(1, round(LASTING_S * rate))
        self._is_label = np.array([not UNNAMED.fullmatch(n) for n in self.names], bool)
        # Per output column (columns only ever grow): its name's index here (-1: not a
        # name yet), whether the tracker made it up (M###), the frames it was seen.
        self._col_k = np.empty(0, np.int64)
        self._col_unnamed = np.empty(0, bool)
        self._lived = np.empty(0, np.int64)
        self.recover_every = max(1, round(RECOVER_S * rate))
        self._strikes = np.zeros(len(self.names), np.int64)
        self.doubted: list[int] = []
        """The columns whose name :meth:`step` found wrong this frame (to unname)."""
        self._tried = -self.recover_every  # the frame of the last try at naming from nothing
        self._pairs_of: Expectation | None = None
        self._pairs: tuple[np.ndarray, ...] = ()

    def _see_columns(self, columns: list[str]) -> None:
        """Take in the columns created since the last frame."""
        old = len(self._col_k)
        if len(columns) == old:
            return
        fresh = columns[old:]
        self._col_k = np.concatenate([self._col_k, [self.index.get(c, -1) for c in fresh]]
                                     ).astype(np.int64)
        self._col_unnamed = np.concatenate([self._col_unnamed,
                                            [bool(UNNAMED.fullmatch(c)) for c in fresh]])
        self._lived = np.concatenate([self._lived, np.zeros(len(fresh), np.int64)])

    def _add_names(self, new: list[str]) -> None:
        """Names from now on: their rows in the window, the prior and the expectation."""
        self.names += new
        self.index = {n: k for k, n in enumerate(self.names)}
        pad = np.full(self.history.shape[:1] + (len(new), 3), np.nan)
        self.history = np.concatenate([self.history, pad], axis=1)
        if self.prior is not None:
            self.prior = self.prior.reindexed(self.names)
        self._is_label = np.array([not UNNAMED.fullmatch(n) for n in self.names], bool)
        self._strikes = np.concatenate([self._strikes, np.zeros(len(new), np.int64)])
        self.expect = None
        self.samples.clear()

    def step(self, columns: list[str], xyz: np.ndarray, waiting: np.ndarray | None = None,
             waiting_xyz: np.ndarray | None = None) -> tuple[dict[int, str], dict[int, str]]:
        """Columns ``columns`` at ``xyz`` (n, 3) mm this frame (NaN: not seen), and the tracks
        ``waiting`` (w,) for a column at ``waiting_xyz`` (w, 3) mm: which unnamed columns
        (column -> name) and which waiting tracks (track id -> name) to name now."""
        seen = np.isfinite(xyz).all(axis=1)
        self._see_columns(columns)
        # A label given while running (a click) is a name from now on; so is an unnamed
        # column once it has lived ``LASTING_S``: a marker outside the labels, whose track
        # should take its column back after an occlusion as a labelled one does.
        outside = self._col_k < 0
        self._lived += seen & outside & self._col_unnamed
        new = np.flatnonzero(outside & (~self._col_unnamed | (self._lived >= self.lasting)))
        if len(new):
            self._add_names([columns[c] for c in new.tolist()])
            self._col_k[new] = np.arange(len(self.names) - len(new), len(self.names))
        K = len(self.names)
        model_k = self._col_k
        is_label = self._is_label
        named_cols = np.flatnonzero(model_k >= 0)
        Y = np.full((K, 3), np.nan)
        Y[model_k[named_cols]] = xyz[named_cols]
        if self.frame % self.every == 0:
            self.history[self.kept % len(self.history)] = Y
            self.kept += 1
        if self.expect is None or self.frame % self.refresh == 0:
            self.expect = Expectation.of_table(self.history[:min(self.kept, len(self.history))],
                                               self.prior)
        self.frame += 1
        taken = np.isfinite(Y).all(axis=1)
        self.doubted = self._doubt(Y, taken, model_k)
        out: dict[int, str] = {}
        tracks: dict[int, str] = {}
        keys = [(0, c, xyz[c]) for c in np.flatnonzero(seen & self._col_unnamed).tolist()]
        if waiting is not None and waiting_xyz is not None:
            keys += [(1, int(t), waiting_xyz[i]) for i, t in enumerate(np.asarray(waiting))]
        alive = set()
        tellable = self.expect.candidate.any(axis=1)
        if self._stuck(taken, len(keys)):
            self._recover(keys, taken, out, tracks)
        for kind, c, point in keys:
            if (tracks if kind else out).get(c) is not None:
                continue
            alive.add((kind, c))
            buf = self.samples.setdefault((kind, c), [])
            buf.append((np.array(point, np.float64), Y))
            self.age[(kind, c)] = age = self.age.get((kind, c), 0) + 1
            if len(buf) > SAMPLE_FRAMES:
                del buf[0]
            # Tested at 3, 6, 12, 24 samples, then every SAMPLE_FRAMES / 2: a track that
            # fits no name costs little however long it runs.
            if not (age in (3, 6, 12, 24) or (age > 24 and age % (SAMPLE_FRAMES // 2) == 0)):
                continue
            x = np.array([b[0] for b in buf])
            named = np.array([b[1] for b in buf])
            free = ~taken & ~(np.isfinite(named).all(axis=2).any(axis=0)) & tellable
            if kind == 0:  # an unnamed column may take a label, not another column's name
                free &= is_label
            cand = np.flatnonzero(free)  # the names no track has now: usually a few
            if len(cand) == 0:
                continue
            sub = self.expect.rows(cand)
            fit, total, outside, turned, steady = candidate_scores(x, named, sub)
            k = choose(fit, total, outside, turned, steady, sub, len(buf))
            if k >= 0:
                a = int(cand[k])
                (tracks if kind else out)[c] = self.names[a]
                taken[a] = True
        for key in [key for key in self.samples if key not in alive]:
            del self.samples[key]  # a run's samples: gone with it
            self.age.pop(key, None)
        return out, tracks

    def _stuck(self, taken: np.ndarray, waiting: int) -> bool:
        """Too few named markers in view to name the others by, and enough waiting, and
        no try in the last ``RECOVER_S``."""
        labels = int(self._is_label.sum())
        if waiting < 4 or labels < 4 or self.frame - self._tried < self.recover_every:
            return False
        return int((taken & self._is_label).sum()) < max(3, STUCK_FRACTION * labels)

    def _recover(self, keys: list, taken: np.ndarray, out: dict[int, str],
                 tracks: dict[int, str]) -> None:
        """Name what the marker set's distances alone tell (:func:`match_expectation`)."""
        self._tried = self.frame
        free = np.flatnonzero(~taken & self._is_label)
        xyz = np.array([point for _, _, point in keys], np.float64)
        found = match_expectation(xyz, self.expect, free)
        for (kind, c, _), k in zip(keys, found.tolist(), strict=True):
            if k >= 0:
                (tracks if kind else out)[c] = self.names[int(free[k])]
                taken[free[k]] = True

    def _doubt(self, Y: np.ndarray, seen: np.ndarray, model_k: np.ndarray) -> list[int]:
        """The columns of the labels (at ``Y`` (K, 3) mm, ``seen``) that have misfit most of
        their confirmed rigid partners in view, two or more, for ``DOUBT_FRAMES`` frames
        running: their tracks have taken another marker (a merged blob that parted the wrong
        way). A misfit partner of many that fit is the partner's fault, not this one's."""
        if self.expect is None:
            return []
        if self._pairs_of is not self.expect:  # the confirmed pairs, (a, b) and (b, a)
            a, b = np.nonzero(self.expect.confirmed)
            self._pairs = (a, b, self.expect.mean[a, b], self.expect.tol[a, b])
            self._pairs_of = self.expect
        a, b, mean, tol = self._pairs
        both = seen[a] & seen[b]
        a, b, mean, tol = a[both], b[both], mean[both], tol[both]
        bad = np.abs(np.linalg.norm(Y[a] - Y[b], axis=1) - mean) > tol
        K = len(Y)
        n_bad = np.bincount(a[bad], minlength=K)
        wrong = self._is_label & (n_bad >= 2) & (n_bad > np.bincount(a[~bad], minlength=K))
        self._strikes = np.where(wrong, self._strikes + 1, 0)
        doubted = np.flatnonzero(self._strikes >= DOUBT_FRAMES)
        if not len(doubted):
            return []
        self._strikes[doubted] = 0
        return np.flatnonzero(np.isin(model_k, doubted)).tolist()
