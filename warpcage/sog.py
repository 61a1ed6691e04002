"""PlayCanvas SOG version 2, unbundled: a ``meta.json`` beside lossless WebP images, one texel per splat.

``meta.json``: ``{"version": 2, "count": N, "means": {"mins", "maxs", "files": [low, high]}, "scales":
{"codebook": [256], "files": [f]}, "quats": {"files": [f]}, "sh0": {"codebook": [256], "files": [f]}, "shN"?:
{"count": P, "bands": b, "codebook": [256], "files": [centroids, labels]}}``. Texel i (row-major) is splat i:

* means: 16 bits an axis (low byte in the first image, high in the second), lerped between ``mins`` and
  ``maxs`` of sign(x)·ln(|x| + 1), then mapped back by sign(v)·(e^|v| − 1);
* quats: r, g, b are three components, (byte / 255 · 2 − 1) / √2, a − 252 names the largest one (w, x, y, z
  order; positive, from the unit norm); a tag outside 252–255 is the identity;
* scales: r, g, b index the log-σ codebook; sh0: r, g, b index the f_dc codebook and a / 255 is the opacity;
* shN: the label r | g << 8 picks a palette entry of (b + 1)² − 1 coefficients; entry ℓ is texels
  (ℓ mod 64)·K … + K − 1 of row ℓ div 64 of the centroid image, whose r, g, b index the shN codebook.

The axes are the INRIA PLY's. File names must be plain names in the folder of ``meta.json`` (no paths): nothing
outside that folder is read. Sizes are checked before any image is decoded.
"""

from __future__ import annotations

import math
import os

import numpy as np

from .confine import ConfineRoot, check_confined
from .errors import SceneFormatError
from .json_io import open_input_file, read_json
from .limits import check_limit

__all__ = ["read_sog_arrays"]

_REST = {1: 3, 2: 8, 3: 15}  # SH bands → coefficients a channel beyond the DC term


def _fail(message: str, path: str) -> SceneFormatError:
    return SceneFormatError(f"this SOG meta.json {message}", path=path)


def _number_list(value, length: int, what: str, path: str) -> np.ndarray:
    ok = isinstance(value, list) and len(value) == length
    ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    array = np.asarray(value if ok else [], dtype=np.float64)
    if not ok or not np.all(np.isfinite(array)):
        raise _fail(f"needs {what} as {length} finite numbers", path)
    return array


def _image(folder: str, name, count: int, path: str, confine: ConfineRoot, *, width: int | None = None) -> np.ndarray:
    """The RGBA bytes (H·W, 4) of image ``name`` beside meta.json, with at least ``count`` texels."""
    from PIL import Image

    if not isinstance(name, str) or not name or os.path.basename(name) != name or name in (".", ".."):
        raise _fail(f"names an image {name!r}: only plain file names in its own folder are read", path)
    image_path = os.path.join(folder, name)
    check_confined(image_path, confine, what="SOG image")
    with open_input_file(image_path, what="SOG image", error=SceneFormatError) as handle:
        try:
            with Image.open(handle) as image:
                if image.format != "WEBP":
                    raise _fail(f"names {name}, which is not a WebP image", path)
                w, h = image.size
                check_limit(w * h, "max_image_pixels", "pixels of a SOG image", path=image_path)
                if w * h < count or (width is not None and w != width):
                    expected = f"{width} wide" if width is not None else f"at least {count} texels"
                    raise _fail(f"names {name}, {w}×{h}: expected {expected}", path)
                rgba = np.asarray(image.convert("RGBA"), dtype=np.uint8)
        except (OSError, ValueError, Image.DecompressionBombError) as error:
            raise SceneFormatError(f"cannot decode the SOG image ({error})", path=image_path) from None
    return rgba.reshape(-1, 4)


