"""``torch.compile`` of the parts of the recurrent step that run once per frame.

The frame loop itself (with its random draws for scheduled sampling) stays in Python; what is
compiled is each per-frame module's own forward: the state and velocity encoders, the two
controllers' decoders, the LSTM cells and the root and state decoders. Their shapes are the
same at every frame of a run, so each compiles once (about two minutes on a 2-core CPU) and the
fused kernels replace many small ones. Compiled methods are set on the instances, so the
state dict, and with it the checkpoint format, is unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

PER_FRAME = ("state_encoder", "velocity_encoder", "lstm1", "lstm2", "root_decoder", "state_decoder")


def compile_per_frame(net: nn.Module) -> nn.Module:
    """Compile ``net``'s per-frame modules in place (KeydanceNet); returns ``net``."""
    # Modules of one class share their forward's code, and dynamo keeps one cache per code
    # object: with its default of 8 entries the later modules would silently stay eager.
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    for name in PER_FRAME:
        module = getattr(net, name, None)
        if module is not None:
            module.forward = torch.compile(module.forward, dynamic=False)
    for name in ("trajectory_controller", "velocity_factor_controller"):
        controller = getattr(net, name, None)
        if controller is not None:
            controller.decode = torch.compile(controller.decode, dynamic=False)
    return net
