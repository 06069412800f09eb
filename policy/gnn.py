"""Stage 2 (pi_obp): graph attention network that scores stage-1 candidates.

Per decision, one graph (paper, section IV-B): a robot node r, the candidates a_1..a_N. The context
embedding of candidate i is

    h_i = W_cbp a_i + W_r r + W_d mu(d) + sum_{j != i} alpha_ij W_bp a_j

computed by three attention layers (torch_geometric ``GATConv`` on a bipartite graph: sources = the other
candidates, destinations = the candidate under consideration, so W_bp and the attention use the source
projection and W_cbp is a separate linear map of the destination), 64-d with ReLU. mu(d) is a small
ResNet over the ortho height image (trained from scratch; an optional local weights file can initialise
it), 64-d. An MLP (2 x 64, ReLU) gives one logit per candidate; softmax over candidates = the policy.

Node features (world frame, metres scaled by 1/2.4): candidate (x, y, cos yaw, sin yaw, stage-1 score,
dx, dy, distance to the robot); robot (x, y, cos yaw, sin yaw, 0, 0, 0, 0). The height image gets a
second channel, a Gaussian blob at the robot's position, so the embedding knows where the robot is.

A network with ``node_dim`` 9 (``vbm-train stage2 --map-cost``) also gets, per candidate, how much longer its
path on the costmap made from the map is than the shortest candidate's (:func:`vbm.policy.hybrid.
cost_map_from_ortho`, the costmap the ``hybrid`` selector ranks by; in units of ``REL_COST_M``, capped at
``REL_COST_CAP``, which unreachable candidates get; 0 for the robot node). The paper's costmap embedding mu(d)
is one vector for the whole scene, from which the network must work out every candidate's route; this gives
the routes' lengths directly and leaves the network to weigh them against the stage-1 score and the rest.
Such a network also adds the feature, times a learned negative gain, to its logits (``cost_skip``): it starts
as the costmap rule and learns its corrections. Its candidates are each block's cheapest pose on that costmap
(:func:`vbm.policy.candidates.select_candidates` with ``cost``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from vbm.policy.features import (  # noqa: F401 - the node and image features, re-exported for their users
    NODE_DIM,
    NODE_DIM_COST,
    REL_COST_CAP,
    REL_COST_M,
    SCALE,
    image_features,
    node_features,
)
from vbm.policy.model_robot import robot_stamp

HIDDEN = 64
COST_SKIP_GAIN = 3.0  # logits per REL_COST_M of extra path at the start of training (Stage2Net cost_skip)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.b1 = nn.BatchNorm2d(cout)
        self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.b2 = nn.BatchNorm2d(cout)
        self.skip = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.b1(self.c1(x)))
        return torch.relu(self.b2(self.c2(y)) + self.skip(x))


class CostmapEncoder(nn.Module):
    """Small ResNet: (B, 2, H, W) height + robot blob -> (B, 64)."""

    def __init__(self, width: int = 16, out: int = HIDDEN):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(2, width, 5, 2, 2, bias=False), nn.BatchNorm2d(width), nn.ReLU())
        self.layers = nn.Sequential(
            BasicBlock(width, width, 2), BasicBlock(width, 2 * width, 2), BasicBlock(2 * width, 4 * width, 2)
        )
        self.head = nn.Linear(4 * width, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.layers(self.stem(x))
        return self.head(h.mean(dim=(-2, -1)))


class Stage2Net(nn.Module):
    """Scores N candidates of one scene (see module doc)."""

    def __init__(
        self,
        hidden: int = HIDDEN,
        layers: int = 3,
        enc_width: int = 16,
        node_dim: int = NODE_DIM,
        cost_skip: bool | None = None,
    ):
        """``cost_skip`` (default: on with the map cost): the logit of a candidate is the MLP's minus a learned
        gain (softplus, starts at ``COST_SKIP_GAIN``) times its map-cost feature, so an untrained network already
        prefers the cheapest candidate (the ``hybrid`` selector's rule) and training learns when not to."""
        super().__init__()
        from torch_geometric.nn import GATConv

        if node_dim not in (NODE_DIM, NODE_DIM_COST):
            raise ValueError(f"node_dim must be {NODE_DIM} or {NODE_DIM_COST} (with the map cost), got {node_dim}")
        self.node_dim = node_dim
        self.cost_skip = (node_dim == NODE_DIM_COST) if cost_skip is None else bool(cost_skip)
        if self.cost_skip and node_dim != NODE_DIM_COST:
            raise ValueError("cost_skip needs the map-cost feature (node_dim 9)")
        if self.cost_skip:
            self.cost_gain = nn.Parameter(torch.tensor(math.log(math.expm1(COST_SKIP_GAIN))))
        self.encoder = CostmapEncoder(enc_width, hidden)
        self.inp_c = nn.Linear(node_dim, hidden)
        self.inp_r = nn.Linear(node_dim, hidden)
        self.gat = nn.ModuleList([GATConv((hidden, hidden), hidden, add_self_loops=False) for _ in range(layers)])
        self.w_cbp = nn.ModuleList([nn.Linear(hidden, hidden) for _ in range(layers)])
        self.w_r = nn.ModuleList([nn.Linear(hidden, hidden, bias=False) for _ in range(layers)])
        self.w_d = nn.ModuleList([nn.Linear(hidden, hidden, bias=False) for _ in range(layers)])
        self.mlp = nn.Sequential(nn.Linear(hidden, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 1))

    def embed(self, image: torch.Tensor) -> torch.Tensor:
        """image (1, 2, H, W) -> (64,) the scene embedding mu(d) (it needs no candidate: the planner makes it
        while stage 1 runs)."""
        return self.encoder(image)[0]

    def forward(
        self, cand: torch.Tensor, robot: torch.Tensor, image: torch.Tensor | None, mu: torch.Tensor | None = None
    ) -> torch.Tensor:
        """cand (N, D), robot (D,), image (1, 2, H, W) or its :meth:`embed` ``mu`` -> (N,) logits
        (D = ``node_dim``)."""
        n = cand.shape[0]
        if mu is None:
            mu = self.embed(image)
        h = torch.relu(self.inp_c(cand))
        r = torch.relu(self.inp_r(robot))
        if n > 1:
            src, dst = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
            keep = src != dst
            edges = torch.stack([src[keep], dst[keep]])
        else:
            edges = torch.zeros((2, 0), dtype=torch.long)
        for gat, wc, wr, wd in zip(self.gat, self.w_cbp, self.w_r, self.w_d, strict=True):
            msg = gat((h, h), edges) if n > 1 else torch.zeros_like(h)
            h = torch.relu(wc(h) + wr(r)[None] + wd(mu)[None] + msg)
        out = self.mlp(h)[:, 0]
        if self.cost_skip:
            out = out - nn.functional.softplus(self.cost_gain) * cand[:, NODE_DIM_COST - 1]
        return out


def dense_gat(gat: nn.Module, h: torch.Tensor, offdiag: torch.Tensor, has: torch.Tensor) -> torch.Tensor:
    """One ``GATConv((h, h), edges)`` of :class:`Stage2Net` on its graph (every candidate j != i sends to i) as
    dense tensor ops, with the same arithmetic as torch_geometric's (the same max shift and the 1e-16 of its
    softmax; sums in another order): no edge list, no scatter, so ONNX export takes it.

    Args:
        gat: a ``GATConv`` with 1 head, no edge features, no residual, no self loops (what Stage2Net builds).
        h: (N, F) node features (sources and destinations). offdiag: (N, N) bool, True where j != i.
        has: (N, 1) bool, True where node i has a source (N > 1): the bias is added only there, since
            Stage2Net's message is zero without edges (N = 1).
    Returns:
        (N, out) messages: ``sum_j alpha_ij W_src h_j + bias``, alpha the softmax over j != i of
        ``leaky_relu(a_src . W_src h_j + a_dst . W_dst h_i)``.
    """
    xs, xd = gat.lin_src(h), gat.lin_dst(h)
    a_src = (xs * gat.att_src[0]).sum(-1)  # (N,)
    a_dst = (xd * gat.att_dst[0]).sum(-1)
    e = nn.functional.leaky_relu(a_src[None, :] + a_dst[:, None], gat.negative_slope)  # [i, j]: j -> i
    top = torch.where(offdiag, e, torch.full_like(e, -math.inf)).amax(-1, keepdim=True)
    top = torch.where(has, top, torch.zeros_like(top))
    w = torch.where(offdiag, torch.exp(e - top), torch.zeros_like(e))
    alpha = w / (w.sum(-1, keepdim=True) + 1e-16)
    return alpha @ xs + gat.bias * has.to(h.dtype)


class DenseStage2(nn.Module):
    """:class:`Stage2Net`'s forward with its GAT layers as :func:`dense_gat` (the same weights: it holds the net),
    the form ONNX export takes: ``forward(cand (N, D), robot (D,), mu (64,)) -> (N,) logits`` for any N >= 1."""

    def __init__(self, net: Stage2Net):
        super().__init__()
        for gat in net.gat:
            if gat.heads != 1 or gat.lin_edge is not None or gat.res is not None or gat.add_self_loops:
                raise ValueError("dense_gat needs GATConv layers with 1 head, no edge features, residual or self loops")
        self.net = net

    def forward(self, cand: torch.Tensor, robot: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        net = self.net
        h = torch.relu(net.inp_c(cand))
        r = torch.relu(net.inp_r(robot))
        idx = torch.cumsum(torch.ones_like(cand[:, 0]), 0)  # 1..N with N from the input (a dynamic ONNX axis)
        offdiag = idx[:, None] != idx[None, :]
        has = offdiag.to(cand.dtype).sum(-1, keepdim=True) > 0
        for gat, wc, wr, wd in zip(net.gat, net.w_cbp, net.w_r, net.w_d, strict=True):
            h = torch.relu(wc(h) + wr(r)[None] + wd(mu)[None] + dense_gat(gat, h, offdiag, has))
        out = net.mlp(h)[:, 0]
        if net.cost_skip:
            out = out - nn.functional.softplus(net.cost_gain) * cand[:, NODE_DIM_COST - 1]
        return out


class TorchStage2:
    """Stage 2 on torch for the planner: the interface :class:`vbm.policy.runtime.OnnxStage2` shares.

    ``embed(img)`` (2, H, W) image features -> the scene embedding (opaque: passed back to ``likelihood``);
    ``likelihood(cand, robot, mu)`` (N, D), (D,) node features -> (N,) float32 softmax over the candidates."""

    runtime = "torch"

    def __init__(self, net: Stage2Net, meta: dict, path=None):
        self.net, self.meta, self.path = net, meta, path
        self.node_dim, self.cost_skip = net.node_dim, net.cost_skip

    def embed(self, img: np.ndarray) -> torch.Tensor:
        with torch.no_grad():  # grad mode is per thread: the planner calls this on its second thread
            return self.net.embed(torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32))[None])

    def likelihood(self, cand: np.ndarray, robot: np.ndarray, mu: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            logits = self.net(torch.from_numpy(cand), torch.from_numpy(robot), None, mu)
        return torch.softmax(logits, 0).numpy()


CHECKPOINT_KIND = "vbm-stage2-gnn"


def save_checkpoint(path, net: Stage2Net, meta: dict) -> None:
    """Write a stage-2 checkpoint: ``{"kind", "state_dict", "meta"}`` (meta: how it was trained, and ``robot``: the
    description it was trained for, the active one unless meta names it: :mod:`vbm.policy.model_robot`)."""
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"robot": robot_stamp(), **meta}
    torch.save({"kind": CHECKPOINT_KIND, "state_dict": net.state_dict(), "meta": meta}, path)


def load_checkpoint(path) -> tuple[Stage2Net, dict]:
    """Read a stage-2 checkpoint (:func:`save_checkpoint`) -> (network in eval mode, meta)."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or ck.get("kind") != CHECKPOINT_KIND:
        kind = ck.get("kind") if isinstance(ck, dict) else type(ck).__name__
        raise ValueError(f"{path} is not a stage-2 GNN checkpoint (found {kind!r})")
    meta = ck["meta"]
    net = Stage2Net(node_dim=int(meta.get("node_dim", NODE_DIM)), cost_skip=bool(meta.get("cost_skip", False)))
    net.load_state_dict(ck["state_dict"])
    net.eval()
    return net, ck["meta"]
