"""Training stage 2 with REINFORCE (one decision per episode, robot teleported).

Episode: a scene's candidates with a precomputed reward for each (built in the simulator, see
``sim/datagen/episodes.py``); one candidate is sampled from the policy's softmax and rewarded

    r = 1 * [no collision] + 1 * [IK ok] - 1 * nav_cost     (nav_cost in m, capped)

Advantage variants:

* ``paper``: greedy baseline (the candidate with the lowest nav cost), A' = log(1 + max(eps, r - r_b));
* ``signed``: greedy baseline, A' = sign(d) * log(1 + |d|) with d = r - r_b (keeps the sign, so a worse
  choice than greedy is pushed down);
* ``none``: the ablation without a baseline, A' = sign(r) * log(1 + |r|).

Loss = -A' * log pi(a), averaged over a batch of episodes, Adam (1e-4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EPS = 1e-3
SUCCESS_REL = 0.02  # success: cost within 2 % of NBS's ...
SUCCESS_ABS = 0.0425  # ... or within one diagonal cell (m)
ADVANTAGES = ("paper", "signed", "none")


@dataclass
class Episode:
    """Everything one decision needs, precomputed from a scene."""

    seed: int
    cand: np.ndarray  # (N, D) node features (D = 8, or 9 with the map-made cost: vbm.policy.gnn)
    robot: np.ndarray  # (D,)
    image: np.ndarray  # (2, H, W)
    reward: np.ndarray  # (N,) reward of each (refined) candidate
    cost: np.ndarray  # (N,) nav cost of each refined candidate, m (inf unreachable)
    valid: np.ndarray  # (N,) bool: IK ok and collision free
    kvu: np.ndarray  # (N, 3) refined poses
    nbs_cost: float  # min nav cost over all of A_valid


def success_cost_bound(nbs_cost: float) -> float:
    """The highest path cost (m) that still counts as a success against NBS's ``nbs_cost`` (m)."""
    return max(nbs_cost * (1 + SUCCESS_REL), nbs_cost + SUCCESS_ABS)


def is_success(valid: bool, cost: float, nbs_cost: float) -> bool:
    return bool(valid and math.isfinite(cost) and cost <= success_cost_bound(nbs_cost))


def advantage(r: float, r_b: float, kind: str) -> float:
    if kind == "paper":
        return math.log(1.0 + max(EPS, r - r_b))
    if kind == "signed":
        d = r - r_b
        return math.copysign(math.log1p(abs(d)), d)
    if kind == "none":
        return math.copysign(math.log1p(abs(r)), r)
    raise ValueError(f"advantage must be one of {ADVANTAGES}, got {kind!r}")


