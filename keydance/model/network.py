"""The network of the paper's section 3.2 (SPEC section 4), one class, ablations as switches.

Everything the network sees is in the transition's canonical frame: the keyframe k1's root
is moved to x = z = 0 and turned to face +Z (heights stay absolute); see ``keydance.data.windows``.
Per step t -> t+1 (i -> i+1 below, i = t - k1):

  state encoder (FC, FC, PReLU)   <- p^b_t, p^r_t, (cos, sin) o^r_t, c_t
  velocity encoder (FC, FC)       <- v_t
  trajectory controller           <- target root window (u frames centred on t+1) / mixture window
  velocity-factor controller      <- target factor window / mixture window
  LSTM 1                          <- the four above
  target controller (FC, FC)      <- keyframe k2: p^b, p^r, (cos, sin) o^r
  position encoder (one FC)       <- target root at t+1 (AP), a_t = (t+1-k1)/(k2-k1) (RP); added
  LSTM 2                          <- [LSTM 1 output, target embedding] + position encoding
  root decoder (FC, FC, out)      -> root position offset, facing offset, root velocity
  state decoder (FC, FC, out)     -> p^b offset, joint velocities, contact logits

Trajectory windows are expressed relative to the target root at t+1 (shape, not place). The
paper does not say; SPEC 8 suggests the current root, but the target-relative choice keeps the
encoder half independent of the network's own output, so it runs for all steps at once.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from keydance.model.config import ModelConfig
from keydance.model.controllers import FCController, TransformerController
from keydance.skeleton import Skeleton

STAT_KEYS = ("local_mean", "local_std", "dlocal_std", "root_std", "droot_std", "dfacing_std",
             "vel_std", "vfac_mean", "vfac_std", "traj_std")


def mlp(sizes: list[int], final_activation: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or final_activation:
            layers.append(nn.PReLU())
    return nn.Sequential(*layers)


def rotate_y(v: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """(..., K, 3) rotated by (...,) radians about +Y (same convention as keydance.rotations)."""
    c = torch.cos(angle)[..., None]
    s = torch.sin(angle)[..., None]
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([c * x + s * z, y, -s * x + c * z], -1)


def local_to_global(local: torch.Tensor, root: torch.Tensor, facing: torch.Tensor, root_index: int) -> torch.Tensor:
    """(..., J-1, 3) root-relative facing-frame positions, (..., 3) root, (...,) facing -> (..., J, 3)."""
    world = rotate_y(local, facing) + root[..., None, :]
    r = root_index
    return torch.cat([world[..., :r, :], root[..., None, :], world[..., r:, :]], -2)


def register_stats(module: nn.Module, shapes: dict[str, tuple]) -> None:
    """Normalisation statistics as buffers (saved in checkpoints): std ones, means zeros."""
    for key, shape in shapes.items():
        module.register_buffer(key, torch.ones(shape) if key.endswith("std") else torch.zeros(shape))


def copy_stats(module: nn.Module, stats: dict, keys) -> None:
    """Fill the statistics buffers ``keys`` of ``module`` from arrays (any array type)."""
    for key in keys:
        buf = getattr(module, key)
        buf.copy_(torch.as_tensor(np.asarray(stats[key]), dtype=torch.float32).reshape(buf.shape))


class _Frames:
    """``x[i]`` is ``x[:, i]``: the plain per-frame slicing of the reference path."""

    def __init__(self, x: torch.Tensor):
        self.x = x

    def __getitem__(self, i: int) -> torch.Tensor:
        return self.x[:, i]


class KeydanceNet(nn.Module):
    # True (the default): per-frame views made once before the loop; False: sliced every frame
    # (the plain reference path; same numbers, see tests/test_train.py).
    unbind_steps = True

    def __init__(self, cfg: ModelConfig, skeleton: Skeleton):
        super().__init__()
        self.cfg = cfg
        J = skeleton.num_joints
        self.J = J
        self.root_index = skeleton.root_index
        # (5, J), rows sum to 1; bones (B, 2) child/parent; the four foot-contact joints.
        self.register_buffer("part_weights", torch.tensor(skeleton.part_weights(), dtype=torch.float32))
        self.register_buffer("bone_index", torch.tensor(skeleton.bones, dtype=torch.long))
        self.register_buffer("contact_index", torch.tensor(skeleton.contact_indices, dtype=torch.long))
        register_stats(self, self._stat_shapes())
        e1, e2 = cfg.enc_hidden
        d1, d2 = cfg.dec_hidden
        H = cfg.lstm_hidden
        state_dim = (J - 1) * 3 + 3 + 2 + 4
        self.state_encoder = mlp([state_dim + (((J - 1) * 3) if cfg.interp_prior else 0), e1, e2])
        self.velocity_encoder = mlp([J * 3, e1, e2])
        self.target_controller = mlp([(J - 1) * 3 + 3 + 2, e1, e2])

        def controller(in_dim: int):
            if cfg.condition_fc:
                return FCController(in_dim, cfg.window, cfg.d_model, cfg.ctrl_out)
            return TransformerController(in_dim, cfg.window, cfg.d_model, cfg.tf_heads, cfg.tf_ff,
                                         cfg.tf_layers, cfg.ctrl_out)

        self.trajectory_controller = controller(3)
        self.velocity_factor_controller = None if cfg.no_vfac else controller(5)
        lstm1_in = 2 * e2 + cfg.ctrl_out * (1 if cfg.no_vfac else 2)
        if cfg.one_lstm:
            # One LSTM takes everything, the target embedding and position encoding included.
            self.lstm1 = nn.LSTMCell(lstm1_in + e2, H)
            self.lstm2 = None
            self.position_encoder = nn.Linear(4, lstm1_in + e2)
        else:
            self.lstm1 = nn.LSTMCell(lstm1_in, H)
            self.lstm2 = nn.LSTMCell(H + e2, H)
            self.position_encoder = nn.Linear(4, H + e2)
        self.root_out = 3 + 1 + 3  # root offset, facing offset, root velocity
        self.state_out = (J - 1) * 3 + J * 3 + 4  # local offset, velocities, contact logits
        if cfg.one_decoder:
            self.root_decoder = None
            self.state_decoder = nn.Sequential(mlp([H, d1, d2]), nn.Linear(d2, self.root_out + self.state_out))
        else:
            self.root_decoder = nn.Sequential(mlp([H, d1, d2]), nn.Linear(d2, self.root_out))
            self.state_decoder = nn.Sequential(mlp([H, d1, d2]), nn.Linear(d2, self.state_out))

    def _stat_shapes(self) -> dict[str, tuple]:
        J = self.J
        return dict(local_mean=(J - 1, 3), local_std=(J - 1, 3), dlocal_std=(J - 1, 3), root_std=(3,),
                    droot_std=(3,), dfacing_std=(1,), vel_std=(J, 3), vfac_mean=(5,), vfac_std=(5,),
                    traj_std=(3,))

    def set_stats(self, stats: dict) -> None:
        copy_stats(self, stats, STAT_KEYS)

    # ----- helpers -----
    def to_global(self, local: torch.Tensor, root: torch.Tensor, facing: torch.Tensor) -> torch.Tensor:
        """(..., J-1, 3), (..., 3), (...,) -> (..., J, 3)."""
        return local_to_global(local, root, facing, self.root_index)

    def velocity_factors(self, vel: torch.Tensor) -> torch.Tensor:
        """(..., J, 3) -> (..., 5), differentiable (the norm is smoothed at zero)."""
        speed = torch.sqrt((vel * vel).sum(-1) + 1e-8)
        return speed @ self.part_weights.T

    def _state_input(self, local, root, facing, contacts, interp_local=None):
        parts = [((local - self.local_mean) / self.local_std).flatten(-2), root / self.root_std,
                 torch.cos(facing)[..., None], torch.sin(facing)[..., None], contacts]
        if interp_local is not None:
            parts.append(((interp_local - self.local_mean) / self.local_std).flatten(-2))
        return torch.cat(parts, -1)

    # ----- the rollout -----
    def prepare(self, batch: dict[str, torch.Tensor]) -> dict:
        """The per-transition half of ``forward``: everything that does not depend on the
        network's own output (controller encoders, target embedding, position code, the
        interpolation prior), with the batch's tensors. Also used by ``keydance.model.rollout``."""
        cfg = self.cfg
        local, root, facing = batch["local"], batch["root"], batch["facing"]
        vfac = batch["vfac"]
        B, N1 = root.shape[:2]
        N = N1 - 1
        dev = root.device
        h = cfg.window // 2
        steps = torch.arange(N, device=dev)
        idx = (steps[:, None] + 1 + torch.arange(-h, h + 1, device=dev)[None]).clamp(0, N)  # (N, u)
        centre = root[:, 1:]  # (B, N, 3) target root at t+1
        traj_target = (root[:, idx] - centre[:, :, None]) / self.traj_std  # (B, N, u, 3)
        ctx = dict(local=local, root=root, facing=facing, contacts=batch["contacts"], vel=batch["vel"], vfac=vfac,
                   idx=idx, centre=centre, traj_memory=self.trajectory_controller.encode(traj_target))
        ctx["vidx"] = vidx = idx.clamp(min=1)
        if self.velocity_factor_controller is not None:
            vf_target = (vfac[:, vidx] - self.vfac_mean) / self.vfac_std
            ctx["vf_memory"] = self.velocity_factor_controller.encode(vf_target)
        ctx["target_emb"] = self.target_controller(torch.cat([
            ((local[:, N] - self.local_mean) / self.local_std).flatten(-2), root[:, N] / self.root_std,
            torch.cos(facing[:, N])[:, None], torch.sin(facing[:, N])[:, None]], -1))
        a = (steps + 1).float() / N
        ctx["pos_code"] = self.position_encoder(torch.cat([centre / self.root_std, a[None, :, None].expand(B, N, 1)], -1))
        if cfg.interp_prior:
            # The pose plain interpolation would give at t+1: local positions lerped between the
            # keys, facing along the shorter arc, root on the given trajectory.
            ctx["interp"] = local[:, :1] + (local[:, N:N + 1] - local[:, :1]) * a[None, :, None, None]  # (B, N, J-1, 3)
            turn = torch.remainder(facing[:, N] - facing[:, 0] + torch.pi, 2 * torch.pi) - torch.pi
            ctx["interp_facing"] = facing[:, :1] + turn[:, None] * a[None]  # (B, N)
        return ctx

    def forward(self, batch: dict[str, torch.Tensor], beta: float = 0.0,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Generate frames k1+1..k2 of a batch of transitions.

        batch (canonical frame; index 0 is keyframe k1, index N is keyframe k2):
          local (B, N+1, J-1, 3) cm, root (B, N+1, 3) cm, facing (B, N+1) rad, contacts
          (B, N+1, 4), vel (B, N+1, J, 3) cm/frame, vfac (B, N+1, 5) cm/frame. Frames 1..N-1 of
          local/facing/contacts/vel are only read for scheduled sampling (beta > 0); root and
          vfac over 1..N are the controls.
        Returns (B, N, ...) for frames 1..N: local, root, facing, contacts, contact_logits, vel,
        positions (global, canonical), vfac (from position differences).
        """
        cfg = self.cfg
        ctx = self.prepare(batch)
        local, root, facing = ctx["local"], ctx["root"], ctx["facing"]
        contacts, vel, vfac = ctx["contacts"], ctx["vel"], ctx["vfac"]
        idx, vidx, centre = ctx["idx"], ctx["vidx"], ctx["centre"]
        traj_memory, vf_memory = ctx["traj_memory"], ctx.get("vf_memory")
        target_emb, pos_code = ctx["target_emb"], ctx["pos_code"]
        interp, interp_facing = ctx.get("interp"), ctx.get("interp_facing")
        B, N1 = root.shape[:2]
        N = N1 - 1
        dev = root.device
        H = cfg.lstm_hidden
        if self.unbind_steps:
            # One view per frame, made once: slicing [:, i] inside the loop costs, in the
            # backward, a zero-filled (B, N, ...) gradient per frame (quadratic in N).
            traj_memory, pos_code = traj_memory.unbind(1), pos_code.unbind(1)
            vf_memory = vf_memory.unbind(1) if vf_memory is not None else None
        else:
            traj_memory, pos_code = _Frames(traj_memory), _Frames(pos_code)
            vf_memory = _Frames(vf_memory) if vf_memory is not None else None
        h1 = c1 = root.new_zeros(B, H)
        h2 = c2 = root.new_zeros(B, H)
        cur = dict(local=local[:, 0], root=root[:, 0], facing=facing[:, 0], contacts=contacts[:, 0], vel=vel[:, 0])
        cur_global = self.to_global(cur["local"], cur["root"], cur["facing"])
        root_hist = [cur["root"]]  # the trajectory produced so far (inputs of each step)
        vf_hist = [vfac[:, 0]]
        outs = {k: [] for k in ("local", "root", "facing", "contacts", "contact_logits", "vel")}
        for i in range(N):
            state = self._state_input(cur["local"], cur["root"], cur["facing"], cur["contacts"],
                                      interp[:, i] if cfg.interp_prior else None)
            feats = [self.state_encoder(state), self.velocity_encoder((cur["vel"] / self.vel_std).flatten(-2))]
            w = idx[i].tolist()
            mix = torch.stack([root_hist[j] if j <= i else root[:, j] for j in w], 1)
            feats.append(self.trajectory_controller.decode((mix - centre[:, i, None]) / self.traj_std, traj_memory[i]))
            if self.velocity_factor_controller is not None:
                vmix = torch.stack([vf_hist[j] if j <= i else vfac[:, j] for j in vidx[i].tolist()], 1)
                feats.append(self.velocity_factor_controller.decode((vmix - self.vfac_mean) / self.vfac_std,
                                                                    vf_memory[i]))
            x = torch.cat(feats, -1)
            if self.lstm2 is None:
                h1, c1 = self.lstm1(torch.cat([x, target_emb], -1) + pos_code[i], (h1, c1))
                top = h1
            else:
                h1, c1 = self.lstm1(x, (h1, c1))
                h2, c2 = self.lstm2(torch.cat([h1, target_emb], -1) + pos_code[i], (h2, c2))
                top = h2
            if self.root_decoder is None:
                y = self.state_decoder(top)
                ry, sy = y[:, : self.root_out], y[:, self.root_out:]
            else:
                ry, sy = self.root_decoder(top), self.state_decoder(top)
            J1 = (self.J - 1) * 3
            if cfg.interp_prior:
                base_local, base_root, base_facing = interp[:, i], centre[:, i], interp_facing[:, i]
            else:  # offsets from the current frame (SPEC 8)
                base_local, base_root, base_facing = cur["local"], cur["root"], cur["facing"]
            nxt = dict(
                root=base_root + ry[:, :3] * self.droot_std,
                facing=base_facing + ry[:, 3] * self.dfacing_std[0],
                local=base_local + sy[:, :J1].reshape(B, self.J - 1, 3) * self.dlocal_std,
                vel=sy[:, J1:J1 + self.J * 3].reshape(B, self.J, 3) * self.vel_std,
            )
            logits = sy[:, J1 + self.J * 3:]
            nxt["contacts"] = torch.sigmoid(logits)
            for k in ("local", "root", "facing", "contacts", "vel"):
                outs[k].append(nxt[k])
            outs["contact_logits"].append(logits)
            if beta > 0.0 and i + 1 < N:
                use_gt = torch.rand(B, device=dev, generator=generator) < beta
                m = use_gt.float()
                nxt = {
                    "local": torch.where(use_gt[:, None, None], local[:, i + 1], nxt["local"]),
                    "root": torch.where(use_gt[:, None], root[:, i + 1], nxt["root"]),
                    "facing": torch.where(use_gt, facing[:, i + 1], nxt["facing"]),
                    "contacts": m[:, None] * contacts[:, i + 1] + (1 - m[:, None]) * nxt["contacts"],
                    "vel": torch.where(use_gt[:, None, None], vel[:, i + 1], nxt["vel"]),
                }
            nxt_global = self.to_global(nxt["local"], nxt["root"], nxt["facing"])
            root_hist.append(nxt["root"])
            vf_hist.append(self.velocity_factors(nxt_global - cur_global))
            cur, cur_global = nxt, nxt_global
        res = {k: torch.stack(v, 1) for k, v in outs.items()}
        res["positions"] = self.to_global(res["local"], res["root"], res["facing"])  # (B, N, J, 3)
        key0 = self.to_global(local[:, 0], root[:, 0], facing[:, 0])[:, None]
        res["vfac"] = self.velocity_factors(torch.diff(torch.cat([key0, res["positions"]], 1), dim=1))
        return res
