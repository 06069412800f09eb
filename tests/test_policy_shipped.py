"""The shipped stage-1 checkpoint: loads offline with plain torch, predicts world poses, is equivariant."""

import math
import subprocess
import sys

import numpy as np
import torch

from vbm.mapping.orthomap import OrthoMap
from vbm.mapping.workspace import DEFAULT_WORKSPACE
from vbm.policy.model import SHIPPED, Stage1Policy, forward_full


def test_shipped_checkpoint_is_small_and_loads_without_e2cnn():
    assert SHIPPED.exists(), f"{SHIPPED} missing"
    assert SHIPPED.stat().st_size < 5e6
    code = (
        "import sys; from vbm.policy.model import Stage1Policy; p = Stage1Policy.load();"
        "assert p.cfg.arch == 'equivariant' and 'e2cnn' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_shipped_model_predicts_and_is_equivariant():
    pol = Stage1Policy.load()
    ws = DEFAULT_WORKSPACE
    rgb = np.full((*ws.shape, 3), 200, np.uint8)
    rgb[60:90, 50:110] = (150, 100, 60)  # a table-coloured block
    height = np.zeros(ws.shape, np.float32)
    height[60:90, 50:110] = 0.6
    rgb[72:75, 70:73] = (30, 200, 30)  # the cube
    height[72:75, 70:73] = 0.675
    robot = np.array([-1.2, -1.0, 0.3])
    prob = pol.predict(OrthoMap(rgb, height), robot)
    assert prob.shape == (ws.n_rot, *ws.shape) and 0 <= prob.min() <= prob.max() <= 1
    poses, scores = pol.propose(OrthoMap(rgb, height), robot, threshold=float(prob.max()) - 1e-6)
    assert len(poses) >= 1 and ws.contains_xy(poses[:, :2]).all()
    # rotating the room by 90 deg CCW rotates the maps and moves channel k to k + 2
    scene = torch.from_numpy(np.concatenate([rgb.transpose(2, 0, 1) / 255.0 - 0.5, height[None] / ws.z_max]))
    scene = scene.float()[None]
    r = torch.tensor([robot], dtype=torch.float32)
    r90 = torch.tensor([[-robot[1], robot[0], robot[2] + math.pi / 2]], dtype=torch.float32)
    with torch.no_grad():
        a = forward_full(pol.model, scene, r, pol.cfg)
        b = forward_full(pol.model, torch.rot90(scene, 1, dims=(-2, -1)), r90, pol.cfg)
    expect = torch.rot90(torch.roll(a, 2, dims=1), 1, dims=(-2, -1))
    assert (b - expect).abs().max() < 1e-3 * max(1.0, float(a.abs().max()))
