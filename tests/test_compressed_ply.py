"""SuperSplat / PlayCanvas compressed PLY: decoded values against the splats that were quantised, the layout
checks, and the real captures of ../shared/data."""

from __future__ import annotations

import warnings

import fuzz_inputs as fz
import numpy as np
import pytest
from conftest import shared_file

from warpcage import SceneFormatError, load_scene, read_ply
from warpcage.splats import SH_C0


def _splats(rng, n):
    return dict(
        means=rng.normal(size=(n, 3)),
        quats=rng.normal(size=(n, 4)),
        log_scales=rng.uniform(-6.0, -2.0, (n, 3)),
        rgb=rng.uniform(0.05, 0.95, (n, 3)),
        alpha=rng.uniform(0.05, 0.95, n),
    )


@pytest.mark.parametrize("colour_ranges", [True, False])
def test_decodes_what_was_quantised(tmp_path, rng, colour_ranges):
    n = 700  # three chunks, the last one partial
    source = _splats(rng, n)
    sh_bytes = rng.integers(0, 256, (n, 24), dtype=np.uint8)
    path = tmp_path / "s.compressed.ply"
    path.write_bytes(fz.compressed_ply_bytes(**source, colour_ranges=colour_ranges, sh_bytes=sh_bytes))
    splats = read_ply(path)
    assert len(splats) == n and splats.sh_degree == 2
    for c in range(3):
        rows = slice(256 * c, min(256 * (c + 1), n))
        span = np.ptp(source["means"][rows], axis=0)
        np.testing.assert_allclose(splats.means[rows], source["means"][rows], atol=float(span.max()) / 1023 * 0.51)
        span = np.ptp(source["log_scales"][rows], axis=0)
        np.testing.assert_allclose(splats.log_scales[rows], source["log_scales"][rows], atol=float(span.max()) / 1023)
    q = source["quats"] / np.linalg.norm(source["quats"], axis=1, keepdims=True)
    agreement = np.abs(np.sum(q * splats.quats, axis=1))  # q and −q are one rotation
    assert agreement.min() > 1 - 2e-5
    colour_step = 1.0 / 255 if not colour_ranges else float(np.ptp(source["rgb"], axis=0).max()) / 255
    np.testing.assert_allclose(splats.sh[:, 0] * SH_C0 + 0.5, source["rgb"], atol=colour_step * 0.51 + 1e-6)
    np.testing.assert_allclose(splats.opacities, source["alpha"], atol=0.5 / 255 + 1e-6)
    # SH bytes: 0 → −4, 255 → +4, else ((n + 0.5) / 256 − 0.5) · 8, channel-major like INRIA f_rest
    t = np.where(sh_bytes == 0, 0.0, np.where(sh_bytes == 255, 1.0, (sh_bytes + 0.5) / 256.0))
    expected = ((t - 0.5) * 8.0).reshape(n, 3, 8).transpose(0, 2, 1)
    np.testing.assert_allclose(splats.sh[:, 1:], expected, atol=1e-6)


def test_opacity_bytes_0_and_255_read_without_infinite_logits(tmp_path, rng):
    source = _splats(rng, 10)
    source["alpha"] = np.array([0.0, 1.0] * 5)
    path = tmp_path / "edges.ply"
    path.write_bytes(fz.compressed_ply_bytes(**source))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no clamping warning
        splats = read_ply(path)
    assert np.all(np.isfinite(splats.opacity_logits))
    np.testing.assert_allclose(splats.opacities, np.clip(source["alpha"], 0.5 / 255, 1 - 0.5 / 255), atol=1e-6)


def test_other_layouts_are_refused_with_what_they_seem(tmp_path, rng):
    good = fz.compressed_ply_bytes(**_splats(rng, 300))
    cases = {
        "wrong chunk count": (good.replace(b"element chunk 2", b"element chunk 3"), "3 chunks for 300 splats"),
        "missing property": (good.replace(b"property float min_x\n", b""), "chunk properties"),
        "ascii": (good.replace(b"binary_little_endian", b"ascii"), "ASCII"),
        "vertex props": (good.replace(b"packed_scale", b"packed_sizes"), "vertex properties"),
        "truncated": (good[:-5], "truncated"),
        "trailing": (good + b"\0" * 64, "bytes follow"),
    }
    for name, (data, message) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.ply"
        path.write_bytes(data)
        with pytest.raises(SceneFormatError, match=message) as caught:
            read_ply(path)
        assert caught.value.path == str(path), name
        if name not in ("truncated", "trailing"):
            assert "SuperSplat compressed PLY" in str(caught.value) and "splat-transform" in str(caught.value)


@pytest.mark.parametrize("name, count", [("guitar.compressed.ply", 90_854), ("biker.compressed.ply", 152_746)])
def test_real_compressed_captures(name, count):
    path = shared_file(name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        splats = load_scene(path)
    assert len(splats) == count and splats.sh_degree == 0
    splats.validate()
    norms = np.linalg.norm(splats.quats.astype(np.float64), axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-5)
    assert np.all(np.isfinite(splats.means)) and 0.0 < np.median(splats.opacities) < 1.0
    assert np.ptp(splats.means, axis=0).max() < 10.0  # a tabletop object, in metres
