"""Do the names stick in the application's default session? (issue "Names that stick")

    python scripts/live_names.py [--seconds 60] [--fast]

Runs the session the desktop application opens when no camera is attached (the synthetic
rig filming the packaged walk, every marker labelled, the application's settings) without
a window, for ``--seconds`` of live frames (the walk is 3.3 s long, so 60 s is 18 plays of
it), then prints:

- the tracks created: the output columns the 3D tracker made (a column is a confirmed
  track that did not take back a name; the labels' own columns count once each), against
  the walk's markers (those the first frame does not show have no label, and need a column
  of their own) -- the issue's goal is at most 1.2 per marker;
- the markers shown in the last frame and how many of them carry a name (the status bar's
  "named / shown"), and which names are missing.

``--fast`` runs the cameras unpaced (as fast as the pipeline goes, no frame dropped)
instead of at their rate, as the application does.
"""

from __future__ import annotations

import argparse
import sys
import time

from openmocap.gui.app import default_settings
from openmocap.session import Session, synthetic_session


def run(seconds: float, paced: bool = True) -> dict[str, object]:
    """Run the default session for ``seconds`` of frames; the figures as a dict."""
    session: Session = synthetic_session(settings=default_settings(), warm_up=True)
    if not paced:
        for camera in session.cameras:
            camera.paced = False
    markers = list(session.label_order)
    in_scene = len(session.cameras[0].camera.scene.motion.names)
    rate = session.rate
    frames_wanted = int(round(seconds * rate))
    started = None
    with session:
        while True:
            time.sleep(0.2)
            snap = session.snapshot(images=False, cameras=[])
            if snap is None:
                continue
            if started is None:
                started = (time.perf_counter(), snap.index)
            if snap.index >= frames_wanted:
                break
            if not session.running:
                break
        wall = time.perf_counter() - started[0] if started else 0.0
        reconstructor = session.reconstructor
        columns = list(reconstructor.names) if reconstructor is not None else []
        named, shown = session.name_counts()
        snap = session.snapshot(images=False, cameras=[])
        messages = [m.text for m in session.messages()]
    final = snap.markers if snap is not None else None
    visible = [] if final is None else [
        n for n, ok in zip(final.names, (final.xyz == final.xyz).all(axis=1), strict=True) if ok]
    return {
        "frames": snap.index + 1 if snap is not None else 0,
        "seconds": wall,
        "segments": session.segments,
        "markers": len(markers),
        "in_scene": in_scene,
        "rate": rate,
        "columns": len(columns),
        "new_columns": [c for c in columns if c not in markers],
        "named": named,
        "shown": shown,
        "missing": [m for m in markers if m not in visible],
        "messages": messages,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="seconds of live frames (default 60)")
    parser.add_argument("--fast", action="store_true",
                        help="cameras unpaced (every frame processed, faster than real time)")
    args = parser.parse_args(argv)
    r = run(args.seconds, paced=not args.fast)
    ratio = r["columns"] / r["in_scene"] if r["in_scene"] else float("nan")
    print(f"frames processed: {r['frames']} ({r['frames'] / r['rate']:.1f} s of the walk at "
          f"{r['rate']:g} Hz, {r['seconds']:.1f} s wall clock, {r['segments']} core run(s))")
    print(f"tracks (output columns) created: {r['columns']} for the {r['in_scene']} markers of "
          f"the walk ({r['markers']} of them labelled in the first frame) = {ratio:.2f} per "
          f"marker (goal <= 1.2)")
    extra = r["new_columns"]
    if extra:
        more = f", ... ({len(extra)} in all)" if len(extra) > 12 else ""
        print(f"  columns beyond the labels: {', '.join(extra[:12])}{more}")
    print(f"last frame: {r['named']}/{r['shown']} markers shown are named "
          f"({'all named' if r['named'] == r['shown'] else 'NOT all named'})")
    if r["missing"]:
        print(f"  labels not shown in the last frame: {', '.join(r['missing'])}")
    for text in r["messages"]:
        print(f"  message: {text}")
    return 0 if ratio <= 1.2 and r["named"] == r["shown"] else 1


if __name__ == "__main__":
    sys.exit(main())
