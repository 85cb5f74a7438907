"""The simulator is an independent plant: it imports none of the companion's packages."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN = ("planner", "perception", "mavlink_io", "companion")


def test_sim_bridge_imports_no_other_project_package():
    code = (
        "import sys, pkgutil, importlib, sim_bridge\n"
        "for m in pkgutil.iter_modules(sim_bridge.__path__):\n"
        "    if m.name != '__main__':\n"
        "        importlib.import_module('sim_bridge.' + m.name)\n"
        f"bad = [n for n in sys.modules if n.split('.')[0] in {FORBIDDEN!r}]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_package_import_is_light():
    code = "import sys, sim_bridge; print('numpy' in sys.modules, 'pymavlink' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
                         timeout=60)
    assert out.stdout.split() == ["False", "False"]
