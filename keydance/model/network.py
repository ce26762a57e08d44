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

import torch
from torch import nn

from keydance.kinematics import interpolate_pose, speed_factors
from keydance.model.config import ModelConfig
from keydance.model.controllers import FCController, TransformerController
from keydance.model.layers import CONTROL_STATS, POSE_STATS, CanonicalNet, mlp, scheduled_sampling
from keydance.model.layout import ROOT_OUT, Layout, state_out
from keydance.skeleton import PART_NAMES, Skeleton

STAT_KEYS = POSE_STATS + CONTROL_STATS
#: Smooths the joint-speed norm at zero, so the velocity-factor loss has gradients there.
SPEED_EPS = 1e-8


def next_frame(root_y, state_y, base: dict, stats: dict, state_layout: Layout) -> dict:
    """The frame t+1 the decoders' outputs (B, ROOT_OUT.width), (B, state_layout.width) give:
    offsets (in units of the offset statistics) added to ``base`` (local (B, J-1, 3), root
    (B, 3), facing (B,)), velocities (B, J, 3) and contact logits (B, 4). Operators only, so
    the numpy loop (``keydance.model.rollout``) runs it on arrays."""
    r, s = ROOT_OUT.split(root_y), state_layout.split(state_y)
    return {"root": base["root"] + r["root"] * stats["droot_std"],
            "facing": base["facing"] + r["facing"] * stats["dfacing_std"][0],
            "local": base["local"] + s["local"] * stats["dlocal_std"],
            "vel": s["vel"] * stats["vel_std"], "contact_logits": s["contact_logits"]}


def interp_base(interp, centre, interp_facing) -> dict:
    """One step's frame of the interpolation prior (``KeydanceNet.prepare``'s ``interp``,
    ``centre`` and ``interp_facing`` at that step) as ``next_frame``'s base: local, root, facing."""
    return {"local": interp, "root": centre, "facing": interp_facing}


class _Frames:
    """``x[i]`` is ``x[:, i]``: the plain per-frame slicing of the reference path."""

    def __init__(self, x: torch.Tensor):
        self.x = x

    def __getitem__(self, i: int) -> torch.Tensor:
        return self.x[:, i]


