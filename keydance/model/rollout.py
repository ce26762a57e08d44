"""The recurrent loop of ``KeydanceNet.forward`` in numpy, for inference at small batch sizes.

At batch 1 every torch operation costs 10 to 20 us of dispatch (an ``addmm`` of a 64-wide layer
took 12.7 us, the profiler says), and a generated frame is about 300 of them; numpy does the
same small matrix products in 1 to 2 us. ``NumpyRollout`` runs exactly the loop of
``KeydanceNet.forward`` (eval mode, no scheduled sampling) on the network's own weights; the
per-transition half (controller encoders, target embedding, position code, interpolation prior)
still runs in torch through ``KeydanceNet.prepare``. A test pins it to the torch forward.
Transformer controllers only (the Condition-FC ablation uses the torch loop).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from keydance.features import positions_from_features
from keydance.model.controllers import TransformerController


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32)


def _mlp(seq: nn.Sequential) -> list:
    """[(W^T, b, prelu_weight or None), ...] of Linear(+PReLU) layers, nested Sequentials flattened."""
    layers: list = []

    def walk(m):
        for sub in m.children() if isinstance(m, nn.Sequential) else [m]:
            if isinstance(sub, nn.Sequential):
                walk(sub)
            elif isinstance(sub, nn.Linear):
                layers.append([_np(sub.weight).T.copy(), _np(sub.bias), None])
            elif isinstance(sub, nn.PReLU):
                layers[-1][2] = float(sub.weight.detach().reshape(-1)[0])
            else:
                raise TypeError(f"unsupported layer {type(sub).__name__}")

    walk(seq)
    return layers


def _run(layers: list, x: np.ndarray) -> np.ndarray:
    for w, b, a in layers:
        x = x @ w + b
        if a is not None:
            x = np.where(x > 0, x, a * x)
    return x


def _lin(m: nn.Linear) -> tuple[np.ndarray, np.ndarray]:
    return _np(m.weight).T.copy(), _np(m.bias)


def _norm(m: nn.LayerNorm) -> tuple[np.ndarray, np.ndarray, float]:
    return _np(m.weight), _np(m.bias), float(m.eps)


def _layer_norm(x, p):
    w, b, eps = p
    inv_n = 1.0 / x.shape[-1]
    d = x - x.sum(-1, keepdims=True) * inv_n  # ndarray.mean costs more in Python than the maths
    var = (d * d).sum(-1, keepdims=True) * inv_n
    return d * (w / np.sqrt(var + eps)) + b


def _softmax(x):
    x = x - x.max(-1, keepdims=True)
    e = np.exp(x)
    return e / e.sum(-1, keepdims=True)


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


class _Decoder:
    """``TransformerController.decode`` in numpy."""

    def __init__(self, c: TransformerController):
        self.window = c.window
        self.embed = _lin(c.embed_mixture)
        self.pe = _np(c.pe)
        self.out = _lin(c.out)
        self.layers = []
        for blk in c.decoder:
            self.layers.append(dict(
                heads=blk.self_att.heads, q=_lin(blk.self_att.q), kv=_lin(blk.self_att.kv), proj=_lin(blk.self_att.proj),
                cq=_lin(blk.cross_att.q), cproj=_lin(blk.cross_att.proj),
                n1=_norm(blk.norm1), n2=_norm(blk.norm2), n3=_norm(blk.norm3),
                ff1=_lin(blk.ff[0]), ff2=_lin(blk.ff[2])))

    @staticmethod
    def _attend(q, kv, heads, proj):
        B, Lq, D = q.shape
        hd = D // heads
        k, v = kv[..., :D], kv[..., D:]
        qh = q.reshape(B, Lq, heads, hd).transpose(0, 2, 1, 3)
        kh = k.reshape(B, -1, heads, hd).transpose(0, 2, 3, 1)
        vh = v.reshape(B, -1, heads, hd).transpose(0, 2, 1, 3)
        att = _softmax((qh @ kh) / math.sqrt(hd))
        o = (att @ vh).transpose(0, 2, 1, 3).reshape(B, Lq, D)
        return o @ proj[0] + proj[1]

    def __call__(self, mixture: np.ndarray, memory_kv: np.ndarray) -> np.ndarray:
        """(B, u, in), (B, layers, u, 2d) -> (B, out)."""
        y = mixture @ self.embed[0] + self.embed[1] + self.pe
        last = len(self.layers) - 1
        for i, p in enumerate(self.layers):
            q_in = y if i < last else y[:, self.window // 2:self.window // 2 + 1]
            kv = y @ p["kv"][0] + p["kv"][1]
            x = _layer_norm(q_in + self._attend(q_in @ p["q"][0] + p["q"][1], kv, p["heads"], p["proj"]), p["n1"])
            x = _layer_norm(x + self._attend(x @ p["cq"][0] + p["cq"][1], memory_kv[:, i], p["heads"], p["cproj"]),
                            p["n2"])
            h = np.maximum(x @ p["ff1"][0] + p["ff1"][1], 0.0)
            y = _layer_norm(x + h @ p["ff2"][0] + p["ff2"][1], p["n3"])
        return y[:, -1] @ self.out[0] + self.out[1]


def _lstm(m: nn.LSTMCell):
    return _np(m.weight_ih).T.copy(), _np(m.weight_hh).T.copy(), _np(m.bias_ih + m.bias_hh)


def _lstm_step(p, x, h, c):
    gates = x @ p[0] + h @ p[1] + p[2]
    n = gates.shape[-1] // 4
    i, f, g, o = gates[:, :n], gates[:, n:2 * n], gates[:, 2 * n:3 * n], gates[:, 3 * n:]
    c = _sigmoid(f) * c + _sigmoid(i) * np.tanh(g)
    return _sigmoid(o) * np.tanh(c), c


def supported(net) -> bool:
    """A KeydanceNet with Transformer controllers (not RMI, not the Condition-FC ablation)."""
    return isinstance(getattr(net, "trajectory_controller", None), TransformerController) and hasattr(net, "prepare")


#: Up to this batch size ``keydance.inference.generate`` uses the numpy loop on CPU; measured
#: per generated frame at N = 50: batch 1, 1.37 ms against 3.14 for torch; batch 8, 0.51
#: against 0.64; at batch 256 torch's batched products win.
MAX_BATCH = 16


def rollout_for(net) -> "NumpyRollout":
    """The network's NumpyRollout, rebuilt whenever a parameter or buffer has changed."""
    version = tuple(t._version for t in (*net.parameters(), *net.buffers()))
    cached = getattr(net, "_numpy_rollout", None)
    if cached is None or cached[0] != version:
        cached = (version, NumpyRollout(net))
        object.__setattr__(net, "_numpy_rollout", cached)
    return cached[1]


