"""Project errors and warnings are one printable line whatever a hostile file or path name holds."""

from __future__ import annotations

import pytest

from warpcage.errors import MAX_REASON_CHARS, OutputError, SketchError, WarpcageError, WarpcageWarning, printable
from warpcage.limits import LIMITS, check_limit, limits_overridden, set_limits


@pytest.mark.parametrize("kind", [SketchError, OutputError, WarpcageWarning])
def test_messages_are_one_printable_line(kind):
    error = kind("bad value \x1b[31mred\x1b[0m\nsecond line\u2028third", path="/tmp/a\nb\x7f.json")
    text = str(error)
    assert text.isprintable() and "\n" not in text
    assert text.startswith("/tmp/a\\nb\\x7f.json: bad value \\x1b[31mred")
    assert error.path == "/tmp/a\nb\x7f.json"  # the real path stays usable


def test_long_reasons_are_shortened_in_the_middle():
    error = WarpcageError("got [" + "32, " * 10_000 + "] at the end", path="m.json")
    assert len(error.reason) == MAX_REASON_CHARS - 1 and "…" in error.reason
    assert error.reason.startswith("got [32, ") and error.reason.endswith("] at the end")
    assert printable("ünïcode ok") == "ünïcode ok"


def test_limits_are_checked_named_and_restored():
    before = LIMITS.max_image_pixels
    with pytest.raises(WarpcageError, match=r"max_image_pixels=.* \(raise it with --limit"):
        check_limit(before + 1, "max_image_pixels", "sketch pixels", path="s.png")
    with limits_overridden(max_image_pixels=before * 4):
        check_limit(before + 1, "max_image_pixels", "sketch pixels")
    assert LIMITS.max_image_pixels == before
    for bad in ({"max_nothing": 3}, {"max_splats": 0}, {"max_splats": True}, {"max_splats": 1.5}):
        with pytest.raises(WarpcageError):
            set_limits(**bad)
    assert LIMITS.max_image_pixels == before
