"""Validation during training: fixed transitions of the validation clips, scored with the
evaluation protocol's metrics (``keydance.metrics``)."""

from __future__ import annotations

import numpy as np
import torch

from keydance.data.windows import canonical, gather, to_torch
from keydance.skeleton import Skeleton


def validation_windows(clips, lengths, stride: int, cap: int):
    """Fixed (clip, k1) picks per length, SPEC 7's protocol, evenly thinned to at most ``cap``."""
    out = {}
    for N in lengths:
        picks = [(c, k) for c, clip in enumerate(clips) for k in range(0, clip.features.num_frames - N - 1, stride)]
        if len(picks) > cap:
            keep = np.linspace(0, len(picks) - 1, cap).round().astype(int)
            picks = [picks[i] for i in keep]
        if picks:
            out[N] = picks
    return out


@torch.no_grad()
def validate(net, skeleton: Skeleton, features, windows: dict, device, rank: int = 0, world: int = 1) -> dict:
    """LRP, AVF and ART per length (and their mean LRP). With ``world`` > 1 (DDP), every rank
    calls this, scores every world-th window and the per-transition metrics are gathered, so the
    ranks share the work; every rank gets the same result."""
    from keydance.metrics import aggregate, transition_metrics

    net.eval()
    res = {}
    for N, picks in windows.items():
        parts = []
        picks = picks[rank::world]
        for s in range(0, len(picks), 256):
            arr = canonical(gather(features, picks[s:s + 256], N))
            b = to_torch(arr, device)
            pred = net(b)
            gt = net.to_global(b["local"], b["root"], b["facing"])  # (B, N+1, J, 3)
            p = torch.cat([gt[:, :1], pred["positions"]], 1)
            parts.append(transition_metrics(p.cpu().double().numpy(), gt.cpu().double().numpy(), skeleton))
        if world > 1:
            import torch.distributed as dist

            gathered = [None] * world
            dist.all_gather_object(gathered, parts)
            parts = [q for rank_parts in gathered for q in rank_parts]
        cat = {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}
        agg = aggregate(cat)
        res[N] = {k: float(agg[k]) for k in ("LRP", "AVF", "ART")}
    net.train()
    if res:
        res["mean_LRP"] = float(np.mean([v["LRP"] for v in res.values()]))
    return res
