"""Positions to joint rotations, and two-bone leg IK for foot locking.

``solve_rotations`` turns generated global joint positions into a BVH-style rotation motion on
a fixed skeleton (the reference clip's offsets, so the keyframes' bone lengths): joints are
solved parents first; each joint's global rotation aims its bone(s) from the joint's already
solved position towards the generated child positions:

- one child: the minimal rotation (swing) that takes the bone's direction under the reference
  rotation to the generated direction, applied on top of the reference rotation, so the twist
  about the bone is the reference's (the keyframes', slerped between them);
- several children (hips, chest): the least-squares rotation (Kabsch) of all child bones, which
  fixes the twist by itself;
- no child (hands, head, toes): the reference's local rotation.

A branch joint (``branches``; points rigs, ``keydance.synthesis.rig``) is a zero-length joint that
carries one bone of its parent so that each of the parent's bones can swing on its own: the parent
fits the bones through its branches as its own, and a branch's twist is its parent's.

Aiming from the solved parent (not the generated one) keeps each joint's error to its own
bone's length mismatch instead of summing errors down the chain. At a keyframe the reference is
the keyframe's own rotation and its positions agree, so the keyframe comes back exactly.

Quaternions are xyzw, matrices act on column vectors (``keydance.rotations``).
"""

from __future__ import annotations

import numpy as np

from keydance.errors import KeydanceError
from keydance.motion import Motion, forward_kinematics
from keydance.rotations import matrix_to_quat_xyzw, quat_xyzw_to_matrix
from keydance.skeleton import Skeleton


def _unit(v: np.ndarray, eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps), n[..., 0]