class KeydanceNet(CanonicalNet):
    # True (the default): per-frame views made once before the loop; False: sliced every frame
    # (the plain reference path; same numbers, see tests/test_train.py).
    unbind_steps = True
    stat_keys = STAT_KEYS
    compiled_frame = None  # (frame, advance) compiled by ``compile_frame``

    def __init__(self, cfg: ModelConfig, skeleton: Skeleton):
        super().__init__(skeleton)
        self.cfg = cfg
        J = self.J
        # (5, J), rows sum to 1; bones (B, 2) child/parent; the four foot-contact joints.
        self.register_buffer("part_weights", torch.tensor(skeleton.part_weights(), dtype=torch.float32))
        self.register_buffer("bone_index", torch.tensor(skeleton.bones, dtype=torch.long))
        self.register_buffer("contact_index", torch.tensor(skeleton.contact_indices, dtype=torch.long))
        self.register_stats()
        self.state_layout = state_out(skeleton)
        e1, e2 = cfg.enc_hidden
        H = cfg.lstm_hidden
        pose, contacts, parts = (J - 1) * 3, len(skeleton.contacts), len(PART_NAMES)
        # state: p^b, p^r, (cos, sin) o^r, c_t (and the interpolated p^b with the prior)
        self.state_encoder = mlp([pose + 3 + 2 + contacts + (pose if cfg.interp_prior else 0), e1, e2])
        self.velocity_encoder = mlp([J * 3, e1, e2])
        self.target_controller = mlp([pose + 3 + 2, e1, e2])
        self.trajectory_controller = self._controller(3)
        self.velocity_factor_controller = None if cfg.no_vfac else self._controller(parts)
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
        self.root_out, self.state_out = ROOT_OUT.width, self.state_layout.width
        if cfg.one_decoder:
            self.root_decoder = None
            self.state_decoder = self._decoder(self.root_out + self.state_out)
        else:
            self.root_decoder = self._decoder(self.root_out)
            self.state_decoder = self._decoder(self.state_out)

    def _controller(self, in_dim: int):
        cfg = self.cfg
        if cfg.condition_fc:
            return FCController(in_dim, cfg.window, cfg.d_model, cfg.ctrl_out)
        return TransformerController(in_dim, cfg.window, cfg.d_model, cfg.tf_heads, cfg.tf_ff,
                                     cfg.tf_layers, cfg.ctrl_out)

    def _decoder(self, out: int) -> nn.Sequential:
        d1, d2 = self.cfg.dec_hidden
        return nn.Sequential(mlp([self.cfg.lstm_hidden, d1, d2]), nn.Linear(d2, out))

    # ----- helpers -----
    def velocity_factors(self, vel: torch.Tensor) -> torch.Tensor:
        """(..., J, 3) -> (..., 5), differentiable (the norm is smoothed at zero)."""
        return speed_factors(vel, self.part_weights, SPEED_EPS)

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
        interpolation prior), with the batch's tensors. Also used by ``keydance.model.rollout``.

        Adds: idx (N, u) and vidx (N, u) frame indices of each step's trajectory and factor
        windows, centre (B, N, 3) target root at t+1, traj_memory / vf_memory (B, N, layers,
        u, 2d) controller encodings, target_emb (B, e2), pos_code (B, N, width), and with the
        prior interp (B, N, J-1, 3), interp_facing (B, N)."""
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
        ctx = {"local": local, "root": root, "facing": facing, "contacts": batch["contacts"], "vel": batch["vel"],
               "vfac": vfac, "idx": idx, "centre": centre,
               "traj_memory": self.trajectory_controller.encode(traj_target)}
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
            # The pose plain interpolation would give at t+1 (the root is on the given trajectory).
            ctx["interp"], ctx["interp_facing"] = interpolate_pose(local[:, :1], local[:, N:N + 1], facing[:, :1],
                                                                   facing[:, N:N + 1], a[None])
        return ctx

    def _per_frame(self, ctx: dict) -> dict:
        """Step i's slices of the per-transition tensors, as ``x[i]``."""
        names = ("traj_memory", "vf_memory", "pos_code", "centre", "interp", "interp_facing")
        frames = {k: ctx.get(k) for k in names}
        if self.compiled_frame is not None:
            # Contiguous per-frame tensors whose strides do not depend on N, so the compiled
            # frame step is specialised once for every transition length.
            return {k: None if v is None else v.transpose(0, 1).contiguous().unbind(0) for k, v in frames.items()}
        if self.unbind_steps:
            # One view per frame, made once: slicing [:, i] inside the loop costs, in the
            # backward, a zero-filled (B, N, ...) gradient per frame (quadratic in N).
            return {k: None if v is None else v.unbind(1) for k, v in frames.items()}
        return {k: None if v is None else _Frames(v) for k, v in frames.items()}

    def _features(self, cur: dict, mix: torch.Tensor, vmix: torch.Tensor | None, traj_memory: torch.Tensor,
                  vf_memory: torch.Tensor | None, centre: torch.Tensor, interp: torch.Tensor | None) -> torch.Tensor:
        """LSTM 1's input at one step: state and velocity encodings, the controllers' outputs on
        the windows ``mix`` / ``vmix`` (B, u, 3) / (B, u, 5) mixing the trajectory / factors
        produced so far with the given ones; ``centre`` (B, 3) is the target root at t+1."""
        state = self._state_input(cur["local"], cur["root"], cur["facing"], cur["contacts"], interp)
        feats = [self.state_encoder(state), self.velocity_encoder((cur["vel"] / self.vel_std).flatten(-2))]
        feats.append(self.trajectory_controller.decode((mix - centre[:, None]) / self.traj_std, traj_memory))
        if self.velocity_factor_controller is not None:
            feats.append(self.velocity_factor_controller.decode((vmix - self.vfac_mean) / self.vfac_std, vf_memory))
        return torch.cat(feats, -1)

    def _frame(self, cur: dict, hc: list, target_emb: torch.Tensor, mix, vmix, traj_memory, vf_memory, pos_code,
               centre, interp, interp_facing) -> tuple[dict, list]:
        """One recurrent step: the frame t+1 (``next_frame`` with contacts) and the LSTM states."""
        hc = list(hc)
        x = self._features(cur, mix, vmix, traj_memory, vf_memory, centre, interp)
        top = self._recur(x, target_emb, pos_code, hc)
        # offsets from the interpolated pose (the prior) or from the current frame (SPEC 8)
        base = interp_base(interp, centre, interp_facing) if self.cfg.interp_prior else cur
        nxt = next_frame(*self._decode(top), base, self.stats(), self.state_layout)
        nxt["contacts"] = torch.sigmoid(nxt["contact_logits"])
        return nxt, hc

    def _advance(self, nxt: dict, cur_global: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The frame's global positions (B, J, 3) and its velocity factors from ``cur_global``."""
        nxt_global = self.to_global(nxt["local"], nxt["root"], nxt["facing"])
        return nxt_global, self.velocity_factors(nxt_global - cur_global)

    def compile_frame(self) -> None:
        """``torch.compile`` the frame step (``_frame`` and ``_advance``) for training; the loop,
        its random draws and the windows' mixing stay in Python (``keydance.model.compiled``)."""
        self.compiled_frame = (torch.compile(self._frame, dynamic=False), torch.compile(self._advance, dynamic=False))

    def _recur(self, x: torch.Tensor, target_emb: torch.Tensor, pos_code: torch.Tensor, hc: list) -> torch.Tensor:
        """LSTM 1 (and 2) one step on; ``hc`` = [(h1, c1), (h2, c2)] is updated; returns the top output."""
        if self.lstm2 is None:
            hc[0] = self.lstm1(torch.cat([x, target_emb], -1) + pos_code, hc[0])
            return hc[0][0]
        hc[0] = self.lstm1(x, hc[0])
        hc[1] = self.lstm2(torch.cat([hc[0][0], target_emb], -1) + pos_code, hc[1])
        return hc[1][0]

    def _decode(self, top: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, H) -> the root and state decoders' outputs (B, ROOT_OUT.width), (B, state width)."""
        if self.root_decoder is None:
            y = self.state_decoder(top)
            return y[:, : self.root_out], y[:, self.root_out:]
        return self.root_decoder(top), self.state_decoder(top)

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
        ctx = self.prepare(batch)
        frames = self._per_frame(ctx)
        keys = ("local", "root", "facing", "contacts", "vel")
        B, N = ctx["root"].shape[0], ctx["root"].shape[1] - 1
        zeros = ctx["root"].new_zeros(B, self.cfg.lstm_hidden)
        hc = [(zeros, zeros), (zeros, zeros)]
        cur = {k: ctx[k][:, 0].contiguous() for k in keys}
        cur_global = self.to_global(cur["local"], cur["root"], cur["facing"])
        hist = {"root": [cur["root"]], "vfac": [ctx["vfac"][:, 0]]}  # the controls produced so far
        outs = {k: [] for k in ("local", "root", "facing", "contacts", "contact_logits", "vel")}
        frame, advance = self._frame, self._advance
        if self.compiled_frame is not None and self.training and torch.is_grad_enabled():
            frame, advance = self.compiled_frame
        root, vfac = ctx["root"], ctx["vfac"]
        for i in range(N):
            mix = torch.stack([hist["root"][j] if j <= i else root[:, j] for j in ctx["idx"][i].tolist()], 1)
            vmix = None
            if self.velocity_factor_controller is not None:
                vmix = torch.stack([hist["vfac"][j] if j <= i else vfac[:, j] for j in ctx["vidx"][i].tolist()], 1)
            at = {k: None if v is None else v[i] for k, v in frames.items()}
            nxt, hc = frame(cur, hc, ctx["target_emb"], mix, vmix, at["traj_memory"], at["vf_memory"], at["pos_code"],
                            at["centre"], at["interp"], at["interp_facing"])
            for k, seq in outs.items():
                seq.append(nxt[k])
            nxt = {k: nxt[k] for k in keys}
            if beta > 0.0 and i + 1 < N:
                nxt = scheduled_sampling(nxt, {k: ctx[k][:, i + 1] for k in keys}, beta, generator)
            nxt_global, nxt_vfac = advance(nxt, cur_global)
            hist["root"].append(nxt["root"])
            hist["vfac"].append(nxt_vfac)
            cur, cur_global = nxt, nxt_global
        res = {k: torch.stack(v, 1) for k, v in outs.items()}
        res["positions"] = self.to_global(res["local"], res["root"], res["facing"])  # (B, N, J, 3)
        key0 = self.to_global(ctx["local"][:, 0], ctx["root"][:, 0], ctx["facing"][:, 0])[:, None]
        res["vfac"] = self.velocity_factors(torch.diff(torch.cat([key0, res["positions"]], 1), dim=1))
        return res
