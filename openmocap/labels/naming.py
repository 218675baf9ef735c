"""Names that stick: re-identifying markers from a marker-set model, live and offline.

A track that is not named yet (a marker back from an occlusion, a new track after a
loss) is tested against every free name of the model (:mod:`~openmocap.labels.model`):
name ``a`` fits when the track's distances to the named markers rigid with ``a`` (its
segment) stay within tolerance of the model's, frame after frame
(:func:`candidate_scores`). A name is taken only when exactly one name fits, on enough
frames and partners, with almost no misfit (:func:`choose`); an ambiguous fit waits.

:func:`name_table` does it for a whole take (``openmocap process``): the tracker's
columns are cut into fragments (runs without a gap or a jump), the fragments the labels
named seed the names, and fragments are named longest first, round after round, each
name written over the fragment's whole extent -- a name found at frame k names the earlier
frames too, and the fragments of one marker join in one column. The model is learned
again from the take's own named data each round (a given model is the prior for the pairs
the take has not shown yet). Fragments that keep naming the wrong partners are cut where
the misfit starts and tried again (a swap). What no name fits is returned unnamed, except
duplicates of named markers, blips and static points (reflections), which are dropped.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from openmocap.labels.model import MarkerModel
from openmocap.labels.names import UNNAMED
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
SAMPLE_FRAMES = 48
"""Frames of a fragment compared (evenly spaced)."""
JUMP_MM = 40.0
"""A column's second difference above this (mm per frame squared) cuts it: not one marker."""
DUPLICATE_MM = 8.0
"""An unnamed fragment this close to a named marker all along is a second track of it."""
STATIC_MM = 5.0
STATIC_S = 1.0
"""An unnamed fragment that stays within ``STATIC_MM`` for ``STATIC_S`` or more is static."""
BLIP_S = 0.1
"""Unnamed fragments shorter than this are blips (ghosts of a moment), dropped."""
MAX_ROUNDS = 40
PLACED_MM = 15.0
SWAP_MARGIN = 3.0
SWAP_FRAMES = 3
"""Two markers are swapped over a run of this many frames that fit better exchanged."""
NEAR_MM = 400.0
STRONG = 1.0
"""A distance steady within this many times the noise while it turns is rigid for sure."""
REFERENCE_S = 0.3
MAX_UNNAMED = 200
STAT_FRAMES = 300
"""The pair statistics of a long take are taken over this many frames of it, evenly."""
LASTING_S = 0.5
"""An unnamed column seen this long is a marker of its own (live)."""
"""The labels' first seconds, the reference a swap is told by."""
SHORT_FRAMES = 10
"""Fragments shorter than this must fit closely to be named (see :func:`_tight`)."""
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


