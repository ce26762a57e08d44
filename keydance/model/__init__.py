"""The paper's network (``KeydanceNet``), its typed config and presets, the shared layers and
output layouts, the numpy loop, and the registry of model families.

``KeydanceNet`` is imported on first use, so that reading a config (``keydance.model.config``,
e.g. for the CLI's choices) never imports torch.
"""

from keydance.model.config import ABLATIONS, ModelConfig, RunConfig, build_config, preset


def use_reference_step(on: bool = True) -> None:
    """Train and run with the plain reference implementation of the step (per-frame slicing,
    attention written out) instead of the fast one; the numbers are the same."""
    from keydance.model.controllers import Attention
    from keydance.model.network import KeydanceNet

    KeydanceNet.unbind_steps = Attention.fused = not on


def __getattr__(name: str):
    if name == "KeydanceNet":
        from keydance.model.network import KeydanceNet

        return KeydanceNet
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ABLATIONS", "KeydanceNet", "ModelConfig", "RunConfig", "build_config", "preset", "use_reference_step"]
