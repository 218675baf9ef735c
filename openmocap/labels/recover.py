"""Names from nothing: which marker each point of one frame is, by the marker set's distances
alone, when no named marker is in view to name the others by (live, after every track was
lost at once: a pipeline that fell behind and skipped a second of frames, everyone out of
view). :mod:`~openmocap.labels.live_naming` asks for it while it is stuck.

It is the quadratic assignment of :mod:`~openmocap.labels.template` (graduated assignment),
with the learned expectation in place of a template's one pose: "point i is marker a and
point j is marker b" is as compatible as the points' distance is likely under the pair's
(mean, tolerance) -- a rigid pair's narrow, a pair across a joint broad and weighted less, so
that a left limb is told from a right one by where it is on the body.
"""

from __future__ import annotations

import numpy as np

from openmocap.labels.fit import Expectation
from openmocap.labels.template import _best_assignment, _Compat, _pairwise, _support

CUTOFF_MM = 600.0
"""Point pairs farther apart are not compared (the local structure says the most)."""
LOOSE_WEIGHT = 0.25
"""The weight of a pair across a joint against a rigid one's 1."""
MIN_SUPPORT = 2.5
"""A point is named only when its name has this much agreement from the others' (about as
much as two rigid partners' fully agreeing and a loose one's)."""


def match_expectation(xyz: np.ndarray, expect: Expectation, names: np.ndarray,
                      min_support: float = MIN_SUPPORT) -> np.ndarray:
    """Which of the markers ``names`` (m,) (rows of ``expect``) each of the points ``xyz``
    (n, 3) mm of one frame is: (n,) an index into ``names``, -1 where the points' distances
    do not say firmly enough."""
    xyz = np.asarray(xyz, np.float64)
    names = np.asarray(names, np.int64)
    n, m = len(xyz), len(names)
    out = np.full(n, -1, np.int64)
    if n < 3 or m < 3:
        return out
    mean = expect.mean[np.ix_(names, names)]
    sigma = 0.5 * expect.tol[np.ix_(names, names)]
    rigid = expect.confirmed[np.ix_(names, names)]
    known = (expect.n[np.ix_(names, names)] >= 2) & (mean > 0) & ~np.eye(m, dtype=bool)
    weight = np.where(rigid, 1.0, LOOSE_WEIGHT) * known
    d = _pairwise(xyz)
    ti, tj = np.nonzero((d < CUTOFF_MM) & ~np.eye(n, dtype=bool))
    ta, tb = np.nonzero(weight > 0)
    if len(ti) == 0 or len(ta) == 0:
        return out
    gap = d[ti, tj][:, None] - mean[ta, tb][None, :]
    value = weight[ta, tb] * np.exp(-0.5 * np.square(gap / sigma[ta, tb]))
    p, q = np.nonzero(value > 1e-3)
    compat = _Compat(ti[p], ta[q], tj[p], tb[q], value[p, q])
    out = _best_assignment(compat, n, m, rate=1.3, inner=2)  # a quicker schedule: it is live
    out[_support(compat, out) < min_support] = -1
    return out
