"""Niantic SPZ: versions 2, 3 (gzip) and 4 (zstd streams) against the splats that were quantised, the RUB axes,
the errors, and the biker capture against its SuperSplat compressed PLY twin."""

from __future__ import annotations

import struct
import warnings

import fuzz_inputs as fz
import numpy as np
import pytest
from conftest import shared_file

from warpcage import SceneFormatError, load_scene
from warpcage.sh import sh_basis


def _source(rng, n, degree):
    return dict(
        means=rng.uniform(-3, 3, (n, 3)),
        quats=rng.normal(size=(n, 4)),
        log_scales=rng.uniform(-7, -1, (n, 3)),
        alpha=rng.uniform(0.02, 0.98, n),
        sh=np.clip(rng.normal(0, 0.3, (n, (degree + 1) ** 2, 3)), -0.95, 0.95),  # inside SPZ's ±1 byte range
    )


@pytest.mark.parametrize("version, degree", [(2, 0), (3, 2), (4, 3), (4, 0)])
def test_decodes_what_was_quantised(tmp_path, rng, version, degree):
    n = 200
    source = _source(rng, n, degree)
    path = tmp_path / "s.spz"
    path.write_bytes(fz.spz_bytes(**source, version=version))
    splats = load_scene(path)
    assert len(splats) == n and splats.sh_degree == degree
    np.testing.assert_allclose(splats.means, source["means"], atol=0.5 / 4096 + 1e-6)
    np.testing.assert_allclose(splats.log_scales, source["log_scales"], atol=0.5 / 16 + 1e-6)
    np.testing.assert_allclose(splats.opacities, source["alpha"], atol=0.5 / 255 + 1e-6)
    q = source["quats"] / np.linalg.norm(source["quats"], axis=1, keepdims=True)
    assert np.abs(np.sum(q * splats.quats, axis=1)).min() > (0.9995 if version >= 3 else 0.99)
    np.testing.assert_allclose(splats.sh[:, 0], source["sh"][:, 0], atol=0.5 / (0.15 * 255) + 1e-6)
    if degree:
        # the view-dependent colour, not the raw coefficients, is what the half turn must keep
        directions = rng.normal(size=(50, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        basis = sh_basis(directions, degree)  # (50, K)
        expected = np.einsum("dk,nkc->ndc", basis[:, 1:], source["sh"][:, 1:])
        actual = np.einsum("dk,nkc->ndc", basis[:, 1:], splats.sh[:, 1:])
        assert np.abs(actual - expected).max() < 0.03


def test_rub_axes_become_the_inria_frame(tmp_path, rng):
    """SPZ stores (x, y, z) of RUB; warpcage's frame is (x, −y, −z) of it: a point written at +y reads at +y."""
    source = _source(rng, 4, 0)
    source["means"] = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 2.0], [1.5, 0.0, 0.0], [0.2, -0.3, 0.4]])
    path = tmp_path / "axes.spz"
    path.write_bytes(fz.spz_bytes(**source, version=4))
    raw = path.read_bytes()
    np.testing.assert_allclose(load_scene(path).means, source["means"], atol=1e-3)
    assert raw[:4] == b"NGSP" and struct.unpack("<I", raw[4:8])[0] == 4


def test_errors_name_the_file_and_the_problem(tmp_path, rng):
    good = fz.spz_bytes(**_source(rng, 30, 1), version=4)
    cases = {
        "magic": (b"XXXX" + good[4:], "not an SPZ file"),
        "version": (good[:4] + struct.pack("<I", 9) + good[8:], "version 9"),
        "streams": (good[:15] + bytes([3]) + good[16:], "3 streams"),
        "truncated": (good[:-7], "past the end|corrupt"),
        "trailing": (good + b"\0" * 9, "after its last stream"),
        "gzip": (b"\x1f\x8b" + b"\0" * 30, "gzip"),
    }
    for name, (data, message) in cases.items():
        path = tmp_path / f"{name}.spz"
        path.write_bytes(data)
        with pytest.raises(SceneFormatError, match=message) as caught:
            load_scene(path)
        assert caught.value.path == str(path), name


def test_biker_spz_matches_its_compressed_ply():
    """The same capture in two formats decodes to the same splats within their quantisation."""
    spz = load_scene(shared_file("biker.spz"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ply = load_scene(shared_file("biker.compressed.ply"))
    assert len(spz) == len(ply) == 152_746
    assert np.abs(spz.means - ply.means).max() < 5e-4  # 1/4096 fixed point against 1/2047 of a chunk range
    agreement = np.abs(np.sum(spz.quats * ply.quats, axis=1))
    assert np.percentile(agreement, 1) > 0.9999
    assert np.abs(spz.opacities - ply.opacities).max() <= 1.0 / 255 + 1e-6
    assert np.percentile(np.abs(spz.sh[:, 0] - ply.sh[:, 0]), 99) < 0.02
    scale_gap = np.abs(spz.log_scales - ply.log_scales)
    assert np.mean(scale_gap < 0.04) > 0.99  # SPZ's 1/16 log steps; a few tiny splats clamp at −10


def test_write_spz_round_trip(tmp_path, rng):
    from warpcage import GaussianSplats, save_scene

    source = _source(rng, 300, 3)
    splats = GaussianSplats(
        source["means"],
        source["quats"] / np.linalg.norm(source["quats"], axis=1, keepdims=True),
        source["log_scales"],
        np.log(source["alpha"] / (1 - source["alpha"])),
        source["sh"],
    )
    path = tmp_path / "out.spz"
    save_scene(splats, path)
    back = load_scene(path)
    assert path.read_bytes()[:8] == b"NGSP\x04\x00\x00\x00" and len(back) == 300 and back.sh_degree == 3
    np.testing.assert_allclose(back.means, splats.means, atol=0.5 / 4096 + 1e-6)
    np.testing.assert_allclose(back.log_scales, splats.log_scales, atol=0.5 / 16 + 1e-6)
    np.testing.assert_allclose(back.opacities, splats.opacities, atol=0.5 / 255 + 1e-6)
    assert np.abs(np.sum(back.quats * splats.quats, axis=1)).min() > 0.9995
    np.testing.assert_allclose(back.sh[:, 0], splats.sh[:, 0], atol=0.5 / (0.15 * 255) + 1e-6)
    # what SPZ decoded, encoded again, decodes to itself
    save_scene(back, tmp_path / "again.spz")
    again = load_scene(tmp_path / "again.spz")
    np.testing.assert_allclose(again.means, back.means, atol=1e-6)
    np.testing.assert_allclose(again.sh, back.sh, atol=1e-5)
    with pytest.raises(SceneFormatError, match="fixed-point range|beyond SPZ"):
        far = GaussianSplats(splats.means * 1e4, splats.quats, splats.log_scales, splats.opacity_logits, splats.sh)
        save_scene(far, tmp_path / "far.spz")
    assert not (tmp_path / "far.spz").exists()
