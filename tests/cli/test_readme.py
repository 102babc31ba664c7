"""The README's first command works as written in an empty directory (a fresh clone).

The install steps (venv, pip) are the environment this test already runs in; everything after
them runs through a shell in an empty directory with ``.venv/bin/`` pointing at this
interpreter's scripts, so a missing ``mkdir`` or a renamed flag fails here, not for a new user.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def _main_command() -> str:
    blocks = re.findall(r"```\n(.*?)\n```", README.read_text(), flags=re.S)
    assert blocks, "README has no command block"
    first = blocks[0].strip()
    steps = [s.strip() for s in first.split("&&")]
    assert steps[0].startswith("python3 -m venv") and "pip install" in steps[1], first
    return " && ".join(steps[2:])


def test_readme_main_command_runs_in_an_empty_directory(tmp_path):
    cmd = _main_command()
    assert "mdteleop simulate" in cmd
    bindir = Path(sys.executable).parent
    cmd = cmd.replace(".venv/bin/", f"{bindir}{os.sep}")
    r = subprocess.run(["bash", "-c", cmd], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    png = tmp_path / "out" / "compare.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the metrics it prints: the three methods side by side, with their asynchrony
    assert re.search(r"metric\s.*mmt\s.*mdt\s.*mdt-dt", r.stdout), r.stdout
    assert "asynchrony_s" in r.stdout
