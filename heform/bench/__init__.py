"""Benchmarks behind ``heform bench KIND``: one module per kind, found by discovery.

A kind is a module of this package that defines ``NAME``, ``HELP``, ``add_arguments(parser)``
and ``run(args) -> int`` (heavy imports inside ``run``). Adding a module is all it takes to add
a kind; :data:`ORDER` only fixes where the known ones appear in ``--help``.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType
from typing import Final

#: kinds listed first, in this order; any other discovered kind follows alphabetically
ORDER: Final = ("crypto", "step", "scale")
_REQUIRED: Final = ("NAME", "HELP", "add_arguments", "run")


def kinds() -> dict[str, ModuleType]:
    """Every bench kind of this package, keyed by its NAME."""
    found: dict[str, ModuleType] = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        if all(hasattr(module, attr) for attr in _REQUIRED):
            found[str(module.NAME)] = module
    rank = {name: i for i, name in enumerate(ORDER)}
    return dict(sorted(found.items(), key=lambda kv: (rank.get(kv[0], len(ORDER)), kv[0])))
