"""One take's marker table from chunks tracked apart, each overlapping the one before.

A chunk tracked from frame ``start`` knows nothing of the frames before it: its
markers get columns ``M001``... of its own, in its own order. Each chunk's
first frames repeat the previous chunk's last ones (the overlap), long
enough for its tracker to find the same markers the same way; there a
column of the chunk and a column of the one before that hold the very same
3D points (triangulated from the same POIs, so equal to the last bit) are
one marker. The chunk's later frames go to those columns; a column with no
partner is a marker that appeared later and takes the next free ``M###`` name,
as the tracker of the whole take would have named it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

_UNNAMED = re.compile(r"M(\d+)")


@dataclass
class Chunk:
    """Frames ``start`` to ``start + len(xyz)`` of a take, tracked alone."""

    start: int
    names: list[str]
    xyz: np.ndarray
    """(F, n, 3) positions, NaN where missing."""
    residual: np.ndarray
    """(F, n) reprojection error, px."""
    born: np.ndarray
    """(n,) the chunk's frame (from 0) each column appeared at."""
    fill: tuple[np.ndarray, ...] | None = None
    """Samples to write where the columns have none: the points of tracks before they had
    a column, as :meth:`~openmocap.reconstruction.tracking.TrackingReconstructor.tentative`
    gives them (frames from 0, columns, positions, residuals, cameras, the frame each track
    got its column)."""

    cameras: np.ndarray | None = None
    """(F, n, C) bool, the cameras that saw each sample (None: not known)."""

    @property
    def stop(self) -> int:
        return self.start + len(self.xyz)


@dataclass
class Seam:
    """How one chunk was joined to the one before."""

    start: int
    """The chunk's first frame (its overlap begins there)."""
    owned: int
    """Its first frame after the overlap (the frames it gives the take)."""
    matched: int
    """Columns found in the previous chunk."""
    new: int
    """Columns that became new markers."""
    dropped: int
    """Columns seen in the overlap only (nothing to give)."""
    differing: int
    """Samples of the overlap's last frame that differ from the previous chunk's
    (0 when the two trackers agree at the seam)."""


@dataclass
class Stitched:
    names: list[str]
    xyz: np.ndarray
    """(F, n, 3)."""
    residual: np.ndarray
    """(F, n)."""
    seams: list[Seam] = field(default_factory=list)
    cameras: np.ndarray | None = None
    """(F, n, C) bool, when every chunk has its own (:attr:`Chunk.cameras`)."""


def chunk_ranges(n_frames: int, n_chunks: int, overlap: int, settle: int = 0
                 ) -> list[tuple[int, int, int]]:
    """``(start, owned, stop)`` of each chunk: it tracks ``[start, stop)`` and gives the
    take ``[owned, stop)``; ``owned - start`` is the overlap (0 for the first chunk).

    No chunk but the first starts before frame ``settle`` (labels clicked at
    frame 0 go on naming tracks for a while: the first chunk sees that through).
    The other chunks own equal shares of the rest; fewer chunks than asked when
    the take is too short for that (the second chunk must begin after frame 0).
    """
    if n_frames < 1 or n_chunks < 1 or overlap < 0 or settle < 0:
        raise ValueError("need n_frames >= 1, n_chunks >= 1, overlap >= 0 and settle >= 0")
    for n in range(n_chunks, 1, -1):
        first = max(round(n_frames / n), settle + overlap)
        share = (n_frames - first) / (n - 1)
        if share >= 1 and first > overlap:
            edges = [0, *np.linspace(first, n_frames, n).round().astype(int).tolist()]
            return [(max(0, a - overlap), a, b) for a, b in zip(edges[:-1], edges[1:],
                                                                strict=True)]
    return [(0, 0, n_frames)]


