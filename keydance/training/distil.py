"""What training knows of a teacher for the control-augmented windows (``train.vfac_teacher``):
an object passed in to ``keydance.training.loop.train`` (``keydance.synthesis.teacher.FollowTeacher``,
which ``keydance train`` builds), never imported here, so training does not import synthesis.
The teacher gives the windows that control augmentation asks for other velocity factors pose
targets that meet the request, so they keep their whole L_rec."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from keydance.errors import KeydanceError
from keydance.skeleton import Skeleton


class Teacher(Protocol):
    path: str  # the checkpoint it was built from (``train.vfac_teacher``)
    sha256: str  # that file's SHA-256, kept in the run's checkpoints

    def attach(self, skeleton: Skeleton, device) -> None:
        """Serve windows of the training data's ``skeleton`` on ``device`` (or refuse them)."""

    def __call__(self, arrays: dict[str, np.ndarray], chosen: np.ndarray) -> dict[str, np.ndarray]:
        """The batch with the ``chosen`` windows' targets replaced and every ``gt_weight`` 1."""


def check_teacher(cfg, teacher: Teacher | None) -> None:
    """A teacher is passed exactly when the config asks for one, and it is that file."""
    path = getattr(cfg.train, "vfac_teacher", "")
    if path and teacher is None:
        raise KeydanceError("train.vfac_teacher is set but no teacher was passed to train() (keydance train "
                            "builds one: keydance.synthesis.teacher.FollowTeacher)", path)
    if teacher is not None and str(teacher.path) != str(path):
        raise KeydanceError(f"the teacher passed to train() is {teacher.path}, but train.vfac_teacher is "
                            f"{path or 'not set'}", getattr(cfg, "source", None))


def check_resumed_teacher(ck: dict, teacher: Teacher | None) -> None:
    """Refuse to resume a run whose teacher file is not the one it was trained with (a run saved
    before checkpoints kept the teacher's SHA-256 is not checked)."""
    kept = ck.get("teacher_sha256")
    if teacher is not None and kept and kept != teacher.sha256:
        raise KeydanceError("--resume: train.vfac_teacher is not the file this run was trained with (its SHA-256 "
                            f"differs: {teacher.sha256[:12]} against the run's {kept[:12]}), so the resume would "
                            "not be exact; put the original back at this path to resume", teacher.path)
