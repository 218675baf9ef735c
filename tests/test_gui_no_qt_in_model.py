"""Only openmocap.gui imports Qt: the model (session, core, everything else) runs headless."""

from __future__ import annotations

import json
import subprocess
import sys

CHECK = r"""
import importlib, json, pkgutil, sys
import openmocap

found = pkgutil.walk_packages(openmocap.__path__, "openmocap.")
# __main__ runs the program when imported.
names = sorted(m.name for m in found
               if not m.name.startswith("openmocap.gui") and not m.name.endswith("__main__"))
failed = {}
for name in names:
    try:
        importlib.import_module(name)
    except Exception as err:
        failed[name] = f"{type(err).__name__}: {err}"
qt = sorted(m for m in sys.modules if m.split(".")[0] in ("PySide6", "pyqtgraph", "OpenGL"))
print(json.dumps({"modules": names, "failed": failed, "qt": qt}))
"""


def test_no_module_outside_the_gui_imports_qt() -> None:
    done = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert "openmocap.session" in result["modules"] and "openmocap.core" in result["modules"]
    assert result["failed"] == {}
    assert result["qt"] == [], f"Qt imported by the model: {result['qt'][:5]}"
