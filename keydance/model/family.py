"""The paper's network as the model family "keydance" (``keydance.model.registry``): configs
without a ``kind`` key. Everything inference needs is here; the losses, which only training
needs, are imported from ``keydance.training.losses`` when they are first called, so loading a
checkpoint imports no training code."""

from __future__ import annotations

import torch

from keydance.model.config import RunConfig
from keydance.model.network import KeydanceNet
from keydance.model.registry import DEFAULT_KIND, ModelFamily


def _losses(pred: dict, batch: dict, net: KeydanceNet, cfg: RunConfig) -> dict:
    from keydance.training.losses import keydance_losses  # training only (see the module's docstring)

    return keydance_losses(pred, batch, net, cfg)


FAMILY = ModelFamily(
    kind=DEFAULT_KIND,
    config_from_dict=RunConfig.from_dict,
    build_net=lambda cfg, skel: KeydanceNet(cfg.model, skel),
    optimizer=lambda params, cfg: torch.optim.Adam(params, lr=cfg.train.lr),
    losses=_losses,
    beta=lambda cfg, cur, epoch: cur.beta(epoch),
)
