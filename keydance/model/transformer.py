"""A whole-window Transformer in-betweener with the paper's controls: the model family
"transformer" (``FAMILY``, found through ``keydance.model.registry``), beside the paper's
recurrent network ("keydance") and the RMI baseline ("rmi").

One Transformer encoder looks at every frame of a transition at once (SILK, 2025; the
Delta-interpolator, Oreshkin et al. 2022, for the offsets), in the canonical frame of
``keydance.data.windows``; frame 0 is keyframe k1, frame N keyframe k2:

  token i  <- the interpolated pose and facing at i (the prior), the given root path around i
              (offsets to frames i +- 1, 2, 4, 8, 16 turned into the interpolated facing: what the
              paper's trajectory controller sees), the requested velocity factors at i, the time
              to each keyframe; the keyframes add their own pose, contacts (and k1 its velocity),
              every in-between frame a learned mask instead
  encoder  <- pre-norm self-attention blocks with a learned bias per head on the clipped,
              log-bucketed frame distance (relative positions, T5-style): any length 5..400
  head     -> per frame: an offset from the interpolated pose (units of ``local_std``) and facing,
              and foot-contact logits

The keyframes are the given ones exactly and the root is the given trajectory exactly, so only the
pose, facing and contacts in between are generated. Velocities and velocity factors are the
positions' own differences, so the paper's velocity-factor loss trains the generated motion.
Trained by ``keydance train --method transformer``; docs/model.md says why relative positions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from keydance.errors import KeydanceError
from keydance.kinematics import interpolate_pose, speed_factors
from keydance.model.config import NOT_A_SETTING, LossConfig, TrainConfig
from keydance.model.layers import CONTROL_STATS, POSE_STATS, CanonicalNet, rotate_y
from keydance.model.registry import FamilyConfig, ModelFamily, with_overrides
from keydance.skeleton import PART_NAMES, Skeleton
from keydance.model.control_inputs import control_inputs
from keydance.model.controls import FACTOR_MODES, PATH_MODES, ControlDropConfig

KIND = "transformer"
#: The given root path is read at these frame offsets around every frame.
ROOT_OFFSETS = (-16, -8, -4, -2, -1, 1, 2, 4, 8, 16)
#: The unit of the facing offset the head outputs, rad.
FACING_UNIT = 0.5
#: The unit of the predicted root offset (x, y, z), cm.
ROOT_UNIT = (20.0, 5.0, 20.0)
#: Smooths the joint-speed norm at zero, so the velocity-factor loss has gradients there.
SPEED_EPS = 1e-8


# ----- configuration -----

@dataclass
class TransformerModelConfig:
    d_model: int = 192
    heads: int = 6
    layers: int = 4
    ff: int = 768
    dropout: float = 0.1
    buckets: int = 32  # relative-position buckets (half each way)
    max_distance: int = 128  # frame distances from here on share the last bucket
    # Every control optional (``CONTROL_LEVELS``): each frame's token says which root path and
    # which velocity factors it was given, and the head also predicts the root where none is.
    controls: bool = False


@dataclass
class TransformerLossConfig(LossConfig):
    w_pos: float = 1.0  # L1 of the global positions (in length_unit_cm) of the recorded windows


@dataclass
class TransformerConfig(FamilyConfig):
    kind: str = KIND
    preset: str = "cpu"
    model: TransformerModelConfig = field(default_factory=TransformerModelConfig)
    loss: TransformerLossConfig = field(default_factory=TransformerLossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    control_drop: ControlDropConfig = field(default_factory=ControlDropConfig)
    source: str | None = field(default=None, compare=False, repr=False, metadata=NOT_A_SETTING)


PRESET_NOTES = {
    "cpu": "d_model 192, 4 blocks of 6 heads, feed-forward 768 (1.8M parameters); AdamW at lr 1e-3, "
           "batches of 32 transitions of 5 to 160 frames",
    "paper": "d_model 384, 8 blocks of 8 heads, feed-forward 1536; batches of 128 (for GPUs)",
}


def transformer_preset(name: str) -> TransformerConfig:
    """The transformer config of a preset: every length from the start (no curriculum: nothing
    recurs, so a long transition costs no more to learn than a short one)."""
    train = TrainConfig(lr=1e-3, batch_size=32, min_len_start=5, max_len_start=160, max_len_growth=0,
                        min_len_growth=0, max_len_stop=160, batches_per_epoch=64, steps=4000,
                        lr_schedule="cosine", warmup_steps=200, lr_final=0.02, val_every=400,
                        val_lengths=(10, 50, 150), no_key_loss=True, checkpoint_every=100)
    loss = TransformerLossConfig(vfac_unit=1.0)
    if name == "cpu":
        return TransformerConfig(preset="cpu", train=train, loss=loss)
    if name == "paper":
        train.batch_size, train.lr = 128, 5e-4
        m = TransformerModelConfig(d_model=384, heads=8, layers=8, ff=1536)
        return TransformerConfig(preset="paper", model=m, train=train, loss=loss)
    raise KeydanceError(f"unknown preset {name!r}; choose cpu or paper")


def build_transformer_config(preset_name: str = "cpu", config_file: str | None = None,
                             seed: int | None = None) -> TransformerConfig:
    """A preset with a TOML / JSON file of overrides applied (unknown keys rejected)."""
    cfg = with_overrides(transformer_preset(preset_name), KIND, config_file, seed)
    check_model_config(cfg.model, config_file)
    return cfg


def check_model_config(m: TransformerModelConfig, source=None) -> None:
    """Refuse sizes the network cannot be built with (``source``: the config file, for the error)."""
    if m.d_model % m.heads:
        raise KeydanceError(f"model.d_model ({m.d_model}) must be a multiple of model.heads ({m.heads})", source)
    if m.max_distance <= max(m.buckets // 4, 1):
        raise KeydanceError(f"model.max_distance ({m.max_distance}) must be above model.buckets / 4", source)


# ----- the network -----

def relative_buckets(n: int, buckets: int, max_distance: int, device=None) -> torch.Tensor:
    """(n, n) bucket of every frame distance j - i: exact up to buckets // 4 frames, then
    log-spaced up to ``max_distance``; the two signs in separate halves."""
    d = torch.arange(n, device=device)[None, :] - torch.arange(n, device=device)[:, None]
    half = buckets // 2
    exact = max(half // 2, 1)
    a = d.abs()
    far = exact + (torch.log(a.clamp(min=1).float() / exact) / math.log(max_distance / exact)
                   * (half - exact)).long()
    return torch.where(a < exact, a, far.clamp(max=half - 1)) + (d > 0).long() * half


class Block(nn.Module):
    """A pre-norm Transformer encoder block; attention takes an additive (heads, L, L) bias."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Linear(ff, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        B, L, D = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(B, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        p = self.dropout if self.training else 0.0
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias[None], dropout_p=p)
        x = x + self.drop(self.proj(o.transpose(1, 2).reshape(B, L, D)))
        return x + self.drop(self.ff(self.norm2(x)))


