from keydance.model.config import ABLATIONS, ModelConfig, RunConfig, build_config, preset
from keydance.model.network import KeydanceNet


def use_reference_step(on: bool = True) -> None:
    """Train and run with the plain reference implementation of the step (per-frame slicing,
    attention written out) instead of the fast one; the numbers are the same."""
    from keydance.model.controllers import Attention

    KeydanceNet.unbind_steps = Attention.fused = not on


__all__ = ["use_reference_step", "ABLATIONS", "ModelConfig", "RunConfig", "build_config", "preset", "KeydanceNet"]
