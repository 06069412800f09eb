"""Every Python example in the README runs, from the repository root, as a user would paste it."""

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


def test_the_readme_has_python_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_readme_python_example_runs(i, tmp_path):
    code = textwrap.dedent(BLOCKS[i])
    if "ortho_map" in code and "ortho_map =" not in code:  # a fragment about a map the user already has
        code = (
            "import numpy as np\nfrom vbm.mapping.orthomap import OrthoMap\n"
            "m = np.load('tests/data/ortho_seed0.npz')\n"
            "ortho_map = OrthoMap(m['rgb'], m['height'], m['known'])\nx, y, yaw = m['robot_pose']\n" + code
        )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