def minimal_rotation(u: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(..., 3), (..., 3) directions -> (..., 3, 3) the smallest rotation taking u onto d."""
    u, _ = _unit(u)
    d, _ = _unit(d)
    axis = np.cross(u, d)
    s = np.linalg.norm(axis, axis=-1)
    c = np.clip((u * d).sum(-1), -1.0, 1.0)
    # Antiparallel: any axis perpendicular to u.
    alt = np.cross(u, np.array([1.0, 0.0, 0.0]))
    alt = np.where((np.linalg.norm(alt, axis=-1) < 1e-6)[..., None], np.cross(u, np.array([0.0, 1.0, 0.0])), alt)
    axis = np.where((s < 1e-9)[..., None], alt, axis)
    k, _ = _unit(axis)
    angle = np.arctan2(s, c)
    K = np.zeros(k.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    sa, ca = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + sa * K + (1 - ca) * (K @ K)


def kabsch(local: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Rotations R minimising sum_c |R local_c - world_c|^2.

    local: (C, 3) vectors in the joint's frame; world: (T, C, 3) targets -> (T, 3, 3).
    """
    H = np.einsum("ci,tcj->tij", local, world)  # (T, 3, 3)
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    det = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    D = np.zeros_like(H)
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(det == 0, 1.0, det)
    return V @ D @ np.swapaxes(U, -1, -2)


def slerp_rotations(R0: np.ndarray, R1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(T, J, 3, 3) pairs and (T,) weights -> (T, J, 3, 3) shortest-arc interpolation."""
    q0 = matrix_to_quat_xyzw(R0)
    q1 = matrix_to_quat_xyzw(R1)
    dot = (q0 * q1).sum(-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    a = np.asarray(a, float)[:, None, None]
    small = sin < 1e-8
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1 - a, np.sin((1 - a) * theta) / safe)
    w1 = np.where(small, a, np.sin(a * theta) / safe)
    q = w0 * q0 + w1 * q1
    return quat_xyzw_to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True))


def solve_rotations(positions: np.ndarray, parents: np.ndarray, offsets: np.ndarray,
                    reference: np.ndarray | None = None,
                    branches: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint rotations that put a skeleton of fixed ``offsets`` onto ``positions``.

    positions: (T, J, 3) global cm; parents: (J,), parents before children; offsets: (J, 3) cm,
    each joint's offset in its parent's frame (the root's is ignored); reference: (T, J, 3, 3)
    global rotations that give the twist (default: identity, the rest pose); branches: (J,) bool,
    the zero-length branch joints (default none).
    Returns local rotations (T, J, 4) xyzw, the root translation (T, 3) cm, and the solved global
    positions (T, J, 3) cm.
    """
    positions = np.asarray(positions, float)
    T, J = positions.shape[:2]
    parents = np.asarray(parents, int)
    if reference is None:
        reference = np.broadcast_to(np.eye(3), (T, J, 3, 3))
    branch = np.zeros(J, bool) if branches is None else np.asarray(branches, bool)
    children: dict[int, list[int]] = {j: [] for j in range(J)}
    for j, p in enumerate(parents):
        if p >= 0:
            if p >= j:
                raise KeydanceError("joint order has a child before its parent")
            children[int(p)].append(j)
    G = np.empty((T, J, 3, 3))
    solved = np.empty((T, J, 3))
    for j in range(J):
        p = parents[j]
        if p < 0:
            solved[:, j] = positions[:, j]
        else:
            solved[:, j] = solved[:, p] + np.einsum("tij,j->ti", G[:, p], offsets[j])
        kids = [g for c in children[j] for g in (children[c] if branch[c] else [c])
                if np.linalg.norm(offsets[g]) > 1e-6]
        ref = G[:, p] if branch[j] else reference[:, j]
        if not kids:
            if p < 0:
                G[:, j] = reference[:, j]
            else:  # keep the reference's local rotation
                G[:, j] = G[:, p] @ np.swapaxes(reference[:, p], -1, -2) @ reference[:, j]
        elif len(kids) == 1:
            c = kids[0]
            u = np.einsum("tij,j->ti", ref, offsets[c])
            d = positions[:, c] - solved[:, j]
            G[:, j] = minimal_rotation(u, d) @ ref
        else:
            local = np.stack([offsets[c] / np.linalg.norm(offsets[c]) for c in kids])  # (C, 3)
            world, _ = _unit(positions[:, kids] - solved[:, j, None])  # (T, C, 3)
            G[:, j] = kabsch(local, world)
    local_rot = G.copy()
    nonroot = parents >= 0
    local_rot[:, nonroot] = np.swapaxes(G[:, parents[nonroot]], -1, -2) @ G[:, nonroot]
    return matrix_to_quat_xyzw(local_rot), solved[:, parents < 0][:, 0], solved


def depth_first_order(parents: np.ndarray) -> list[int]:
    """Joint indices in depth-first order (children in index order), the order BVH files use."""
    parents = np.asarray(parents, int)
    kids: dict[int, list[int]] = {j: [] for j in range(len(parents))}
    for j, p in enumerate(parents):
        if p >= 0:
            kids[int(p)].append(j)
    order: list[int] = []
    stack = [int(j) for j in np.nonzero(parents < 0)[0]][::-1]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(kids[j][::-1])
    return order


class RotationRig:
    """A fixed skeleton to solve rotations on: joint order, parents, offsets and BVH details.

    Built from a reference clip (``from_motion``: its offsets, channel orders and end sites; the
    keyframes' bone lengths) or, with no clip, from one pose (``from_pose``: the pose itself is
    the rest pose, every rotation identity there). ``order`` maps rig joints to skeleton joints (a
    branch joint, see ``solve_rotations``, to its parent's).
    """

    def __init__(self, joints, parents, offsets, order, fps, channel_orders=None, end_sites=None, branches=None):
        self.joints = list(joints)
        self.parents = np.asarray(parents, int)
        self.offsets = np.asarray(offsets, float)
        self.order = list(order)  # rig joint i is skeleton joint order[i]
        self.fps = float(fps)
        self.channel_orders = channel_orders
        self.end_sites = dict(end_sites or {})
        self.branches = None if branches is None else np.asarray(branches, bool)  # (J,) see solve_rotations

    @classmethod
    def from_motion(cls, motion: Motion, skeleton: Skeleton) -> RotationRig:
        if not motion.has_rotations:
            raise KeydanceError("the reference clip has no rotations", motion.source)
        extra = [n for n in motion.joints if n not in skeleton.joints]
        m = motion.drop_joints(extra) if extra else motion
        offsets = m.offsets if m.offsets is not None else m.translations[0]
        order = [skeleton.joints.index(n) for n in m.joints]
        return cls(m.joints, m.parents, offsets, order, m.fps, m.channel_orders, m.end_sites)

    @classmethod
    def from_pose(cls, pose: np.ndarray, skeleton: Skeleton, fps: float) -> RotationRig:
        """pose: (J, 3) global cm in skeleton order; becomes the rest pose."""
        order = depth_first_order(np.array(skeleton.parents))
        inv = {old: new for new, old in enumerate(order)}
        parents = np.array([inv[skeleton.parents[o]] if skeleton.parents[o] >= 0 else -1 for o in order])
        p = pose[order]
        offsets = np.where((parents >= 0)[:, None], p - p[np.maximum(parents, 0)], p)
        return cls([skeleton.joints[o] for o in order], parents, offsets, order, fps)

    def global_rotations(self, motion: Motion, frames) -> np.ndarray:
        """(F, J, 3, 3) global rotations of a clip's frames, in rig joint order."""
        _, grot = forward_kinematics(motion.rotations[frames], motion.translations[frames], motion.parents)
        return grot[:, [motion.joints.index(n) for n in self.joints]]

    def solve(self, positions: np.ndarray, reference: np.ndarray | None = None) -> Motion:
        """positions: (T, J, 3) global cm in skeleton order -> a rotation Motion in rig order.

        reference: (T, J, 3, 3) global rotations in rig order (the twist), default the rest pose.
        """
        pos = np.asarray(positions, float)[:, self.order]
        quats, root, _ = solve_rotations(pos, self.parents, self.offsets, reference, self.branches)
        T, J = pos.shape[:2]
        translations = np.broadcast_to(self.offsets, (T, J, 3)).copy()
        r = int(np.nonzero(self.parents < 0)[0][0])
        translations[:, r] = root
        has_pos = np.zeros(J, bool)
        has_pos[r] = True
        return Motion(joints=list(self.joints), parents=self.parents.copy(), fps=self.fps, rotations=quats,
                      translations=translations, offsets=self.offsets.copy(),
                      channel_orders=list(self.channel_orders) if self.channel_orders else None,
                      has_position_channels=has_pos, end_sites=dict(self.end_sites))


# ----------------------------------------------------------------------------- foot locking

def leg_chains(skeleton: Skeleton) -> list[tuple[int, int, int, list[int], list[int]]]:
    """Per leg: (hip, knee, ankle, [foot joints moved with the ankle], [its contact indices 0..3]).

    The ankle is the heel contact joint itself when the toe hangs below it (cyprus: Foot ->
    ToeBase), else the heel's parent (melody: Ankle -> Heel, Toe).
    """
    par = skeleton.parents
    idx = skeleton.contact_indices
    legs = []
    for side in (0, 1):
        heel, toe = int(idx[2 * side]), int(idx[2 * side + 1])
        ankle = heel if par[toe] == heel else par[heel]
        knee = par[ankle]
        hip = par[knee] if knee >= 0 else -1
        if ankle < 0 or knee < 0 or hip < 0:
            raise KeydanceError(f"skeleton {skeleton.name!r}: cannot find a hip-knee-ankle chain above "
                                f"{skeleton.joints[heel]}")
        foot = [ankle]
        for j in range(skeleton.num_joints):
            a = par[j]
            while a >= 0 and a != ankle:
                a = par[a]
            if a == ankle:
                foot.append(j)
        legs.append((int(hip), int(knee), int(ankle), foot, [2 * side, 2 * side + 1]))
    return legs


def two_bone_ik(hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """New (knee, ankle) (F, 3) reaching ``target`` from a fixed hip, bone lengths kept, the knee
    bending in the plane of the original bend. All (F, 3) cm."""
    L1 = np.linalg.norm(knee - hip, axis=-1)
    L2 = np.linalg.norm(ankle - knee, axis=-1)
    d, D = _unit(target - hip)
    D = np.clip(D, np.abs(L1 - L2) + 1e-3, L1 + L2 - 1e-3)
    x = (L1 ** 2 - L2 ** 2 + D ** 2) / (2 * D)
    h = np.sqrt(np.maximum(L1 ** 2 - x ** 2, 0.0))
    bend = knee - hip
    perp = bend - (bend * d).sum(-1, keepdims=True) * d
    n, nlen = _unit(perp)
    # A straight leg has no bend plane: keep the knee's forward side from the ankle-to-knee bone.
    fallback, _ = _unit(np.cross(d, np.cross(knee - ankle, d) + 1e-6))
    n = np.where((nlen < 1e-6)[..., None], fallback, n)
    new_knee = hip + x[..., None] * d + h[..., None] * n
    return new_knee, hip + D[..., None] * d


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal [start, end] (inclusive) runs of True."""
    m = np.concatenate([[False], mask, [False]]).astype(int)
    starts = np.nonzero(np.diff(m) == 1)[0]
    ends = np.nonzero(np.diff(m) == -1)[0] - 1
    return list(zip(starts.tolist(), ends.tolist()))


def bridge_gaps(mask: np.ndarray, gap: int) -> np.ndarray:
    """``mask`` with every run of at most ``gap`` False frames between two True runs set True."""
    out = np.array(mask, dtype=bool, copy=True)
    for s, e in _runs(~out):
        if s > 0 and e < len(out) - 1 and e - s + 1 <= gap:
            out[s:e + 1] = True
    return out


def _hold(xz: np.ndarray, planted: np.ndarray, keys: np.ndarray, dist_key: np.ndarray,
          blend: int, slow: float, gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the (T, 2) horizontal shift that holds one joint still over its contact runs,
    and a (T,) weight (1 inside runs, fading to 0 over ``blend`` frames outside). Runs split by at
    most ``gap`` unplanted frames are one contact: a label that flickers off for a frame or two
    (a network's foot that slides at the speed threshold) would otherwise start a second hold at
    a new place, and the joint would jump there inside the contact (measured: 6 to 7.5 cm in one
    frame on a test clip, tests/test_synthesize.py)."""
    T = len(xz)
    planted = bridge_gaps(planted, gap)
    delta = np.zeros((T, 2))
    weight = np.zeros(T)
    for s, e in _runs(planted):
        # A run that stops just short of a keyframe, with the joint still slow over the gap, is
        # the same contact (the keyframe's own label depends on the clip's velocity there).
        for k in keys:
            if 0 < s - k <= blend and np.linalg.norm(xz[s] - xz[k]) <= slow * (s - k):
                s = int(k)
            if 0 < k - e <= blend and np.linalg.norm(xz[e] - xz[k]) <= slow * (k - e):
                e = int(k)
        # Cut the run at every keyframe inside it: a keyframe's foot stays where it is.
        cuts = sorted({s, e, *[int(k) for k in keys if s < k < e]})
        pieces = [(cuts[i], cuts[i + 1]) for i in range(len(cuts) - 1)] or [(s, e)]
        for a, b in pieces:
            t = np.arange(a, b + 1)
            ka, kb = a in keys, b in keys
            if ka and kb and b > a:
                w = ((t - a) / (b - a))[:, None]
                anchor = (1 - w) * xz[a] + w * xz[b]
            elif ka:
                anchor = np.broadcast_to(xz[a], (len(t), 2))
            elif kb:
                anchor = np.broadcast_to(xz[b], (len(t), 2))
            else:
                anchor = np.broadcast_to(xz[a:b + 1].mean(axis=0), (len(t), 2))
            delta[t] = anchor - xz[t]
            if not (ka or kb):  # fade to the free keyframe nearby
                delta[t] *= np.minimum(1.0, dist_key[t] / (blend + 1))[:, None]
            weight[t] = 1.0
        for k in range(1, blend + 1):  # fade the hold in before and out after the run
            w = (1 - k / (blend + 1)) * 1.0
            for t, edge in ((s - k, s), (e + k, e)):
                if 0 <= t < T and weight[t] < w:
                    fade = w * min(1.0, dist_key[t] / (blend + 1))
                    delta[t] = delta[edge] * fade / max(w, 1e-9)
                    weight[t] = w
    delta[keys] = 0.0
    return delta, weight


def foot_lock(positions: np.ndarray, contacts: np.ndarray, skeleton: Skeleton, key_frames: np.ndarray,
              blend: int = 3, gap: int = 2) -> np.ndarray:
    """Pin planted feet and re-solve the legs by two-bone IK.

    positions: (T, J, 3) global cm; contacts: (T, 4) 0/1 labels (left heel, left toe, right heel,
    right toe); key_frames: frames that must not change. Each contact joint is held at one
    horizontal place over each of its contact runs: the keyframe's place where the run reaches a
    keyframe (or stops within ``blend`` slow frames of one; runs are cut at keyframes, and a
    run from keyframe to keyframe glides between their places), else the run's mean; the hold fades in and out over
    ``blend`` frames outside the run, and near a keyframe the run does not reach; runs split by at most
    ``gap`` unplanted frames are held as one. The whole foot (ankle and
    below) moves rigidly by the heel's shift where the heel is planted, else by the toe's (a
    foot rolling onto its toe pivots about the toe); the knee and ankle are then re-solved from
    the hip by two-bone IK; heights are left as generated. Returns new positions (T, J, 3).
    """
    out = np.array(positions, dtype=float, copy=True)
    T = len(out)
    keys = np.asarray(key_frames, int)
    dist_key = np.min(np.abs(np.arange(T)[:, None] - keys[None]), axis=1)
    cj = skeleton.contact_indices
    for hip, knee, ankle, foot, cidx in leg_chains(skeleton):
        slow = skeleton.contact_speed
        d_heel, w_heel = _hold(out[:, cj[cidx[0]]][:, [0, 2]], contacts[:, cidx[0]] > 0.5, keys, dist_key, blend,
                               slow, gap)
        d_toe, w_toe = _hold(out[:, cj[cidx[1]]][:, [0, 2]], contacts[:, cidx[1]] > 0.5, keys, dist_key, blend,
                             slow, gap)
        delta = np.where((w_heel >= w_toe)[:, None], d_heel, d_toe)
        moved = np.nonzero(np.abs(delta).sum(axis=1) > 1e-9)[0]
        if not len(moved):
            continue
        target = out[moved, ankle].copy()
        target[:, [0, 2]] += delta[moved]
        new_knee, new_ankle = two_bone_ik(out[moved, hip], out[moved, knee], out[moved, ankle], target)
        shift = new_ankle - out[moved, ankle]
        out[moved, knee] = new_knee
        for j in foot:
            out[moved, j] += shift
        # Where both contact joints are held, the one that did not drive the foot is pulled the
        # rest of the way to its own hold (weighted by its hold), so that a planted toe does not
        # slide with a planted heel's shift; the foot's bones change by the gap between holds.
        heel_j, toe_j = cj[cidx[0]], cj[cidx[1]]
        heel_led = (w_heel >= w_toe)[:, None]
        for j, own, other, w in ((toe_j, d_toe, d_heel, w_toe), (heel_j, d_heel, d_toe, w_heel)):
            if j == ankle:
                continue  # the IK target itself
            extra = np.where(heel_led == (j == toe_j), w[:, None] * (own - other), 0.0)
            out[:, j, 0] += extra[:, 0]
            out[:, j, 2] += extra[:, 1]
    return out

