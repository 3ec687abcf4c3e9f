"""The plant registry: name → class."""

from __future__ import annotations

from typing import Any

from .base import Plant

PLANTS: dict[str, type[Plant]] = {}


def register_plant(cls: type[Plant]) -> type[Plant]:
    """Class decorator: add ``cls`` to :data:`PLANTS` under ``cls.name``."""
    if cls.name in PLANTS and PLANTS[cls.name] is not cls:
        raise ValueError(f"a plant named {cls.name!r} is already registered")
    PLANTS[cls.name] = cls
    return cls


def make_plant(name: str, **kwargs: Any) -> Plant:
    """Instantiate a registered plant by name."""
    try:
        cls = PLANTS[name]
    except KeyError:
        raise ValueError(f"unknown plant {name!r}; registered: {sorted(PLANTS)}") from None
    return cls(**kwargs)
