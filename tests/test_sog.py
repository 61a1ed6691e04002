"""PlayCanvas SOG v2 (unbundled meta.json + WebP): the decode formulas on a generated scene, the checks, and the
real playbot capture."""

from __future__ import annotations

import json
import math
import os

import fuzz_inputs as fz
import numpy as np
import pytest
from conftest import shared_file
from PIL import Image

from warpcage import ConfinementError, SceneFormatError, load_scene


def _texels(folder, name):
    return np.asarray(Image.open(os.path.join(folder, name)).convert("RGBA")).reshape(-1, 4)


def test_decodes_by_the_documented_formulas(tmp_path):
    path = fz.sog_folder(str(tmp_path), n=20)
    meta = json.loads(open(path).read())
    splats = load_scene(path)
    assert len(splats) == 20 and splats.sh_degree == 1
    low, high = (_texels(tmp_path, f)[:20, :3].astype(float) for f in meta["means"]["files"])
    v = -1.0 + 2.0 * (low + 256 * high) / 65535
    np.testing.assert_allclose(splats.means, np.sign(v) * np.expm1(np.abs(v)), rtol=1e-6, atol=1e-6)
    scales = _texels(tmp_path, "scales.webp")[:20, :3]
    np.testing.assert_allclose(splats.log_scales, np.asarray(meta["scales"]["codebook"])[scales], atol=1e-6)
    colour = _texels(tmp_path, "sh0.webp")[:20]
    np.testing.assert_allclose(splats.sh[:, 0], np.asarray(meta["sh0"]["codebook"])[colour[:, :3]], atol=1e-6)
    np.testing.assert_allclose(splats.opacities, np.clip(colour[:, 3] / 255.0, 1e-6, 1 - 1e-6), atol=1e-6)
    quats = _texels(tmp_path, "quats.webp")[:20]
    for i in range(20):
        slot = int(quats[i, 3]) - 252
        others = (quats[i, :3] / 255.0 * 2 - 1) / math.sqrt(2)
        expected = np.insert(others, slot, math.sqrt(max(0.0, 1 - np.sum(others**2))))
        np.testing.assert_allclose(splats.quats[i], expected / np.linalg.norm(expected), atol=1e-6)
    # SH: label → palette entry (3 coefficients of 3 texels) → codebook
    label = _texels(tmp_path, "shN_labels.webp")[:20, 0].astype(int)
    centroids = _texels(tmp_path, "shN_centroids.webp")
    entry = centroids[(label[:, None] % 64) * 3 + np.arange(3)[None, :]][:, :, :3]
    np.testing.assert_allclose(splats.sh[:, 1:], np.asarray(meta["shN"]["codebook"])[entry], atol=1e-6)


def test_refuses_what_it_should(tmp_path):
    good = json.loads(open(fz.sog_folder(str(tmp_path / "base"), n=20)).read())
    cases = {
        "version": ({**good, "version": 3}, "version 3"),
        "path": ({**good, "quats": {"files": ["../base/quats.webp"]}}, "plain file names"),
        "missing": (
            {**good, "scales": {"codebook": good["scales"]["codebook"], "files": ["gone.webp"]}},
            "does not exist",
        ),
        "codebook": ({**good, "sh0": {"codebook": [0.0] * 10, "files": ["sh0.webp"]}}, "sh0.codebook"),
        "count": ({**good, "count": 10_000}, "texels"),
    }
    for name, (meta, message) in cases.items():
        folder = tmp_path / name
        path = fz.sog_folder(str(folder), n=20, meta=meta)
        with pytest.raises(SceneFormatError, match=message) as caught:
            load_scene(path)
        assert str(folder) in str(caught.value.path), name
    with pytest.raises(ConfinementError):
        load_scene(fz.sog_folder(str(tmp_path / "c"), n=20), confine=str(tmp_path / "base"))


def test_real_sog_capture():
    splats = load_scene(shared_file("playbot_sog/meta.json"))
    assert len(splats) == 31_000 and splats.sh_degree == 2
    splats.validate()
    np.testing.assert_allclose(np.linalg.norm(splats.quats.astype(np.float64), axis=1), 1.0, atol=1e-5)
    assert np.ptp(splats.means, axis=0).max() < 5.0 and 0.3 < np.median(splats.opacities) < 1.0
