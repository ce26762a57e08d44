"""The one motion type every reader returns and every writer takes."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from keydance.errors import KeydanceError
from keydance.rotations import matrix_to_quat_xyzw, quat_xyzw_to_matrix
from keydance.skeleton import Skeleton


@dataclass
class Motion:
    """A clip: a joint tree and per-frame data.

    Rotation data (BVH) carries ``rotations`` (T, J, 4) local quaternions xyzw and
    ``translations`` (T, J, 3) local joint translations in cm (the OFFSETs, or the position
    channels where a joint has them); ``positions`` then comes from forward kinematics.
    Point data carries ``positions`` (T, J, 3) global cm directly and no rotations.
    """

    joints: list[str]
    parents: np.ndarray  # (J,) int, -1 for the root
    fps: float
    rotations: np.ndarray | None = None  # (T, J, 4) local, xyzw
    translations: np.ndarray | None = None  # (T, J, 3) local, cm
    offsets: np.ndarray | None = None  # (J, 3) rest offsets, cm
    channel_orders: list[str] | None = None  # per joint Euler order for BVH writing, e.g. "ZXY"
    has_position_channels: np.ndarray | None = None  # (J,) bool
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)  # joint -> (3,) offset, cm
    skeleton: Skeleton | None = None
    source: str | None = None
    _positions: np.ndarray | None = None  # (T, J, 3) global, cm

    def __post_init__(self):
        self.parents = np.asarray(self.parents, dtype=int)
        if self.rotations is None and self._positions is None:
            raise KeydanceError("a Motion needs rotations or positions", self.source)

    @classmethod
    def from_positions(cls, positions: np.ndarray, joints, parents, fps: float, **kw) -> "Motion":
        return cls(list(joints), np.asarray(parents), float(fps), _positions=np.asarray(positions, float), **kw)

    @property
    def num_frames(self) -> int:
        return (self.rotations if self.rotations is not None else self._positions).shape[0]

    @property
    def num_joints(self) -> int:
        return len(self.joints)

    @property
    def has_rotations(self) -> bool:
        return self.rotations is not None

    @property
    def positions(self) -> np.ndarray:
        """(T, J, 3) global joint positions, cm (forward kinematics for rotation data)."""
        if self._positions is None:
            self._positions, _ = forward_kinematics(self.rotations, self.translations, self.parents)
        return self._positions

    def global_rotations(self) -> np.ndarray:
        """(T, J, 3, 3) global rotation matrices."""
        if self.rotations is None:
            raise KeydanceError("this motion has no rotations", self.source)
        _, rot = forward_kinematics(self.rotations, self.translations, self.parents)
        return rot

    def select(self, names: list[str] | tuple[str, ...]) -> np.ndarray:
        """(T, len(names), 3) global positions of the named joints."""
        missing = [n for n in names if n not in self.joints]
        if missing:
            raise KeydanceError(f"motion has no joint(s) {', '.join(missing)}", self.source)
        idx = [self.joints.index(n) for n in names]
        return self.positions[:, idx]

    def slice(self, start: int, stop: int) -> "Motion":
        """Frames [start, stop)."""
        kw = {}
        if self.rotations is not None:
            kw = dict(rotations=self.rotations[start:stop], translations=self.translations[start:stop])
        pos = None if self._positions is None else self._positions[start:stop]
        return replace(self, _positions=pos, **kw)

    def drop_joints(self, names: list[str]) -> "Motion":
        """Remove joints; every remaining joint keeps its global position and rotation."""
        drop = set(names)
        if self.joints[int(np.where(self.parents < 0)[0][0])] in drop:
            raise KeydanceError("cannot remove the root joint", self.source)
        keep = [j for j, n in enumerate(self.joints) if n not in drop]
        remap = {old: new for new, old in enumerate(keep)}

        def kept_ancestor(j: int) -> int:
            p = self.parents[j]
            while p >= 0 and p not in remap:
                p = self.parents[p]
            return p

        new_parents = np.array([remap[kept_ancestor(j)] if kept_ancestor(j) >= 0 else -1 for j in keep])
        joints = [self.joints[j] for j in keep]
        if self.rotations is None:
            return Motion.from_positions(self._positions[:, keep], joints, new_parents, self.fps,
                                         skeleton=self.skeleton, source=self.source)
        direct = all(kept_ancestor(j) == self.parents[j] for j in keep)
        if direct:
            # Only leaves/subtrees went: the remaining local transforms are unchanged, exactly.
            rotations = self.rotations[:, keep]
            translations = self.translations[:, keep]
        else:
            pos = self.positions
            grot = self.global_rotations()
            rotations = np.empty((self.num_frames, len(keep), 4))
            translations = np.empty((self.num_frames, len(keep), 3))
            for new, old in enumerate(keep):
                anc = kept_ancestor(old)
                if anc < 0:
                    rotations[:, new] = self.rotations[:, old]
                    translations[:, new] = self.translations[:, old]
                    continue
                inv = np.swapaxes(grot[:, anc], -1, -2)
                rotations[:, new] = matrix_to_quat_xyzw(inv @ grot[:, old])
                translations[:, new] = np.einsum("tij,tj->ti", inv, pos[:, old] - pos[:, anc])
        moving = np.ptp(translations, axis=0).max(axis=-1) > 1e-6
        has_pos = moving if self.has_position_channels is None else (self.has_position_channels[keep] | moving)
        end_sites = {remap[j]: v for j, v in self.end_sites.items() if j in remap}
        return replace(
            self, joints=joints, parents=new_parents, rotations=rotations, translations=translations,
            offsets=translations[0].copy(),
            channel_orders=None if self.channel_orders is None else [self.channel_orders[j] for j in keep],
            has_position_channels=has_pos, end_sites=end_sites, _positions=None,
        )


def forward_kinematics(rotations: np.ndarray, translations: np.ndarray, parents: np.ndarray):
    """Local (T, J, 4) xyzw + (T, J, 3) cm -> global positions (T, J, 3) and rotations (T, J, 3, 3).

    Parents must come before children (BVH order guarantees it).
    """
    T, J = rotations.shape[:2]
    local = quat_xyzw_to_matrix(rotations)  # (T, J, 3, 3)
    grot = np.empty_like(local)
    gpos = np.empty((T, J, 3))
    for j in range(J):
        p = parents[j]
        if p < 0:
            grot[:, j] = local[:, j]
            gpos[:, j] = translations[:, j]
        else:
            if p >= j:
                raise KeydanceError("joint order has a child before its parent")
            grot[:, j] = grot[:, p] @ local[:, j]
            gpos[:, j] = gpos[:, p] + np.einsum("tij,tj->ti", grot[:, p], translations[:, j])
    return gpos, grot
