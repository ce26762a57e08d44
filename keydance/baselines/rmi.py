"""Harvey et al. 2020, "Robust Motion In-betweening" (RMI), retrained on keydance's features: the
learned baseline of SPEC section 7, and its model family "rmi" (``FAMILY``, found through
``keydance.model.registry``); ``keydance.training.loop.train_rmi`` trains it.

``RMINet`` maps canonical-frame batches (``keydance.data.windows``) to frames k1+1..k2 with the
same forward contract as ``KeydanceNet``; per step t -> t+1 (tta = k2 - t):

  state, offset, target encoders (FC, FC)  <- current state, keyframe k2 minus it, keyframe k2
  + z_tta (sinusoidal, clamped at tta_max); + lambda_target(tta) z_target on [offset, target]
  LSTM (one layer)                         <- the three embeddings
  decoder (FC, FC, out)                    -> ``keydance.model.layout.rmi_out``: offsets from the
                                              current frame (p^b, root velocity, facing), contact logits

The architecture, and every choice against the paper (no critics, positions only, no
trajectory control, PLU, AMSGrad, the shared curriculum): docs/rmi.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from keydance.errors import KeydanceError
from keydance.synthesis.inference import model_predict_fn
from keydance.model.config import NOT_A_SETTING, TrainConfig
from keydance.model.config import preset as _main_preset
from keydance.model.layers import POSE_STATS, CanonicalNet, mlp, scheduled_sampling
from keydance.model.layout import rmi_out
from keydance.model.registry import FamilyConfig, ModelFamily, build_from_checkpoint, with_overrides
from keydance.skeleton import Skeleton

KIND = "rmi"


# ----- configuration -----

@dataclass
class RMIModelConfig:
    enc_hidden: tuple[int, int] = (512, 256)  # each encoder: FC 512, FC 256
    lstm_hidden: int = 1024
    dec_hidden: tuple[int, int] = (512, 256)  # decoder: FC 512, FC 256, output
    activation: str = "plu"  # the paper's PLU, or "prelu"
    tta_max: int = 30  # z_tta is constant from this many frames to the target on
    tta_basis: float = 10000.0
    noise_sigma: float = 0.5  # sigma_target
    noise_t_zero: int = 5  # no target noise within this many frames of the target
    noise_t_max: int = 30  # full target noise from this many frames on


@dataclass
class RMILossConfig:
    w_pos: float = 1.0
    w_root: float = 1.0
    w_contacts: float = 1.0
    length_unit_cm: float = 10.0  # positions and root are measured in this unit


@dataclass
class RMIOptimConfig:
    amsgrad: bool = True
    betas: tuple[float, float] = (0.5, 0.9)
    scheduled_sampling: bool = False  # True: the main model's beta schedule (Curriculum.beta)


@dataclass
class RMIConfig(FamilyConfig):
    kind: str = KIND
    preset: str = "paper"
    model: RMIModelConfig = field(default_factory=RMIModelConfig)
    loss: RMILossConfig = field(default_factory=RMILossConfig)
    optim: RMIOptimConfig = field(default_factory=RMIOptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    #: the config file the overrides came from (as ``RunConfig.source``)
    source: str | None = field(default=None, compare=False, repr=False, metadata=NOT_A_SETTING)


PRESET_NOTES = {
    "paper": "the paper's sizes (encoders 512/256, LSTM 1024, decoder 512/256); the main paper preset's "
             "curriculum and batches, RMI's AMSGrad at lr 1e-3",
    "cpu": "encoders and decoder 256/128, LSTM 256; the main cpu preset's curriculum and batches (lr 1e-3)",
}


def rmi_preset(name: str) -> RMIConfig:
    """The RMI config of a preset; training settings are the main preset's, for matched budgets."""
    train = _main_preset(name).train  # raises on an unknown name
    if name == "paper":
        train.lr = 1e-3  # the paper's AMSGrad learning rate
        return RMIConfig(preset="paper", train=train)
    m = RMIModelConfig(enc_hidden=(256, 128), lstm_hidden=256, dec_hidden=(256, 128))
    return RMIConfig(preset=name, model=m, train=train)


def build_rmi_config(preset_name: str = "cpu", config_file: str | None = None,
                     seed: int | None = None) -> RMIConfig:
    """A preset with a TOML / JSON file of overrides applied (unknown keys rejected)."""
    return with_overrides(rmi_preset(preset_name), KIND, config_file, seed)


# ----- the network -----

class PLU(nn.Module):
    """Piecewise linear unit (Nicolae 2018): slope 1 on [-c, c], slope alpha outside."""

    def __init__(self, alpha: float = 0.1, c: float = 1.0):
        super().__init__()
        self.alpha, self.c = alpha, c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, c = self.alpha, self.c
        return torch.maximum(a * (x + c) - c, torch.minimum(a * (x - c) + c, x))


def _mlp(sizes: list[int], activation: str) -> nn.Sequential:
    """FC layers, each followed by the activation ("plu" or "prelu")."""
    if activation not in ("plu", "prelu"):
        raise KeydanceError(f"unknown activation {activation!r}; choose plu or prelu")
    return mlp(sizes, activation=PLU if activation == "plu" else nn.PReLU)


