"""Plants, one file each, registered by name in :data:`PLANTS`.

Adding a plant: write ``rknn_torch/plants/<name>.py`` with a :class:`Plant` subclass decorated
by :func:`register_plant`, import it below, and add ``conf/plant/<name>.yaml``.
"""

from __future__ import annotations

from .base import Plant, Signal
from .cstr import CSTR
from .registry import PLANTS, make_plant, register_plant
from .three_tank import ThreeTank
from .van_de_vusse import VanDeVusse

__all__ = ["CSTR", "PLANTS", "Plant", "Signal", "ThreeTank", "VanDeVusse", "make_plant", "register_plant"]
