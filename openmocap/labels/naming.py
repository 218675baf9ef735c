"""Names that stick, offline: :func:`name_table` names a whole take's tracks again.

``openmocap process`` runs it after tracking. The tracker's columns are cut into
fragments (runs without a gap or a jump, :func:`fragments`); the fragments the labels
named seed the names (or, with no labels, a model's reference pose matched to the
tracks); then fragments are named longest first, round after round, by the tests of
:mod:`~openmocap.labels.fit`, each name written over the fragment's whole extent -- a name
found at frame k names the earlier frames too, and the fragments of one marker join in
one column. The take's own named data teach the distances again each round (a given
model is the prior for the pairs the take has not shown yet); a fragment that no longer
fits its name loses it, two markers that fit better exchanged are swapped back, and runs
that misfit their partners are cut off and tried again. A marker no name fits becomes a
marker of its own (``M###``) that its other fragments join; duplicates of named markers,
blips and static points (reflections) are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from openmocap.labels.fit import (
    AGREE,
    MAX_MISFIT,
    Expectation,
    PairStatistics,
    candidate_scores,
    choose,
    distance_noise,
    pair_row,
    placed_where_expected,
    robust_statistics,
    swapped_frames,
)
from openmocap.labels.model import MarkerModel
from openmocap.labels.names import UNNAMED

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
SWAP_FRAMES = 3
"""Two markers are swapped over a run of this many frames that fit better exchanged."""
NEAR_MM = 400.0
REFERENCE_S = 0.3
MAX_UNNAMED = 200
STAT_FRAMES = 300
"""The pair statistics of a long take are taken over this many frames of it, evenly."""
LASTING_S = 0.15
"""An unnamed column seen this long is a marker of its own (live)."""
"""The labels' first seconds, the reference a swap is told by."""
SHORT_FRAMES = 10
"""Fragments shorter than this must fit closely to be named (see :func:`_tight`)."""


