"""A marker-set model: what the distances between named markers are, learned from takes.

Markers on one body segment keep their distance whatever the pose; markers across a joint
keep it within a range. :class:`MarkerModel` holds, for every pair of named markers, the
statistics of their distance over the frames both were seen (count, mean, standard
deviation, lowest, highest; mm), and one reference pose (the frame with the most markers)
for naming a take that has no labels at all. A pair whose distance varied by at most
``RIGID_MM`` (standard deviation) is *rigid*: the two are on the same segment.

The model learns from anything that names markers -- a labelled TRC or C3D, a take
processed with labels, the tracks a take's frame-0 labels named -- with :meth:`learn`
(a whole table at once) or :meth:`update` (one frame, live), and is saved as TOML
(:meth:`save`, :func:`load_model`)::

    version = 1
    units = "mm"
    markers = ["LASI", "RASI", ...]
    [pose_mm]            # the reference pose, one [x, y, z] per marker seen in it
    LASI = [..., ..., ...]
    [[pair]]             # one per pair seen together
    a = "LASI"
    b = "RASI"
    n = 1234             # frames seen together
    mean_mm = 231.4
    std_mm = 1.7
    min_mm = 228.0
    max_mm = 235.1
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tomli_w

from openmocap.errors import InputError
from openmocap.output.atomic import write_atomic
from openmocap.toml_file import read_toml

RIGID_MM = 4.0
"""A pair whose distance has at most this standard deviation is on one segment."""
PRIOR_STD_MM = 1.0
"""The spread assumed of a pair seen in a single frame (nothing known yet of its motion)."""
VERSION = 1


class MarkerModel:
    """Pairwise distance statistics of a named marker set (see the module docstring).

    Attributes
    ----------
    names : the model's markers, K of them.
    n : (K, K) int64, frames each pair was seen together.
    sum, sum2 : (K, K) float64, sums of the pair's distance (mm) and of its square.
    low, high : (K, K) float64, the lowest and highest distance, mm (inf/-inf: never).
    pose : (K, 3) float64, the reference pose, mm (NaN for markers it lacks).
    """

    def __init__(self, names: list[str]) -> None:
        if len(set(names)) != len(names):
            raise ValueError("marker names must be unique")
        self.names = list(names)
        K = len(names)
        self.index = {name: k for k, name in enumerate(names)}
        self.n = np.zeros((K, K), np.int64)
        self.sum = np.zeros((K, K))
        self.sum2 = np.zeros((K, K))
        self.low = np.full((K, K), np.inf)
        self.high = np.full((K, K), -np.inf)
        self.pose = np.full((K, 3), np.nan)
        self._pose_count = 0
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.names)

    @property
    def frames(self) -> int:
        """The most frames any pair was seen together."""
        return int(self.n.max()) if self.n.size else 0

    # --- learning ---------------------------------------------------------------------------

    def add_markers(self, names: list[str]) -> None:
        """Grow the model by the markers ``names`` it does not have yet."""
        new = [n for n in names if n not in self.index]
        if not new:
            return
        K0, K = len(self.names), len(self.names) + len(new)

        def grow(a: np.ndarray, fill: float) -> np.ndarray:
            out = np.full((K, K), fill, a.dtype)
            out[:K0, :K0] = a
            return out

        self.n, self.sum, self.sum2 = grow(self.n, 0), grow(self.sum, 0.0), grow(self.sum2, 0.0)
        self.low, self.high = grow(self.low, np.inf), grow(self.high, -np.inf)
        self.pose = np.vstack([self.pose, np.full((len(new), 3), np.nan)])
        self.names += new
        self.index = {name: k for k, name in enumerate(self.names)}
        self._cache = None

    def learn(self, names: list[str], xyz: np.ndarray) -> None:
        """Learn from a table: ``xyz`` (F, M, 3) mm of the markers ``names``, NaN where missing.

        Names the model lacks are added.
        """
        xyz = np.asarray(xyz, np.float64)
        if xyz.ndim != 3 or xyz.shape[1:] != (len(names), 3):
            raise ValueError(f"xyz must be (F, {len(names)}, 3), got {xyz.shape}")
        self.add_markers(names)
        cols = np.array([self.index[n] for n in names], np.int64)
        seen = np.isfinite(xyz).all(axis=2)
        for start in range(0, len(xyz), 256):  # (chunk, M, M) at a time
            x = xyz[start:start + 256]
            s = seen[start:start + 256]
            d = np.linalg.norm(x[:, :, None, :] - x[:, None, :, :], axis=3)
            both = s[:, :, None] & s[:, None, :]
            d0 = np.where(both, d, 0.0)
            ix = np.ix_(cols, cols)
            self.n[ix] += both.sum(axis=0)
            self.sum[ix] += d0.sum(axis=0)
            self.sum2[ix] += (d0 * d0).sum(axis=0)
            self.low[ix] = np.minimum(self.low[ix], np.where(both, d, np.inf).min(axis=0))
            self.high[ix] = np.maximum(self.high[ix], np.where(both, d, -np.inf).max(axis=0))
        counts = seen.sum(axis=1)
        if len(counts) and counts.max() > self._pose_count:
            best = int(np.argmax(counts))
            self._pose_count = int(counts[best])
            self.pose[:] = np.nan
            self.pose[cols] = np.where(seen[best][:, None], xyz[best], np.nan)
        self._cache = None

    def update(self, names: list[str], xyz: np.ndarray) -> None:
        """Learn from one frame: ``xyz`` (M, 3) mm of ``names`` (NaN where not seen)."""
        self.learn(names, np.asarray(xyz, np.float64)[None])

    def reindexed(self, names: list[str]) -> MarkerModel:
        """A copy over ``names`` (the model's own in any order, and new ones, unknown)."""
        out = MarkerModel(names)
        mine = [k for k, n in enumerate(names) if n in self.index]
        src = np.array([self.index[names[k]] for k in mine], np.int64)
        dst = np.array(mine, np.int64)
        for attr in ("n", "sum", "sum2", "low", "high"):
            getattr(out, attr)[np.ix_(dst, dst)] = getattr(self, attr)[np.ix_(src, src)]
        out.pose[dst] = self.pose[src]
        out._pose_count = self._pose_count
        return out

    # --- what it knows ----------------------------------------------------------------------

    def statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, K) mean distance and its standard deviation, mm (NaN: never seen together)."""
        if self._cache is None:
            with np.errstate(invalid="ignore", divide="ignore"):
                mean = self.sum / self.n
                var = np.maximum(self.sum2 / self.n - mean * mean, 0.0)
            std = np.sqrt(var)
            std = np.where(self.n > 1, std, PRIOR_STD_MM)
            np.fill_diagonal(mean, np.nan)
            self._cache = (mean, np.where(self.n > 0, std, np.nan))
        return self._cache

    def rigid(self, rigid_mm: float = RIGID_MM) -> np.ndarray:
        """(K, K) bool: the pairs on one segment (distance spread within ``rigid_mm``)."""
        mean, std = self.statistics()
        return np.isfinite(mean) & (std <= rigid_mm)

    def partners(self, name: str, rigid_mm: float = RIGID_MM) -> list[str]:
        """The markers rigid with ``name``, steadiest first."""
        k = self.index[name]
        _, std = self.statistics()
        rigid = np.flatnonzero(self.rigid(rigid_mm)[k])
        return [self.names[j] for j in rigid[np.argsort(std[k, rigid])]]

    # --- files ------------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write the model as TOML (atomically)."""
        mean, std = self.statistics()
        pose = {self.names[k]: [round(float(v), 3) for v in self.pose[k]]
                for k in range(len(self)) if np.isfinite(self.pose[k]).all()}
        pairs = []
        a, b = np.nonzero(np.triu(self.n > 0, 1))
        for i, j in zip(a.tolist(), b.tolist(), strict=True):
            pairs.append({
                "a": self.names[i], "b": self.names[j], "n": int(self.n[i, j]),
                "mean_mm": round(float(mean[i, j]), 4), "std_mm": round(float(std[i, j]), 4),
                "min_mm": round(float(self.low[i, j]), 4),
                "max_mm": round(float(self.high[i, j]), 4),
            })
        data = {"version": VERSION, "units": "mm", "markers": list(self.names),
                "pose_mm": pose, "pair": pairs}
        write_atomic(Path(path), tomli_w.dumps(data).encode())


