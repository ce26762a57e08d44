"""``torch.compile`` of the recurrent step that runs once per frame.

The frame loop itself stays in Python, with its random draws for scheduled sampling and the
mixing of the controls produced so far into each step's windows; what is compiled is the
whole step between those: ``KeydanceNet._frame`` (state and velocity encoders, the two
controllers' decoders, both LSTM cells, both decoders and the frame they give) and
``KeydanceNet._advance`` (its global positions and velocity factors). Every input of the step is a
contiguous (B, ...) tensor whose shape and strides do not depend on the transition length, so
each compiles once per run (forward and backward; about a minute on a 2-core CPU, seconds with
inductor's cache warm) and a new curriculum length or a resumed run does not recompile.
Validation and inference run the same step eagerly. The compiled functions are set on the
instance, so the state dict, and with it the checkpoint format, is unchanged.

Measured (2-core x86_64, torch 2.13 CPU, one thread, ``cpu`` preset, batch 32, N = 60):
1.44 s a training step eager, 1.12 to 1.13 s compiled (forward 0.53 -> 0.46 s, backward
0.90 -> 0.65 s). Compiling the per-frame modules one by one, as this module did before, gained
3%: the time was in the glue between the small modules, which only the whole step fuses.
"""

from __future__ import annotations

from torch import nn


def compile_per_frame(net: nn.Module) -> nn.Module:
    """Compile ``net``'s frame step in place (a KeydanceNet; other families train eagerly); returns ``net``."""
    if hasattr(net, "compile_frame"):
        net.compile_frame()
    return net
