"""A teacher for the control-augmented windows: a trained network plus the following step.

Control augmentation (``keydance.data.augment.scale_factor_controls``) asks some windows of a
batch for faster (or slower) body parts than the recording moves. No recording moves that way on
the same root path, so on its own the augmentation drops those windows' pose terms. With
``train.vfac_teacher`` set, a frozen network (a checkpoint) runs each such window on its scaled
request, lands on its keyframes the way inference does (``keydance.synthesis.inference``), and
the following step (``keydance.synthesis.follow``) makes that motion meet the request. The
result's pose, facing, contacts and velocities become the window's targets, so its whole L_rec
stays: the student learns to do by itself what the teacher needs the following step for.

``keydance train`` builds it when the config asks for ``train.vfac_teacher`` and passes it to
``keydance.training.loop.train``, which never imports this package.
"""

from __future__ import annotations

import numpy as np

from keydance.checkpoint import build_model, load_checkpoint_and_digest
from keydance.errors import KeydanceError
from keydance.features import compute_features, positions_from_features
from keydance.skeleton import Skeleton
from keydance.synthesis.follow import follow_factors
from keydance.synthesis.inference import land_on_keys, network_positions

#: The per-window arrays the teacher replaces on frames 1..N (the root path and the velocity
#: factors are the request; frame 0 is keyframe k1 and stays as recorded).
TARGETS = ("local", "facing", "contacts", "vel")


class FollowTeacher:
    """A frozen network plus the following step, giving control-augmented windows their targets."""

    def __init__(self, path: str, skeleton: Skeleton | None = None, device="cpu"):
        #: the file's SHA-256, kept in the run's checkpoints: a resume with another teacher
        #: behind the same path would not be exact (``keydance.training.distil.check_resumed_teacher``)
        ck, self.sha256 = load_checkpoint_and_digest(path)
        net, _, self.skeleton = build_model(ck)
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.path, self.device = path, device
        self.attach(skeleton or self.skeleton, device)

    def attach(self, skeleton: Skeleton, device) -> None:
        """Serve windows of ``skeleton`` (the training data's; refused unless it has the teacher's
        joints) on ``device``: the training loop calls this once it knows both."""
        if self.skeleton.joints != skeleton.joints:
            raise KeydanceError(f"train.vfac_teacher is a {self.skeleton.name!r} model "
                                f"({self.skeleton.num_joints} joints); the training data is "
                                f"{skeleton.name!r} ({skeleton.num_joints} joints)", self.path)
        self.net = self.net.to(device)
        self.skeleton, self.device = skeleton, device

    def motion(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        """Canonical (B, N+1, ...) windows -> the teacher's global positions (B, N+1, J, 3) cm,
        frames k1..k2: the network on each window's request, landed on its keyframes, then made to
        follow its velocity factors."""
        r = self.skeleton.root_index
        pred = network_positions(self.net, arrays, self.device)

        def key(i):
            return positions_from_features(arrays["root"][:, i].astype(np.float64),
                                           arrays["facing"][:, i].astype(np.float64),
                                           arrays["local"][:, i].astype(np.float64), r)

        pos = land_on_keys(pred, key(0), key(-1))
        return follow_factors(pos, arrays["vfac"][:, 1:], self.skeleton)

    def __call__(self, arrays: dict[str, np.ndarray], chosen: np.ndarray) -> dict[str, np.ndarray]:
        """The batch with the ``chosen`` windows' TARGETS (frames 1..N) replaced by the teacher's
        motion and every window's ``gt_weight`` 1 (all windows keep their whole L_rec; an
        ``arrival_weight`` stays, weighing the chosen windows' keyframe k2 more). The
        contacts are ``compute_features``' rule on the window alone: feet near their lowest height
        over its N+1 frames, where the recorded ones are measured over the whole clip."""
        out = dict(arrays)
        out["gt_weight"] = np.ones(len(arrays["root"]), np.float32)
        idx = np.flatnonzero(chosen)
        if not idx.size:
            return out
        pos = self.motion({k: v[idx] for k, v in arrays.items()})
        for k in TARGETS:
            out[k] = arrays[k].copy()
        for b, i in enumerate(idx):
            f = compute_features(pos[b], self.skeleton)
            facing = np.unwrap(f.facing_angle)  # canonical: unwrapped, from keyframe k1's
            out["local"][i, 1:] = f.local_positions[1:]
            out["facing"][i, 1:] = facing[1:] - facing[0] + arrays["facing"][i, 0]
            out["contacts"][i, 1:] = f.contacts[1:]
            out["vel"][i, 1:] = f.velocities[1:]
        return out
