"""Does a track fit a name? The tests behind re-identification
(:mod:`~openmocap.labels.naming`, :mod:`~openmocap.labels.live_naming`).

Markers on one body segment keep their distances whatever the pose. An
:class:`Expectation` holds what the named markers have shown of each pair's distance
(robust statistics: a few wrong samples do not move them) and which pairs are rigid --
*candidates* (their distance held whenever seen) and *confirmed* ones (it held while the
pose changed); :func:`candidate_scores` measures, partner by partner, how a track's
distances fit each candidate name, and :func:`choose` takes a name only when exactly one
fits: enough partners agreeing, none that should fit against it, no ambiguity (a name
that fits as well waits). :func:`placed_where_expected` checks in 3D that the marker's
segment, carried by the rigid motion of its partners, puts it where the track is;
:func:`swapped_frames` finds two named markers that fit better with their names
exchanged. Distances are millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openmocap.labels.model import MarkerModel
from openmocap.reconstruction.rigid import rigid_fit

FIT_SIGMAS = 4.0
NOISE_MM = 1.0
"""A distance fits within ``FIT_SIGMAS * sqrt(std^2 + NOISE_MM^2) + SLACK_MM`` of the model's
mean (``std`` the pair's spread in the model; ``NOISE_MM`` the reconstruction's)."""
SLACK_MM = 1.0
RANGE_FRAMES = 50
"""A pair seen together in this many frames also bounds the distance across joints: one
outside ``[min - RANGE_MARGIN, max + RANGE_MARGIN]`` is a misfit."""
RANGE_MARGIN = 0.15
"""Of the pair's mean distance, at least ``RANGE_MIN_MM``."""
RANGE_MIN_MM = 30.0
MIN_FITS = 4
"""A name needs this many fitting distances (frames x partners)..."""
MAX_MISFIT = 0.1
"""...no more than this fraction of frames out of a known range..."""
AMBIGUITY = 3.0
"""...and, when another name fits as many partners, this many times its fits."""
PLACED_MM = 15.0
SWAP_MARGIN = 3.0
SWAP_EVIDENCE = 20
"""Frames together a partner needs before its distance may say two markers are swapped."""
STRONG = 1.0
"""A distance steady within this many times the noise while it turns is rigid for sure."""
RIGID_FRAMES = 50
"""A pair is taken for rigid only after this many frames together..."""
MOVE_MM = 20.0
TURN = 0.2
TRAVEL_MM = 300.0
"""...over which the vector between them turned by ``TURN`` of its length (about 12 degrees)
and at least ``MOVE_MM``, or the two travelled ``TRAVEL_MM`` together (a subject walking,
hopping): the pose changed and the distance did not."""
RIGID_MM = 4.0
"""A pair whose distance spreads by at most this (standard deviation) is rigid."""
AGREE = 0.9


