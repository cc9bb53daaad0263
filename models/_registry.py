"""Name → constructor registry: ``@register_model`` records a builder, ``build`` calls it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch.nn as nn

_BUILDERS: dict[str, Callable[..., nn.Module]] = {}


def register_model(fn: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
    """Record ``fn`` under its function name; a name can be registered once."""
    name = fn.__name__
    if name in _BUILDERS:
        raise ValueError(f"model {name!r} is already registered")
    _BUILDERS[name] = fn
    return fn


def names() -> list[str]:
    """Every registered model name, sorted."""
    return sorted(_BUILDERS)


def build(name: str, **overrides: Any) -> nn.Module:
    """Construct model ``name`` at the paper's configuration, with keyword overrides."""
    try:
        builder = _BUILDERS[name]
    except KeyError:
        raise KeyError(f"unknown model {name!r}; available: {', '.join(names())}") from None
    return builder(**overrides)
