"""Naming tracks from a marker-set template: inexact graph matching of distances.

A template is one pose of named markers: a static trial (TRC), one frame of
any labelled TRC or C3D, or a BVH skeleton's joints in its rest pose
(:func:`load_template`). Markers on one body segment keep their distances
whatever the pose, so the template's inter-marker distances are matched to
the tracks' (:func:`match_template`): a quadratic assignment problem, solved
approximately by graduated assignment (Gold & Rangarajan, 1996, "A graduated
assignment algorithm for graph matching"):

- the compatibility of "track i is marker a and track j is marker b" is
  ``w_ij exp(-(d_ij - D_ab)^2 / (2 s_ij^2))`` for the pairs nearer than
  ``cutoff_mm`` in both (the local structure that survives a change of
  pose), where ``d_ij`` is the tracks' distance (its mean over the take so
  far), ``s_ij`` the tolerance (``sigma_mm`` plus the spread the distance had
  in the take) and ``w_ij`` favours pairs that stayed rigid;
- a soft assignment matrix is iterated ``M <- sinkhorn(exp(beta Q(M)))`` with
  ``Q(M)_ia = sum_jb C_iajb M_jb`` while ``beta`` grows, with slack rows and
  columns for tracks and names that match nothing; the result is rounded by
  a linear assignment.

Distances cannot tell a body from its mirror image: a solution may come out
mirrored left-right. Its handedness -- whether nearby marker quadruples turn
the template's way, the sign of their triple product -- says so
(``Match.handedness`` negative), and ``process`` warns.
A track is named only when enough of its neighbours agree with the name
(``min_support``); the rest keep ``M001``-style names.

:func:`label_table` names the columns of a whole take of tracks (what
``openmocap process --template`` does after tracking): the distance of each
pair of tracks is known over the take as a range (rigid pairs keep a narrow
one), a template distance inside the range counts, and every track segment
-- a marker that reappeared after an occlusion as a new track included --
is named on its own evidence: the long tracks by the matching, the short
ones by which free name agrees best with the named tracks around them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from openmocap.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class Template:
    """Named marker positions of one pose, mm, Z up."""

    names: list[str]
    xyz: np.ndarray  # (K, 3)
    source: str = ""

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        if len(self.names) != len(self.xyz):
            raise ValueError(f"{len(self.names)} names for {len(self.xyz)} positions")


def load_template(path: str | Path, frame: int | None = None) -> Template:
    """A template from a ``.trc`` or ``.c3d`` file (frame ``frame``, by default the first
    with the most markers) or a ``.bvh`` skeleton (its rest pose: every channel zero).

    Raises
    ------
    InputError
        A missing or unreadable file, a frame out of range, or fewer than four markers.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".trc", ".c3d", ".bvh"):
        raise InputError(path, "unknown template format (expected .trc, .c3d or .bvh)")
    if not path.is_file():
        raise InputError(path, "template file not found")
    if suffix == ".bvh":
        names, xyz = _rest_pose(path)
    else:
        from openmocap.motion.sources import load_motion

        motion = load_motion(path)
        present = np.isfinite(motion.xyz).all(axis=2)
        if frame is None:
            frame = int(np.argmax(present.sum(axis=1)))
        if not 0 <= frame < motion.n_frames:
            raise InputError(path, f"frame {frame} is out of range (0-{motion.n_frames - 1})")
        keep = present[frame]
        names = [n for n, k in zip(motion.names, keep, strict=True) if k]
        xyz = motion.xyz[frame, keep]
    if len(names) < 4:
        raise InputError(path, f"a template needs at least 4 markers, this one has {len(names)}")
    return Template(list(names), xyz, str(path))


def _rest_pose(path: Path) -> tuple[list[str], np.ndarray]:
    from openmocap.labels.bvh import BVH, read_bvh
    from openmocap.motion.bvh_markers import CMU_SCALE
    from openmocap.motion.sources import bvh_joint_markers

    bvh = read_bvh(path)
    rest = BVH(bvh.skeleton, bvh.frame_time, np.zeros((1, bvh.skeleton.n_channels)))
    motion = bvh_joint_markers(path, rest, CMU_SCALE, "y")
    return list(motion.names), motion.xyz[0]


# --- the matching --------------------------------------------------------------------------