def train(
    episodes: list[Episode],
    interactions: int,
    seed: int = 0,
    advantage_kind: str = "paper",
    lr: float = 1e-4,
    batch: int = 8,
    progress: bool = True,
    init_state: dict | None = None,
    dist=None,
):
    """REINFORCE over ``interactions`` sampled episodes. Returns (net, curve) with curve a list of per-
    interaction success flags (1 if the sampled choice would count as a success).

    ``dist`` (:func:`vbm.train.distributed.setup`): under torchrun every rank draws the same episode sequence
    and takes the interactions ``rank, rank + W, ...`` of each step's ``batch`` (DistributedDataParallel averages
    the gradients; each of the rank's episodes is one forward and backward, the last one syncs); the action
    sampling is seeded per rank; the curve is gathered in interaction order on every rank."""
    import torch
    from tqdm import tqdm

    from vbm.policy.gnn import Stage2Net
    from vbm.train.distributed import Dist, check_batch, no_sync, wrap

    dist = dist or Dist()
    if dist.on:
        check_batch(batch, dist)
        if interactions % batch:
            raise ValueError(
                f"--interactions {interactions} must be a multiple of --batch {batch} on several processes"
            )
    torch.manual_seed(seed + dist.rank)
    rng = np.random.default_rng(seed)
    net = Stage2Net(node_dim=int(episodes[0].cand.shape[1]))
    if init_state:
        net.load_state_dict(init_state)
    model = wrap(net, dist)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    curve: list[int] = []
    losses = []
    progress = progress and dist.main
    bar = tqdm(range(interactions), desc=f"stage2 {advantage_kind} s{seed}", disable=not progress, mininterval=2)
    for step in bar:
        ep = episodes[int(rng.integers(len(episodes)))]  # every rank draws, to keep the sequence
        if dist.on and (step % batch) % dist.world != dist.rank:
            curve.append(-1)  # another rank's interaction
            continue
        last = dist.on and (step % batch) + dist.world >= batch  # this rank's last interaction of the step
        with no_sync(model, not dist.on or last):
            logits = model(torch.from_numpy(ep.cand), torch.from_numpy(ep.robot), torch.from_numpy(ep.image)[None])
            logp = torch.log_softmax(logits, 0)
            i = int(torch.multinomial(logp.exp().detach(), 1, generator=None).item())
            greedy = int(np.argmin(ep.cost))  # the cheapest candidate (inf = unreachable)
            a = advantage(float(ep.reward[i]), float(ep.reward[greedy]), advantage_kind)
            curve.append(int(is_success(bool(ep.valid[i]), float(ep.cost[i]), ep.nbs_cost)))
            if dist.on:
                (-a * logp[i] / (batch // dist.world)).backward()
            else:
                losses.append(-a * logp[i])
        if dist.on and last:
            opt.step()
            opt.zero_grad()
        elif not dist.on and (len(losses) == batch or step == interactions - 1):
            opt.zero_grad()
            torch.stack(losses).mean().backward()
            opt.step()
            losses = []
        if progress and step % 100 == 99:
            bar.set_postfix(success_last100=f"{np.mean([c for c in curve[-100:] if c >= 0]):.2f}")
    return net, _gather_curve(curve, dist)


def _gather_curve(curve: list[int], dist) -> list[int]:
    """Every rank's part of the curve (-1 where another rank took the interaction) merged in interaction order."""
    if not dist.on:
        return curve
    import torch.distributed as tdist

    parts: list = [None] * dist.world
    tdist.all_gather_object(parts, curve)
    return [max(flags) for flags in zip(*parts, strict=True)]


def greedy_choice(net, ep: Episode) -> int:
    import torch

    with torch.no_grad():
        logits = net(torch.from_numpy(ep.cand), torch.from_numpy(ep.robot), torch.from_numpy(ep.image)[None])
    return int(torch.argmax(logits))


def evaluate(net, episodes: list[Episode]) -> dict:
    """Greedy (argmax) decisions on episodes: success rate, executes rate (valid), cost ratio to NBS."""
    net.eval()
    succ, valid, ratio = [], [], []
    for ep in episodes:
        i = greedy_choice(net, ep)
        succ.append(is_success(bool(ep.valid[i]), float(ep.cost[i]), ep.nbs_cost))
        valid.append(bool(ep.valid[i]))
        if math.isfinite(ep.cost[i]) and ep.nbs_cost > 0:
            ratio.append(ep.cost[i] / ep.nbs_cost)
    net.train()
    return {
        "success_rate": float(np.mean(succ)),
        "valid_rate": float(np.mean(valid)),
        "cost_ratio_median": float(np.median(ratio)) if ratio else None,
        "episodes": len(episodes),
    }


def cheapest_success(episodes: list[Episode]) -> float:
    """Success rate of the costmap rule (``vbm-hybrid``: the cheapest candidate) on the episodes, with their
    navigation costs (the simulator's, which the map-made costmap approximates): the line a learned stage 2
    has to beat on the same candidates."""
    out = []
    for ep in episodes:
        ok = np.isfinite(ep.cost)
        if not ok.any():
            out.append(False)
            continue
        i = int(np.flatnonzero(ok)[np.argmin(ep.cost[ok])])
        out.append(is_success(bool(ep.valid[i]), float(ep.cost[i]), ep.nbs_cost))
    return float(np.mean(out)) if out else float("nan")