class TransformerNet(CanonicalNet):
    """The whole-window in-betweener; same forward contract as ``KeydanceNet``."""

    stat_keys = POSE_STATS + tuple(k for k in CONTROL_STATS if k != "traj_std")  # no controller windows

    def __init__(self, cfg: TransformerModelConfig, skeleton: Skeleton):
        super().__init__(skeleton)
        check_model_config(cfg)
        self.cfg = cfg
        J, d = self.J, cfg.d_model
        self.register_buffer("part_weights", torch.tensor(skeleton.part_weights(), dtype=torch.float32))
        self.register_buffer("bone_index", torch.tensor(skeleton.bones, dtype=torch.long))
        self.register_buffer("contact_index", torch.tensor(skeleton.contact_indices, dtype=torch.long))
        self.register_stats()
        self.skeleton_contacts = tuple(skeleton.contacts)
        self.drop = ControlDropConfig()  # the training draw's shares (the family sets the run's)
        pose, contacts, parts = (J - 1) * 3, len(skeleton.contacts), len(PART_NAMES)
        flags = len(PATH_MODES) + len(FACTOR_MODES) if cfg.controls else 0
        self.frame_in = nn.Linear(pose + 2 + 3 + 3 * len(ROOT_OFFSETS) + parts + 5 + flags, d)
        self.key_in = nn.Linear(pose + contacts + J * 3 + 2, d)
        self.mask = nn.Parameter(torch.zeros(d))
        self.distance_bias = nn.Embedding(cfg.buckets, cfg.heads)
        self.blocks = nn.ModuleList(Block(d, cfg.heads, cfg.ff, cfg.dropout) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, pose + 1 + contacts + (3 if cfg.controls else 0))
        nn.init.zeros_(self.head.weight)  # untrained, the network is the interpolation
        nn.init.zeros_(self.head.bias)
        self.register_buffer("offsets", torch.tensor(ROOT_OFFSETS), persistent=False)
        self.register_buffer("root_unit", torch.tensor(ROOT_UNIT), persistent=False)

    def velocity_factors(self, vel: torch.Tensor) -> torch.Tensor:
        return speed_factors(vel, self.part_weights, SPEED_EPS)

    def _norm_pose(self, local: torch.Tensor) -> torch.Tensor:
        return ((local - self.local_mean) / self.local_std).flatten(-2)

    def _frame_tokens(self, batch: dict, interp: torch.Tensor, interp_facing: torch.Tensor) -> torch.Tensor:
        """(B, N+1, frame_in width): what every frame's token reads of the prior and the controls."""
        root = batch.get("ctrl_root", batch["root"])
        B, L = root.shape[:2]
        N = L - 1
        i = torch.arange(L, device=root.device)
        near = root[:, (i[:, None] + self.offsets[None]).clamp(0, N)] - root[:, :, None]  # (B, L, K, 3)
        near = rotate_y(near, -interp_facing) / (self.droot_std * self.offsets.abs()[:, None])
        vfac = (batch.get("ctrl_vfac", batch["vfac"])[:, i.clamp(min=1)] - self.vfac_mean) / self.vfac_std
        t = i.float()
        time = torch.stack([t / N, 1 - t / N, torch.log1p(t) / math.log(401), torch.log1p(N - t) / math.log(401),
                            torch.full_like(t, N / 400)], -1)
        parts = [self._norm_pose(interp), torch.cos(interp_facing)[..., None], torch.sin(interp_facing)[..., None]]
        if self.cfg.controls:
            path, factors = batch["path_mode"], batch["vfac_mode"]
            vfac = vfac * (factors > 0).to(vfac.dtype)[:, None, None]  # no factors: the mean, flagged
            flags = torch.cat([F.one_hot(path, len(PATH_MODES)), F.one_hot(factors, len(FACTOR_MODES))], -1)
            time = torch.cat([time[None].expand(B, L, 5), flags.to(root.dtype)[:, None].expand(B, L, -1)], -1)
        else:
            time = time[None].expand(B, L, 5)
        return torch.cat(parts + [root / self.root_std, near.flatten(-2), vfac, time], -1)

    def _key_tokens(self, batch: dict) -> torch.Tensor:
        """(B, 2, key_in width): keyframes k1 and k2: pose, contacts, velocity (k1's only), flags."""
        N = batch["root"].shape[1] - 1
        ends = [0, N]
        vel = (batch["vel"][:, ends] / self.vel_std).flatten(-2)
        vel[:, 1] = 0.0  # k2's velocity is not given
        flags = torch.eye(2, device=vel.device)[None].expand(len(vel), 2, 2)
        return torch.cat([self._norm_pose(batch["local"][:, ends]), batch["contacts"][:, ends], vel, flags], -1)

    def encode(self, batch: dict, interp: torch.Tensor, interp_facing: torch.Tensor) -> torch.Tensor:
        """(B, N+1, d_model): the encoder's output for every frame."""
        L = batch["root"].shape[1]
        x = self.frame_in(self._frame_tokens(batch, interp, interp_facing))
        keys = self.key_in(self._key_tokens(batch))
        x = torch.cat([x[:, :1] + keys[:, :1], x[:, 1:-1] + self.mask, x[:, -1:] + keys[:, 1:]], 1)
        bias = self.distance_bias(relative_buckets(L, self.cfg.buckets, self.cfg.max_distance, x.device))
        bias = bias.permute(2, 0, 1).to(x.dtype)  # (heads, L, L)
        for block in self.blocks:
            x = block(x, bias)
        return self.norm(x)

    def forward(self, batch: dict[str, torch.Tensor], beta: float = 0.0,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Generate frames k1+1..k2 of a batch of transitions (``KeydanceNet.forward``'s batch;
        frames 1..N-1 of local, facing, contacts and vel are never read, ``beta`` and
        ``generator`` are not used: nothing is fed back).

        Returns (B, N, ...) for frames 1..N: local, root (the given one), facing, contacts,
        contact_logits, vel and vfac (from position differences), positions (global, canonical).
        """
        if self.cfg.controls:
            batch = control_inputs(batch, self.training, generator, self.drop)
        local, root, facing = batch["local"], batch.get("ctrl_root", batch["root"]), batch["facing"]
        L = root.shape[1]
        N = L - 1
        a = torch.arange(L, device=root.device, dtype=root.dtype) / N
        interp, interp_facing = interpolate_pose(local[:, :1], local[:, N:], facing[:, :1], facing[:, N:], a[None])
        y = self.head(self.encode(batch, interp, interp_facing))
        P = (self.J - 1) * 3
        out_local = interp + y[..., :P].unflatten(-1, (self.J - 1, 3)) * self.local_std
        out_facing = interp_facing + y[..., P] * FACING_UNIT
        # The keyframes are the given ones exactly (not merely the interpolation's rounding of them).
        out_local = torch.cat([local[:, :1], out_local[:, 1:N], local[:, N:]], 1)
        out_facing = torch.cat([facing[:, :1], out_facing[:, 1:N], facing[:, N:]], 1)
        C = len(self.skeleton_contacts)
        if self.cfg.controls:
            # Where the path is not given (or only roughly), the root is the path in plus an
            # offset on the free axes; the keys' roots stay exact.
            path = batch["path_mode"]
            free = torch.stack([path == 0, path <= 1, path == 0], -1).to(root.dtype)[:, None]  # (B, 1, 3)
            off = y[..., P + 1 + C:] * self.root_unit * free
            root = torch.cat([root[:, :1], root[:, 1:N] + off[:, 1:N], root[:, N:]], 1)
        glob = self.to_global(out_local, root, out_facing)  # (B, L, J, 3)
        vel = torch.diff(glob, dim=1)
        logits = y[:, 1:, P + 1:P + 1 + C]
        out = {"local": out_local[:, 1:], "root": root[:, 1:], "facing": out_facing[:, 1:],
               "contact_logits": logits, "contacts": torch.sigmoid(logits), "vel": vel,
               "positions": glob[:, 1:], "vfac": self.velocity_factors(vel)}
        if self.cfg.controls:
            out["path_mode"], out["vfac_mode"] = batch["path_mode"], batch["vfac_mode"]
        return out


# ----- growing a plain network -----

def widen_plain_weights(ck: dict, cfg: TransformerConfig) -> dict:
    """A plain network's weights (``model.controls`` off) as the start of a network with every
    control optional and otherwise the same config: the new inputs (the control flags) and
    outputs (the root offset) start at zero, so it starts as the plain network at the recorded
    level. ``train.init_from`` calls it; any other difference of config is refused there."""
    old = dict(ck["config"].get("model", {}))
    new = cfg.to_dict()["model"]
    if old.get("controls", False) or not new.get("controls") or {**old, "controls": True} != new:
        return ck["model"]
    state = dict(ck["model"])
    flags = len(PATH_MODES) + len(FACTOR_MODES)
    w = state["frame_in.weight"]
    state["frame_in.weight"] = torch.cat([w, w.new_zeros(w.shape[0], flags)], 1)
    state["head.weight"] = torch.cat([state["head.weight"], state["head.weight"].new_zeros(3, w.shape[0])], 0)
    state["head.bias"] = torch.cat([state["head.bias"], state["head.bias"].new_zeros(3)], 0)
    return state


# ----- training -----

def transformer_losses(pred: dict, batch: dict, net: TransformerNet, cfg: TransformerConfig) -> dict:
    """The paper's losses (``keydance.training.losses.compute_losses``: reconstruction, bone and
    foot-contact consistency, root and facing smoothness, velocity factors of the generated motion;
    the key loss under ``train.no_key_loss`` off, since the keyframes are exact) plus the L1 of
    the global positions of recorded windows (control-augmented windows have none)."""
    from keydance.training.losses import compute_losses  # training only: loading imports no training code

    paper_pred = pred
    if "path_mode" in pred:
        # A root the network generated is trained through the position L1 below; the paper's
        # L_rec would weigh its error by one frame's step spread and swamp every other term.
        free = (pred["path_mode"] < 2)[:, None, None]
        paper_pred = {**pred, "root": torch.where(free, batch["root"][:, 1:], pred["root"])}
    losses = compute_losses(paper_pred, batch, net, cfg.loss, batch["bones"], use_key=not cfg.train.no_key_loss)
    gt_root = batch["root"][:, 1:]
    if "path_mode" in pred:
        # A rough path is followed on the floor: the recorded poses are scored as if they had
        # travelled along it (else the position L1 teaches the pose to lean towards where the
        # recording's root was, away from the path it is on).
        rough = (pred["path_mode"] == 1)[:, None]
        floor = torch.stack([pred["root"][..., 0], gt_root[..., 1], pred["root"][..., 2]], -1).detach()
        gt_root = torch.where(rough[..., None], floor, gt_root)
    gt = net.to_global(batch["local"][:, 1:], gt_root, batch["facing"][:, 1:])
    err = (pred["positions"] - gt).abs().sum((-1, -2)).mean(-1) / cfg.loss.length_unit_cm  # (B,)
    if "gt_weight" in batch:
        w = batch["gt_weight"]
        pos = (err * w).sum() / w.sum().clamp(min=1.0)
    else:
        pos = err.mean()
    losses["pos"] = pos
    losses["total"] = losses["total"] + cfg.loss.w_pos * pos
    return losses


def _build(cfg: TransformerConfig, skeleton: Skeleton) -> TransformerNet:
    net = TransformerNet(cfg.model, skeleton)
    net.drop = cfg.control_drop
    return net


def _optimizer(params, cfg: TransformerConfig):
    return torch.optim.AdamW(params, lr=cfg.train.lr, betas=(0.9, 0.98), weight_decay=0.01)


FAMILY = ModelFamily(
    kind=KIND,
    config_from_dict=TransformerConfig.from_dict,
    build_net=_build,
    optimizer=_optimizer,
    losses=transformer_losses,
    beta=lambda cfg, cur, epoch: 0.0,  # nothing is fed back: no scheduled sampling
    label="train transformer",
    adapt_init=widen_plain_weights,
)
