"""Model inference on world-frame requests: keyframes and controls in, global positions out.

Both ``keydance inbetween`` and ``keydance.synthesis.pipeline`` go through ``generate``: it puts each
request into its canonical frame (``keydance.data.windows.canonical``), runs the network in batches
of equal length, and maps the result back to the world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from keydance.data.windows import canonical, to_torch
from keydance.features import compute_features
from keydance.kinematics import interpolate_pose
from keydance.model import rollout
from keydance.rotations import rotate_y
from keydance.skeleton import NUM_PARTS, Skeleton
from keydance.synthesis.follow import follow_factors
from keydance.synthesis.levels import DEFAULT_LEVEL, FACTOR_MODES, PATH_MODES, check_serves, resolve


@dataclass
class Request:
    """One transition of N frames between two keyframes, world frame, skeleton joint order.

    key1, key2: (J, 3) global cm poses of keyframes k1 and k2 = k1 + N.
    trajectory: (N+1, 3) root positions for frames k1..k2 (index 0 and N should be the keys').
    factors: (N+1, 5) velocity factors for frames k1..k2 (index 0 is not used as a control).
    before: optional (J, 3) pose of frame k1-1, for the keyframe's velocity (else zero velocity).
    path_mode, factor_mode: the controls' forms (``keydance.synthesis.levels``): a path followed
    exactly or roughly, or none (then ``trajectory`` is only the straight line the predicted root
    is an offset from); a factor curve, one speed per part, or none (then ``factors`` is unread).
    """

    key1: np.ndarray
    key2: np.ndarray
    trajectory: np.ndarray
    factors: np.ndarray
    before: np.ndarray | None = None
    path_mode: str = "exact"
    factor_mode: str = "curve"

    @property
    def length(self) -> int:
        return len(self.trajectory) - 1


def request_arrays(reqs: list[Request], skeleton: Skeleton) -> dict[str, np.ndarray]:
    """World-frame (B, N+1, ...) arrays in the layout ``keydance.data.windows.gather`` makes."""
    N = reqs[0].length
    B = len(reqs)
    J = skeleton.num_joints
    r = skeleton.root_index
    out = {"local": np.zeros((B, N + 1, J - 1, 3)), "root": np.zeros((B, N + 1, 3)), "facing": np.zeros((B, N + 1)),
           "contacts": np.zeros((B, N + 1, 4)), "vel": np.zeros((B, N + 1, J, 3)), "vfac": np.zeros((B, N + 1, NUM_PARTS)),
           "path_mode": np.array([PATH_MODES.index(q.path_mode) for q in reqs]),
           "vfac_mode": np.array([FACTOR_MODES.index(q.factor_mode) for q in reqs])}
    for b, q in enumerate(reqs):
        prev = q.key1 if q.before is None else q.before
        f = compute_features(np.stack([prev, q.key1, q.key2]), skeleton)
        out["local"][b], out["facing"][b] = interpolate_pose(f.local_positions[1], f.local_positions[2],
                                                             f.facing_angle[1], f.facing_angle[2],
                                                             np.linspace(0.0, 1.0, N + 1))
        out["root"][b] = q.trajectory
        out["root"][b, 0] = q.key1[r]
        out["root"][b, N] = q.key2[r]
        out["vel"][b, 0] = q.key1 - prev
        out["vfac"][b] = q.factors
        # Keyframe contacts: the features' rule needs a clip; use speed and the lower of the keys.
        feet = skeleton.contact_indices
        low = np.minimum(q.key1[feet, 1], q.key2[feet, 1]).min()
        for k, pose in ((0, q.key1), (N, q.key2)):
            out["contacts"][b, k] = (pose[feet, 1] - low < skeleton.contact_height).astype(float)
    return out


@torch.inference_mode()
def generate(net, reqs: list[Request], skeleton: Skeleton, batch_size: int = 256, device="cpu",
             follow: bool = True) -> list[np.ndarray]:
    """Generated global positions (N+1, J, 3) per request, frames k1..k2 (the keys exactly).

    follow: after the network, make the motion obey the requests' velocity factors
    (``keydance.synthesis.follow``); False gives the network's own motion (with the keyframe ramp)."""
    results: list[np.ndarray | None] = [None] * len(reqs)
    by_len: dict[int, list[int]] = {}
    for i, q in enumerate(reqs):
        by_len.setdefault(q.length, []).append(i)
    net.eval()
    for N, ids in by_len.items():
        for s in range(0, len(ids), batch_size):
            chunk = ids[s:s + batch_size]
            world = request_arrays([reqs[i] for i in chunk], skeleton)
            if (world["path_mode"] == 0).any():
                check_serves(net, "keys")
            pred = network_positions(net, canonical(world), device)
            o1 = world["facing"][:, 0]
            r1 = world["root"][:, 0].copy()
            r1[:, 1] = 0.0
            pos = rotate_y(pred, np.broadcast_to(o1[:, None], pred.shape[:2])) + r1[:, None, None]
            pos = land_on_keys(pos, np.stack([reqs[i].key1 for i in chunk]), np.stack([reqs[i].key2 for i in chunk]))
            given = world["vfac_mode"] > 0  # the following step needs factors to follow
            if follow and given.any():
                pos[given] = follow_factors(pos[given], world["vfac"][given, 1:], skeleton)
            for b, i in enumerate(chunk):
                results[i] = pos[b]
    return results  # type: ignore[return-value]


def network_positions(net, arrays: dict[str, np.ndarray], device="cpu") -> np.ndarray:
    """The network's global positions (B, N, J, 3) float64 of frames k1+1..k2 for canonical
    (B, N+1, ...) arrays (eval mode, no gradient): the numpy rollout at small CPU batches."""
    with torch.inference_mode():
        if len(arrays["root"]) <= rollout.MAX_BATCH and str(device) == "cpu" and rollout.supported(net):
            return rollout.rollout_for(net)(to_torch(arrays, device)).astype(np.float64)
        return net(to_torch(arrays, device))["positions"].double().cpu().numpy()


def land_on_keys(pred: np.ndarray, key1: np.ndarray, key2: np.ndarray) -> np.ndarray:
    """(B, N, J, 3) network frames k1+1..k2 and the (B, J, 3) keyframes -> (B, N+1, J, 3) frames
    k1..k2. The network ends near keyframe k2, not on it; what is left is spread over the whole
    transition (weight (t-k1)/N) so that k2 is met exactly without a jump at the end."""
    N = pred.shape[1]
    ramp = np.arange(1, N + 1, dtype=np.float64) / N
    pos = pred + ramp[None, :, None, None] * (key2 - pred[:, -1])[:, None]
    pos = np.concatenate([key1[:, None], pos], 1)
    pos[:, -1] = key2  # exact, not merely within rounding
    return pos


def requests_from_motion(positions: np.ndarray, feats, k1s, N: int, level: str = DEFAULT_LEVEL) -> list[Request]:
    """Requests for transitions k1..k1+N of one clip, with its own trajectory and factors as the
    controls ``level`` reads of them (``keydance.synthesis.levels``; at ``keys`` none: only the
    two keys and the frame before k1 are read).

    positions: (T, J, 3) global cm in skeleton order; feats: its Features.
    """
    out = []
    for k in map(int, k1s):
        c = resolve(level, feats.root_position[k], feats.root_position[k + N], N,
                    trajectory=feats.root_position[k:k + N + 1], factors=feats.velocity_factors[k:k + N + 1])
        out.append(Request(positions[k], positions[k + N], c.trajectory, c.factors,
                           positions[k - 1] if k > 0 else None, c.path_mode, c.factor_mode))
    return out


def model_predict_fn(net, skeleton: Skeleton, batch_size: int = 256, follow: bool = True,
                     level: str = DEFAULT_LEVEL):
    """A ``keydance.evaluate.PredictFn`` for a trained network (``follow``: see ``generate``)
    given the controls of ``level``; a level the network cannot serve is refused here."""
    check_serves(net, level)
    from keydance.features import motion_features

    cache: dict[int, tuple] = {}

    def predict(motion, requests) -> np.ndarray:
        key = id(motion)
        if key not in cache:
            cache.clear()
            cache[key] = (motion.select(skeleton.joints), motion_features(motion, skeleton))
        pos, feats = cache[key]
        reqs = []
        for k1, N in requests:
            reqs += requests_from_motion(pos, feats, [k1], int(N), level)
        return np.stack(generate(net, reqs, skeleton, batch_size=batch_size, follow=follow))

    return predict


@dataclass
class Chain:
    """A chain of keys to fill: (K, J, 3) key poses at the increasing ``frames`` (K >= 2).
    trajectory (T, 3) and factors (T, 5) cover frames[0]..frames[-1] where the level reads them;
    speeds (K-1, 5) or (5,): one speed per part for each segment, in place of the factors'
    means; before: (J, 3) the pose of the frame before the first key (motion the animator has)."""

    keys: np.ndarray
    frames: list[int]
    trajectory: np.ndarray | None = None
    factors: np.ndarray | None = None
    speeds: np.ndarray | None = None
    before: np.ndarray | None = None

    def request(self, i: int, level: str, before: np.ndarray | None, root_index: int) -> Request:
        """Segment i (keys i and i+1) at ``level``, the key's velocity read from ``before``."""
        k0 = int(self.frames[0])
        a, b = int(self.frames[i]) - k0, int(self.frames[i + 1]) - k0
        speeds = None
        if self.speeds is not None:
            rows = np.asarray(self.speeds, np.float64).reshape(-1, NUM_PARTS)
            speeds = rows[min(i, len(rows) - 1)]
        key1, key2 = np.asarray(self.keys[i], np.float64), np.asarray(self.keys[i + 1], np.float64)
        c = resolve(level, key1[root_index], key2[root_index], b - a,
                    trajectory=None if self.trajectory is None else self.trajectory[a:b + 1],
                    factors=None if self.factors is None else self.factors[a:b + 1], speeds=speeds)
        return Request(key1, key2, c.trajectory, c.factors, before, c.path_mode, c.factor_mode)


def generate_chains(net, skeleton: Skeleton, chains: list[Chain], level: str = DEFAULT_LEVEL, *,
                    follow: bool = False, device="cpu", batch_size: int = 256) -> list[np.ndarray]:
    """Chains of keys filled at one control level: per chain (frames[-1] - frames[0] + 1, J, 3)
    world cm, every key exactly at its frame. Segment i of every chain goes in one ``generate``
    call; each later key's velocity is read from the frame the segment before it generated."""
    out = [[np.asarray(c.keys[0], np.float64)[None]] for c in chains]
    prev = [c.before for c in chains]
    for i in range(max(len(c.frames) for c in chains) - 1):
        live = [j for j, c in enumerate(chains) if i < len(c.frames) - 1]
        reqs = [chains[j].request(i, level, prev[j], skeleton.root_index) for j in live]
        for j, seg in zip(live, generate(net, reqs, skeleton, batch_size=batch_size, device=device, follow=follow)):
            out[j].append(seg[1:])
            prev[j] = seg[-2]
    return [np.concatenate(o) for o in out]


def generate_chain(net, skeleton: Skeleton, keys: np.ndarray, frames, level: str = DEFAULT_LEVEL, *,
                   trajectory: np.ndarray | None = None, factors: np.ndarray | None = None,
                   speeds: np.ndarray | None = None, before: np.ndarray | None = None,
                   follow: bool = False, device="cpu") -> np.ndarray:
    """One chain of keys filled at one control level (``Chain`` says what each argument is):
    (frames[-1] - frames[0] + 1, J, 3) world cm, every key exactly at its frame."""
    chain = Chain(keys, [int(f) for f in frames], trajectory, factors, speeds, before)
    return generate_chains(net, skeleton, [chain], level, follow=follow, device=device)[0]
