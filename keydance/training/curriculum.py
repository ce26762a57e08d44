"""The training recipe's schedules by epoch and step: transition lengths (the paper's
curriculum), learning rate (warm-up, constant or cosine) and the scheduled-sampling probability."""

from __future__ import annotations

import math

from keydance.errors import KeydanceError


class Curriculum:
    """min_len and max_len start at 5; max_len +1 per epoch, min_len +4 every 5 epochs."""

    def __init__(self, cfg):
        if cfg.lr_schedule not in ("constant", "cosine"):
            raise KeydanceError(f"train.lr_schedule must be constant or cosine, not {cfg.lr_schedule!r}")
        self.cfg = cfg

    def lengths(self, epoch: int) -> tuple[int, int]:
        c = self.cfg
        if c.steps:  # a step budget: the lengths stay at the curriculum's last ones
            epoch = min(epoch, (c.max_len_stop - c.max_len_start) // max(c.max_len_growth, 1))
        max_len = c.max_len_start + c.max_len_growth * epoch
        min_len = min(c.min_len_start + c.min_len_growth * (epoch // c.min_len_every), max_len)
        return min_len, max_len

    def done(self, epoch: int, step: int = 0) -> bool:
        if self.cfg.steps:
            return step >= self.cfg.steps
        return self.lengths(epoch)[1] > self.cfg.max_len_stop

    def lr(self, step: int) -> float:
        """Learning rate of step ``step`` (0-based): warm-up, then constant, or constant until
        ``decay_start`` and a cosine down to ``lr * lr_final`` at ``steps``."""
        c = self.cfg
        if c.warmup_steps and step < c.warmup_steps:
            return c.lr * (step + 1) / c.warmup_steps
        start = max(c.warmup_steps, c.decay_start)
        if c.lr_schedule == "constant" or not c.steps or step < start:
            return c.lr
        t = min(1.0, (step - start) / max(c.steps - start, 1))
        return c.lr * (c.lr_final + (1 - c.lr_final) * 0.5 * (1 + math.cos(math.pi * t)))

    def beta(self, epoch: int) -> float:
        return max(self.cfg.ss_min, self.cfg.ss_decay ** epoch)