def _turned(moved: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Whether a pair's vector turned enough (mm moved, at ``distance`` mm) to show it rigid."""
    return (moved >= MOVE_MM) & (moved >= TURN * np.abs(distance))


def tolerance(std: np.ndarray, noise_mm: float = NOISE_MM) -> np.ndarray:
    """How far (mm) a distance may differ from a model mean of spread ``std`` (mm), measured
    with noise ``noise_mm`` (standard deviation of a distance, mm)."""
    return FIT_SIGMAS * np.sqrt(np.square(std) + noise_mm**2) + SLACK_MM


def distance_noise(xyz: np.ndarray) -> float:
    """The noise (mm) of a distance between two of the tracks ``xyz`` (F, n, 3) mm, at least
    ``NOISE_MM``: from the median jitter of the tracks (a second difference of white noise
    of deviation s has deviation sqrt(6) s per axis; a distance has sqrt(2) s)."""
    if len(xyz) < 3:
        return NOISE_MM
    jitter = np.abs(xyz[2:] - 2 * xyz[1:-1] + xyz[:-2])
    jitter = jitter[np.isfinite(jitter)]
    if len(jitter) < 30:
        return NOISE_MM
    per_axis = float(np.median(jitter)) / 0.6745 / np.sqrt(6.0)  # median |N(0,1)| = 0.6745
    return max(NOISE_MM, np.sqrt(2.0) * per_axis)


@dataclass
class Expectation:
    """The model's distances as the tests use them: (K, K) arrays, mm.

    ``candidate`` pairs kept their distance whenever seen together; ``confirmed`` ones did
    so while moving (``MOVE_MM``), over ``RIGID_FRAMES`` or more: only a confirmed pair's
    misfit counts against a name (a pair seen only while the subject stood still may still
    turn out to cross a joint). ``low``/``high`` bound every pair seen long enough.
    """

    mean: np.ndarray
    tol: np.ndarray
    candidate: np.ndarray
    confirmed: np.ndarray
    low: np.ndarray
    high: np.ndarray
    n: np.ndarray
    """Frames each pair was seen together (what its statistics rest on)."""
    noise_mm: float = NOISE_MM
    """The take's noise of a distance (:func:`distance_noise`)."""

    def rows(self, names: np.ndarray) -> Expectation:
        """The expectation of candidate names ``names`` only (rows; partners stay all): what
        :func:`candidate_scores` and :func:`choose` need to weigh just those."""
        return Expectation(self.mean[names], self.tol[names], self.candidate[names],
                           self.confirmed[names], self.low[names], self.high[names],
                           self.n[names], self.noise_mm)

    @classmethod
    def of(cls, model: MarkerModel, noise_mm: float = NOISE_MM) -> Expectation:
        """From a model learned elsewhere (its rigid pairs are taken as confirmed)."""
        mean, std = model.statistics()
        moved = np.where(model.n >= RIGID_FRAMES, np.inf, 0.0)
        return cls.build(model.n, mean, std, model.low, model.high, moved, noise_mm=noise_mm)


    @classmethod
    def of_table(cls, xyz: np.ndarray, prior: MarkerModel | None = None,
                 min_frames: int = 20, noise_mm: float = NOISE_MM) -> Expectation:
        """From named markers ``xyz`` (F, K, 3) mm (robust statistics); where they show a pair
        in fewer than ``min_frames`` frames and a ``prior`` (same names) has it, the prior's."""
        return cls.of_statistics(robust_statistics(xyz), prior, min_frames, noise_mm)

    @classmethod
    def of_statistics(cls, stats: tuple[np.ndarray, ...], prior: MarkerModel | None = None,
                      min_frames: int = 20, noise_mm: float = NOISE_MM) -> Expectation:
        """:meth:`of_table` from what :func:`robust_statistics` returned."""
        n, mean, std, low, high, moved, travel = stats
        if prior is not None:
            pmean, pstd = prior.statistics()
            use = (n < min_frames) & (prior.n > n)
            mean, std = np.where(use, pmean, mean), np.where(use, pstd, std)
            low, high = np.where(use, prior.low, low), np.where(use, prior.high, high)
            # A pair the prior knows rigid needs no turn in this take to be confirmed (a
            # pelvis hardly turns in a walk); it must still hold its distance here.
            known = prior.rigid(RIGID_MM) & (prior.n >= RIGID_FRAMES)
            n = np.where(use, prior.n, n)
            ranged = prior.n >= RANGE_FRAMES
            low = np.fmin(np.where(ranged, prior.low, np.nan), low)
            high = np.fmax(np.where(ranged, prior.high, np.nan), high)
        else:
            ranged = known = np.zeros(n.shape, bool)
        # The take's own ranges grow as it is named: only a prior's bound a pair.
        low, high = np.where(ranged, low, -np.inf), np.where(ranged, high, np.inf)
        return cls.build(n, mean, std, low, high, moved, known, travel, noise_mm)

    @classmethod
    def build(cls, n, mean, std, low, high, moved, known=None, travel=None,
              noise_mm: float = NOISE_MM) -> Expectation:
        """From pair statistics (see :func:`robust_statistics`); ``known`` pairs are rigid
        whatever this take has shown of them yet (a prior's)."""
        tol = tolerance(np.nan_to_num(std), noise_mm)
        candidate = np.isfinite(mean) & (std <= RIGID_MM) & (n >= 2)
        shown = _turned(moved, mean) | (False if travel is None else travel >= TRAVEL_MM)
        confirmed = candidate & (((n >= RIGID_FRAMES) & shown)
                                 | (False if known is None else known))
        margin = np.maximum(RANGE_MIN_MM, RANGE_MARGIN * np.nan_to_num(mean))
        ranged = n >= RANGE_FRAMES
        low = np.where(ranged, low - margin, -np.inf)
        high = np.where(ranged, high + margin, np.inf)
        return cls(np.nan_to_num(mean, nan=-1e9), tol, candidate, confirmed, low, high,
                   np.asarray(n), noise_mm)


PAIR_BLOCK = 1 << 18
"""Frames x pairs :func:`robust_statistics` takes at a time (a few MB of arrays)."""


def robust_statistics(xyz: np.ndarray, max_frames: int = 1500) -> tuple[np.ndarray, ...]:
    """Per pair of the columns of ``xyz`` (F, K, 3) mm: frames together, median distance, its
    spread (the 5th to 95th percentile over 3.29, a Gaussian's standard deviation: a few wrong
    samples do not widen it, a pair that moves only now and then still shows it), the 1st and
    99th percentiles, how far (mm) the vector between them turned (the largest range of
    one of its coordinates; 0 for a pair that only translated), and how far the two
    travelled together (the same for their positions, the lesser of the two); each (K, K),
    NaN where never together (a marker is seen in a frame where its 3 coordinates are
    finite). Over at most ``max_frames`` frames, evenly spaced."""
    return PairStatistics(xyz, max_frames).get()


class PairStatistics:
    """:func:`robust_statistics` of a table whose columns change now and then: after
    :meth:`changed`, :meth:`get` works out again only the pairs with a changed column (the
    others are what they were, to the bit)."""

    def __init__(self, xyz: np.ndarray, max_frames: int = 1500) -> None:
        self.xyz = xyz
        self.step = max(1, -(-len(xyz) // max_frames))
        self._stats: tuple[np.ndarray, ...] | None = None
        self._dirty = np.zeros(xyz.shape[1], bool)

    def changed(self, column: int) -> None:
        """Column ``column`` of the table was written to."""
        self._dirty[column] = True

    def get(self) -> tuple[np.ndarray, ...]:
        """(n, median, spread, low, high, turned, travel), each (K, K), the caller's to keep:
        see :func:`robust_statistics`."""
        return tuple(a.copy() for a in self._update())

    def _update(self) -> tuple[np.ndarray, ...]:
        x = self.xyz[::self.step]
        K = x.shape[1]
        if self._stats is None:
            shape = (K, K)
            self._stats = (np.zeros(shape, np.int64), np.full(shape, np.nan),
                           np.full(shape, np.nan), np.full(shape, np.nan),
                           np.full(shape, np.nan), np.zeros(shape), np.zeros(shape))
            redo = np.ones(K, bool)
        else:
            redo = self._dirty
            if not redo.any():
                return self._stats
        self._dirty = np.zeros(K, bool)
        n, med, spread, low, high, moved, travel = self._stats
        if len(x) == 0 or K == 0:
            return self._stats
        seen = np.isfinite(x).all(axis=2)
        together = seen.T.astype(np.float64)
        n[...] = np.rint(together @ together.T).astype(np.int64)
        # The pairs to work out: a changed column with any other, each pair once, the lower
        # column first (as a full pass takes them).
        pairs = np.triu(redo[:, None] | redo[None, :], 1)
        for out in (med, spread, low, high):
            out[pairs | pairs.T] = np.nan
        for out in (moved, travel):
            out[pairs | pairs.T] = 0.0
        ia, ib = np.nonzero(pairs & (n > 0))
        if len(ia) == 0:
            return self._stats
        xt, st = _by_marker(x, seen)
        step = max(1, PAIR_BLOCK // len(x))
        for s in range(0, len(ia), step):
            a, b = ia[s:s + step], ib[s:s + step]
            q1, q5, q50, q95, q99, m, ta, tb = _pair_statistics(xt, st, a, b)
            for out, value in ((med, q50), (spread, (q95 - q5) / 3.29), (low, q1),
                               (high, q99), (moved, m), (travel, np.minimum(ta, tb))):
                out[a, b] = out[b, a] = value
        return self._stats


def pair_row(x: np.ndarray, a: int, rows: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`robust_statistics` of marker ``a`` with every marker, over frames ``rows``
    (F,) bool of ``x`` (F, K, 3) mm: (n, median, spread, low, high, turned, travel), each
    (K,); ``travel`` is how far ``a`` travelled (not the lesser of the two)."""
    K = x.shape[1]
    med, spread = np.full(K, np.nan), np.full(K, np.nan)
    low, high = np.full(K, np.nan), np.full(K, np.nan)
    moved, travel = np.zeros(K), np.zeros(K)
    sr = np.isfinite(x[rows]).all(axis=2)
    n = (sr & sr[:, a:a + 1]).sum(axis=0)
    has = n > 0
    has[a] = False
    b = np.flatnonzero(has)
    if len(b):
        xt, st = _by_marker(x[rows], sr)
        q1, q5, q50, q95, q99, m, ta, _ = _pair_statistics(xt, st, np.full(len(b), a), b)
        med[b], spread[b], low[b], high[b] = q50, (q95 - q5) / 3.29, q1, q99
        moved[b], travel[b] = m, ta
    return n, med, spread, low, high, moved, travel


def _by_marker(x: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x`` (F, K, 3) and ``seen`` (F, K) laid out marker first, frames last: (K, 3, F) and
    (K, F), so that what :func:`_pair_statistics` reduces over frames is contiguous."""
    return np.ascontiguousarray(x.transpose(1, 2, 0)), np.ascontiguousarray(seen.T)


def _pair_statistics(xt: np.ndarray, st: np.ndarray, a: np.ndarray, b: np.ndarray
                     ) -> tuple[np.ndarray, ...]:
    """For pairs ``a``, ``b`` (p,) of the markers ``xt`` (K, 3, F) mm seen ``st`` (K, F), over
    the frames both are seen in: the 1st, 5th, 50th, 95th and 99th percentiles of their
    distance (nearest rank), how far the vector between them turned, and how far each
    travelled (see :func:`robust_statistics`); each (p,)."""
    both = st[a] & st[b]  # (p, F)
    n = both.sum(axis=1)
    rel = xt[a] - xt[b]  # (p, 3, F)
    d = np.sqrt(rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1] + rel[:, 2] * rel[:, 2])
    d[~both] = np.nan
    ordered = np.sort(d, axis=1)  # NaN last
    rows = np.arange(len(a))
    q = [ordered[rows, np.round(f * (n - 1)).astype(np.int64)]
         for f in (0.01, 0.05, 0.5, 0.95, 0.99)]
    use = both[:, None, :]
    return (*q, _span(rel, use), _span(xt[a], use), _span(xt[b], use))


def _span(v: np.ndarray, use: np.ndarray) -> np.ndarray:
    """(p,) the largest range of a coordinate of ``v`` (p, 3, F) over the frames ``use``
    (p, 1, F); 0 where there are none."""
    v = np.where(use, v, np.nan)
    extent = np.fmax.reduce(v, axis=2) - np.fmin.reduce(v, axis=2)  # NaN: no frame
    return np.where(np.isfinite(extent), extent, 0.0).max(axis=1)


def candidate_scores(x: np.ndarray, named: np.ndarray, expect: Expectation
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How well each name fits a track, partner by partner.

    Parameters
    ----------
    x : (T, 3) mm, the track's samples (NaN rows allowed).
    named : (T, K, 3) mm, the named markers at the same frames (NaN where none).

    Returns
    -------
    fit, total : (A, K) for candidate name a and partner b (a candidate rigid pair): the
        frames the distance fits, and the frames both were seen.
    out : (A,) frames where a distance to some marker leaves the range the model knows.
    turned : (K,) mm, how far the vector from each named marker to the track turned over
        these frames (a distance that fits while it turns shows the pair rigid).
    steady : (K,) mm, the standard deviation of the distance to each named marker.
    """
    rel_xyz = x[:, None, :] - named  # (T, K, 3)
    # fmax/fmin skip NaN (a partner not seen) and give NaN where all are: no turn known.
    turned = np.nan_to_num((np.fmax.reduce(rel_xyz, axis=0) - np.fmin.reduce(rel_xyz, axis=0)
                            ).max(axis=1))
    d = np.linalg.norm(rel_xyz, axis=2)  # (T, K)
    ok = np.isfinite(d)
    d = np.where(ok, d, 0.0)
    rel = expect.candidate[:, None, :] & ok[None]  # (A, T, K)
    gap = np.abs(d[None, :, :] - expect.mean[:, None, :])
    fit = (rel & (gap <= expect.tol[:, None, :])).sum(axis=1)
    total = rel.sum(axis=1)
    # np.nanstd over the frames seen, without its warning for a partner never seen.
    count = ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        dev = np.where(ok, d - d.sum(axis=0) / count, 0.0)
        steady = np.nan_to_num(np.sqrt((dev * dev).sum(axis=0) / count), nan=np.inf)  # (K,)
    outside = ok[None] & ((d[None] < expect.low[:, None, :]) | (d[None] > expect.high[:, None, :]))
    return fit, total, outside.any(axis=2).sum(axis=1), turned, steady


def choose(fit: np.ndarray, total: np.ndarray, out: np.ndarray, turned: np.ndarray,
           steady: np.ndarray, expect: Expectation, frames: int,
           span: int | None = None) -> int:
    """Of the candidate names (the rows of ``expect`` and of :func:`candidate_scores`'
    results), the one that fits (its row), or -1 while none or more than one does.

    ``frames`` are the samples compared, ``span`` the frames the track spans (default
    ``frames``). A partner agrees when the distance fitted in at least ``AGREE`` of three or
    more frames, and disagrees when it fitted in fewer than half (counted only if the pair's
    statistics rest on as many frames as the track spans). A name needs a partner that is
    confirmed or that the track shows rigid; then three agreeing partners (two when fewer
    are in view), more than disagree, or a single one the track shows rigid beyond doubt
    with none against; no range left in more than ``MAX_MISFIT`` of the frames; and no other
    name fitting about as well.
    """
    enough = total >= 3
    frac = np.where(enough, fit / np.maximum(total, 1), 0.0)
    agree = enough & (frac >= AGREE)
    # A partner that does not fit speaks against a name only if what the model knows of
    # the pair rests on as many frames as the track spans: a longer track that keeps
    # its distance elsewhere shows the pair not rigid after all (a head nods on the neck).
    disagree = (expect.candidate & enough & (frac < 0.5)
                & (expect.n >= (frames if span is None else span)))
    # A confirmed one is against when the distance to it holds steady, but at another
    # length; one that wanders says the pair was not rigid after all.
    against = (disagree & expect.confirmed & (steady[None, :] <= expect.tol)).sum(axis=1)
    n_agree = agree.sum(axis=1)
    fits = (fit * agree).sum(axis=1)
    shown = _turned(turned[None, :], expect.mean)
    sure = (agree & (expect.confirmed | shown)).any(axis=1)
    # The track itself shows a partner rigid beyond doubt: the distance held to the noise
    # while the pair turned (a knee on its hip, whatever a standing start taught the rest).
    # One partner alone names a marker only so (a distance that merely matches says little:
    # a thumb can sit at the wrist's distance from the elbow).
    held = (turned >= MOVE_MM) & (steady <= STRONG * expect.noise_mm)  # (K,)
    strong = (agree & held[None, :]).any(axis=1)
    doubt = disagree.sum(axis=1)  # partners that may be rigid and do not fit
    veto = (against >= n_agree) | (out > MAX_MISFIT * frames)
    # Two distances leave a circle of places, where a neighbour of the marker may sit: with
    # more partners in view, a name needs three, and more agreeing than doubting.
    visible = (expect.candidate & enough).sum(axis=1)
    several = (n_agree >= np.minimum(3, visible)) & (n_agree >= 2) & (n_agree > doubt)
    good = ~veto & sure & ((several & (fits >= MIN_FITS))
                           | ((against == 0) & strong & (fits >= 3 * MIN_FITS)))
    if not good.any():
        return -1
    idx = np.flatnonzero(good)
    ranked = idx[np.lexsort((-fits[idx], -n_agree[idx]))]
    if len(ranked) > 1:
        best, second = ranked[0], ranked[1]
        if not (n_agree[best] > n_agree[second] or fits[best] >= AMBIGUITY * fits[second]):
            return -1
    return int(ranked[0])


def placed_where_expected(x: np.ndarray, frames: np.ndarray, a: int, P: np.ndarray,
                          expect: Expectation) -> bool:
    """Whether samples ``x`` (T, 3) mm at ``frames`` (T,) sit where marker ``a``'s segment
    puts it: the rigid motion of ``a``'s rigid partners from the nearest frame in which
    ``a`` and three or more of them were named (``P`` (F, K, 3)) carries ``a`` there within
    ``PLACED_MM`` (median over the frames it can be told; partners from :func:`_segment`).
    Distances alone leave a mirror image, and a hand resting on the hip keeps the hip's
    distances for a while."""
    partners = _segment(x, P[frames], a, expect)
    if len(partners) < 3:
        return True
    have = np.isfinite(P[:, partners]).all(axis=2)  # (F, p)
    refs = np.flatnonzero(np.isfinite(P[:, a]).all(axis=1) & (have.sum(axis=1) >= 3))
    refs = refs[(refs < frames.min()) | (refs > frames.max())]  # not the samples' own frames
    if len(refs) == 0:
        return True
    pos = np.clip(np.searchsorted(refs, frames), 1, len(refs)) - 1
    after = np.minimum(pos + 1, len(refs) - 1)
    r = np.where(np.abs(refs[after] - frames) < np.abs(refs[pos] - frames), refs[after],
                 refs[pos])
    w = (have[r] & have[frames]).astype(np.float64)
    R, t, S = rigid_fit(P[r][:, partners], P[frames][:, partners], w)
    told = (w.sum(axis=1) >= 3) & (S[:, 1] >= 0.05 * np.maximum(S[:, 0], 1e-12))
    if not told.any():
        return True
    guess = np.einsum("tij,tj->ti", R, P[r, a]) + t
    return bool(np.median(np.linalg.norm(x - guess, axis=1)[told]) <= PLACED_MM)


def _segment(x: np.ndarray, named: np.ndarray, a: int, expect: Expectation) -> np.ndarray:
    """Partners of ``a`` whose distances the samples keep, and that are rigid with each
    other (one segment: a knee's thigh and shin partners are not), best kept first."""
    d = np.linalg.norm(x[:, None, :] - named, axis=2)  # (T, K)
    ok = np.isfinite(d)
    fits = (ok & (np.abs(np.where(ok, d, 0.0) - expect.mean[a]) <= expect.tol[a])).sum(axis=0)
    agree = expect.candidate[a] & (ok.sum(axis=0) >= 3) & (fits >= AGREE * ok.sum(axis=0))
    chosen: list[int] = []
    for b in np.flatnonzero(agree)[np.argsort(-fits[agree])].tolist():
        if all(expect.candidate[b, c] for c in chosen):
            chosen.append(b)
    return np.array(chosen, np.int64)


def swapped_frames(P: np.ndarray, a: int, b: int, expect: Expectation) -> np.ndarray:
    """(F,) bool: frames where named markers ``a`` and ``b`` (columns of ``P`` (F, K, 3) mm)
    fit their rigid partners better with their names exchanged -- by at least
    ``SWAP_MARGIN`` tolerances over all the distances, and by half (two markers the tracker
    swapped as they passed each other). Only partners seen with them for ``SWAP_EVIDENCE``
    frames or more count: a pair seen together for a moment may keep its distance by
    chance."""
    both = np.isfinite(P[:, a]).all(axis=1) & np.isfinite(P[:, b]).all(axis=1)
    partner = expect.candidate & (expect.n >= SWAP_EVIDENCE)
    near = partner[a] | partner[b]
    near[[a, b]] = False
    others = np.flatnonzero(near)
    if not both.any() or len(others) == 0:
        return np.zeros(len(P), bool)
    da = np.linalg.norm(P[:, a, None, :] - P[:, others], axis=2)  # (F, c)
    db = np.linalg.norm(P[:, b, None, :] - P[:, others], axis=2)

    def misfit(d: np.ndarray, k: int) -> np.ndarray:
        use = partner[k, others]
        gap = np.abs(d - expect.mean[k, others]) / np.maximum(expect.tol[k, others], 1e-9)
        return np.where(np.isfinite(gap) & use, np.minimum(gap, 10.0), 0.0).sum(axis=1)

    keep = misfit(da, a) + misfit(db, b)
    swap = misfit(da, b) + misfit(db, a)
    return both & (keep - swap >= SWAP_MARGIN) & (swap <= 0.5 * keep)
