"""The model families keydance can train and load, by the ``kind`` their configs carry.

``FAMILY_MODULES`` names, for each kind, the module whose ``FAMILY`` defines it: the paper's
network ("keydance", configs without a ``kind`` key) in ``keydance.model.family``, the RMI
baseline ("rmi") in ``keydance.baselines.rmi``, the whole-window Transformer ("transformer") in
``keydance.model.transformer``. ``family_of`` imports that module on first use,
so loading a checkpoint imports its own family and nothing else (no training code). The
training loop and checkpoint loading ask this registry; they never import a family themselves.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from keydance.errors import KeydanceError
from keydance.model.config import apply_overrides, read_overrides, settings_dict, without_retired
from keydance.skeleton import Skeleton

if TYPE_CHECKING:
    import torch

#: The kind of a config that names none: the paper's network.
DEFAULT_KIND = "keydance"


@dataclass(frozen=True)
class ModelFamily:
    """What the training loop and checkpoint loading need to know of a model: how to read its
    config, build it, optimise it and score it. The loop itself is the same for every family."""

    kind: str
    config_from_dict: Callable[[dict], Any]
    build_net: Callable[[Any, Skeleton], torch.nn.Module]  # (config, skeleton)
    optimizer: Callable[[Any, Any], torch.optim.Optimizer]  # (parameters, config)
    losses: Callable[[dict, dict, torch.nn.Module, Any], dict]  # (pred, batch, net, config)
    beta: Callable[[Any, Any, int], float]  # (config, curriculum, epoch) -> scheduled-sampling probability
    label: str = "train"  # the progress bar's
    # (init checkpoint, run config) -> the run's start weights, where a fine-tune's network grows
    # inputs or outputs (None: the checkpoint's network config must be the run's)
    adapt_init: Callable[[dict, Any], dict] | None = None


#: kind -> the module whose ``FAMILY`` is that kind's ModelFamily (imported by ``family_of``).
FAMILY_MODULES = {DEFAULT_KIND: "keydance.model.family", "rmi": "keydance.baselines.rmi",
                  "transformer": "keydance.model.transformer"}


class FamilyConfig:
    """``to_dict`` and ``from_dict`` of a model family's config dataclass, whose ``kind`` field
    (its default) names the family."""

    kind: str

    def to_dict(self) -> dict:
        return settings_dict(self)

    @classmethod
    def from_dict(cls, d: dict):
        return config_of_kind(cls, d, cls.kind)


def config_of_kind(cls, d: dict, kind: str):
    """A model family's saved config (a checkpoint's ``config``, ``to_dict``'s) as ``cls``, less
    any retired setting; refused unless its ``kind`` is ``kind``."""
    if d.get("kind", kind) != kind:
        raise KeydanceError(f"not a config of the {kind!r} model family (kind {d.get('kind')!r})")
    cfg = cls()
    apply_overrides(cfg, without_retired(d))
    return cfg


def with_overrides(cfg, kind: str, config_file: str | None = None, seed: int | None = None):
    """A family's preset ``cfg`` with a TOML / JSON file of overrides applied (unknown keys and
    another family's ``kind`` refused; the file kept as ``cfg.source``) and the seed set."""
    if config_file:
        data = read_overrides(config_file)
        if data.get("kind", kind) != kind:
            raise KeydanceError(f"config kind must be {kind!r}", config_file)
        apply_overrides(cfg, data, config_file)
        cfg.source = str(config_file)
    if seed is not None:
        cfg.train.seed = seed
    return cfg


def kind_of(config: dict) -> str:
    return config.get("kind", DEFAULT_KIND)


def family_of(config: dict) -> ModelFamily:
    """The family of a config dict (a checkpoint's ``config``, or ``cfg.to_dict()``), its module
    imported on first use."""
    kind = kind_of(config)
    if kind not in FAMILY_MODULES:
        raise KeydanceError(f"model kind {kind!r} is not known (known: {', '.join(sorted(FAMILY_MODULES))})")
    return importlib.import_module(FAMILY_MODULES[kind]).FAMILY


def build_from_checkpoint(ck: dict):
    """(net, config, skeleton) of a loaded checkpoint (``keydance.checkpoint.load_checkpoint``):
    the family's network with the checkpoint's weights, in eval mode."""
    family = family_of(ck["config"])
    cfg = family.config_from_dict(ck["config"])
    skeleton = Skeleton.from_dict(ck["skeleton"])
    net = family.build_net(cfg, skeleton)
    try:
        net.load_state_dict(ck["model"])
    except RuntimeError:
        raise KeydanceError(f"{family.kind} checkpoint weights do not match its config") from None
    net.eval()
    return net, cfg, skeleton
