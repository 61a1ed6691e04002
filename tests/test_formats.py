"""The format registry: the core finds USD through ``warpcage.formats`` and never imports ``warpcage.usd_io``."""

from __future__ import annotations

import pathlib
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from warpcage import GaussianSplats, SceneFormatError, WarpcageError, formats
from warpcage.formats import FORMAT_MODULES, FileFormat, format_for, format_offers, register_format
from warpcage.rotation import normalize_quats_wxyz

ROOT = pathlib.Path(__file__).resolve().parents[1]


def random_splats(rng: np.random.Generator, n: int) -> GaussianSplats:
    return GaussianSplats(
        rng.standard_normal((n, 3)),
        normalize_quats_wxyz(rng.standard_normal((n, 4))),
        rng.uniform(-4.0, 0.0, (n, 3)),
        rng.uniform(-4.0, 4.0, n),
        rng.standard_normal((n, 4, 3)),
    )


def run_python(code: str, cwd: pathlib.Path) -> str:
    """Run ``code`` in a fresh interpreter (so ``sys.modules`` starts empty); returns its stdout."""
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, cwd=cwd, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stdout


def test_ply_and_obj_pipeline_never_loads_usd(tmp_path):
    out = run_python(
        """
        import sys
        import numpy as np
        import warpcage
        from warpcage.rotation import normalize_quats_wxyz

        rng = np.random.default_rng(0)
        splats = warpcage.GaussianSplats(
            rng.uniform(-0.3, 0.3, (8, 3)), normalize_quats_wxyz(rng.standard_normal((8, 4))),
            np.full((8, 3), -3.0), np.zeros(8), rng.standard_normal((8, 1, 3)),
        )
        warpcage.write_ply(splats, "scene.ply")
        assert len(warpcage.load_scene("scene.ply", confine=".")) == 8
        warpcage.save_scene(splats, "copy.ply")
        cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
        warpcage.Cage(cube, faces).save("cage.obj")
        assert len(warpcage.Cage.load("cage.obj", confine=".").faces) == 12
        print(sorted(m for m in sys.modules if m == "pxr" or m.startswith(("pxr.", "warpcage.usd_io"))))
        """,
        tmp_path,
    )
    assert out.strip() == "[]"


def test_load_scene_of_usda_loads_and_registers_the_usd_format(tmp_path, rng):
    from warpcage.usd_io import write_usd_splats

    splats = random_splats(rng, 6)
    write_usd_splats(splats, tmp_path / "scene.usda")
    np.save(tmp_path / "means.npy", splats.means)
    out = run_python(
        """
        import sys
        import numpy as np
        import warpcage
        from warpcage.formats import format_for

        assert "warpcage.usd_io" not in sys.modules
        splats = warpcage.load_scene("scene.usda", confine=".")
        np.testing.assert_array_equal(splats.means, np.load("means.npy"))
        assert "warpcage.usd_io" in sys.modules
        print(format_for("other.USDC", needs="read_scene").__module__)
        """,
        tmp_path,
    )
    assert out.strip() == "warpcage.usd_io"


def test_core_never_imports_usd_io():
    pattern = re.compile(r"usd_io(\.\w+)* import|import (warpcage\.)?usd_io")
    sources = sorted((ROOT / "warpcage").rglob("*.py"))
    assert sources
    offenders = [
        f"{path}:{n}"
        for path in sources
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not offenders, offenders


def test_unknown_extension_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "scene.xyz"
    with pytest.raises(SceneFormatError) as info:
        format_for(path, needs="read_scene")
    assert info.value.path == str(path)
    assert str(info.value) == f"{path}: cannot read splats from '.xyz' files; use one of .usd, .usda, .usdc, .usdz"
    assert not format_offers(path, "read_scene") and not format_offers(tmp_path / "cage.obj", "layer_files")
    with pytest.raises(SceneFormatError, match=r"cannot validate '\(no extension\)' files"):
        format_for(tmp_path / "README", needs="validate")


def test_registered_format_is_found_and_a_missing_callable_is_named(tmp_path, monkeypatch, rng):
    monkeypatch.setattr(formats, "_REGISTRY", dict(formats._REGISTRY))
    splats = random_splats(rng, 2)
    register_format(FileFormat(name="Toy", extensions=(".toy",), read_scene=lambda path, *, confine: splats))
    assert format_for(tmp_path / "A.TOY", needs="read_scene")("A.TOY", confine=None) is splats
    with pytest.raises(SceneFormatError, match=r"A\.toy: cannot write splats to '\.toy' files; use one of \.usd"):
        format_for(tmp_path / "A.toy", needs="write_scene")
    with pytest.raises(WarpcageError, match="extensions look like"):
        register_format(FileFormat(name="Bad", extensions=("toy",)))


def test_missing_pip_package_of_a_plugin_is_one_line(tmp_path, monkeypatch):
    (tmp_path / "warpcage_test_plugin.py").write_text("import absent_package_for_a_test\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(FORMAT_MODULES, ".fake", ("warpcage_test_plugin", "absent-package"))
    path = tmp_path / "scene.fake"
    with pytest.raises(SceneFormatError) as info:
        format_for(path, needs="read_scene")
    assert str(info.value) == f"{path}: .fake files need the 'absent-package' package (pip install absent-package)"