def stitch(chunks: list[Chunk], reserved: list[str] | tuple[str, ...] = ()) -> Stitched:
    """The take's columns from ``chunks``, in frame order, each starting inside the one before
    (the first at the take's frame 0, with the labels' names).

    ``reserved`` are names the tracker never gives an unlabelled marker (the
    labels'): new markers skip them, as :class:`~openmocap.tracking.tracks3d.
    Tracks3D` does.
    """
    if not chunks:
        raise ValueError("no chunks to stitch")
    first = chunks[0]
    names = list(first.names)
    taken = set(names) | set(reserved)
    next_m = 1 + max((int(m.group(1)) for n in names if (m := _UNNAMED.fullmatch(n))),
                     default=0)
    maps = [np.arange(len(first.names))]
    owned = [first.start]
    seams = []
    for k in range(1, len(chunks)):
        prev, cur = chunks[k - 1], chunks[k]
        own = prev.stop
        if not prev.start < cur.start <= own <= cur.stop:
            raise ValueError(f"chunk {k} ([{cur.start}, {cur.stop})) does not overlap the end "
                             f"of chunk {k - 1} ([{prev.start}, {prev.stop}))")
        match, differing = _match(prev, maps[-1], cur, own)
        mapping = np.full(len(cur.names), -1, np.int64)
        n_new = n_dropped = 0
        after = own - cur.start
        gives = np.isfinite(cur.xyz[after:]).all(axis=2).any(axis=0) | (cur.born >= after)
        for j in range(len(cur.names)):
            if match[j] >= 0:
                mapping[j] = match[j]
            elif gives[j]:
                while f"M{next_m:03d}" in taken:
                    next_m += 1
                name = f"M{next_m:03d}"
                next_m += 1
                taken.add(name)
                names.append(name)
                mapping[j] = len(names) - 1
                n_new += 1
            else:
                n_dropped += 1
        seams.append(Seam(cur.start, own, int((match >= 0).sum()), n_new, n_dropped, differing))
        maps.append(mapping)
        owned.append(own)
    n_frames = chunks[-1].stop - first.start
    xyz = np.full((n_frames, len(names), 3), np.nan)
    residual = np.full((n_frames, len(names)), np.nan)
    known = all(c.cameras is not None for c in chunks)
    cameras = np.zeros((n_frames, len(names), first.cameras.shape[2]), bool) if known else None
    for chunk, mapping, own in zip(chunks, maps, owned, strict=True):
        rows = slice(own - first.start, chunk.stop - first.start)
        keep = mapping >= 0
        xyz[rows, mapping[keep]] = chunk.xyz[own - chunk.start:, keep]
        residual[rows, mapping[keep]] = chunk.residual[own - chunk.start:, keep]
        if cameras is not None:
            cameras[rows, mapping[keep]] = chunk.cameras[own - chunk.start:, keep]
    for chunk, mapping, own in zip(chunks, maps, owned, strict=True):
        if chunk.fill is None:
            continue
        f, c, points, res, seen, confirmed = chunk.fill
        at = f + chunk.start - first.start
        # A track's samples belong to the chunk it got its column in (within the frames the
        # chunk gives): the same event as in the whole take.
        take = (confirmed + chunk.start >= own) & (mapping[c] >= 0)
        at, col, points, res, seen = (at[take], mapping[c[take]], points[take], res[take],
                                      seen[take])
        empty = ~np.isfinite(xyz[at, col]).all(axis=1)
        xyz[at[empty], col[empty]] = points[empty]
        residual[at[empty], col[empty]] = res[empty]
        if cameras is not None and seen.shape[1] == cameras.shape[2]:
            cameras[at[empty], col[empty]] = seen[empty]
    return Stitched(names, xyz, residual, seams, cameras)


def _match(prev: Chunk, prev_map: np.ndarray, cur: Chunk, own: int
           ) -> tuple[np.ndarray, int]:
    """(n_cur,) the take's column of each of ``cur``'s columns (-1: none), from the overlap
    ``[cur.start, own)``; and how many samples of the overlap's last frame differ.

    A column goes to the previous chunk's column that holds the same point at the
    latest overlap frame where it holds one the previous chunk has; each of the
    take's columns takes at most one (the later agreement wins).
    """
    a = prev.xyz[cur.start - prev.start: own - prev.start]  # (O, n_prev, 3)
    b = cur.xyz[: own - cur.start]  # (O, n_cur, 3)
    n_take = int(prev_map.max(initial=-1)) + 1
    seen_a = np.isfinite(a).all(axis=2)
    seen_b = np.isfinite(b).all(axis=2)
    # Equal to the last bit: the same POIs triangulate to the same point.
    same = (a[:, :, None, :] == b[:, None, :, :]).all(axis=3)  # (O, n_prev, n_cur)
    same &= seen_a[:, :, None] & seen_b[:, None, :]
    last = np.full((a.shape[1], b.shape[1]), -1, np.int64)
    hit = same.any(axis=0)
    last[hit] = len(a) - 1 - np.argmax(same[::-1], axis=0)[hit]
    match = np.full(b.shape[1], -1, np.int64)
    owner = np.full(n_take, -1, np.int64)
    for j in np.argsort(-last.max(axis=0, initial=-1), kind="stable").tolist():
        i = int(np.argmax(last[:, j])) if last.shape[0] else 0
        if last.shape[0] == 0 or last[i, j] < 0 or prev_map[i] < 0:
            continue
        g = int(prev_map[i])
        if owner[g] < 0:
            owner[g] = j
            match[j] = g
    differing = 0
    if len(a):
        at_a = np.full((n_take, 3), np.nan)
        ok = prev_map >= 0
        at_a[prev_map[ok]] = a[-1, ok]
        at_b = np.full((n_take, 3), np.nan)
        ok = match >= 0
        at_b[match[ok]] = b[-1, ok]
        unmatched_b = int((seen_b[-1] & (match < 0)).sum())
        both = np.isfinite(at_a).all(axis=1) | np.isfinite(at_b).all(axis=1)
        differing = int((both & ~(at_a == at_b).all(axis=1)).sum()) + unmatched_b
    return match, differing
