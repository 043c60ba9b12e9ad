"""Building the whole `oaw` parser imports no simulator, scipy or OpenCV (every CLI start pays it)."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("scipy", "cv2", "open3d", "oaworkstation.sim.scenario", "oaworkstation.sim.open_water",
         "oaworkstation.workflows.simulate_session")


def test_the_full_parser_imports_nothing_heavy() -> None:
    code = ("import json, sys\n"
            "from oaworkstation.cli import build_parser\n"
            "build_parser().format_help()\n"
            f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert json.loads(out.stdout) == [], f"imported while building the parser: {out.stdout}"