@dataclass
class Fragment:
    """Frames ``start:stop`` of column ``column``: one marker's samples, no gap, no jump."""

    column: int
    start: int
    stop: int
    name: int = -1
    strikes: dict[int, int] = field(default_factory=dict)
    """Times each name was found not to fit (it is tried again twice, then never)."""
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
    first: dict[int, int] = {}  # column -> its first fragment
    for i, fr in enumerate(frags):
        first.setdefault(fr.column, i)
    P = np.full((F, K + n_spare, 3), np.nan)
    owner = np.full((F, K + n_spare), -1, np.int64)

    pair_stats = PairStatistics(P, max_frames=STAT_FRAMES)

    def assign(i: int, a: int) -> None:
        fr = frags[i]
        fr.name = a
        P[fr.start:fr.stop, a] = xyz[fr.start:fr.stop, fr.column]
        owner[fr.start:fr.stop, a] = i
        pair_stats.changed(a)

    def unassign(i: int) -> None:
        fr = frags[i]
        mine = owner[fr.start:fr.stop, fr.name] == i
        P[fr.start:fr.stop, fr.name][mine] = np.nan
        owner[fr.start:fr.stop, fr.name][mine] = -1
        pair_stats.changed(fr.name)
        fr.name = -1

    trusted = set()
    for column, name in seeds.items():
        i = first.get(column)
        if i is not None and (owner[frags[i].start:frags[i].stop, index[name]] < 0).all():
            assign(i, index[name])
            trusted.add(i)
    if not trust_seeds and prior is not None:
        trusted.clear()
        judge = Expectation.of(prior, noise_mm=noise)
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
        return Expectation.of_statistics(pair_stats.get(), prior, noise_mm=noise)

    # The labels' first frames say what the marker set is like before anything else: a
    # pair the tracker swapped soon after (two markers of a foot) is put right first.
    start = int(np.flatnonzero(np.isfinite(P).all(axis=2).any(axis=1))[0]) if (
        np.isfinite(P).any()) else 0
    early = P.copy()
    early[start + max(SWAP_FRAMES, round(REFERENCE_S * rate)):] = np.nan
    _fix_swaps(frags, P, owner, Expectation.of_table(early, prior, noise_mm=noise), assign,
               unassign, split, before=start + max(SWAP_FRAMES, round(REFERENCE_S * rate)))

    given = unnamed_names or []

    def tracked(fr: Fragment) -> int:
        """The name the tracker gave fragment ``fr``'s column, if a marker's (-1: none)."""
        return index.get(given[fr.column], -1) if fr.column < len(given) else -1

    def settle() -> None:
        """Name, check, put swaps right, round after round until nothing changes."""
        for _round in range(MAX_ROUNDS):
            order = sorted(range(len(frags)), key=lambda i: -len(frags[i]))
            expect = expectation()
            changed = False
            for i in order:
                fr = frags[i]
                if fr.name < 0:
                    a = _best_name(xyz, fr, P, owner, expect, _round, tracked=tracked(fr))
                    if a >= 0:
                        assign(i, a)
                        changed = True
            # What the names learnt since may show wrong: a fragment that no longer fits its
            # name, judged on what the others of that name teach, loses it (for two rounds;
            # the third time, for good: Fragment.ban).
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
                row = pair_row(Ps, fr.name, rows)  # Ps as it is now (names come and go)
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
    expect = expectation()
    for i in sorted(range(len(frags)), key=lambda i: -len(frags[i])):
        fr = frags[i]
        a = tracked(fr)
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
        else:
            column = extra.setdefault(fr.column, np.full((F, 3), np.nan))
            column[fr.start:fr.stop] = x
    out_names = names[:K_out]
    cols = [P[:, :K_out]]
    column_of = np.array([f.column for f in frags] + [-1])
    source = [np.where(owner[:, :K_out] >= 0, column_of[owner[:, :K_out]], -1)]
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
    return choose(fit, total, out, turned, steady, sub, len(frames), len(fr)) == 0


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
               expect: Expectation, now: int, only: np.ndarray | None = None,
               tracked: int = -1) -> int:
    """The name fragment ``fr`` takes this round (-1: none yet). ``tracked`` is the name the
    tracker follows its column with (-1: none): free and unobjected to, it wins; and another
    name beats it only by fitting better on the partners the two share (the tracker kept
    or took back that column by the same distances; the marker of the other side of a
    symmetric segment, with fewer partners to fit, may fit as well)."""
    free = (owner[fr.start:fr.stop] < 0).all(axis=0)
    if only is not None:
        free &= only
    free[fr.banned(now)] = False
    tracked = tracked if tracked >= 0 and free[tracked] else -1
    if tracked >= 0 and _no_objection(xyz, fr, tracked, P, expect):
        return tracked
    cand = np.flatnonzero(free & expect.candidate.any(axis=1))  # free names it can tell
    if len(cand) == 0:
        return -1
    frames = _sample(fr)
    x = xyz[frames, fr.column]
    sub = expect.rows(cand)
    fit, total, out, turned, steady = candidate_scores(x, P[frames], sub)
    k = choose(fit, total, out, turned, steady, sub, len(frames), len(fr))
    if k < 0:
        return -1
    a = int(cand[k])
    if tracked >= 0 and a != tracked and not _fits_better(x, P[frames], a, tracked, expect):
        a = tracked
    if not placed_where_expected(x, frames, a, P, expect) or (
            len(fr) < SHORT_FRAMES and not _tight(x, P[frames], a, expect)):
        fr.ban(a, now)
        return -1
    return a


def _fits_better(x: np.ndarray, named: np.ndarray, a: int, b: int, expect: Expectation
                 ) -> bool:
    """Whether samples ``x`` (S, 3) fit name ``a`` better than ``b`` on the rigid partners
    the two names share (seen in ``named`` (S, K, 3)): more of their distances agree."""
    shared = np.flatnonzero(expect.candidate[a] & expect.candidate[b])
    shared = shared[(shared != a) & (shared != b)]
    if len(shared) == 0:
        return True
    fit, total, _, _, _ = candidate_scores(x, named, expect.rows(np.array([a, b])))
    fit, total = fit[:, shared], total[:, shared]
    share = fit.sum(axis=1) / np.maximum(total.sum(axis=1), 1)
    return bool(total.sum() > 0 and share[0] > share[1])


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


def _fix_swaps(frags, P, owner, expect, assign, unassign, split, before: int | None = None
               ) -> bool:
    """Exchange the names of two named markers over each run of ``SWAP_FRAMES`` or more
    frames where they fit better swapped (:func:`swapped_frames`), of the runs that begin
    before frame ``before`` (None: all). True when any were."""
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
                if e - s < SWAP_FRAMES or (before is not None and s >= before):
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