class RMINet(CanonicalNet):
    """RMI on canonical-frame batches; same forward contract as ``KeydanceNet``."""

    stat_keys = POSE_STATS

    def __init__(self, cfg: RMIModelConfig, skeleton: Skeleton):
        super().__init__(skeleton)
        self.cfg = cfg
        self.register_stats()
        e1, e2 = cfg.enc_hidden
        if e2 % 2:
            raise KeydanceError(f"model.enc_hidden[1] must be even (time-to-arrival embedding), got {e2}")
        d1, d2 = cfg.dec_hidden
        self.pose_dim = P = (self.J - 1) * 3
        contacts = len(skeleton.contacts)
        self.state_encoder = _mlp([P + 3 + 2 + contacts, e1, e2], cfg.activation)
        self.offset_encoder = _mlp([P + 3 + 2, e1, e2], cfg.activation)
        self.target_encoder = _mlp([P + 2, e1, e2], cfg.activation)
        # 1 / basis^(2i / d) for the (sin, cos) pairs of z_tta.
        inv_freq = cfg.tta_basis ** (-torch.arange(0, e2, 2, dtype=torch.float32) / e2)
        self.register_buffer("tta_inv_freq", inv_freq, persistent=False)
        self.lstm = nn.LSTMCell(3 * e2, cfg.lstm_hidden)
        self.layout = rmi_out(skeleton)
        self.out_dim = self.layout.width
        self.decoder = nn.Sequential(_mlp([cfg.lstm_hidden, d1, d2], cfg.activation), nn.Linear(d2, self.out_dim))

    # ----- the two additive modifiers -----
    def tta_embedding(self, tta: torch.Tensor) -> torch.Tensor:
        """(K,) frames to the target -> (K, e2) sinusoidal z_tta, tta clamped at ``tta_max``."""
        t = tta.float().clamp(max=self.cfg.tta_max)[:, None] * self.tta_inv_freq  # (K, e2/2)
        return torch.stack([torch.sin(t), torch.cos(t)], -1).flatten(-2)  # sin, cos interleaved

    def noise_scale(self, tta: torch.Tensor) -> torch.Tensor:
        """(K,) -> (K,) lambda_target: 0 within T_zero of the target, 1 from T_max on, linear between."""
        c = self.cfg
        return ((tta.float() - c.noise_t_zero) / max(c.noise_t_max - c.noise_t_zero, 1e-6)).clamp(0.0, 1.0)

    def target_noise(self, batch: int, tta: torch.Tensor,
                     generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, K, 2 e2) scheduled noise for the [offset, target] embeddings; zero in eval mode."""
        e2 = self.cfg.enc_hidden[1]
        dev = self.tta_inv_freq.device
        if not self.training or self.cfg.noise_sigma == 0.0:
            return torch.zeros(batch, len(tta), 2 * e2, device=dev)
        # z_target is drawn once per sequence and kept over its frames
        z = torch.randn(batch, 2 * e2, device=dev, generator=generator) * self.cfg.noise_sigma
        return self.noise_scale(tta.to(dev))[None, :, None] * z[:, None, :]

    # ----- the rollout -----
    def _norm_pose(self, p: torch.Tensor) -> torch.Tensor:
        return ((p - self.local_mean) / self.local_std).flatten(-2)

    def _step(self, cur: dict, target: dict, z: torch.Tensor, z_target: torch.Tensor, hc: tuple) -> tuple[dict, tuple]:
        """One frame on: cur (local, root, facing, contacts, root_vel of frame t), target
        (local, root, cos_sin, h of keyframe k2), z (e2,) z_tta, z_target (B, 2 e2) ->
        (frame t+1 with its contact_logits, the LSTM's (h, c))."""
        cs = _cos_sin(cur["facing"])
        h_state = self.state_encoder(torch.cat([self._norm_pose(cur["local"]), cur["root_vel"] / self.droot_std,
                                                cs, cur["contacts"]], -1))
        offset = [((target["local"] - cur["local"]) / self.local_std).flatten(-2),
                  (target["root"] - cur["root"]) / self.root_std, target["cos_sin"] - cs]
        h_offset = self.offset_encoder(torch.cat(offset, -1))
        x = torch.cat([h_state + z, torch.cat([h_offset + z, target["h"] + z], -1) + z_target], -1)
        hc = self.lstm(x, hc)
        y = self.layout.split(self.decoder(hc[0]))
        root_vel = y["root_vel"] * self.droot_std
        nxt = {"local": cur["local"] + y["local"] * self.dlocal_std, "root": cur["root"] + root_vel,
               "facing": cur["facing"] + y["facing"] * self.dfacing_std[0],
               "contacts": torch.sigmoid(y["contact_logits"]), "root_vel": root_vel,
               "contact_logits": y["contact_logits"]}
        return nxt, hc

    def forward(self, batch: dict[str, torch.Tensor], beta: float = 0.0,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Generate frames k1+1..k2 of a batch of transitions.

        batch (canonical frame; index 0 is keyframe k1, index N is keyframe k2): local (B, N+1, J-1, 3)
          cm, root (B, N+1, 3) cm, facing (B, N+1) rad, contacts (B, N+1, 4), vel (B, N+1, J, 3)
          cm/frame. Read: frames 0 and N, vel at frame 0 (the keyframe's root velocity), and frames
          1..N-1 only for scheduled sampling (beta > 0).
        Returns (B, N, ...) for frames 1..N: local, root, facing, contacts, contact_logits, root_vel,
        positions (global, canonical frame).
        """
        frames = {k: batch[k] for k in ("local", "root", "facing", "contacts")}
        frames["root_vel"] = batch["vel"][:, :, self.root_index]
        B, N = frames["root"].shape[0], frames["root"].shape[1] - 1
        target = {"local": frames["local"][:, N], "root": frames["root"][:, N],
                  "cos_sin": _cos_sin(frames["facing"][:, N])}
        target["h"] = self.target_encoder(torch.cat([self._norm_pose(target["local"]), target["cos_sin"]], -1))
        tta = (N - torch.arange(N, device=frames["root"].device)).float()  # (N,) frames from the current one to k2
        z_tta = self.tta_embedding(tta)  # (N, e2)
        z_target = self.target_noise(B, tta, generator)  # (B, N, 2 e2)
        zeros = frames["root"].new_zeros(B, self.cfg.lstm_hidden)
        hc = (zeros, zeros)
        cur = {k: v[:, 0] for k, v in frames.items()}
        outs = {k: [] for k in ("local", "root", "facing", "contacts", "contact_logits", "root_vel")}
        for i in range(N):
            nxt, hc = self._step(cur, target, z_tta[i], z_target[:, i], hc)
            for k, seq in outs.items():
                seq.append(nxt[k])
            cur = {k: nxt[k] for k in frames}
            if beta > 0.0 and i + 1 < N:
                cur = scheduled_sampling(cur, {k: v[:, i + 1] for k, v in frames.items()}, beta, generator)
        res = {k: torch.stack(v, 1) for k, v in outs.items()}
        res["positions"] = self.to_global(res["local"], res["root"], res["facing"])  # (B, N, J, 3)
        return res


def _cos_sin(facing: torch.Tensor) -> torch.Tensor:
    """(...,) rad -> (..., 2)."""
    return torch.stack([torch.cos(facing), torch.sin(facing)], -1)


def rmi_losses(pred: dict, batch: dict, model: RMINet, cfg: RMILossConfig) -> dict:
    """L1 reconstruction losses (per frame: L1 norm over the dimensions; mean over batch and frames).

    pos: global positions, root: root position (both in ``length_unit_cm``), contacts: probabilities.
    """
    u = cfg.length_unit_cm
    gt_pos = model.to_global(batch["local"][:, 1:], batch["root"][:, 1:], batch["facing"][:, 1:])  # (B,N,J,3)
    pos = (pred["positions"] - gt_pos).abs().sum((-1, -2)).mean() / u
    root = (pred["root"] - batch["root"][:, 1:]).abs().sum(-1).mean() / u
    contacts = (pred["contacts"] - batch["contacts"][:, 1:]).abs().sum(-1).mean()
    total = cfg.w_pos * pos + cfg.w_root * root + cfg.w_contacts * contacts
    return {"total": total, "pos": pos, "root": root, "contacts": contacts}


# ----- training -----

def _rmi_optimizer(params, cfg: RMIConfig):
    return torch.optim.Adam(params, lr=cfg.train.lr, betas=tuple(cfg.optim.betas), amsgrad=cfg.optim.amsgrad)


FAMILY = RMI = ModelFamily(
    kind=KIND,
    config_from_dict=RMIConfig.from_dict,
    build_net=lambda cfg, skel: RMINet(cfg.model, skel),
    optimizer=_rmi_optimizer,
    losses=lambda pred, batch, net, cfg: rmi_losses(pred, batch, net, cfg.loss),
    beta=lambda cfg, cur, epoch: cur.beta(epoch) if cfg.optim.scheduled_sampling else 0.0,
    label="train rmi",
)


# ----- inference -----

def build_rmi(ck: dict) -> tuple[RMINet, RMIConfig, Skeleton]:
    """The RMINet of a loaded checkpoint (``keydance.checkpoint.load_checkpoint``), in eval mode."""
    if ck.get("config", {}).get("kind") != KIND:
        kind = ck.get("config", {}).get("kind")
        raise KeydanceError(f"not an RMI checkpoint (config kind {kind!r}); "
                            "train one with keydance train --method rmi")
    return build_from_checkpoint(ck)


def predict_fn_from_checkpoint(ck: dict, batch_size: int = 256):
    """(predict_fn, skeleton): a ``keydance.evaluate.PredictFn`` for a loaded RMI checkpoint, the
    method as published: no velocity-factor following step (``following`` adds it)."""
    net, _, skel = build_rmi(ck)
    return model_predict_fn(net, skel, batch_size=batch_size, follow=False), skel