@dataclass
class Match:
    """The result of :func:`match_template`.

    ``name`` (n,) int: the template marker each track is, -1 for none;
    ``support`` (n,) float: how many neighbours agree with that name;
    ``handedness``: nearby quadruples turning the template's way, less those
    turning the other (negative: the names are probably mirrored left-right).
    """

    name: np.ndarray
    support: np.ndarray
    handedness: float = 0.0


def match_template(
    template: Template,
    xyz: np.ndarray,
    *,
    distance: np.ndarray | None = None,
    spread: np.ndarray | None = None,
    sigma_mm: float = 10.0,
    cutoff_mm: float = 500.0,
    min_support: float = 2.0,
    fixed: dict[int, int] | None = None,
) -> Match:
    """Which template marker each of ``n`` tracks is.

    Parameters
    ----------
    template : the named pose.
    xyz : (n, 3) mm
        The tracks' positions now (for handedness, and distances if no ``distance``).
    distance, spread : (n, n) mm, optional
        Each pair's mean distance over the take and its standard deviation
        (NaN where never seen together).
    sigma_mm : how far a distance may differ from the template's.
    cutoff_mm : pairs farther apart than this (in both) are not compared.
    min_support : a track is named only if its name has this much agreement.
    fixed : track -> template index already known (kept, and used as anchors).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    if n == 0:
        return Match(np.empty(0, np.int64), np.empty(0))
    d = _pairwise(xyz) if distance is None else np.where(np.isfinite(distance), distance,
                                                         _pairwise(xyz))
    s = np.zeros((n, n)) if spread is None else np.nan_to_num(spread, nan=0.0)
    D = _pairwise(template.xyz)
    compat = _compatibility(d, s, D, sigma_mm, cutoff_mm)
    name = _best_assignment(compat, n, len(D), fixed)
    support = _support(compat, name)
    name[support < min_support] = -1
    return Match(name, support, _handedness(xyz, template.xyz, name))


def _best_assignment(compat: _Compat, n: int, K: int, fixed: dict[int, int] | None = None,
                     **schedule: float) -> np.ndarray:
    """Graduated assignment (``schedule``: :func:`_graduated`'s ``rate``, ``inner``...)
    rounded to a one-to-one assignment: (n,) template index, -1."""
    soft = _graduated(compat, n, K, fixed, **schedule)
    rows, cols = linear_sum_assignment(-soft)
    name = np.full(n, -1, np.int64)
    name[rows] = cols
    for i, a in (fixed or {}).items():
        name[i] = a
    return name


def _pairwise(x: np.ndarray) -> np.ndarray:
    return np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=2))


@dataclass
class _Compat:
    """The sparse compatibility tensor: entries (i, a, j, b) with their values."""

    i: np.ndarray
    a: np.ndarray
    j: np.ndarray
    b: np.ndarray
    value: np.ndarray


def _compatibility(d, s, D, sigma_mm: float, cutoff_mm: float) -> _Compat:
    n = len(d)
    ti, tj = np.nonzero((d < cutoff_mm) & ~np.eye(n, dtype=bool))
    tol = sigma_mm + s[ti, tj]
    pair, ta, tb, Dk = _template_pairs_within(D, cutoff_mm, d[ti, tj] - 3 * tol,
                                              d[ti, tj] + 3 * tol)
    gap = d[ti[pair], tj[pair]] - Dk
    weight = 1.0 / (1.0 + s[ti, tj] / sigma_mm)  # steady pairs say more
    value = weight[pair] * np.exp(-0.5 * (gap / tol[pair]) ** 2)
    return _Compat(ti[pair], ta, tj[pair], tb, value)


def _template_pairs_within(D, cutoff_mm: float, lower: np.ndarray, upper: np.ndarray):
    """For track pairs with template-distance windows ``[lower, upper]`` (p,), every template
    pair (a, b), a != b, closer than ``cutoff_mm`` whose distance ``D_ab`` lies inside:
    (track-pair index, a, b, D_ab), each (q,)."""
    K = len(D)
    ta, tb = np.nonzero((D < cutoff_mm) & ~np.eye(K, dtype=bool))
    order = np.argsort(D[ta, tb])
    ta, tb = ta[order], tb[order]
    Ds = D[ta, tb]
    lo = np.searchsorted(Ds, lower)
    count = np.searchsorted(Ds, upper) - lo
    pair = np.repeat(np.arange(len(lower)), count)
    k = lo[pair] + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    return pair, ta[k], tb[k], Ds[k]


def _graduated(c: _Compat, n: int, K: int, fixed: dict[int, int] | None,
               beta0: float = 0.5, beta_max: float = 40.0, rate: float = 1.15,
               inner: int = 3, start: np.ndarray | None = None,
               forbid: np.ndarray | None = None) -> np.ndarray:
    """The soft assignment (n, K) of graduated assignment (from ``start``, else uniform;
    pairs ``forbid`` (n, K) never)."""
    M = np.full((n, K), 1.0 / max(K, 1)) if start is None else start
    anchors = fixed or {}
    beta = beta0
    flat_ia = c.i * K + c.a
    while beta < beta_max:
        for _ in range(inner):
            Q = np.bincount(flat_ia, weights=c.value * M[c.j, c.b], minlength=n * K)
            logits = np.full((n + 1, K + 1), 0.0)
            logits[:n, :K] = beta * Q.reshape(n, K)
            if forbid is not None:
                logits[:n, :K][forbid] = -np.inf
            for i, a in anchors.items():
                logits[i, :K] = -np.inf
                logits[:n, a] = -np.inf
                logits[i, a] = beta * (Q.max() + 1.0)
            for _ in range(20):  # Sinkhorn, with the slack row and column left free
                logits[:n] -= _logsumexp(logits[:n], axis=1)
                logits[:, :K] -= _logsumexp(logits[:, :K], axis=0)
            M = np.exp(logits[:n, :K])
        beta *= rate
    return M


def _logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    """``log(sum(exp(x)))`` along ``axis``, dimensions kept: scipy's, without its checks (a
    tenth of the time on these small arrays, called thousands of times a match)."""
    top = np.max(x, axis=axis, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        return top + np.log(np.sum(np.exp(x - top), axis=axis, keepdims=True))


def _support(c: _Compat, name: np.ndarray) -> np.ndarray:
    """(n,) sum of compatibilities of each track's name with its neighbours' names."""
    n = len(name)
    ok = (name[c.i] == c.a) & (name[c.j] == c.b) & (c.a >= 0)
    return np.bincount(c.i[ok], weights=c.value[ok], minlength=n)


def _handedness(xyz: np.ndarray, txyz: np.ndarray, name: np.ndarray) -> float:
    """How many nearby quadruples turn the same way in the tracks and (named) in the template."""
    named = np.flatnonzero(name >= 0)
    if len(named) < 4:
        return 0.0
    p, t = xyz[named], txyz[name[named]]
    near = np.argsort(_pairwise(p), axis=1)[:, 1:4]
    vp = p[near] - p[:, None, :]
    vt = t[near] - t[:, None, :]
    dp, dt = np.linalg.det(vp), np.linalg.det(vt)
    scale = np.linalg.norm(vp, axis=2).prod(axis=1)
    firm = np.abs(dp) > 0.05 * scale
    same = np.sign(dp) == np.sign(dt)
    return float(same[firm].sum() - (~same)[firm].sum())


def _pairwise_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))


# --- a whole take ----------------------------------------------------------------------------


@dataclass
class TableLabels:
    """What :func:`label_table` found.

    ``names`` (n_columns,): the template name of each column, or None;
    ``placed``: how many template names were given to some column;
    ``support`` (n_columns,): agreement behind each name;
    ``handedness``: as for :class:`Match` (negative: probably mirrored).
    """

    names: list[str | None]
    placed: int
    support: np.ndarray
    handedness: float = 0.0


def label_table(
    xyz: np.ndarray,
    template: Template,
    *,
    columns: np.ndarray | None = None,
    sigma_mm: float = 10.0,
    cutoff_mm: float = 700.0,
    min_support: float = 2.0,
    min_frames: int = 10,
) -> TableLabels:
    """Name the columns of a take of tracks from a template.

    Parameters
    ----------
    xyz : (F, n, 3) mm
        The tracks over the take, NaN where a track has no sample.
    template : the named pose.
    columns : (n,) bool, optional
        Which columns may be named (default all).
    sigma_mm, cutoff_mm, min_support : as for :func:`match_template`; a
        template distance counts when it lies within ``sigma_mm`` of the
        range the pair's distance took in the take.
    min_frames : tracks with fewer samples are named after the others.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    F, n, _ = xyz.shape
    allowed = np.ones(n, bool) if columns is None else np.asarray(columns, bool)
    seen = np.isfinite(xyz).all(axis=2)
    count = seen.sum(axis=0)
    low, high, spread, together = _ranges(xyz, seen)
    D = _pairwise(template.xyz)
    main = np.flatnonzero(allowed & (count >= min_frames))
    names = np.full(n, -1, np.int64)
    support = np.zeros(n)
    if len(main) >= 2:
        sub = np.ix_(main, main)
        compat = _range_compatibility(low[sub], high[sub], spread[sub], together[sub], D,
                                      sigma_mm, cutoff_mm)
        name = _best_assignment(compat, len(main), len(D))
        sup = _support(compat, name)
        f = int(np.argmax(seen[:, main].sum(axis=1)))  # the busiest frame, for handedness
        hand = _handedness(np.nan_to_num(xyz[f, main]), template.xyz,
                           np.where(seen[f, main], name, -1))
        name[sup < min_support] = -1
        names[main], support[main] = name, sup
    _name_the_rest(names, support, allowed, seen, low, high, spread, together, D,
                   sigma_mm, cutoff_mm, min_support)
    placed = len({int(k) for k in names if k >= 0})
    out = [template.names[k] if k >= 0 else None for k in names.tolist()]
    return TableLabels(out, placed, support, hand if len(main) >= 2 else 0.0)


