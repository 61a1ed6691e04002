"""warpcage studio: a local web app to look at a scene, draw the target silhouette, deform, compare and export.

``warpcage studio SCENE [--project DIR]`` serves the page on 127.0.0.1 with a random token in the printed URL.
The page is a client of a JSON API (docs/STUDIO.md) that scripts can call too; all state lives in the project
folder in the files the CLI reads (:mod:`warpcage.studio.project`). Optional: ``pip install "warpcage[studio]"``
(Starlette and uvicorn). Importing this package loads nothing of the server stack: the names below load on
first use, and the core package imports none of it.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["Project", "StudioSession", "create_app", "new_token"]

_HOMES = {
    "Project": ".project",
    "StudioSession": ".session",
    "create_app": ".server",
    "new_token": ".server",
}


def __getattr__(name: str) -> Any:
    """Load a public name's module on first use (so ``warpcage.studio.cli`` stays free of Starlette)."""
    if name not in _HOMES:
        raise AttributeError(f"module 'warpcage.studio' has no attribute {name!r}")
    return getattr(importlib.import_module(_HOMES[name], __name__), name)
