"""Per-frame rigid-body poses from unlabelled 3D markers.

:class:`BodySolver` is called once per frame, in frame order. For each body it

1. takes the points that carry the body's marker names, if any;
2. follows a body tracked in the last frames: its markers are predicted (constant
   velocity) and each takes the nearest free point within a gate;
3. identifies a body it does not follow by its distance signature: every triple of free
   points whose three distances match three of the layout's is a hypothesis, fitted
   (Kabsch, :func:`~openmocap.reconstruction.rigid.rigid_fit`) and completed with the free
   points where its other markers fall. The hypothesis with the most markers wins, unless
   another one (another body, or the same body placed otherwise) explains as many of the
   same points: then the frame is left untracked for those bodies, rather than risk a swap;
4. checks every pose: the mean marker residual and every pairwise distance against the
   layout (the signature), with an outlying marker dropped when 4 or more remain.

A pose that fails a check is not reported (``tracked`` False).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from openmocap.bodies.model import BodyPoses, RigidBody, check_bodies
from openmocap.reconstruction.rigid import rigid_fit

TOLERANCE_MM = 4.0
"""Default: how far a measured distance between two of a body's markers may be from the
layout's (mm). Bodies told apart by distance must differ by more than twice this."""
MAX_RESIDUAL_MM = 2.0
"""Default: the largest mean distance of a body's markers to their fitted places (mm)."""
GATE_MM = 25.0
"""How far a followed marker may be from its predicted place (mm), one frame after the last
pose; it grows with the frames since then."""
NEAR_MM = 100.0
"""A body lost for :data:`HOLD_FRAMES` frames at most is looked for this near (plus its gate and
its own size) to where it was heading."""
HOLD_FRAMES = 10
"""A body lost for longer than this many frames is identified afresh."""