def read_sog_arrays(path: str | os.PathLike, *, confine: ConfineRoot = None) -> dict[str, np.ndarray]:
    """Decode an unbundled SOG v2 scene (its ``meta.json``) into raw 3DGS arrays (``means``, ``quats`` wxyz,
    ``log_scales``, ``opacity_logits``, ``sh``; float64) for :mod:`warpcage.scene_io`'s reading rules.

    Raises:
        SceneFormatError: not a SOG v2 meta.json, missing or malformed fields or images.
        ConfinementError: meta.json or an image outside ``confine``. LimitError: sizes above the limits.
    """
    path = os.fspath(path)
    meta = read_json(path, what="SOG meta.json", error=SceneFormatError)
    if not isinstance(meta, dict) or "means" not in meta or "sh0" not in meta:
        raise SceneFormatError("not a SOG meta.json (no means / sh0 entries)", path=path)
    if meta.get("version") != 2:
        raise _fail(f"is version {meta.get('version')!r}; warpcage reads SOG version 2", path)
    n = meta.get("count")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise _fail(f'needs "count", a positive integer (got {n!r})', path)
    check_limit(n, "max_splats", "splats (SOG count)", path=path)
    entries = {}
    for key, needs_codebook, files in (("means", False, 2), ("scales", True, 1), ("quats", False, 1), ("sh0", True, 1)):
        entry = meta.get(key)
        if not isinstance(entry, dict) or not isinstance(entry.get("files"), list) or len(entry["files"]) != files:
            raise _fail(f'needs "{key}" with {files} file name(s)', path)
        if needs_codebook:
            entry = {**entry, "codebook": _number_list(entry.get("codebook"), 256, f"{key}.codebook", path)}
        entries[key] = entry
    mins = _number_list(entries["means"].get("mins"), 3, "means.mins", path)
    maxs = _number_list(entries["means"].get("maxs"), 3, "means.maxs", path)
    folder = os.path.dirname(os.path.abspath(path))
    load = lambda name, **kw: _image(folder, name, n, path, confine, **kw)[:n]  # noqa: E731

    low, high = (load(name).astype(np.float64) for name in entries["means"]["files"])
    t = (low[:, :3] + 256.0 * high[:, :3]) / 65535.0
    with np.errstate(over="ignore", invalid="ignore"):  # huge ranges give ±inf: dropped by the reading rules
        v = mins + (maxs - mins) * t
        means = np.sign(v) * np.expm1(np.abs(v))

    q = load(entries["quats"]["files"][0])
    tag = q[:, 3].astype(np.int64) - 252
    others = (q[:, :3].astype(np.float64) / 255.0 * 2.0 - 1.0) / math.sqrt(2.0)
    quats = np.zeros((n, 4))
    quats[:, 0] = 1.0  # a tag outside 252–255: the identity
    for slot in range(4):
        rows = tag == slot
        columns = [c for c in range(4) if c != slot]
        quats[np.ix_(rows, columns)] = others[rows]
        quats[rows, slot] = np.sqrt(np.maximum(0.0, 1.0 - np.sum(others[rows] ** 2, axis=1)))

    scales = load(entries["scales"]["files"][0])
    log_scales = entries["scales"]["codebook"][scales[:, :3]]
    colour = load(entries["sh0"]["files"][0])
    f_dc = entries["sh0"]["codebook"][colour[:, :3]]
    alpha = np.clip(colour[:, 3].astype(np.float64) / 255.0, 1e-6, 1.0 - 1e-6)
    opacity_logits = np.log(alpha / (1.0 - alpha))

    rest_per_channel = 0
    sh_n = meta.get("shN")
    if sh_n is not None:
        bands = sh_n.get("bands") if isinstance(sh_n, dict) else None
        if (
            not (isinstance(bands, int) and bands in _REST)
            or not isinstance(sh_n.get("files"), list)
            or len(sh_n["files"]) != 2
        ):
            raise _fail('needs "shN" with "bands" 1–3 and 2 file names', path)
        palette = sh_n.get("count")
        if isinstance(palette, bool) or not isinstance(palette, int) or not 1 <= palette <= 1 << 16:
            raise _fail(f'needs "shN.count" in 1..65536 (got {palette!r})', path)
        codebook = _number_list(sh_n.get("codebook"), 256, "shN.codebook", path)
        rest_per_channel = _REST[bands]
        width = 64 * rest_per_channel
        centroids = _image(folder, sh_n["files"][0], -(-palette // 64) * width, path, confine, width=width)
        labels = load(sh_n["files"][1])
        label = labels[:, 0].astype(np.int64) | (labels[:, 1].astype(np.int64) << 8)
        valid = label < palette
        texel = (label // 64) * width + (label % 64) * rest_per_channel
        index = np.where(valid, texel, 0)[:, None] + np.arange(rest_per_channel)[None, :]
        rest = codebook[centroids[index][:, :, :3]]  # (N, K, 3): coefficient j, channel c
        rest[~valid] = 0.0
    sh = np.zeros((n, 1 + rest_per_channel, 3))
    sh[:, 0] = f_dc
    if rest_per_channel:
        sh[:, 1:] = rest
    # float64; the reading rules take them to float32 (values beyond it become ±inf and are dropped)
    return {"means": means, "quats": quats, "log_scales": log_scales, "opacity_logits": opacity_logits, "sh": sh}
