"""The one place warpcage reads Warp's active ``wp.Tape`` (to attach hand-written adjoints with
``Tape.record_func``).

Warp 1.19 keeps the tape entered by ``with wp.Tape():`` on its runtime object (``warp/_src/context.py``) and has
no public accessor for it.
"""

from __future__ import annotations

import warp as wp

__all__ = ["active_tape"]


def active_tape() -> wp.Tape | None:
    """The ``wp.Tape`` currently recording, or None outside any ``with wp.Tape():`` block."""
    context = getattr(getattr(wp, "_src", None), "context", None)
    return getattr(getattr(context, "runtime", None), "tape", None)
