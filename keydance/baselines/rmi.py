"""Harvey et al. 2020, "Robust Motion In-betweening" (RMI), retrained on keydance's features: the
learned baseline of SPEC section 7 (the "Harvey et al." row of Pan et al.'s Table 1).

The architecture is the paper's (its section 3), on our position features instead of joint
quaternions. Everything is in the transition's canonical frame (``keydance.data.windows``); per step
t -> t+1 (i = t - k1, tta = k2 - t frames to the target):

  state encoder  (FC 512, FC 256)  <- p^b_t (root-relative positions, facing frame), root velocity,
                                      (cos, sin) facing, contacts c_t
  offset encoder (FC 512, FC 256)  <- keyframe k2 minus the current state: p^b, root position,
                                      (cos, sin) facing
  target encoder (FC 512, FC 256)  <- keyframe k2: p^b, (cos, sin) facing
  z_tta (sinusoidal, tta clamped at tta_max = 30)          added to all three embeddings
  z_target ~ N(0, sigma_target^2 = 0.5^2), once per sequence,
      times lambda_target(tta)                             added to [offset, target] embeddings
  LSTM (one layer, 1024)           <- [state, offset, target] embeddings
  decoder (FC 512, FC 256, out)    -> offsets from the current frame: p^b, root velocity, facing;
                                      contact logits

lambda_target follows the paper's schedule: 0 within T_zero = 5 frames of the target, 1 from
T_max = 30 frames away, linear in between; the noise is off in eval mode.

Choices and simplifications against the paper, all deliberate:

- No adversarial critics (the paper's short/long sliding-window discriminators and LSGAN loss):
  only the reconstruction losses are trained. Pan et al. do not say which variant their Harvey
  row is; the critics mostly buy realism, not the position error SPEC 7 scores, and leaving them
  out keeps the step cost comparable with the main model's.
- Positions only: our data have no joint rotations, so the quaternion loss L_quat and the
  forward-kinematics step do not apply. The losses are L1 on global positions (via the same
  ``to_global`` as ``KeydanceNet``), L1 on the root position and L1 on contacts, weights 1.
- Keyframe k1 (with its velocity from frame k1-1) is the only past context; the paper warms the
  LSTM up on 10 seed frames, which our two-keyframe task does not have.
- No trajectory control: RMI predicts its own root (as in Pan et al.'s comparison, where only
  methods that take a trajectory get one). The network reads only frames 0 and N of the batch
  (and frames 1..N-1 when scheduled sampling is switched on), never the control trajectory or
  velocity factors.
- The activation is the paper's PLU (piecewise linear unit); ``activation = "prelu"`` swaps in
  PReLU. The optimiser is the paper's AMSGrad (lr 1e-3, betas 0.5 / 0.9).
- Training reuses the main model's curriculum, batch size, epoch length and step semantics
  (``--max-steps``) so budgets can be matched; RMI is trained on its own outputs throughout
  (no scheduled sampling) unless ``optim.scheduled_sampling`` is set, which then follows the
  main model's beta schedule. Single process (no DDP).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn

from keydance.errors import KeydanceError
from keydance.model.config import TrainConfig, _apply, read_overrides
from keydance.model.config import preset as _main_preset
from keydance.model.network import copy_stats, local_to_global, register_stats
from keydance.skeleton import Skeleton

log = logging.getLogger(__name__)

KIND = "rmi"
STAT_KEYS = ("local_mean", "local_std", "dlocal_std", "root_std", "droot_std", "dfacing_std")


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
class RMIConfig:
    kind: str = KIND
    preset: str = "paper"
    model: RMIModelConfig = field(default_factory=RMIModelConfig)
    loss: RMILossConfig = field(default_factory=RMILossConfig)
    optim: RMIOptimConfig = field(default_factory=RMIOptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RMIConfig":
        if d.get("kind", KIND) != KIND:
            raise KeydanceError(f"not an RMI config (kind {d.get('kind')!r})")
        cfg = cls()
        _apply(cfg, d, "config")
        return cfg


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
    cfg = rmi_preset(preset_name)
    if config_file:
        data = read_overrides(config_file)
        if data.get("kind", KIND) != KIND:
            raise KeydanceError("config kind must be 'rmi'", config_file)
        _apply(cfg, data, "config")
    if seed is not None:
        cfg.train.seed = seed
    return cfg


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
    """FC layers, each followed by the activation."""
    if activation not in ("plu", "prelu"):
        raise KeydanceError(f"unknown activation {activation!r}; choose plu or prelu")
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), PLU() if activation == "plu" else nn.PReLU()]
    return nn.Sequential(*layers)


class RMINet(nn.Module):
    """RMI on canonical-frame batches; same forward contract as ``KeydanceNet``."""

    def __init__(self, cfg: RMIModelConfig, skeleton: Skeleton):
        super().__init__()
        self.cfg = cfg
        J = skeleton.num_joints
        self.J = J
        self.root_index = skeleton.root_index
        register_stats(self, self._stat_shapes())
        e1, e2 = cfg.enc_hidden
        if e2 % 2:
            raise KeydanceError(f"model.enc_hidden[1] must be even (time-to-arrival embedding), got {e2}")
        d1, d2 = cfg.dec_hidden
        H = cfg.lstm_hidden
        self.pose_dim = (J - 1) * 3
        P = self.pose_dim
        self.state_encoder = _mlp([P + 3 + 2 + 4, e1, e2], cfg.activation)
        self.offset_encoder = _mlp([P + 3 + 2, e1, e2], cfg.activation)
        self.target_encoder = _mlp([P + 2, e1, e2], cfg.activation)
        # 1 / basis^(2i / d) for the (sin, cos) pairs of z_tta.
        inv_freq = cfg.tta_basis ** (-torch.arange(0, e2, 2, dtype=torch.float32) / e2)
        self.register_buffer("tta_inv_freq", inv_freq, persistent=False)
        self.lstm = nn.LSTMCell(3 * e2, H)
        self.out_dim = P + 3 + 1 + 4  # p^b offset, root velocity, facing offset, contact logits
        self.decoder = nn.Sequential(_mlp([H, d1, d2], cfg.activation), nn.Linear(d2, self.out_dim))

    def _stat_shapes(self) -> dict[str, tuple]:
        J = self.J
        return dict(local_mean=(J - 1, 3), local_std=(J - 1, 3), dlocal_std=(J - 1, 3), root_std=(3,),
                    droot_std=(3,), dfacing_std=(1,))

    def set_stats(self, stats: dict) -> None:
        copy_stats(self, stats, STAT_KEYS)

    def to_global(self, local: torch.Tensor, root: torch.Tensor, facing: torch.Tensor) -> torch.Tensor:
        """(..., J-1, 3), (..., 3), (...,) -> (..., J, 3); the convention of ``KeydanceNet.to_global``."""
        return local_to_global(local, root, facing, self.root_index)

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
        local, root, facing = batch["local"], batch["root"], batch["facing"]
        contacts, vel = batch["contacts"], batch["vel"]
        B, N1 = root.shape[:2]
        N = N1 - 1
        dev = root.device
        P, r = self.pose_dim, self.root_index

        def norm_pose(p):
            return ((p - self.local_mean) / self.local_std).flatten(-2)

        def cos_sin(f):
            return torch.stack([torch.cos(f), torch.sin(f)], -1)

        tgt_local, tgt_root, tgt_cs = local[:, N], root[:, N], cos_sin(facing[:, N])
        tta = (N - torch.arange(N, device=dev)).float()  # (N,) frames from the current frame to k2
        z_tta = self.tta_embedding(tta)  # (N, e2)
        z_target = self.target_noise(B, tta, generator)  # (B, N, 2 e2)
        h_target = self.target_encoder(torch.cat([norm_pose(tgt_local), tgt_cs], -1))  # (B, e2)

        H = self.cfg.lstm_hidden
        h = c = root.new_zeros(B, H)
        cur = dict(local=local[:, 0], root=root[:, 0], facing=facing[:, 0], contacts=contacts[:, 0],
                   root_vel=vel[:, 0, r])
        outs = {k: [] for k in ("local", "root", "facing", "contacts", "contact_logits", "root_vel")}
        for i in range(N):
            cs = cos_sin(cur["facing"])
            h_state = self.state_encoder(torch.cat([norm_pose(cur["local"]), cur["root_vel"] / self.droot_std,
                                                    cs, cur["contacts"]], -1))
            offset = [((tgt_local - cur["local"]) / self.local_std).flatten(-2),
                      (tgt_root - cur["root"]) / self.root_std, tgt_cs - cs]
            h_offset = self.offset_encoder(torch.cat(offset, -1))
            z = z_tta[i]
            x = torch.cat([h_state + z, torch.cat([h_offset + z, h_target + z], -1) + z_target[:, i]], -1)
            h, c = self.lstm(x, (h, c))
            y = self.decoder(h)
            root_vel = y[:, P:P + 3] * self.droot_std
            logits = y[:, P + 4:]
            nxt = dict(local=cur["local"] + y[:, :P].reshape(B, self.J - 1, 3) * self.dlocal_std,
                       root=cur["root"] + root_vel, facing=cur["facing"] + y[:, P + 3] * self.dfacing_std[0],
                       contacts=torch.sigmoid(logits), root_vel=root_vel)
            for k in ("local", "root", "facing", "contacts", "root_vel"):
                outs[k].append(nxt[k])
            outs["contact_logits"].append(logits)
            if beta > 0.0 and i + 1 < N:
                use = torch.rand(B, device=dev, generator=generator) < beta
                m = use.float()
                nxt = dict(local=torch.where(use[:, None, None], local[:, i + 1], nxt["local"]),
                           root=torch.where(use[:, None], root[:, i + 1], nxt["root"]),
                           facing=torch.where(use, facing[:, i + 1], nxt["facing"]),
                           contacts=m[:, None] * contacts[:, i + 1] + (1 - m[:, None]) * nxt["contacts"],
                           root_vel=torch.where(use[:, None], vel[:, i + 1, r], nxt["root_vel"]))
            cur = nxt
        res = {k: torch.stack(v, 1) for k, v in outs.items()}
        res["positions"] = self.to_global(res["local"], res["root"], res["facing"])  # (B, N, J, 3)
        return res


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
    return dict(total=total, pos=pos, root=root, contacts=contacts)


# ----- training -----

def _rmi_optimizer(params, cfg: "RMIConfig"):
    return torch.optim.Adam(params, lr=cfg.train.lr, betas=tuple(cfg.optim.betas), amsgrad=cfg.optim.amsgrad)


def _method():
    from keydance.train import Method

    return Method(
        config_from_dict=RMIConfig.from_dict,
        build_net=lambda cfg, skel: RMINet(cfg.model, skel),
        optimizer=_rmi_optimizer,
        losses=lambda pred, batch, net, cfg: rmi_losses(pred, batch, net, cfg.loss),
        beta=lambda cfg, cur, epoch: cur.beta(epoch) if cfg.optim.scheduled_sampling else 0.0,
        name="train rmi",
    )


def train_rmi(data: list[str] | str, out: str, max_steps: int | None = None, preset: str = "cpu",
              config: RMIConfig | None = None, resume: bool = False, device: str = "cpu",
              progress: bool = True, skeleton: str | None = None) -> dict:
    """Train (or resume) an RMI run in ``out`` with the main model's loop and curriculum (same
    per-step random draws, same meaning of ``max_steps``); returns a summary.

    ``config`` overrides ``preset``. Writes RUN/config.json, RUN/metrics.jsonl and
    RUN/checkpoint-{last,best}.pt (``ck["config"]["kind"] == "rmi"``).
    """
    from keydance.train import train

    data = [str(data)] if isinstance(data, (str, Path)) else [str(d) for d in data]
    cfg = config if config is not None else rmi_preset(preset)
    return train(cfg, data, out, max_steps=max_steps, resume=resume, device=device, progress=progress,
                 skeleton=skeleton, method=_method())


# ----- inference -----

def build_rmi(ck: dict) -> tuple[RMINet, RMIConfig, Skeleton]:
    """The RMINet of a loaded checkpoint (``keydance.checkpoint.load_checkpoint``), in eval mode."""
    if ck.get("config", {}).get("kind") != KIND:
        kind = ck.get("config", {}).get("kind")
        raise KeydanceError(f"not an RMI checkpoint (config kind {kind!r}); "
                            "train one with keydance train --method rmi")
    cfg = RMIConfig.from_dict(ck["config"])
    skel = Skeleton.from_dict(ck["skeleton"])
    net = RMINet(cfg.model, skel)
    try:
        net.load_state_dict(ck["model"])
    except RuntimeError:
        raise KeydanceError("RMI checkpoint weights do not match its config") from None
    net.eval()
    return net, cfg, skel


def predict_fn_from_checkpoint(ck: dict, batch_size: int = 256):
    """(predict_fn, skeleton): a ``keydance.evaluate.PredictFn`` for a loaded RMI checkpoint."""
    from keydance.inference import model_predict_fn

    net, _, skel = build_rmi(ck)
    return model_predict_fn(net, skel, batch_size=batch_size), skel