class NumpyRollout:
    """Generate frames k1+1..k2 with a trained ``KeydanceNet``'s weights; returns the global
    positions (B, N, J, 3) of ``KeydanceNet.forward``'s output, in the canonical frame."""

    def __init__(self, net):
        if not supported(net):
            raise ValueError("NumpyRollout needs Transformer controllers")
        self.net = net
        self.cfg = net.cfg
        self.J = net.J
        self.r = net.root_index
        self.state_encoder = _mlp(net.state_encoder)
        self.velocity_encoder = _mlp(net.velocity_encoder)
        self.traj = _Decoder(net.trajectory_controller)
        self.vfac = None if net.velocity_factor_controller is None else _Decoder(net.velocity_factor_controller)
        self.lstm1 = _lstm(net.lstm1)
        self.lstm2 = None if net.lstm2 is None else _lstm(net.lstm2)
        self.root_decoder = None if net.root_decoder is None else _mlp(net.root_decoder)
        self.state_decoder = _mlp(net.state_decoder)
        self.stats = {k: _np(getattr(net, k)) for k in ("local_mean", "local_std", "dlocal_std", "root_std",
                                                         "droot_std", "dfacing_std", "vel_std", "vfac_mean",
                                                         "vfac_std", "traj_std")}
        self.part_weights_t = _np(net.part_weights).T.copy()

    def __call__(self, batch: dict[str, torch.Tensor]) -> np.ndarray:
        with torch.inference_mode():
            ctx = {k: (_np(v) if isinstance(v, torch.Tensor) and v.is_floating_point() else v)
                   for k, v in self.net.prepare(batch).items()}
        st, cfg, J = self.stats, self.cfg, self.J
        local, root, facing = ctx["local"], ctx["root"], ctx["facing"]
        vfac, idx, vidx = ctx["vfac"], ctx["idx"].tolist(), ctx["vidx"].tolist()
        B, N1 = root.shape[:2]
        N = N1 - 1
        centre = root[:, 1:]
        H = cfg.lstm_hidden
        h1 = c1 = np.zeros((B, H), np.float32)
        h2 = c2 = np.zeros((B, H), np.float32)
        cur_local, cur_root, cur_facing = local[:, 0], root[:, 0], facing[:, 0]
        cur_contacts, cur_vel = ctx["contacts"][:, 0], ctx["vel"][:, 0]
        cur_global = positions_from_features(cur_root, cur_facing, cur_local, self.r)
        root_hist, vf_hist = [cur_root], [vfac[:, 0]]
        out = np.zeros((B, N, J, 3), np.float32)
        J1 = (J - 1) * 3
        for i in range(N):
            parts = [((cur_local - st["local_mean"]) / st["local_std"]).reshape(B, -1), cur_root / st["root_std"],
                     np.cos(cur_facing)[:, None], np.sin(cur_facing)[:, None], cur_contacts]
            if cfg.interp_prior:
                parts.append(((ctx["interp"][:, i] - st["local_mean"]) / st["local_std"]).reshape(B, -1))
            feats = [_run(self.state_encoder, np.concatenate(parts, -1)),
                     _run(self.velocity_encoder, (cur_vel / st["vel_std"]).reshape(B, -1))]
            mix = np.stack([root_hist[j] if j <= i else root[:, j] for j in idx[i]], 1)
            feats.append(self.traj((mix - centre[:, i, None]) / st["traj_std"], ctx["traj_memory"][:, i]))
            if self.vfac is not None:
                vmix = np.stack([vf_hist[j] if j <= i else vfac[:, j] for j in vidx[i]], 1)
                feats.append(self.vfac((vmix - st["vfac_mean"]) / st["vfac_std"], ctx["vf_memory"][:, i]))
            x = np.concatenate(feats, -1)
            if self.lstm2 is None:
                h1, c1 = _lstm_step(self.lstm1, np.concatenate([x, ctx["target_emb"]], -1) + ctx["pos_code"][:, i],
                                    h1, c1)
                top = h1
            else:
                h1, c1 = _lstm_step(self.lstm1, x, h1, c1)
                h2, c2 = _lstm_step(self.lstm2, np.concatenate([h1, ctx["target_emb"]], -1) + ctx["pos_code"][:, i],
                                    h2, c2)
                top = h2
            if self.root_decoder is None:
                y = _run(self.state_decoder, top)
                ry, sy = y[:, :self.net.root_out], y[:, self.net.root_out:]
            else:
                ry, sy = _run(self.root_decoder, top), _run(self.state_decoder, top)
            if cfg.interp_prior:
                base_local, base_root, base_facing = ctx["interp"][:, i], centre[:, i], ctx["interp_facing"][:, i]
            else:
                base_local, base_root, base_facing = cur_local, cur_root, cur_facing
            cur_root = base_root + ry[:, :3] * st["droot_std"]
            cur_facing = base_facing + ry[:, 3] * st["dfacing_std"][0]
            cur_local = base_local + sy[:, :J1].reshape(B, J - 1, 3) * st["dlocal_std"]
            cur_vel = sy[:, J1:J1 + J * 3].reshape(B, J, 3) * st["vel_std"]
            cur_contacts = _sigmoid(sy[:, J1 + J * 3:])
            nxt_global = positions_from_features(cur_root, cur_facing, cur_local, self.r)
            out[:, i] = nxt_global
            root_hist.append(cur_root)
            speed = np.sqrt(((nxt_global - cur_global) ** 2).sum(-1) + 1e-8)
            vf_hist.append(speed @ self.part_weights_t)
            cur_global = nxt_global
        return out
