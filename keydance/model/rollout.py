"""``KeydanceNet.forward``'s recurrent loop in numpy (eval mode, no scheduled sampling), on the
network's own weights, for inference at small batch sizes: returns the global positions
(B, N, J, 3) of the forward's output, canonical frame. The per-transition half still runs in
torch (``KeydanceNet.prepare``); Transformer controllers only (Condition-FC stays in torch).
tests/test_fast.py pins it to the torch forward; why and how fast: docs/model.md.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from keydance.features import positions_from_features
from keydance.kinematics import speed_factors
from keydance.model.controllers import TransformerController
from keydance.model.network import SPEED_EPS, STAT_KEYS, interp_base, next_frame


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
            self.layers.append({
                "heads": blk.self_att.heads, "q": _lin(blk.self_att.q), "kv": _lin(blk.self_att.kv), "proj": _lin(blk.self_att.proj),
                "cq": _lin(blk.cross_att.q), "cproj": _lin(blk.cross_att.proj),
                "n1": _norm(blk.norm1), "n2": _norm(blk.norm2), "n3": _norm(blk.norm3),
                "ff1": _lin(blk.ff[0]), "ff2": _lin(blk.ff[2])})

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


#: Up to this batch size ``keydance.synthesis.inference.generate`` uses the numpy loop on CPU (where it
#: is faster than torch: docs/model.md).
MAX_BATCH = 16


def rollout_for(net) -> NumpyRollout:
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
        self.r = net.root_index
        self.state_layout = net.state_layout
        self.state_encoder = _mlp(net.state_encoder)
        self.velocity_encoder = _mlp(net.velocity_encoder)
        self.traj = _Decoder(net.trajectory_controller)
        self.vfac = None if net.velocity_factor_controller is None else _Decoder(net.velocity_factor_controller)
        self.lstm1 = _lstm(net.lstm1)
        self.lstm2 = None if net.lstm2 is None else _lstm(net.lstm2)
        self.root_decoder = None if net.root_decoder is None else _mlp(net.root_decoder)
        self.state_decoder = _mlp(net.state_decoder)
        self.stats = {k: _np(getattr(net, k)) for k in STAT_KEYS}
        self.part_weights = _np(net.part_weights)

    def _features(self, i: int, cur: dict, ctx: dict, hist: dict) -> np.ndarray:
        """``KeydanceNet._features``: LSTM 1's input at step i, (B, width)."""
        st = self.stats
        B = cur["root"].shape[0]
        parts = [((cur["local"] - st["local_mean"]) / st["local_std"]).reshape(B, -1), cur["root"] / st["root_std"],
                 np.cos(cur["facing"])[:, None], np.sin(cur["facing"])[:, None], cur["contacts"]]
        if self.cfg.interp_prior:
            parts.append(((ctx["interp"][:, i] - st["local_mean"]) / st["local_std"]).reshape(B, -1))
        feats = [_run(self.state_encoder, np.concatenate(parts, -1)),
                 _run(self.velocity_encoder, (cur["vel"] / st["vel_std"]).reshape(B, -1))]
        root, vfac = ctx["root"], ctx["vfac"]
        mix = np.stack([hist["root"][j] if j <= i else root[:, j] for j in ctx["idx"][i]], 1)
        feats.append(self.traj((mix - ctx["centre"][:, i, None]) / st["traj_std"], ctx["traj_memory"][:, i]))
        if self.vfac is not None:
            vmix = np.stack([hist["vfac"][j] if j <= i else vfac[:, j] for j in ctx["vidx"][i]], 1)
            feats.append(self.vfac((vmix - st["vfac_mean"]) / st["vfac_std"], ctx["vf_memory"][:, i]))
        return np.concatenate(feats, -1)

    def _recur(self, x: np.ndarray, target_emb: np.ndarray, pos_code: np.ndarray, hc: list) -> np.ndarray:
        """``KeydanceNet._recur``: the LSTMs one step on, ``hc`` updated; the top output (B, H)."""
        if self.lstm2 is None:
            hc[0] = _lstm_step(self.lstm1, np.concatenate([x, target_emb], -1) + pos_code, *hc[0])
            return hc[0][0]
        hc[0] = _lstm_step(self.lstm1, x, *hc[0])
        hc[1] = _lstm_step(self.lstm2, np.concatenate([hc[0][0], target_emb], -1) + pos_code, *hc[1])
        return hc[1][0]

    def _decode(self, top: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.root_decoder is None:
            y = _run(self.state_decoder, top)
            return y[:, :self.net.root_out], y[:, self.net.root_out:]
        return _run(self.root_decoder, top), _run(self.state_decoder, top)

    def __call__(self, batch: dict[str, torch.Tensor]) -> np.ndarray:
        with torch.inference_mode():
            ctx = {k: (_np(v) if isinstance(v, torch.Tensor) and v.is_floating_point() else v)
                   for k, v in self.net.prepare(batch).items()}
        ctx["idx"], ctx["vidx"] = ctx["idx"].tolist(), ctx["vidx"].tolist()
        B, N = ctx["root"].shape[0], ctx["root"].shape[1] - 1
        zeros = np.zeros((B, self.cfg.lstm_hidden), np.float32)
        hc = [(zeros, zeros), (zeros, zeros)]
        cur = {k: ctx[k][:, 0] for k in ("local", "root", "facing", "contacts", "vel")}
        cur_global = positions_from_features(cur["root"], cur["facing"], cur["local"], self.r)
        hist = {"root": [cur["root"]], "vfac": [ctx["vfac"][:, 0]]}
        out = np.zeros((B, N, self.net.J, 3), np.float32)
        for i in range(N):
            top = self._recur(self._features(i, cur, ctx, hist), ctx["target_emb"], ctx["pos_code"][:, i], hc)
            base = (interp_base(ctx["interp"][:, i], ctx["centre"][:, i], ctx["interp_facing"][:, i])
                    if self.cfg.interp_prior else cur)
            cur = next_frame(*self._decode(top), base, self.stats, self.state_layout)
            cur["contacts"] = _sigmoid(cur["contact_logits"])
            nxt_global = positions_from_features(cur["root"], cur["facing"], cur["local"], self.r)
            out[:, i] = nxt_global
            hist["root"].append(cur["root"])
            hist["vfac"].append(speed_factors(nxt_global - cur_global, self.part_weights, SPEED_EPS))
            cur_global = nxt_global
        return out