def _ranges(xyz: np.ndarray, seen: np.ndarray, step: int = 1):
    """Per pair of tracks: lowest and highest distance, its spread, frames seen together."""
    F, n, _ = xyz.shape
    low = np.full((n, n), np.inf)
    high = np.full((n, n), -np.inf)
    total = np.zeros((n, n))
    total2 = np.zeros((n, n))
    together = np.zeros((n, n))
    for f in range(0, F, step):
        idx = np.flatnonzero(seen[f])
        if len(idx) < 2:
            continue
        d = _pairwise(xyz[f, idx])
        ix = np.ix_(idx, idx)
        low[ix] = np.minimum(low[ix], d)
        high[ix] = np.maximum(high[ix], d)
        total[ix] += d
        total2[ix] += d * d
        together[ix] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / together
        spread = np.sqrt(np.maximum(total2 / together - mean * mean, 0.0))
    return low, high, np.nan_to_num(spread, nan=0.0), together


def _range_compatibility(low, high, spread, together, D, sigma_mm, cutoff_mm) -> _Compat:
    """Sparse compatibilities: template distance ``D_ab`` against each pair's range."""
    n = len(low)
    ti, tj = np.nonzero((together > 0) & (low < cutoff_mm) & ~np.eye(n, dtype=bool))
    pair, ta, tb, Dk = _template_pairs_within(D, cutoff_mm, low[ti, tj] - 3 * sigma_mm,
                                              high[ti, tj] + 3 * sigma_mm)
    gap = np.maximum(0.0, np.maximum(low[ti, tj][pair] - Dk, Dk - high[ti, tj][pair]))
    width = high[ti, tj] - low[ti, tj]
    weight = 1.0 / (1.0 + width / sigma_mm)  # a narrow range (a rigid pair) says more
    value = weight[pair] * np.exp(-0.5 * (gap / sigma_mm) ** 2)
    return _Compat(ti[pair], ta, tj[pair], tb, value)


