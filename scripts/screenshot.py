"""Take the README's screenshot of the main window, under Xvfb.

    python scripts/screenshot.py [OUT.png]      (default docs/screenshot.png)

Runs the application on the synthetic rig for a few seconds (the walk,
labelled), opens the parameters panel, and saves the window. Run it again
whenever the window changes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def child(out: Path, seconds: float) -> int:
    from openmocap.gui.app import create_app

    app, window = create_app()
    window.resize(1500, 900)
    window.arrange()
    window.parameters_dock.show()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        app.processEvents()
        time.sleep(0.005)
    window.arrange()
    app.processEvents()
    image = window.grab().toImage()
    gl = window.preview.gl if window.preview is not None else None
    if gl is not None:
        # A widget grab leaves the 3D view (a window of its own) out: paint it in.
        from PySide6 import QtCore, QtGui

        painter = QtGui.QPainter(image)
        container = window.preview.container
        painter.drawImage(container.mapTo(window, QtCore.QPoint(0, 0)), gl.grabFramebuffer())
        painter.end()
    out.parent.mkdir(parents=True, exist_ok=True)
    if not image.save(str(out)):
        print(f"could not write {out}", file=sys.stderr)
        return 1
    snapshot = window.session.snapshot(images=False)
    seen = 0 if snapshot is None or snapshot.markers is None else int(
        (snapshot.markers.xyz == snapshot.markers.xyz).all(axis=1).sum())
    print(f"wrote {out} ({image.width()}x{image.height()}), frame "
          f"{snapshot.index if snapshot else '-'}, {seen} markers in 3D")
    window.close()
    return 0


def main() -> int:
    args = sys.argv[1:]
    if args and args[0] == "--child":
        return child(Path(args[1]), float(args[2]))
    out = Path(args[0]) if args else REPO / "docs" / "screenshot.png"
    from openmocap.gui.display import virtual_display

    with virtual_display(1600, 1000) as env:
        done = subprocess.run([sys.executable, __file__, "--child", str(out.resolve()), "4"],
                              env=env, timeout=120)
    return done.returncode


if __name__ == "__main__":
    os.chdir(REPO)
    sys.exit(main())
