"""Do live names survive a pipeline that falls behind? (issues "Names that stick" and
"Results you can trust")

    python scripts/live_skips.py [--minutes 1] [--cameras 8] [--skip 0|N|-N]

Runs the live pipeline (what ``openmocap capture`` and the soak run) on the synthetic rig
filming the packaged walk, its cameras unpaced, for ``--minutes`` of frames, leaving frames
out as a live pipeline that cannot keep up does: ``--skip N`` leaves out N frames every
15 s (N = 150: a 1.5 s gap, every track lost at once), ``--skip -N`` one frame in every N.
Every 30 s of frames it prints the output columns so far, the markers shown and named in
that frame, and over all frames so far the share of the points shown that carry one of the
walk's names and the share of those that are wrong (more than 20 mm from the true position
of the marker so named). At the end: the wrong names, by which marker they were on.
"""

from __future__ import annotations

import argparse
import collections
import sys

import numpy as np

from openmocap.cameras.synthetic import synthetic_rig_cameras
from openmocap.core import Core
from openmocap.output.base import MarkerSink
from openmocap.settings import Settings
from openmocap.synthetic.take import first_frame_labels
from openmocap.types import Markers3D

WRONG_MM = 20.0


def skipping(camera, skip: int):  # noqa: ANN001, ANN201 - a SyntheticCamera's grab
    """``camera.grab`` leaving frames out (see the module's docstring)."""
    grab = camera.grab

    def grab_skipping():  # noqa: ANN202
        if camera._start is not None:  # noqa: SLF001 - opened
            index = camera._index  # noqa: SLF001
            if skip > 0 and index % 1500 == 1000:
                camera._index += skip  # noqa: SLF001
            elif skip < 0 and index % -skip == 0:
                camera._index += 1  # noqa: SLF001
        return grab()
    return grab_skipping


class Score(MarkerSink):
    """Scores each frame's markers against the walk's truth (a writer of no file)."""

    def __init__(self, core: Core, cameras: list, frames: int) -> None:
        self.core, self.camera, self.frames = core, cameras[0], frames
        self.motion = cameras[0].scene.motion
        self.index = {n: k for k, n in enumerate(self.motion.names)}
        self.written = self.shown = self.named = self.wrong = 0
        self.wrongs: collections.Counter = collections.Counter()

    def write(self, markers: Markers3D) -> None:
        self.written += 1
        frame = self.core.reconstructor._last_index  # noqa: SLF001 - the frame just made
        position = self.camera.motion_position(frame)
        f0 = min(int(np.floor(position)), self.motion.n_frames - 2)
        w = position - f0
        truth = (1 - w) * self.motion.xyz[f0] + w * self.motion.xyz[f0 + 1]
        seen = np.flatnonzero(np.isfinite(markers.xyz).all(axis=1))
        self.shown += len(seen)
        named = [k for k in seen.tolist() if markers.names[k] in self.index]
        self.named += len(named)
        for k in named:
            if not np.linalg.norm(markers.xyz[k] - truth[self.index[markers.names[k]]]) <= WRONG_MM:
                self.wrong += 1
                d = np.linalg.norm(truth - markers.xyz[k], axis=1)
                on = self.motion.names[int(np.nanargmin(d))] if np.isfinite(d).any() else "?"
                self.wrongs[(markers.names[k], on)] += 1
        if self.written % 3000 == 0:
            print(f"{self.written / 6000:5.2f} min of frames: {len(self.core.reconstructor.names)}"
                  f" columns; shown {len(seen)}, named {len(named)}; so far "
                  f"{self.named / max(self.shown, 1):.1%} of the points named, "
                  f"{self.wrong / max(self.named, 1):.2%} of those wrong", flush=True)
        if self.written >= self.frames:
            self.core.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=1.0)
    parser.add_argument("--cameras", type=int, default=8)
    parser.add_argument("--skip", type=int, default=0)
    args = parser.parse_args(argv)
    cameras, calibration = synthetic_rig_cameras(args.cameras, realtime=False)
    if args.skip:
        for camera in cameras:
            camera.grab = skipping(camera, args.skip)
    core = Core(cameras, calibration, first_frame_labels(cameras[0].scene), Settings(),
                "the synthetic rig", "the synthetic rig")
    score = Score(core, cameras, int(round(args.minutes * 60 * cameras[0].rate)))
    core.run([score])
    for (name, on), count in score.wrongs.most_common(8):
        print(f"  {name} on {on}: {count} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