def _name_the_rest(names, support, allowed, seen, low, high, spread, together, D,
                   sigma_mm, cutoff_mm, min_support) -> None:
    """Name the tracks left (short ones, and ones the matching left out), longest first, by the
    free name (not used by a track seen at the same time) that agrees best with the named."""
    n = len(names)
    order = np.argsort(-seen.sum(axis=0))
    for i in order.tolist():
        if names[i] >= 0 or not allowed[i]:
            continue
        named = np.flatnonzero((names >= 0) & (together[i] > 0) & (low[i] < cutoff_mm))
        if len(named) == 0:
            continue
        overlap = (seen[:, [i]] & seen[:, names >= 0]).any(axis=0)
        busy = set(names[names >= 0][overlap].tolist())
        free = np.array([a for a in range(len(D)) if a not in busy], np.int64)
        if len(free) == 0:
            continue
        target = D[free][:, names[named]]  # (free, named)
        gap = np.maximum(0.0, np.maximum(low[i, named][None] - target,
                                         target - high[i, named][None]))
        width = (high[i, named] - low[i, named])[None]
        score = (np.exp(-0.5 * (gap / sigma_mm) ** 2) / (1.0 + width / sigma_mm)).sum(axis=1)
        best = int(np.argmax(score))
        second = np.partition(score, -2)[-2] if len(score) > 1 else 0.0
        if score[best] >= min_support and score[best] >= second + 1.0:
            names[i] = free[best]
            support[i] = score[best]
    del n, spread
