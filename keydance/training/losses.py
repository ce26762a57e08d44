"""The losses of the paper's equations 3 to 9 (SPEC section 5), each term returned apart.

L = 0.3 L_rec + 0.2 L_con + 0.15 L_root + 0.2 L_key + 0.15 L_vfac, L_con = L_bone +
L_contact + L_velocity. L_rec is the MSE of z-scored quantities (each group by the model's
normalisation statistics); the geometric terms are in units of ``length_unit_cm``.
``keydance_losses`` is the "keydance" model family's loss (``keydance.model.family``).
"""

from __future__ import annotations

import torch

from keydance.model.config import LossConfig, RunConfig
from keydance.model.network import KeydanceNet


def _mse_over_frames(x: torch.Tensor) -> torch.Tensor:
    """(B, N, ...) squared errors -> mean over batch of (1/N) sum_t sum_dims."""
    return x.flatten(2).sum(-1).mean()


def compute_losses(pred: dict, batch: dict, model, cfg: LossConfig, bones, use_key: bool = True) -> dict:
    """pred from KeydanceNet.forward, batch as given to it (plus 'bones' (B, nb) cm).

    Returns a dict of scalar tensors: rec, bone, contact, velocity, con, root, key, vfac, total.
    """
    u = cfg.length_unit_cm
    rec = _reconstruction(pred, batch, model)
    pos = pred["positions"] / u  # (B, N, J, 3)
    bone, contact, velocity = _consistency(pred, batch, model, pos, bones, u)
    con = bone + contact + velocity
    # --- root smoothness ---
    root_seq = torch.cat([batch["root"][:, :1], pred["root"]], 1) / u
    fac_seq = torch.cat([batch["facing"][:, :1], pred["facing"]], 1)
    root = (torch.diff(root_seq, dim=1) ** 2).sum(-1).mean() + (torch.diff(fac_seq, dim=1) ** 2).mean()
    key = _key(pred, batch, cfg, pos)
    # --- velocity factors of the predicted motion against the given ones ---
    vfac = (((pred["vfac"] - batch["vfac"][:, 1:]) / (cfg.vfac_unit or u)) ** 2).sum(-1).mean()
    total = cfg.w_rec * rec + cfg.w_con * con + cfg.w_root * root + cfg.w_vfac * vfac
    if use_key:
        total = total + cfg.w_key * key
    return {"total": total, "rec": rec, "con": con, "bone": bone, "contact": contact, "velocity": velocity,
            "root": root, "key": key, "vfac": vfac}


def _reconstruction(pred: dict, batch: dict, model) -> torch.Tensor:
    """L_rec: the MSE of the z-scored pose, root, facing, contacts and velocities of frames 1..N."""
    gt = {k: batch[k][:, 1:] for k in ("local", "root", "facing", "contacts", "vel")}
    N = gt["root"].shape[1]
    # 0.1: the root error is scaled by droot_std, the spread of one frame's root step rather than
    # of root positions, so its z-score can run far above the other groups'; 0.1 keeps it from
    # swamping L_rec. 0.5: the (cos, sin) error summed over its two components, halved to their
    # mean like every other group (about half the squared facing error, in rad^2).
    local = (((pred["local"] - gt["local"]) / model.local_std) ** 2).flatten(2).mean(-1)  # (B, N) each
    contacts = ((pred["contacts"] - gt["contacts"]) ** 2).mean(-1)
    vel = (((pred["vel"] - gt["vel"]) / model.vel_std) ** 2).flatten(2).mean(-1)
    if "gt_weight" in batch:
        # Control-augmented windows (data.augment.scale_factor_controls) have no recorded
        # in-between poses; their root path and facing are still the recorded ones, and their
        # last frame, the keyframe k2, may keep its pose and contacts (arrival_weight).
        w = batch["gt_weight"]
        w = (w * (w.numel() / w.sum().clamp(min=1.0)))[:, None]
        wf = w.expand(-1, N)
        if "arrival_weight" in batch:
            wf = torch.cat([wf[:, :-1], wf[:, -1:] + batch["arrival_weight"][:, None]], 1)
        local, contacts, vel = local * wf, contacts * wf, vel * w
    return (
        local
        + (((pred["root"] - gt["root"]) / model.droot_std) ** 2).mean(-1) * 0.1
        + ((torch.cos(pred["facing"]) - torch.cos(gt["facing"])) ** 2 + (torch.sin(pred["facing"])
           - torch.sin(gt["facing"])) ** 2) * 0.5
        + contacts
        + vel
    ).mean()


def _consistency(pred: dict, batch: dict, model, pos: torch.Tensor, bones, u: float):
    """(L_bone, L_contact, L_velocity): bone lengths against the clip's, planted feet that move,
    predicted velocities against the positions' own differences (from keyframe k1)."""
    b = bones
    child, parent = model.bone_index[:, 0], model.bone_index[:, 1]
    length = torch.sqrt(((pos[:, :, child] - pos[:, :, parent]) ** 2).sum(-1) + 1e-8)
    bone = ((length - b[:, None] / u) ** 2).sum(-1).mean()
    foot_speed = torch.sqrt(((pred["vel"][:, :, model.contact_index] / u) ** 2).sum(-1) + 1e-8)
    contact = (pred["contacts"] * foot_speed).sum(-1).mean()
    key0 = model.to_global(batch["local"][:, 0], batch["root"][:, 0], batch["facing"][:, 0])[:, None] / u
    diffs = torch.diff(torch.cat([key0, pos], 1), dim=1)
    velocity = _mse_over_frames((pred["vel"] / u - diffs) ** 2)
    return bone, contact, velocity


def _key(pred: dict, batch: dict, cfg: LossConfig, pos: torch.Tensor) -> torch.Tensor:
    """L_key: p_t = {p^r, p^b} of the frames near each keyframe against that keyframe's."""
    u = cfg.length_unit_cm
    N = pred["root"].shape[1]
    m = cfg.key_frames

    def p_of(local, root_):
        return torch.cat([root_[..., None, :], local], -2) / u

    p_pred = p_of(pred["local"], pred["root"])  # (B, N, J, 3)
    p_k1 = p_of(batch["local"][:, 0], batch["root"][:, 0])[:, None]
    p_k2 = p_of(batch["local"][:, N], batch["root"][:, N])[:, None]
    e1 = ((p_pred - p_k1) ** 2).sum((-1, -2))  # (B, N)
    e2 = ((p_pred - p_k2) ** 2).sum((-1, -2))
    if N > 2 * m:
        key = (e1[:, :m].sum(1) + e2[:, N - m:].sum(1)).mean() / (2 * m)
    else:
        w = torch.arange(1, N + 1, dtype=pos.dtype, device=pos.device) / N  # (t - k1) / N
        # The paper's eq. 8 prints the weights the other way round, which would pull the first
        # frames towards the far keyframe k2; its text ("impact factor ... influence of two
        # keyframes") reads as the nearer keyframe weighing more, which is what we do.
        key = ((1 - w) * e1 + w * e2).mean()
    if cfg.key_unit:
        key = key * (u / cfg.key_unit) ** 2
    return key


def keydance_losses(pred: dict, batch: dict, net: KeydanceNet, cfg: RunConfig) -> dict:
    """The losses of a batch under a run's config (the key loss off under ``no_key_loss``)."""
    return compute_losses(pred, batch, net, cfg.loss, batch["bones"], use_key=not cfg.train.no_key_loss)