def load_model(path: str | Path) -> MarkerModel:
    """Read a model saved by :meth:`MarkerModel.save`; a malformed file raises InputError."""
    path = Path(path)
    data = read_toml(path, "marker model")
    names = data.get("markers")
    if data.get("version") != VERSION or not isinstance(names, list) or not all(
            isinstance(n, str) for n in names) or len(set(names)) != len(names):
        raise InputError(path, f"not a marker model (version {VERSION}, markers = [names...])")
    model = MarkerModel(names)
    pose = data.get("pose_mm", {})
    pairs = data.get("pair", [])
    if not isinstance(pose, dict) or not isinstance(pairs, list):
        raise InputError(path, "pose_mm must be a table and pair an array of tables [[pair]]")
    for name, xyz in pose.items():
        if name not in model.index or not _numbers(xyz, 3):
            raise InputError(path, f"pose_mm.{name} must be [x, y, z] of a model marker")
        model.pose[model.index[name]] = xyz
    model._pose_count = int(np.isfinite(model.pose).all(axis=1).sum())
    for p in pairs:
        keys = ("a", "b", "n", "mean_mm", "std_mm", "min_mm", "max_mm")
        ok = isinstance(p, dict) and all(k in p for k in keys)
        ok = ok and all(isinstance(p[k], str) and p[k] in model.index for k in "ab")
        ok = ok and isinstance(p["n"], int) and _numbers([p[k] for k in keys[3:]], 4, False)
        if not ok:
            raise InputError(path, f"pair {p!r} needs a, b (model markers), n (frames), "
                             "mean_mm, std_mm, min_mm, max_mm (numbers)")
        i, j = model.index[p["a"]], model.index[p["b"]]
        n = p["n"]
        mean, std, low, high = (float(p[k]) for k in keys[3:])
        sum2 = n * (mean * mean + (std * std if n > 1 else 0.0))
        finite = np.isfinite([mean, std, low, high, sum2]).all()
        if i == j or not 1 <= n < 2**62 or not finite or std < 0 or not 0 <= low <= high:
            raise InputError(path, f"pair {p['a']}-{p['b']}: impossible statistics")
        for u, v in ((i, j), (j, i)):
            model.n[u, v] = n
            model.sum[u, v] = n * mean
            # std of one frame is the prior (see statistics): keep var = 0 then.
            model.sum2[u, v] = sum2
            model.low[u, v], model.high[u, v] = low, high
    return model


def _is_number(value: object) -> bool:
    """A TOML int or float (not a bool) that a float can hold."""
    if not isinstance(value, int | float) or isinstance(value, bool):
        return False
    try:
        float(value)
    except OverflowError:
        return False
    return True


def _numbers(value: object, count: int, finite: bool = True) -> bool:
    return (isinstance(value, list) and len(value) == count
            and all(_is_number(v) for v in value)
            and (not finite or all(np.isfinite(float(v)) for v in value)))