class BodySolver:
    """Rigid-body poses, frame after frame, from unlabelled (or named) 3D points.

    Parameters
    ----------
    bodies : the definitions, in the order the poses report them.
    rate : frames per second (the prediction's clock).
    tolerance : distance tolerance of the signature, mm (default :data:`TOLERANCE_MM`).
    max_residual : largest mean marker residual of a pose, mm (default
        :data:`MAX_RESIDUAL_MM`).
    """

    def __init__(self, bodies: list[RigidBody], rate: float = 100.0, *,
                 tolerance: float = TOLERANCE_MM, max_residual: float = MAX_RESIDUAL_MM) -> None:
        self.bodies = check_bodies(list(bodies))
        self.rate = float(rate)
        self.tolerance = float(tolerance)
        self.max_residual = float(max_residual)
        self.marker_names: list[str] = [m for b in self.bodies for m in b.markers]
        self._index = {m: i for i, m in enumerate(self.marker_names)}
        sizes = np.array([len(b.layout) for b in self.bodies], np.int64)
        self._start = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._size = sizes
        n_max = int(sizes.max()) if len(sizes) else 0
        self._n_max = n_max
        n_bodies = len(self.bodies)
        self._layout = np.full((n_bodies, n_max, 3), np.nan)
        self._slot = np.zeros((n_bodies, n_max), bool)
        for b, body in enumerate(self.bodies):
            self._layout[b, :len(body.layout)] = body.layout
            self._slot[b, :len(body.layout)] = True
        self._pivot = np.array([b.pivot for b in self.bodies]).reshape(n_bodies, 3)
        self._dist = [b.distances for b in self.bodies]
        self._triples = [np.array(list(itertools.combinations(range(len(b.layout)), 3)),
                                  np.int64) for b in self.bodies]
        self._template = BodyPoses.untracked(self.bodies)
        self.reset()

    def reset(self) -> None:
        """Forget the past: the next frame identifies every body afresh."""
        n = len(self.bodies)
        self._R = np.tile(np.eye(3), (n, 1, 1))
        self._t = np.zeros((n, 3))
        self._v = np.zeros((n, 3))
        self._w = np.zeros((n, 3))  # rotation vector per frame
        self._age = np.full(n, HOLD_FRAMES + 1, np.int64)

    # ------------------------------------------------------------------ per frame
    def solve(self, xyz: np.ndarray, names: Sequence[str] | None = None
              ) -> tuple[BodyPoses, np.ndarray]:
        """One frame's poses.

        Parameters
        ----------
        xyz : (M, 3) points, mm; NaN rows are missing.
        names : (M,) their names, or None; a point named as one of a body's markers is
            taken as that marker (if the pose it gives passes the checks).

        Returns
        -------
        poses : BodyPoses of every body.
        assigned : (M,) int64, the index in :attr:`marker_names` of the body marker each
            point is, -1 for none.
        """
        pts = np.asarray(xyz, np.float64).reshape(-1, 3)
        n_pts = len(pts)
        n_bodies = len(self.bodies)
        valid = np.isfinite(pts).all(axis=1)
        match = np.full((n_bodies, self._n_max), -1, np.int64)
        if names is not None and n_pts:
            hint = np.fromiter((self._index.get(n, -1) for n in names), np.int64, n_pts)
            hint[~valid] = -1
            named = np.flatnonzero(hint >= 0)
            if len(named):
                g = hint[named]
                b = np.searchsorted(self._start, g, side="right") - 1
                match[b, g - self._start[b]] = named
        followed = self._age <= HOLD_FRAMES
        if followed.any() and n_pts:
            self._follow(pts, valid, match, followed)
        R = np.full((n_bodies, 3, 3), np.nan)
        t = np.full((n_bodies, 3), np.nan)
        residual = np.full(n_bodies, np.nan)
        ok = np.zeros(n_bodies, bool)
        counted = (match >= 0).sum(axis=1) >= 3
        if counted.any():
            self._fit(pts, match, counted, R, t, residual, ok)
        match[~ok] = -1
        lost = ~ok
        if lost.any() and valid.sum() >= 3:
            used = np.zeros(n_pts, bool)
            used[match[match >= 0]] = True
            free = np.flatnonzero(valid & ~used)
            if len(free) >= 3:
                self._identify(pts, free, np.flatnonzero(lost), match, R, t, residual, ok)
        return self._report(pts, match, R, t, residual, ok)

    def _follow(self, pts: np.ndarray, valid: np.ndarray, match: np.ndarray,
                followed: np.ndarray) -> None:
        """Fill ``match`` for followed bodies: each predicted marker takes the nearest free
        point within the gate (a point wanted by two markers goes to the nearer)."""
        bodies = np.flatnonzero(followed)
        steps = (self._age[bodies] + 1).astype(np.float64)
        turn = _matrix_from_rotvec(self._w[bodies] * steps[:, None])
        R = turn @ self._R[bodies]
        t = self._t[bodies] + self._v[bodies] * steps[:, None]
        pred = np.einsum("bij,bnj->bni", R, self._layout[bodies]) + t[:, None]  # (b, n, 3)
        want = self._slot[bodies] & (match[bodies] < 0)
        taken = np.zeros(len(pts), bool)
        taken[match[match >= 0]] = True
        free = valid & ~taken
        if not want.any() or not free.any():
            return
        flat = pred[want]  # (k, 3)
        d = np.linalg.norm(flat[:, None] - pts[None], axis=-1)
        d[:, ~free] = np.inf
        best = np.argmin(d, axis=1)
        dist = d[np.arange(len(flat)), best]
        gate = np.repeat(GATE_MM * np.minimum(steps, 4.0), want.sum(axis=1))
        good = dist <= gate
        # A point wanted by two markers: the nearer keeps it.
        order = np.lexsort((dist, best))
        first = np.ones(len(order), bool)
        first[1:] = best[order][1:] != best[order][:-1]
        keep = np.zeros(len(flat), bool)
        keep[order[first]] = True
        good &= keep
        rows, cols = np.nonzero(want)
        sub = match[bodies]
        sub[rows[good], cols[good]] = best[good]
        match[bodies] = sub

    def _fit(self, pts: np.ndarray, match: np.ndarray, which: np.ndarray, R: np.ndarray,
             t: np.ndarray, residual: np.ndarray, ok: np.ndarray) -> None:
        """Fit the bodies ``which`` to their matched points; keep the poses that pass."""
        bodies = np.flatnonzero(which)
        m = match[bodies]
        Rb, tb, res, m = self._fit_matched(pts, bodies, m)
        sig = self._signature_ok(pts, bodies, m)
        good = (res <= self.max_residual) & sig & ((m >= 0).sum(axis=1) >= 3)
        # A failed body with 4 or more markers: one of them may be astray (a merge, a ghost
        # taken for it); without the one farthest from its fitted place, try again.
        retry = ~good & ((m >= 0).sum(axis=1) >= 4)
        while retry.any():
            k = np.flatnonzero(retry)
            Rk, tk, _ = rigid_fit(self._layout[bodies[k]], np.where(
                (m[k] >= 0)[..., None], pts[np.maximum(m[k], 0)], np.nan),
                (m[k] >= 0).astype(np.float64))
            fitted = np.einsum("bij,bnj->bni", Rk, self._layout[bodies[k]]) + tk[:, None]
            err = np.linalg.norm(fitted - pts[np.maximum(m[k], 0)], axis=-1)
            worst = np.argmax(np.where(m[k] >= 0, err, -1.0), axis=1)
            m[k, worst] = -1
            R2, t2, r2, m2 = self._fit_matched(pts, bodies[k], m[k])
            ok2 = (r2 <= self.max_residual) & self._signature_ok(pts, bodies[k], m2) & (
                (m2 >= 0).sum(axis=1) >= 3)
            m[k] = m2
            Rb[k], tb[k], res[k] = R2, t2, r2
            good[k] = ok2
            retry = ~good & ((m >= 0).sum(axis=1) >= 4)
        match[bodies] = np.where(good[:, None], m, -1)
        R[bodies[good]], t[bodies[good]] = Rb[good], tb[good]
        residual[bodies[good]] = res[good]
        ok[bodies[good]] = True

    def _fit_matched(self, pts: np.ndarray, bodies: np.ndarray, m: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Batched fit of ``bodies`` (k,) to the points ``m`` (k, n) (-1: unseen); with 4 or
        more markers, the worst one is dropped when it lies beyond the tolerance, and the
        fit redone. Returns R, t, mean residual (mm) and the match used."""
        m = m.copy()
        src = self._layout[bodies]
        for _ in range(2):
            seen = m >= 0
            dst = np.where(seen[..., None], pts[np.maximum(m, 0)], np.nan)
            Rb, tb, _ = rigid_fit(src, dst, seen.astype(np.float64))
            fitted = np.einsum("bij,bnj->bni", Rb, src) + tb[:, None]
            err = np.linalg.norm(fitted - dst, axis=-1)
            err = np.where(seen, err, np.nan)
            count = seen.sum(axis=1)
            worst = np.argmax(np.where(seen, err, -1.0), axis=1)
            worst_err = err[np.arange(len(bodies)), worst]
            drop = (count >= 4) & (worst_err > self.tolerance)
            if not drop.any():
                break
            m[np.flatnonzero(drop), worst[drop]] = -1
        res = np.where(seen, err, 0.0).sum(axis=1) / np.maximum(count, 1)
        return Rb, tb, np.where(count >= 3, res, np.inf), m

    def _signature_ok(self, pts: np.ndarray, bodies: np.ndarray, m: np.ndarray) -> np.ndarray:
        """(k,) bool: every distance between a body's matched points is its layout's, within
        the tolerance."""
        seen = m >= 0
        p = np.where(seen[..., None], pts[np.maximum(m, 0)], np.nan)
        d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
        layout = self._layout[bodies]
        ref = np.linalg.norm(layout[:, :, None] - layout[:, None], axis=-1)
        both = seen[:, :, None] & seen[:, None]
        bad = both & ~(np.abs(d - ref) <= self.tolerance)
        return ~bad.any(axis=(1, 2))

    def _identify(self, pts: np.ndarray, free: np.ndarray, lost: np.ndarray, match: np.ndarray,
                  R: np.ndarray, t: np.ndarray, residual: np.ndarray, ok: np.ndarray) -> None:
        """Find the ``lost`` bodies among the ``free`` points by their distance signature; a
        body lost in the last :data:`HOLD_FRAMES` frames is looked for near where it was
        heading only (within :data:`NEAR_MM` and its gate, from its layout's reach)."""
        P = pts[free]
        E_all = np.linalg.norm(P[:, None] - P[None], axis=-1)
        tol = self.tolerance
        hyps: list[tuple[int, np.ndarray, float]] = []  # (body, match (n,) in pts, residual)
        all_free = free
        for b in lost:
            free, E = all_free, E_all
            if self._age[b] <= HOLD_FRAMES:
                steps = float(self._age[b] + 1)
                centroid = self._layout[b, self._slot[b]].mean(axis=0)
                reach = np.linalg.norm(self._layout[b, self._slot[b]] - centroid, axis=1).max()
                centre = self._R[b] @ centroid + self._t[b] + self._v[b] * steps
                near = np.linalg.norm(P - centre, axis=1) <= reach + NEAR_MM + GATE_MM * steps
                if near.sum() < 3:
                    continue
                free, E = all_free[near], E_all[np.ix_(near, near)]
            D = self._dist[b]
            tri = self._triples[b]
            found = []
            for a, c, e in tri:
                close_ac = np.abs(E - D[a, c]) <= tol
                i, j = np.nonzero(close_ac)
                if not len(i):
                    continue
                ks = (np.abs(E[i] - D[a, e]) <= tol) & (np.abs(E[j] - D[c, e]) <= tol)
                h, k = np.nonzero(ks)
                if not len(h):
                    continue
                cand = np.full((len(h), self._n_max), -1, np.int64)
                cand[:, a], cand[:, c], cand[:, e] = free[i[h]], free[j[h]], free[k]
                found.append(cand)
            if not found:
                continue
            cand = np.unique(np.concatenate(found), axis=0)
            cand = self._complete(pts, free, b, cand)
            bodies = np.full(len(cand), b, np.int64)
            _, _, res, cand = self._fit_matched(pts, bodies, cand)
            sig = self._signature_ok(pts, bodies, cand)
            keep = (res <= self.max_residual) & sig & ((cand >= 0).sum(axis=1) >= 3)
            for row, r in zip(cand[keep], res[keep], strict=True):
                hyps.append((int(b), row, float(r)))
        if not hyps:
            return
        # The hypotheses explaining the most markers first, then the best fitting.
        hyps.sort(key=lambda h: (-(h[1] >= 0).sum(), h[2]))
        sets = [frozenset(h[1][h[1] >= 0].tolist()) for h in hyps]
        counts = [len(s) for s in sets]
        taken: set[int] = set()
        done: set[int] = set()
        for k, (b, row, _) in enumerate(hyps):
            if b in done or sets[k] & taken:
                continue
            rival = any(counts[q] >= counts[k] and (sets[q] & sets[k])
                        and (hyps[q][0] != b or not np.array_equal(hyps[q][1], row))
                        for q in range(len(hyps)) if q != k and hyps[q][0] not in done
                        and not sets[q] & taken)
            if rival:
                continue
            match[b] = row
            done.add(b)
            taken |= sets[k]
        chosen = np.array(sorted(done), np.int64)
        if len(chosen):
            which = np.zeros(len(self.bodies), bool)
            which[chosen] = True
            self._fit(pts, match, which, R, t, residual, ok)

    def _complete(self, pts: np.ndarray, free: np.ndarray, b: int, cand: np.ndarray
                  ) -> np.ndarray:
        """Hypotheses ``cand`` (h, n) of three markers, with the body's other markers taken
        from the free points where the triple's fit puts them (within the tolerance)."""
        n = int(self._size[b])
        seen = cand >= 0
        src = np.broadcast_to(self._layout[b], cand.shape + (3,))
        dst = np.where(seen[..., None], pts[np.maximum(cand, 0)], np.nan)
        Rb, tb, spread = rigid_fit(src, dst, seen.astype(np.float64))
        fitted = np.einsum("hij,hnj->hni", Rb, src[:, :n]) + tb[:, None]  # (h, n, 3)
        d = np.linalg.norm(fitted[:, :, None] - pts[free][None, None], axis=-1)  # (h, n, K)
        best = np.argmin(d, axis=2)
        near = np.take_along_axis(d, best[..., None], axis=2)[..., 0] <= self.tolerance
        out = cand.copy()
        fill = ~seen[:, :n] & near
        sub = out[:, :n]
        sub[fill] = free[best[fill]]
        out[:, :n] = sub
        # A point taken twice in one hypothesis: keep only the triple's.
        for col in range(n):
            dup = (out[:, :, None] == out[:, None, col:col + 1]).sum(axis=1)[:, 0] > 1
            dup &= ~seen[:, col] & (out[:, col] >= 0)
            out[dup, col] = -1
        thin = spread[:, 1] < 1e-6 * np.maximum(spread[:, 0], 1e-12)  # collinear: no rotation
        out[thin] = -1
        return out

    def _report(self, pts: np.ndarray, match: np.ndarray, R: np.ndarray, t: np.ndarray,
                residual: np.ndarray, ok: np.ndarray) -> tuple[BodyPoses, np.ndarray]:
        """Poses, the assignment, and the state for the next frame's prediction."""
        n_bodies = len(self.bodies)
        assigned = np.full(len(pts), -1, np.int64)
        rows, cols = np.nonzero((match >= 0) & ok[:, None])
        assigned[match[rows, cols]] = self._start[rows] + cols
        position = np.full((n_bodies, 3), np.nan)
        quaternion = np.full((n_bodies, 4), np.nan)
        if ok.any():
            position[ok] = np.einsum("bij,bj->bi", R[ok], self._pivot[ok]) + t[ok]
            quaternion[ok] = quaternion_from_matrix(R[ok])
            # Velocity from the last pose (only when it is recent: no coasting on old ones).
            recent = ok & (self._age <= 2)
            steps = (self._age[recent] + 1).astype(np.float64)[:, None]
            self._v[recent] = (t[recent] - self._t[recent]) / steps
            delta = R[recent] @ np.swapaxes(self._R[recent], 1, 2)
            if recent.any():
                self._w[recent] = _rotvec_from_matrix(delta) / steps
            fresh = ok & ~recent
            self._v[fresh] = 0.0
            self._w[fresh] = 0.0
            self._R[ok], self._t[ok] = R[ok], t[ok]
        self._age = np.where(ok, 0, self._age + 1)
        markers = np.where(ok, (match >= 0).sum(axis=1), 0).astype(np.int64)
        poses = BodyPoses(self._template.ids, self._template.names, position, quaternion,
                          np.where(ok, residual, np.nan), markers, ok.copy())
        return poses, assigned


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions x, y, z, w (w >= 0) of proper rotation matrices (..., 3, 3)
    (as scipy's ``Rotation.from_matrix(R).as_quat()``, without its checks: fast on a few)."""
    R = np.asarray(R, np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    cands = np.stack([
        np.stack([1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                  R[..., 0, 2] + R[..., 2, 0], R[..., 2, 1] - R[..., 1, 2]], axis=-1),
        np.stack([R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22,
                  R[..., 1, 2] + R[..., 2, 1], R[..., 0, 2] - R[..., 2, 0]], axis=-1),
        np.stack([R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1],
                  1 - m00 - m11 + m22, R[..., 1, 0] - R[..., 0, 1]], axis=-1),
        np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1], 1 + m00 + m11 + m22], axis=-1),
    ], axis=-2)  # (..., 4, 4): row k is 4 q_k q (scaled); the largest diagonal is stable
    diag = np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22,
                     1 + m00 + m11 + m22], axis=-1)
    k = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)


def _rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (rad) of rotation matrices (..., 3, 3)."""
    q = quaternion_from_matrix(R)
    s = np.linalg.norm(q[..., :3], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)
    return q[..., :3] * scale[..., None]


def _matrix_from_rotvec(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of rotation vectors (..., 3), rad (Rodrigues)."""
    v = np.asarray(v, np.float64)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(safe) / safe)
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)
