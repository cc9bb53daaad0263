"""Environment-prediction models (PyTorch only): ``models.build(name)``, ``models.names()``."""

from models._registry import build, names, register_model

__all__ = ["build", "names", "register_model"]
