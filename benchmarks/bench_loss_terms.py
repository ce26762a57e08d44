"""Each loss term (SPEC 5) of the ground truth, of interpolation and of a checkpoint's network
on the same training windows: where the loss's minimum lies against the real motion.

    .venv/bin/python benchmarks/bench_loss_terms.py [--checkpoint checkpoints/melody.pt] [--data cache/melody]

Prints, per transition length, every weighted term and the total for the three. A term on which
the ground truth scores far worse than interpolation pulls the network away from real motion
(docs/training.md: L_key in 10 cm units).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
WEIGHTS = ("rec", "con", "root", "key", "vfac")


def main() -> int:
    from keydance.checkpoint import build_model, load_checkpoint
    from keydance.data.cache import load_clips
    from keydance.data.windows import WindowSampler, to_torch
    from keydance.kinematics import interpolate_pose
    from keydance.training.losses import compute_losses
    from keydance.model.config import RunConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=str(REPO / "checkpoints" / "melody.pt"))
    ap.add_argument("--data", default=str(REPO / "cache" / "melody"), help="a prepared cache (keydance prepare)")
    ap.add_argument("--lengths", type=int, nargs="+", default=[10, 30, 50, 70])
    ap.add_argument("--batch", type=int, default=128)
    args = ap.parse_args()
    torch.set_num_threads(1)
    net, cfg, skel = build_model(load_checkpoint(args.checkpoint))
    loss_cfg = (RunConfig.from_dict(cfg) if isinstance(cfg, dict) else cfg).loss
    sampler = WindowSampler(load_clips(args.data, split="train"), skel)
    rng = np.random.default_rng(0)
    weights = {k: getattr(loss_cfg, f"w_{k}") for k in WEIGHTS}

    def as_pred(local, root, facing, contacts, batch):
        pos = net.to_global(local, root, facing)
        key0 = net.to_global(batch["local"][:, 0], batch["root"][:, 0], batch["facing"][:, 0])[:, None]
        vel = torch.diff(torch.cat([key0, pos], 1), dim=1)
        return {"local": local, "root": root, "facing": facing, "contacts": contacts, "vel": vel, "positions": pos,
                "vfac": net.velocity_factors(vel)}

    print(f"{args.checkpoint}, loss units: lengths {loss_cfg.length_unit_cm} cm, L_vfac "
          f"{loss_cfg.vfac_unit or loss_cfg.length_unit_cm} cm/frame, L_key {loss_cfg.key_unit or loss_cfg.length_unit_cm} cm")
    print("N  motion   " + "  ".join(f"{k:>13s}" for k in WEIGHTS) + "   total (weighted terms in brackets)")
    with torch.no_grad():
        for N in args.lengths:
            b = to_torch(sampler.sample(rng, args.batch, N))
            a = (torch.arange(N) + 1).float() / N
            il, ifa = interpolate_pose(b["local"][:, :1], b["local"][:, N:N + 1], b["facing"][:, :1],
                                       b["facing"][:, N:N + 1], a[None])
            rows = {"truth": as_pred(b["local"][:, 1:], b["root"][:, 1:], b["facing"][:, 1:], b["contacts"][:, 1:], b),
                    "interp": as_pred(il, b["root"][:, 1:], ifa, b["contacts"][:, 1:], b),
                    "network": net(b)}
            for name, pred in rows.items():
                terms = compute_losses(pred, b, net, loss_cfg, b["bones"])
                cells = "  ".join(f"{float(terms[k]):6.3f}({weights[k] * float(terms[k]):5.3f})" for k in WEIGHTS)
                print(f"{N:<3d}{name:8s} {cells}   {float(terms['total']):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
