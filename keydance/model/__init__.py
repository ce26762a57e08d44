from keydance.model.config import ABLATIONS, ModelConfig, RunConfig, build_config, preset
from keydance.model.network import KeydanceNet

__all__ = ["ABLATIONS", "ModelConfig", "RunConfig", "build_config", "preset", "KeydanceNet"]