def robust_statistics(xyz: np.ndarray, max_frames: int = 1500) -> tuple[np.ndarray, ...]:
    """Per pair of the columns of ``xyz`` (F, K, 3) mm: frames together, median distance, its
    spread (the 5th to 95th percentile over 3.29, a Gaussian's standard deviation: a few wrong
    samples do not widen it, a pair that moves only now and then still shows it), the 1st and
    99th percentiles, how far (mm) the vector between them turned (the largest range of
    one of its coordinates; 0 for a pair that only translated), and how far the two
    travelled together (the same for their positions); each (K, K), NaN where never
    together."""
    x = xyz[::max(1, -(-len(xyz) // max_frames))]
    K = x.shape[1]
    shape = (K, K)
    med, spread = np.full(shape, np.nan), np.full(shape, np.nan)
    low, high = np.full(shape, np.nan), np.full(shape, np.nan)
    moved, travel = np.zeros(shape), np.zeros(shape)
    n = np.zeros(shape, np.int64)
    if len(x) == 0 or K == 0:
        return n, med, spread, low, high, moved, travel
    seen = np.isfinite(x).all(axis=2)
    for a in range(K):  # (F, K) at a time
        (n[a], med[a], spread[a], low[a], high[a], moved[a],
         travel[a]) = _pair_row(x, seen, a, seen[:, a])
    np.fill_diagonal(med, np.nan)
    return n, med, spread, low, high, moved, np.minimum(travel, travel.T)


def _pair_row(x: np.ndarray, seen: np.ndarray, a: int, rows: np.ndarray
              ) -> tuple[np.ndarray, ...]:
    """:func:`robust_statistics` of marker ``a`` with every marker, over frames ``rows``:
    (n, median, spread, low, high, turned, travel), each (K,)."""
    K = x.shape[1]
    n = np.zeros(K, np.int64)
    med, spread = np.full(K, np.nan), np.full(K, np.nan)
    low, high = np.full(K, np.nan), np.full(K, np.nan)
    moved = np.zeros(K)
    travel = np.zeros(K)
    if rows.any():
        xa = x[rows, a]
        d = np.linalg.norm(xa[:, None, :] - x[rows], axis=2)  # NaN where not seen
        n = np.isfinite(d).sum(axis=0)
        has = n > 0
        has[a] = False
        if has.any():
            q = _quantiles(d[:, has], n[has], (0.01, 0.05, 0.5, 0.95, 0.99))
            med[has], spread[has] = q[2], (q[3] - q[1]) / 3.29
            low[has], high[has] = q[0], q[4]
            rel = xa[:, None, :] - x[rows][:, has]  # (R, k, 3), NaN where b not seen
            both = np.isfinite(rel)
            moved[has] = _span(rel, both)
            travel[has] = _span(np.broadcast_to(xa[:, None, :], rel.shape), both)
    return n, med, spread, low, high, moved, travel


def _span(v: np.ndarray, use: np.ndarray) -> np.ndarray:
    """(k,) the largest range of a coordinate of ``v`` (R, k, 3) over the rows ``use``."""
    high = np.where(use, v, -np.inf).max(axis=0)
    low = np.where(use, v, np.inf).min(axis=0)
    return np.where(np.isfinite(high - low), high - low, 0.0).max(axis=1)


def _quantiles(d: np.ndarray, n: np.ndarray, qs: tuple[float, ...]) -> np.ndarray:
    """Quantiles ``qs`` of each column of ``d`` (R, k) over its ``n`` (k,) finite values,
    nearest rank: (len(qs), k). (``np.nanpercentile`` loops over columns; this sorts once.)"""
    ordered = np.sort(d, axis=0)  # NaN last
    cols = np.arange(d.shape[1])
    return np.stack([ordered[np.round(q * (n - 1)).astype(np.int64), cols] for q in qs])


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
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN partners
        turned = np.nan_to_num((np.nanmax(rel_xyz, axis=0) - np.nanmin(rel_xyz, axis=0)
                                ).max(axis=1))
    d = np.linalg.norm(rel_xyz, axis=2)  # (T, K)
    ok = np.isfinite(d)
    d = np.where(ok, d, 0.0)
    rel = expect.candidate[:, None, :] & ok[None]  # (A, T, K)
    gap = np.abs(d[None, :, :] - expect.mean[:, None, :])
    fit = (rel & (gap <= expect.tol[:, None, :])).sum(axis=1)
    total = rel.sum(axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        steady = np.nan_to_num(np.nanstd(np.where(ok, d, np.nan), axis=0), nan=np.inf)  # (K,)
    outside = ok[None] & ((d[None] < expect.low[:, None, :]) | (d[None] > expect.high[:, None, :]))
    return fit, total, outside.any(axis=2).sum(axis=1), turned, steady


def choose(fit: np.ndarray, total: np.ndarray, out: np.ndarray, turned: np.ndarray,
           steady: np.ndarray, allowed: np.ndarray, expect: Expectation, frames: int,
           span: int | None = None) -> int:
    """The one name that fits (index), or -1 while none or more than one does.

    A partner agrees when the distance fitted in at least ``AGREE`` of three or more frames,
    a confirmed one disagrees when it fitted in fewer than half; a name needs more partners
    agreeing than disagreeing (two, or one confirmed and none against, over a longer fit),
    and no range left in more than ``MAX_MISFIT`` of the frames.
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
    good = allowed & ~veto & sure & ((several & (fits >= MIN_FITS))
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


@dataclass
class Fragment:
    """Frames ``start:stop`` of column ``column``: one marker's samples, no gap, no jump."""

    column: int
    start: int
    stop: int
    name: int = -1
    strikes: dict[int, int] = field(default_factory=dict)
    """Times each name was found not to fit (it may be tried again once, then never)."""
    until: dict[int, int] = field(default_factory=dict)
    """Name -> the round before which it is not tried again."""

    def ban(self, name: int, now: int) -> None:
        self.strikes[name] = self.strikes.get(name, 0) + 1
        self.until[name] = now + 2 if self.strikes[name] < 3 else 1 << 30

    def banned(self, now: int) -> list[int]:
        return [a for a, r in self.until.items() if r > now]

    def __len__(self) -> int:
        return self.stop - self.start


def fragments(xyz: np.ndarray, jump_mm: float = JUMP_MM) -> list[Fragment]:
    """The runs of each column of ``xyz`` (F, n, 3) without a missing sample or a jump."""
    F, n, _ = xyz.shape
    seen = np.isfinite(xyz).all(axis=2)
    accel = np.zeros((F, n))
    if F >= 3:
        a = np.linalg.norm(xyz[2:] - 2 * xyz[1:-1] + xyz[:-2], axis=2)
        accel[2:] = np.nan_to_num(a)  # a jump into frame f shows at f (and f + 1)
    out = []
    for j in range(n):
        s = seen[:, j]
        cut = np.flatnonzero(np.diff(np.concatenate([[0], s.astype(np.int8), [0]])))
        for start, stop in zip(cut[::2].tolist(), cut[1::2].tolist(), strict=True):
            big = np.zeros(stop - start + 1, np.int8)
            big[2:stop - start] = accel[start + 2:stop, j] > jump_mm
            # A jump into frame f raises the second difference at f and f + 1, a single wild
            # sample at f, f + 1 and f + 2: cut at f, and after a wild sample at f + 1 too.
            edges = np.flatnonzero(np.diff(np.concatenate([[0], big])))
            bounds = [start]
            for f, g in zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True):
                bounds += [start + f] + ([start + f + 1] if g - f >= 3 else [])
            bounds = sorted(set(bounds + [stop]))
            out += [Fragment(j, a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)
                    if b > a]
    return out


@dataclass
class NamedTable:
    """What :func:`name_table` returns."""

    names: list[str]
    xyz: np.ndarray  # (F, len(names), 3) mm
    source: np.ndarray  # (F, len(names)) int64: the input column of each sample, -1 none
    named: int  # fragments named
    dropped: dict[str, int] = field(default_factory=dict)  # why unnamed fragments were dropped
    missing: list[str] = field(default_factory=list)  # model markers never found
    n_model: int = 0  # the first n_model columns are the model's markers


def name_table(
    xyz: np.ndarray,
    seeds: dict[int, str],
    model: MarkerModel | None = None,
    *,
    rate: float = 100.0,
    unnamed_names: list[str] | None = None,
    keep_unnamed: bool = True,
    trust_seeds: bool = True,
) -> NamedTable:
    """Name a take's tracks (see the module docstring).

    Parameters
    ----------
    xyz : (F, n, 3) mm, the tracker's columns.
    seeds : column -> name: columns whose first fragment a label named.
    model : the marker set (a prior); None learns one from the seeds alone.
    rate : frames per second (for the static and blip durations).
    unnamed_names : the input columns' names (default ``M001``... in order): unnamed columns
        keep theirs, and a fragment of a column named as a marker that no evidence names
        keeps that name if the model has nothing against it.
    keep_unnamed : False leaves unnamed fragments out.
    trust_seeds : False when the seeds are guesses (a model's reference pose matched to the
        tracks, not labels): each must fit the model's distances to the others, or it goes.
    """
    xyz = np.asarray(xyz, np.float64)
    F, n, _ = xyz.shape
    names = list(model.names) if model is not None else []
    for name in seeds.values():
        if name not in names:
            names.append(name)
    K = len(names)
    frags = fragments(xyz)
    noise = distance_noise(xyz)
    # Room for the markers no name is given for (see the end).
    n_spare = min(MAX_UNNAMED, sum(len(fr) >= LASTING_S * rate for fr in frags))
    names += [f"\0spare{k}" for k in range(n_spare)]
    index = {nm: k for k, nm in enumerate(names[:K])}
    prior = None if model is None else model.reindexed(names)
    first: dict[int, Fragment] = {}
    for fr in frags:
        if fr.column not in first:
            first[fr.column] = fr
    P = np.full((F, K + n_spare, 3), np.nan)
    owner = np.full((F, K + n_spare), -1, np.int64)

    def assign(i: int, a: int) -> None:
        fr = frags[i]
        fr.name = a
        P[fr.start:fr.stop, a] = xyz[fr.start:fr.stop, fr.column]
        owner[fr.start:fr.stop, a] = i

    def unassign(i: int) -> None:
        fr = frags[i]
        mine = owner[fr.start:fr.stop, fr.name] == i
        P[fr.start:fr.stop, fr.name][mine] = np.nan
        owner[fr.start:fr.stop, fr.name][mine] = -1
        fr.name = -1

    position = {id(fr): i for i, fr in enumerate(frags)}
    trusted = set()
    for column, name in seeds.items():
        fr = first.get(column)
        if fr is not None and (owner[fr.start:fr.stop, index[name]] < 0).all():
            assign(position[id(fr)], index[name])
            trusted.add(position[id(fr)])
    if not trust_seeds and prior is not None:
        trusted.clear()
        judge = Expectation.of(prior, noise_mm=distance_noise(xyz))
        for _ in range(MAX_ROUNDS):
            wrong = [i for i, fr in enumerate(frags)
                     if fr.name >= 0 and not _still_fits(xyz, fr, P, judge)]
            if not wrong:
                break
            for i in wrong:  # the worst go first; the rest are judged again without them
                unassign(i)

    def split(i: int, at: int) -> int:
        """Cut fragment ``i`` at frame ``at`` (if inside): the index of the piece from it."""
        fr = frags[i]
        if not fr.start < at < fr.stop:
            return i
        frags.append(Fragment(fr.column, at, fr.stop, fr.name))
        fr.stop = at
        if fr.name >= 0:
            owner[at:frags[-1].stop, fr.name] = len(frags) - 1
        if i in trusted:
            trusted.add(len(frags) - 1)
        return len(frags) - 1

    def expectation() -> Expectation:
        return Expectation.of_statistics(robust_statistics(P, max_frames=STAT_FRAMES), prior,
                                         noise_mm=noise)

    # The labels' first frames say what the marker set is like before anything else: a
    # pair the tracker swapped soon after (two markers of a foot) is put right first.
    start = int(np.flatnonzero(np.isfinite(P).all(axis=2).any(axis=1))[0]) if (
        np.isfinite(P).any()) else 0
    early = P.copy()
    early[start + max(SWAP_FRAMES, round(REFERENCE_S * rate)):] = np.nan
    _fix_swaps(frags, P, owner, Expectation.of_table(early, prior, noise_mm=noise), assign,
               unassign, split)

    def settle() -> None:
        """Name, check, put swaps right, round after round until nothing changes."""
        for _round in range(MAX_ROUNDS):
            order = sorted(range(len(frags)), key=lambda i: -len(frags[i]))
            expect = expectation()
            changed = False
            for i in order:
                fr = frags[i]
                if fr.name < 0:
                    a = _best_name(xyz, fr, P, owner, expect, _round)
                    if a >= 0:
                        assign(i, a)
                        changed = True
            # What the names learnt since may show wrong: a fragment that no longer fits its
            # name, judged on what the others of that name teach, loses it (for good).
            step = max(1, -(-F // STAT_FRAMES))
            Ps = P[::step]
            stats = robust_statistics(Ps, max_frames=len(Ps))
            seen = np.isfinite(Ps).all(axis=2)
            for i in order:
                fr = frags[i]
                if fr.name < 0 or i in trusted:
                    continue
                rows = seen[:, fr.name].copy()
                rows[-(-fr.start // step):-(-fr.stop // step)] = False
                row = _pair_row(Ps, seen, fr.name, rows)
                without = tuple(np.array(s_) for s_ in stats)
                for full, part in zip(without, row, strict=True):
                    full[fr.name] = part
                if not _still_fits(xyz, fr, P, Expectation.of_statistics(without, prior,
                                                                         noise_mm=noise)):
                    fr.ban(fr.name, _round)
                    unassign(i)
                    changed = True
            expect = expectation()
            changed |= _fix_swaps(frags, P, owner, expect, assign, unassign, split)
            changed |= _cut_misfits(xyz, frags, P, owner, expect, assign, unassign)
            if not changed:
                break

    settle()
    # Last, the tracker's own names (a column named as a label), where the model has
    # nothing against them: evidence too thin to name a track is enough to keep a name
    # the tracker followed it with.
    given = unnamed_names or []
    expect = expectation()
    for i in sorted(range(len(frags)), key=lambda i: -len(frags[i])):
        fr = frags[i]
        a = index.get(given[fr.column], -1) if fr.column < len(given) else -1
        if fr.name < 0 and a >= 0 and (owner[fr.start:fr.stop, a] < 0).all() and (
                _no_objection(xyz, fr, a, P, expect)):
            assign(i, a)

    # Markers that no label or model names: the longest unnamed track becomes a marker of
    # its own (an M### name), and the other fragments of that marker join it by the same
    # tests -- one column a marker, named or not.
    lasting = max(1, round(LASTING_S * rate))
    for spare in range(K, K + n_spare):
        pool = [i for i, fr in enumerate(frags) if fr.name < 0 and len(fr) >= lasting
                and not _static(xyz, fr, rate) and not _duplicate(xyz, fr, P)]
        if not pool:
            break
        i = max(pool, key=lambda i: len(frags[i]))
        names[spare] = _fresh_name((unnamed_names or [])[frags[i].column:][:1], names)
        assign(i, spare)
        trusted.add(i)
        new = np.zeros(P.shape[1], bool)
        new[K:spare + 1] = True
        for _ in range(MAX_ROUNDS):
            expect = expectation()
            joined = False
            for j in sorted(range(len(frags)), key=lambda j: -len(frags[j])):
                if frags[j].name < 0:
                    a = _best_name(xyz, frags[j], P, owner, expect, MAX_ROUNDS, new)
                    if a >= 0:
                        assign(j, a)
                        joined = True
            if not joined:
                break
    K_out = K + sum(not n.startswith("\0") for n in names[K:])

    # Unnamed: duplicates, blips and static points go; the rest keep their column's name.
    dropped = {"duplicate": 0, "blip": 0, "static": 0}
    extra: dict[int, np.ndarray] = {}
    for fr in frags:
        if fr.name >= 0:
            continue
        x = xyz[fr.start:fr.stop, fr.column]
        if _duplicate(xyz, fr, P):
            dropped["duplicate"] += 1
        elif len(fr) < BLIP_S * rate:
            dropped["blip"] += 1
        elif _static(xyz, fr, rate):
            dropped["static"] += 1
        elif keep_unnamed:
            column = extra.setdefault(fr.column, np.full((F, 3), np.nan))
            column[fr.start:fr.stop] = x
    kept = K_out if keep_unnamed else K
    out_names = names[:kept]
    cols = [P[:, :kept]]
    column_of = np.array([f.column for f in frags] + [-1])
    source = [np.where(owner[:, :kept] >= 0, column_of[owner[:, :kept]], -1)]
    taken = set(out_names)
    for j in sorted(extra):
        name = _fresh_name((unnamed_names or [])[j:][:1], names)
        names.append(name)  # taken from now on
        taken.add(name)
        out_names.append(name)
        cols.append(extra[j][:, None, :])
        src = np.where(np.isfinite(extra[j]).all(axis=1), j, -1)
        source.append(src[:, None])
    missing = [names[a] for a in range(K) if not (owner[:, a] >= 0).any()]
    named = sum(fr.name >= 0 for fr in frags)
    return NamedTable(out_names, np.concatenate(cols, axis=1),
                      np.concatenate(source, axis=1), named, dropped, missing, K)


def _fresh_name(wanted: list[str], names: list[str]) -> str:
    """``wanted[0]`` if it is an unnamed column's name no marker has yet, else the first
    ``M###`` free."""
    if wanted and UNNAMED.fullmatch(wanted[0]) and wanted[0] not in names:
        return wanted[0]
    k = 1
    while f"M{k:03d}" in names:
        k += 1
    return f"M{k:03d}"


def _duplicate(xyz: np.ndarray, fr: Fragment, P: np.ndarray) -> bool:
    """A second track of a named marker: within ``DUPLICATE_MM`` of one all along."""
    x = xyz[fr.start:fr.stop, fr.column]
    near = np.linalg.norm(x[:, None, :] - P[fr.start:fr.stop], axis=2)
    return bool((np.nan_to_num(near, nan=np.inf).min(axis=1) <= DUPLICATE_MM).all())


def _static(xyz: np.ndarray, fr: Fragment, rate: float) -> bool:
    """A point that stays within ``STATIC_MM`` for ``STATIC_S`` or more (a reflection)."""
    x = xyz[fr.start:fr.stop, fr.column]
    return len(fr) >= STATIC_S * rate and float(np.ptp(x, axis=0).max()) <= 2 * STATIC_MM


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


def _sample(fr: Fragment) -> np.ndarray:
    return np.unique(np.linspace(fr.start, fr.stop - 1, min(len(fr), SAMPLE_FRAMES)
                                 ).round().astype(np.int64))


def _still_fits(xyz: np.ndarray, fr: Fragment, P: np.ndarray, expect: Expectation) -> bool:
    """Whether a named fragment keeps its name on what is named now (no evidence: yes)."""
    frames = _sample(fr)
    sub = expect.rows(np.array([fr.name]))
    fit, total, out, turned, steady = candidate_scores(xyz[frames, fr.column], P[frames], sub)
    if not (total[0] >= 3).any():
        return True
    return choose(fit, total, out, turned, steady, np.ones(1, bool), sub, len(frames),
                  len(fr)) == 0


def _no_objection(xyz: np.ndarray, fr: Fragment, a: int, P: np.ndarray,
                  expect: Expectation) -> bool:
    """Whether nothing the model knows speaks against fragment ``fr`` being marker ``a``, and
    something for it: a partner fits, none that should fit does not, no range is left, and
    the segment puts ``a`` there."""
    frames = _sample(fr)
    x = xyz[frames, fr.column]
    fit, total, out, _, _ = candidate_scores(x, P[frames], expect.rows(np.array([a])))
    fit, total = fit[0], total[0]
    enough = total >= 3
    # A pair counts when what it rests on is long enough (as in choose), or, for a near
    # partner (the same limb, most likely), whatever it rests on.
    weighty = (expect.n[a] >= 0.5 * len(fr)) | (expect.mean[a] <= NEAR_MM)
    misfit = enough & (fit < AGREE * total) & expect.candidate[a] & weighty
    agree = enough & (fit >= AGREE * total) & expect.candidate[a] & weighty
    return (agree.any() and not misfit.any() and out[0] <= MAX_MISFIT * len(frames)
            and placed_where_expected(x, frames, a, P, expect))


def _best_name(xyz: np.ndarray, fr: Fragment, P: np.ndarray, owner: np.ndarray,
               expect: Expectation, now: int, only: np.ndarray | None = None) -> int:
    free = (owner[fr.start:fr.stop] < 0).all(axis=0)
    if only is not None:
        free &= only
    free[fr.banned(now)] = False
    if not free.any():
        return -1
    frames = _sample(fr)
    cand = np.flatnonzero(free & expect.candidate.any(axis=1))  # free names it can tell
    if len(cand) == 0:
        return -1
    sub = expect.rows(cand)
    fit, total, out, turned, steady = candidate_scores(xyz[frames, fr.column], P[frames], sub)
    k = choose(fit, total, out, turned, steady, np.ones(len(cand), bool), sub, len(frames),
               len(fr))
    if k < 0:
        return -1
    a = int(cand[k])
    x = xyz[frames, fr.column]
    if not placed_where_expected(x, frames, a, P, expect) or (
            len(fr) < SHORT_FRAMES and not _tight(x, P[frames], a, expect)):
        fr.ban(a, now)
        return -1
    return a


def _tight(x: np.ndarray, named: np.ndarray, a: int, expect: Expectation) -> bool:
    """A short track's thin evidence must fit closely: the median misfit of the distance to
    each of ``a``'s rigid partners within half the tolerance (a blob of two merged markers,
    or a hand on the hip, fits loosely)."""
    d = np.linalg.norm(x[:, None, :] - named, axis=2)
    use = np.isfinite(d) & expect.candidate[a][None, :]
    if not use.any():
        return False
    gap = np.where(use, np.abs(d - expect.mean[a][None, :]) / expect.tol[a][None, :], np.nan)
    per_partner = np.nanmedian(gap[:, use.any(axis=0)], axis=0)
    return bool(per_partner.max() <= 0.5)


def swapped_frames(P: np.ndarray, a: int, b: int, expect: Expectation) -> np.ndarray:
    """(F,) bool: frames where named markers ``a`` and ``b`` (columns of ``P`` (F, K, 3) mm)
    fit their rigid partners better with their names exchanged -- by at least
    ``SWAP_MARGIN`` tolerances over all the distances, and by half (two markers the tracker
    swapped as they passed each other)."""
    both = np.isfinite(P[:, a]).all(axis=1) & np.isfinite(P[:, b]).all(axis=1)
    near = expect.candidate[a] | expect.candidate[b]
    near[[a, b]] = False
    others = np.flatnonzero(near)
    if not both.any() or len(others) == 0:
        return np.zeros(len(P), bool)
    da = np.linalg.norm(P[:, a, None, :] - P[:, others], axis=2)  # (F, c)
    db = np.linalg.norm(P[:, b, None, :] - P[:, others], axis=2)

    def misfit(d: np.ndarray, k: int) -> np.ndarray:
        use = expect.candidate[k, others]
        gap = np.abs(d - expect.mean[k, others]) / np.maximum(expect.tol[k, others], 1e-9)
        return np.where(np.isfinite(gap) & use, np.minimum(gap, 10.0), 0.0).sum(axis=1)

    keep = misfit(da, a) + misfit(db, b)
    swap = misfit(da, b) + misfit(db, a)
    return both & (keep - swap >= SWAP_MARGIN) & (swap <= 0.5 * keep)


def _fix_swaps(frags, P, owner, expect, assign, unassign, split) -> bool:
    """Exchange the names of two named markers over each run of ``SWAP_FRAMES`` or more
    frames where they fit better swapped (:func:`swapped_frames`). True when any were."""
    K = P.shape[1]
    changed = False
    for a in range(K):
        for b in np.flatnonzero(expect.candidate[a]).tolist():
            if b <= a:
                continue
            bad = swapped_frames(P, a, b, expect)
            if bad.sum() < SWAP_FRAMES:
                continue
            edges = np.flatnonzero(np.diff(np.concatenate([[0], bad.astype(np.int8), [0]])))
            for s, e in zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True):
                if e - s < SWAP_FRAMES:
                    continue
                pieces = {}
                for name in (a, b):
                    for i in set(owner[s:e, name].tolist()) - {-1}:
                        for cut in (s, e):
                            split(i, cut)
                    pieces[name] = sorted(set(owner[s:e, name].tolist()) - {-1})
                for i in pieces[a] + pieces[b]:
                    unassign(i)
                for i in pieces[a]:
                    assign(i, b)
                for i in pieces[b]:
                    assign(i, a)
                changed = True
    return changed


def _cut_misfits(xyz, frags, P, owner, expect, assign, unassign) -> bool:
    """Unname the runs of a named fragment where it misfits its partners (a swap, a wrong
    name); the good runs keep the name. True when anything changed."""
    changed = False
    for i in range(len(frags)):
        fr = frags[i]
        if fr.name < 0 or len(fr) < 2:
            continue
        a = fr.name
        x = xyz[fr.start:fr.stop, fr.column]
        others = P[fr.start:fr.stop].copy()
        others[:, a] = np.nan
        d = np.linalg.norm(x[:, None, :] - others, axis=2)
        ok = np.isfinite(d) & expect.confirmed[a][None, :]
        gap = np.abs(np.where(ok, d, 0.0) - expect.mean[a][None, :])
        fit = (ok & (gap <= expect.tol[a][None, :])).sum(axis=1)
        miss = (ok & (gap > expect.tol[a][None, :])).sum(axis=1)
        bad = (miss >= 2) & (miss > fit)
        if not bad.any():
            continue
        # Cut at the edges of each bad run; the pieces are named afresh.
        edges = np.flatnonzero(np.diff(np.concatenate([[0], bad.astype(np.int8), [0]])))
        bounds = sorted({0, len(fr), *edges.tolist()})
        unassign(i)
        pieces = [(fr.start + s, fr.start + e) for s, e in zip(bounds[:-1], bounds[1:],
                                                               strict=True)]
        fr.stop = pieces[0][1]
        for s, e in pieces[1:]:
            frags.append(Fragment(fr.column, s, e))
        for k, (s, e) in enumerate(pieces):
            j = i if k == 0 else len(frags) - len(pieces) + k
            if not bad[s - pieces[0][0]:e - pieces[0][0]].any():
                assign(j, a)
        changed = True
    return changed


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
        self.lived: dict[str, int] = {}
        self.lasting = max(1, round(LASTING_S * rate))

    def step(self, columns: list[str], xyz: np.ndarray, waiting: np.ndarray | None = None,
             waiting_xyz: np.ndarray | None = None) -> tuple[dict[int, str], dict[int, str]]:
        """Columns ``columns`` at ``xyz`` (n, 3) mm this frame (NaN: not seen), and the tracks
        ``waiting`` (w,) for a column at ``waiting_xyz`` (w, 3) mm: which unnamed columns
        (column -> name) and which waiting tracks (track id -> name) to name now."""
        # A label given while running (a click) is a name from now on; so is an unnamed
        # column once it has lived ``LASTING_S``: a marker outside the labels, whose track
        # should take its column back after an occlusion as a labelled one does.
        for c, ok in zip(columns, np.isfinite(xyz).all(axis=1), strict=True):
            if ok and c not in self.index and UNNAMED.fullmatch(c):
                self.lived[c] = self.lived.get(c, 0) + 1
        new = [c for c in columns if c not in self.index and (
            not UNNAMED.fullmatch(c) or self.lived.get(c, 0) >= self.lasting)]
        if new:
            self.names += new
            self.index = {n: k for k, n in enumerate(self.names)}
            pad = np.full(self.history.shape[:1] + (len(new), 3), np.nan)
            self.history = np.concatenate([self.history, pad], axis=1)
            if self.prior is not None:
                self.prior = self.prior.reindexed(self.names)
            self.expect = None
            self.samples.clear()
        K = len(self.names)
        model_k = np.array([self.index.get(c, -1) for c in columns], np.int64)
        is_label = np.array([not UNNAMED.fullmatch(n) for n in self.names], bool)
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
        seen = np.isfinite(xyz).all(axis=1)
        taken = np.isfinite(Y).all(axis=1)
        out: dict[int, str] = {}
        tracks: dict[int, str] = {}
        unnamed = np.array([bool(UNNAMED.fullmatch(c)) for c in columns], bool)
        keys = [(0, c, xyz[c]) for c in np.flatnonzero(seen & unnamed).tolist()]
        if waiting is not None and waiting_xyz is not None:
            keys += [(1, int(t), waiting_xyz[i]) for i, t in enumerate(np.asarray(waiting))]
        alive = set()
        tellable = self.expect.candidate.any(axis=1)
        for kind, c, point in keys:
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
            k = choose(fit, total, outside, turned, steady, np.ones(len(cand), bool), sub,
                       len(buf))
            if k >= 0:
                a = int(cand[k])
                (tracks if kind else out)[c] = self.names[a]
                taken[a] = True
        for key in [key for key in self.samples if key not in alive]:
            del self.samples[key]  # a run's samples: gone with it
            self.age.pop(key, None)
        return out, tracks
