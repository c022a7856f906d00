"""The SDK snippet of docs/client.md (the README's "five lines") runs as written against a live service."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "client.md"
DOC_URL = "http://127.0.0.1:8000"


def sdk_snippet() -> str:
    section = DOC.read_text().split("## Python SDK", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)


def test_the_documented_sdk_snippet_bakes_the_cornell_box_and_samples_it(live_service, tmp_path):
    snippet = sdk_snippet()
    assert DOC_URL in snippet
    code_lines = [line for line in snippet.splitlines() if line.strip() and not line.startswith(("from ", "import "))]
    assert len(code_lines) <= 6, "the README promises five lines (and a print)"
    service = live_service()
    # Run from the repository root, as a reader of the README would, writing `out/` into tmp_path.
    script = snippet.replace(DOC_URL, service.url).replace('"out"', repr(str(tmp_path / "out")))
    result = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                            timeout=240, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.returncode == 0, result.stderr
    irradiance = np.array([float(v) for v in re.findall(r"-?\d+\.?\d*(?:[eE][-+]?\d+)?", result.stdout)])
    assert irradiance.shape == (3,) and np.all(np.isfinite(irradiance)) and np.all(irradiance > 0), result.stdout
    assert (tmp_path / "out" / "volume.lpv").is_file()
