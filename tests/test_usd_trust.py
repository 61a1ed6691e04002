"""USD inputs under issue 10 ("Trust"): confinement, captured diagnostics, typed reads, bounded sizes, crashes.

Each test asserts a property that would fail if the protection were missing: files outside the confined folder
are watched with inotify (any open by any library) and a Python audit hook, stderr is captured at the file
descriptor level, limits are lowered with ``limits_overridden`` so small files exceed them.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import subprocess
import sys
import threading
import warnings
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pxr import Sdf, Tf, Usd, UsdUtils

from warpcage import Cage, Camera, GaussianSplats, load_scene
from warpcage.errors import ConfinementError, LimitError, SceneFormatError, WarpcageError, WarpcageWarning
from warpcage.formats import format_for
from warpcage.limits import limits_overridden
from warpcage.rotation import normalize_quats_wxyz
from warpcage.usd_io import dependencies as usd_dependencies
from warpcage.usd_io import (
    open_usd_stage,
    read_usd_cage,
    read_usd_camera,
    read_usd_cameras,
    read_usd_splats,
    read_usd_time_codes,
    save_usd_stage,
    validate_usd,
    write_usd_animation,
    write_usd_splats,
)
from warpcage.usd_io.cage import _fan_triangulate
from warpcage.usd_io.dependencies import text_nesting_depth
from warpcage.usd_io.diagnostics import describe_usd_message, quiet_stderr, sanitise_text, usd_diagnostics


def random_splats(rng: np.random.Generator, n: int, degree: int = 1) -> GaussianSplats:
    return GaussianSplats(
        rng.standard_normal((n, 3)),
        normalize_quats_wxyz(rng.standard_normal((n, 4))),
        rng.uniform(-4.0, 0.0, (n, 3)),
        rng.uniform(-4.0, 4.0, n),
        rng.standard_normal((n, (degree + 1) ** 2, 3)),
    )


def cube_cage() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64) - 0.5
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return v, np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int32)


def one_line(error: BaseException) -> str:
    text = str(error)
    assert "\n" not in text and "\r" not in text, text
    assert all(ch.isprintable() for ch in text), repr(text)
    return text


# ---------------------------------------------------------------- watching files that must not be opened
_AUDIT = {"armed": False, "paths": (), "hits": []}


def _audit(event: str, args: tuple) -> None:
    if _AUDIT["armed"] and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
        path = os.path.realpath(os.fsdecode(args[0]) if isinstance(args[0], bytes) else os.fspath(args[0]))
        if any(path == p or path.startswith(p + os.sep) for p in _AUDIT["paths"]):
            _AUDIT["hits"].append(path)


sys.addaudithook(_audit)  # audit hooks cannot be removed: this one does nothing unless armed


class OpenWatch:
    """Record every open of the files in folders ``roots``: by any library through inotify (Linux), and by
    Python code through the audit hook."""

    IN_ACCESS, IN_OPEN = 0x001, 0x020

    def __init__(self, *roots: os.PathLike):
        self.roots = [os.path.realpath(r) for r in roots]
        self.events = b""
        self.fd = -1

    def __enter__(self) -> OpenWatch:  # noqa: PYI034
        if sys.platform.startswith("linux"):
            libc = ctypes.CDLL(None, use_errno=True)
            self.fd = libc.inotify_init1(os.O_NONBLOCK)
            for root in self.roots:
                for folder, _, files in os.walk(root):
                    for path in [folder] + [os.path.join(folder, f) for f in files]:
                        libc.inotify_add_watch(self.fd, os.fsencode(path), self.IN_OPEN | self.IN_ACCESS)
        _AUDIT.update(armed=True, paths=tuple(self.roots), hits=[])
        return self

    def __exit__(self, *exc) -> None:
        _AUDIT["armed"] = False
        if self.fd >= 0:
            with contextlib.suppress(BlockingIOError):
                self.events = os.read(self.fd, 1 << 16)
            os.close(self.fd)

    @property
    def opened(self) -> bool:
        return bool(self.events) or bool(_AUDIT["hits"])


# ---------------------------------------------------------------- confinement
@pytest.fixture
def tree(tmp_path, rng):
    """inside/ (the confined folder) and outside/secret.usda (a particle field that must never be opened)."""
    inside, outside = tmp_path / "inside", tmp_path / "outside"
    inside.mkdir()
    outside.mkdir()
    secret = outside / "secret.usda"
    write_usd_splats(random_splats(rng, 5), secret)
    return inside, outside, secret


ESCAPES = {
    "sublayer": "#usda 1.0\n(\n    subLayers = [@{rel}@]\n)\n",
    "reference": '#usda 1.0\ndef Xform "Ref" (\n    references = @{rel}@\n)\n{{\n}}\n',
    "payload": '#usda 1.0\ndef Xform "Ref" (\n    payload = @{rel}@\n)\n{{\n}}\n',
    "absolute": '#usda 1.0\ndef Xform "Ref" (\n    references = @{abs}@\n)\n{{\n}}\n',
    "variant": (
        '#usda 1.0\ndef Xform "Ref" (\n    variants = {{\n        string look = "a"\n    }}\n'
        '    prepend variantSets = "look"\n)\n{{\n    variantSet "look" = {{\n        "a" (\n'
        "            references = @{rel}@\n        ) {{\n        }}\n    }}\n}}\n"
    ),
    "symlink": '#usda 1.0\ndef Xform "Ref" (\n    references = @./link.usda@\n)\n{{\n}}\n',
    "symlinked folder": '#usda 1.0\ndef Xform "Ref" (\n    references = @./linked/secret.usda@\n)\n{{\n}}\n',
    "nested": "#usda 1.0\n(\n    subLayers = [@./middle.usda@]\n)\n",
}


def _escaping_stage(kind: str, inside, outside, secret) -> tuple[str, str]:
    """Write inside/stage.usda escaping the folder by ``kind``; returns (stage path, entry as written)."""
    rel = "../outside/secret.usda"
    if kind == "symlink":
        os.symlink(secret, inside / "link.usda")
    if kind == "symlinked folder":
        os.symlink(outside, inside / "linked", target_is_directory=True)
    if kind == "nested":
        (inside / "middle.usda").write_text(ESCAPES["reference"].format(rel=rel, abs=secret))
    text = ESCAPES[kind].format(rel=rel, abs=secret)
    stage = inside / "stage.usda"
    stage.write_text(text)
    entry = {"symlink": "./link.usda", "symlinked folder": "./linked/secret.usda", "absolute": str(secret)}
    return str(stage), entry.get(kind, rel)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="inotify")
def test_open_watch_sees_usd_open_a_file(tree):
    _, outside, secret = tree
    with OpenWatch(outside) as watch:
        Sdf.Layer.OpenAsAnonymous(str(secret))  # C++ opens, invisible to Python's audit hook
    assert watch.opened


@pytest.mark.parametrize("kind", list(ESCAPES))
def test_escape_is_refused_before_the_outside_file_is_opened(tree, kind):
    inside, outside, secret = tree
    stage, entry = _escaping_stage(kind, inside, outside, secret)
    with OpenWatch(outside) as watch, pytest.raises(ConfinementError) as info:
        read_usd_splats(stage, confine=inside)
    assert not watch.opened, f"{watch.events!r} {_AUDIT['hits']}"
    assert Sdf.Layer.Find(str(secret)) is None
    message = one_line(info.value)
    assert message.startswith(f"{stage}: ") and f"@{entry}@" in message and "outside the confined folder" in message
    assert str(os.path.realpath(secret)) in message
    if kind == "nested":
        assert "(in middle.usda)" in message

    # the same stage composes normally without confinement (the pipeline case): the outside splats are read
    if kind != "variant":
        assert len(read_usd_splats(stage)) == 5
    else:
        assert open_usd_stage(stage).GetPrimAtPath("/Ref/Splats").IsValid()


def test_sibling_inside_and_usdz_package_work_under_confinement(tree, rng):
    inside, outside, _ = tree
    splats = random_splats(rng, 7)
    write_usd_splats(splats, inside / "asset.usdc")
    stage = inside / "shot.usda"
    stage.write_text('#usda 1.0\ndef Xform "Shot" (\n    references = @./asset.usdc@\n)\n{\n}\n')
    with OpenWatch(outside) as watch:
        back = read_usd_splats(stage, confine=inside)
        packaged = inside / "asset.usdz"
        write_usd_splats(splats, packaged)
        from_package = read_usd_splats(packaged, confine=inside)
    assert not watch.opened
    np.testing.assert_array_equal(back.means, splats.means)
    np.testing.assert_array_equal(from_package.means, splats.means)


def test_package_reference_outside_is_refused(tree, tmp_path):
    inside, outside, secret = tree
    package = inside / "package.usdz"
    with zipfile.ZipFile(package, "w", zipfile.ZIP_STORED) as archive:  # CreateNewUsdzPackage would copy it in
        archive.writestr("main.usda", f'#usda 1.0\ndef Xform "Ref" (\n    references = @{secret}@\n)\n{{\n}}\n')
    with OpenWatch(outside) as watch, pytest.raises(ConfinementError, match="package.usdz: .*outside"):
        read_usd_splats(package, confine=inside)
    assert not watch.opened


def test_root_outside_or_linking_out_is_refused(tree):
    inside, outside, secret = tree
    os.symlink(secret, inside / "alias.usda")
    for path in (secret, inside / "alias.usda", inside / ".." / "outside" / "secret.usda"):
        with OpenWatch(outside) as watch, pytest.raises(ConfinementError, match="outside the confined folder"):
            read_usd_splats(path, confine=inside)
        assert not watch.opened
    with pytest.raises(ConfinementError, match="confinement folder does not exist"):
        read_usd_splats(secret, confine=inside / "missing")


@pytest.mark.parametrize(
    "reader",
    [
        read_usd_splats,
        read_usd_cage,
        read_usd_camera,
        read_usd_cameras,
        read_usd_time_codes,
        validate_usd,
        open_usd_stage,
    ],
)
def test_every_reader_takes_confine(tree, reader):
    inside, outside, secret = tree
    stage, _ = _escaping_stage("reference", inside, outside, secret)
    with OpenWatch(outside) as watch, pytest.raises(ConfinementError):
        reader(stage, confine=inside)
    assert not watch.opened


@pytest.mark.parametrize("entry", ["load_scene", "Cage.load", "layer_files", "validate"])
def test_core_entry_points_pass_confine_through_the_format_registry(tree, entry):
    """The core reaches these readers through ``warpcage.formats``: ``confine`` must travel with the call."""
    inside, outside, secret = tree
    stage, _ = _escaping_stage("reference", inside, outside, secret)
    call = {
        "load_scene": lambda: load_scene(stage, confine=inside),
        "Cage.load": lambda: Cage.load(stage, confine=inside),
        "layer_files": lambda: format_for(stage, needs="layer_files")(stage, confine=inside),
        "validate": lambda: format_for(stage, needs="validate")(stage, builtin=False, confine=inside),
    }[entry]
    with OpenWatch(outside) as watch, pytest.raises(ConfinementError, match="secret.usda"):
        call()
    assert not watch.opened


def test_open_stage_argument_is_checked_against_confine(tree):
    inside, outside, secret = tree
    stage_path, _ = _escaping_stage("reference", inside, outside, secret)
    stage = Usd.Stage.Open(stage_path)  # the caller opened it: USD already read the outside file
    with pytest.raises(ConfinementError, match="secret.usda"):
        read_usd_splats(stage, confine=inside)
    assert len(read_usd_splats(stage)) == 5


def test_value_clips_and_expressions_outside_are_refused(tree):
    inside, outside, _ = tree
    clip = (
        '#usda 1.0\ndef Xform "Clipped" (\n    clips = {{\n        dictionary default = {{\n'
        '            asset[] assetPaths = [@{asset}@]\n            string primPath = "/Scene"\n'
        "            double2[] active = [(0, 0)]\n        }}\n    }}\n)\n{{\n}}\n"
    )
    stage = inside / "clips.usda"
    stage.write_text(clip.format(asset="../outside/secret.usda"))
    with OpenWatch(outside) as watch, pytest.raises(ConfinementError, match=r"value clip @\.\./outside"):
        open_usd_stage(stage, confine=inside)
    assert not watch.opened
    open_usd_stage(stage)  # composes without confinement

    template = inside / "template.usda"
    template.write_text(
        clip.replace("asset[] assetPaths = [@{asset}@]", 'string templateAssetPath = "{asset}"').format(
            asset="../outside/secret.#.usda"
        )
    )
    with pytest.raises(ConfinementError, match="clip template"):
        open_usd_stage(template, confine=inside)

    expression = inside / "expression.usda"
    expression.write_text(
        '#usda 1.0\n(\n    expressionVariables = {\n        string NAME = "secret"\n    }\n'
        '    subLayers = [@`"../outside/${NAME}.usda"`@]\n)\n'
    )
    with OpenWatch(outside) as watch, pytest.raises(ConfinementError, match="expression"):
        open_usd_stage(expression, confine=inside)
    assert not watch.opened
    assert open_usd_stage(expression).GetPrimAtPath("/Scene/Splats").IsValid()  # USD evaluates it unconfined


# ---------------------------------------------------------------- diagnostics never reach the terminal
def test_parse_error_is_one_sanitised_line_and_nothing_is_printed(tmp_path, capfd):
    secret = "TOPSECRET-" + "x" * 200 + "-END"
    path = tmp_path / "scene.usda"
    path.write_bytes(b'#usda 1.0\ndef Xform "A" {\n    float x = \x01\x1b[31m' + secret.encode() + b"\n}\n")
    with pytest.raises(SceneFormatError) as info:
        read_usd_splats(path)
    message = one_line(info.value)
    assert message.startswith(f"{path}: not a readable USD layer (line 3")
    assert "-END" not in message and "\x1b" not in message
    quoted = [part for i, part in enumerate(message.split("'")) if i % 2]
    assert quoted and max(len(q) for q in quoted) <= 80
    assert capfd.readouterr().err == ""

    # the unprotected call does print (so the assertion above can fail)
    with contextlib.suppress(Tf.ErrorException):
        Usd.Stage.Open(str(tmp_path / "missing_ref.usda"))
    (tmp_path / "missing_ref.usda").write_text('#usda 1.0\ndef Xform "A" (\n    references = @./gone.usda@\n)\n{\n}\n')
    Usd.Stage.Open(str(tmp_path / "missing_ref.usda"))
    assert "gone.usda" in capfd.readouterr().err


def test_usd_warnings_become_one_line_warpcage_warnings(tmp_path, rng, capfd):
    write_usd_splats(random_splats(rng, 3), tmp_path / "asset.usda")
    path = tmp_path / "shot.usda"
    path.write_text(
        '#usda 1.0\ndef Xform "A" (\n    references = @./asset.usda@\n)\n{\n}\n'
        'def Xform "B" (\n    references = @./gone.usda@\n)\n{\n}\n'
    )
    with pytest.warns(WarpcageWarning) as record:
        assert len(read_usd_splats(path)) == 3
    assert capfd.readouterr().err == ""
    lines = [str(w.message) for w in record if issubclass(w.category, WarpcageWarning)]
    assert lines and all(line.startswith(f"{path}: USD: ") and "gone.usda" in line for line in lines)
    assert all("\n" not in line for line in lines)


def test_invalid_utf8_and_garbage_are_scene_format_errors(tmp_path, capfd):
    cases = {
        "utf8.usda": b'#usda 1.0\ndef Xform "A\xff\xfe" {\n}\n',
        "garbage.usdc": b"PXR-USDC" + bytes(range(256)),
        "empty.usda": b"",
        "zip.usdz": b"PK\x03\x04" + b"\0" * 40,
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(SceneFormatError) as info:
            read_usd_splats(tmp_path / name)
        assert one_line(info.value).startswith(str(tmp_path / name))
    assert capfd.readouterr().err == ""


def test_quiet_stderr_restores_everything_and_replays_warnings(capfd):
    stream = sys.stderr
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        with quiet_stderr():
            os.write(2, b"hidden from the terminal\n")
            sys.stderr.write("hidden too\n")
            warnings.warn("held back until the end", UserWarning, stacklevel=1)
            assert not record  # held back while stderr is redirected
    assert [str(w.message) for w in record] == ["held back until the end"]
    assert sys.stderr is stream
    os.write(2, b"visible\n")
    assert capfd.readouterr().err == "visible\n"

    errors = []

    def work():
        try:
            for _ in range(20):
                with usd_diagnostics("x.usda"):
                    os.write(2, b"noise\n")
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors and sys.stderr is stream
    os.write(2, b"still visible\n")
    assert capfd.readouterr().err == "still visible\n"


def test_usd_diagnostics_turns_tf_errors_into_project_errors():
    failing = usd_diagnostics("f.usda", failure="failed")
    with pytest.raises(SceneFormatError, match=r"^f\.usda: failed \(.*boom\)$"), failing:
        Tf.RaiseRuntimeError("boom")
    with pytest.raises(SceneFormatError, match="not valid UTF-8"), usd_diagnostics("f.usda"):
        b"\xff".decode()
    with pytest.raises(ValueError, match="not mine"), usd_diagnostics("f.usda"):  # other errors are not rewritten
        raise ValueError("not mine")


def test_messages_are_sanitised():
    text = "/abs/dir/scene.usda:12:7: Expected } at 'float x = \x1b[2J" + "y" * 100 + "' in </A>\n"
    line = describe_usd_message(text, ["/abs/dir/scene.usda"])
    assert line.startswith("line 12, column 7: Expected }") and "\x1b" not in line and "/abs/dir" not in line
    assert len(line) <= 160 and max(len(q) for q in line.split("'")[1::2]) <= 40
    assert sanitise_text("a\u202eb\tc\x00", 10) == "a?b c?"
    assert len(sanitise_text("z" * 500, 50)) == 50


# ---------------------------------------------------------------- typed reads
FIELD = '#usda 1.0\ndef ParticleField3DGaussianSplat "S" {{\n{body}\n}}\n'
GOOD = {
    "positions": "point3f[] positions = [(0, 0, 0), (1, 0, 0)]",
    "orientations": "quatf[] orientations = [(1, 0, 0, 0), (1, 0, 0, 0)]",
    "scales": "float3[] scales = [(0.1, 0.1, 0.1), (0.2, 0.2, 0.2)]",
    "opacities": "float[] opacities = [0.5, 0.5]",
    "degree": "uniform int radiance:sphericalHarmonicsDegree = 0",
    "sh": "float3[] radiance:sphericalHarmonicsCoefficients = [(0, 0, 0), (1, 1, 1)]",
}
WRONG_TYPES = {
    "positions as string[]": (
        "positions",
        'string[] positions = ["a", "b"]',
        "positions: authored as string[], expected point3f[]",
    ),
    "positions as int[]": ("positions", "int[] positions = [1, 2]", "positions: authored as int[], expected point3f[]"),
    "positions as float2[]": ("positions", "float2[] positions = [(0, 0), (1, 0)]", "expected point3f[]"),
    "scales as float": ("scales", "float scales = 3", "scales: authored as float, expected float3[]"),
    "orientations as float3[]": ("orientations", "float3[] orientations = [(1, 0, 0), (1, 0, 0)]", "expected quatf[]"),
    "opacities as double3[]": ("opacities", "double3[] opacities = [(1, 2, 3), (1, 2, 3)]", "expected float[]"),
    "sh as float2[]": (
        "sh",
        "float2[] radiance:sphericalHarmonicsCoefficients = [(0, 0), (1, 1)]",
        "expected float3[]",
    ),
    "degree as string": ("degree", 'uniform string radiance:sphericalHarmonicsDegree = "zero"', "expected int"),
    "half positions as float[]": (
        "positions",
        "float[] positionsh = [1, 2]",
        "positionsh: authored as float[], expected point3h[]",
    ),
    "extra as string[]": (
        "extra",
        'custom string[] warpcage:extra:f_x = ["a", "b"]',
        "warpcage:extra:f_x: authored as string[]",
    ),
    "token positions": ("positions", 'token positions = "x"', "expected point3f[]"),
}


def _field(tmp_path, **replace: str) -> str:
    body = dict(GOOD)
    body.update(replace)
    path = tmp_path / "field.usda"
    path.write_text(FIELD.format(body="\n".join(f"    {line}" for line in body.values() if line)))
    return str(path)


@pytest.mark.parametrize("case", list(WRONG_TYPES))
@pytest.mark.parametrize("strict", [True, False])
def test_wrongly_typed_attributes_are_one_line_errors(tmp_path, case, strict):
    key, line, expected = WRONG_TYPES[case]
    path = _field(tmp_path, **{key: line})
    if key == "extra" and not strict:  # lenient reading skips extra properties it cannot use
        assert "f_x" not in read_usd_splats(path, strict=False).extra
        return
    with pytest.raises(SceneFormatError) as info:
        read_usd_splats(path, strict=strict)
    message = one_line(info.value)
    assert message.startswith(f"{path}: /S.") and expected in message, message
    assert any(i.code in ("WrongValueType", "AttributeTypeMismatch") for i in validate_usd(path).errors)


def test_counts_nan_and_double_precision(tmp_path):
    assert len(read_usd_splats(_field(tmp_path))) == 2
    path = _field(tmp_path, opacities="float[] opacities = [0.5]")
    with pytest.raises(SceneFormatError, match=r"/S\.opacities: has 1 entries, expected 2"):
        read_usd_splats(path)
    assert len(read_usd_splats(path, strict=False)) == 2
    with pytest.raises(SceneFormatError, match=r"/S\.positions: non-finite values"):
        read_usd_splats(_field(tmp_path, positions="point3f[] positions = [(nan, 0, 0), (1, 0, inf)]"))
    doubles = _field(
        tmp_path,
        positions="double3[] positions = [(0.25, 0, 0), (1, 0, 0)]",
        scales="double3[] scales = [(0.1, 0.1, 0.1), (0.2, 0.2, 0.2)]",
    )
    back = read_usd_splats(doubles)
    np.testing.assert_array_equal(back.means[:, 0], [0.25, 1.0])
    np.testing.assert_allclose(np.exp(back.log_scales[:, 0]), [0.1, 0.2], rtol=1e-6)


def test_particle_count_is_bounded(tmp_path, rng):
    path = tmp_path / "four.usdc"
    write_usd_splats(random_splats(rng, 4), path)
    with (
        limits_overridden(max_splats=3),
        pytest.raises(
            LimitError,
            match=r"positions: particles: 4 is above the "
            r"limit max_splats=3",
        ),
    ):
        read_usd_splats(path)
    with limits_overridden(max_splats=4):
        assert len(read_usd_splats(path)) == 4


def test_text_layer_size_is_checked_before_parsing(tmp_path, rng):
    big = tmp_path / "big.usda"
    write_usd_splats(random_splats(rng, 20), big)
    crate = tmp_path / "big.usdc"
    write_usd_splats(random_splats(rng, 20), crate)
    shot = tmp_path / "shot.usda"
    shot.write_text("#usda 1.0\n(\n    subLayers = [@./big.usda@]\n)\n")
    with limits_overridden(max_text_bytes=1000):
        for path, what in ((big, "big.usda: "), (shot, "sublayer @./big.usda@: ")):
            with pytest.raises(LimitError, match=f"{what}.*text layer bytes: .* max_text_bytes=1,000"):
                read_usd_splats(path)
        assert Sdf.Layer.Find(str(big)) is None  # refused before USD parsed it
        assert len(read_usd_splats(crate)) == 20  # binary layers are not text


def test_deep_nesting_is_refused_before_usd_parses_it(tmp_path):
    # OpenUSD's text parser overflows the stack (segfault) on this 600 KB file; without the check this test
    # process would die.
    path = tmp_path / "deep.usda"
    depth = 300_000
    path.write_text("#usda 1.0\n(\n    customLayerData = {\n" + "dictionary a = {\n" * depth + "}\n" * depth + "}\n)\n")
    with pytest.raises(LimitError, match="nesting depth .*300,002 is above the limit max_usd_nesting_depth"):
        read_usd_splats(path)
    assert text_nesting_depth(b'#usda 1.0 [[[\n( a = { b = [1, (2, 3)] } ) "((((" @[[@ /* {{{ */ // [[[\n') == 4
    assert text_nesting_depth(b"\"\"\"\n[[[\n\"\"\" '''((''' []") == 1


def test_cage_types_limits_and_triangulation(tmp_path):
    text = (
        '#usda 1.0\ndef Mesh "Cage" {{\n    uniform token purpose = "guide"\n    point3f[] points = {points}\n'
        "    int[] faceVertexCounts = {counts}\n    int[] faceVertexIndices = {indices}\n}}\n"
    )
    v, _ = cube_cage()
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    points = "[" + ", ".join(f"({x}, {y}, {z})" for x, y, z in v) + "]"
    good = {"points": points, "counts": str([4] * 6), "indices": str([i for q in quads for i in q])}
    path = tmp_path / "cage.usda"
    path.write_text(text.format(**good))
    vertices, faces = read_usd_cage(path)
    assert vertices.shape == (8, 3) and faces.shape == (12, 3)
    with limits_overridden(max_cage_vertices=7), pytest.raises(LimitError, match="points: cage vertices: 8"):
        read_usd_cage(path)
    with limits_overridden(max_cage_faces=5), pytest.raises(LimitError, match="faceVertexCounts: cage faces: 6"):
        read_usd_cage(path)
    with limits_overridden(max_cage_faces=11), pytest.raises(LimitError, match="after fan triangulation: 12"):
        read_usd_cage(path)
    for old, new, expected in (
        (
            "point3f[] points = [(",
            'string[] points = ["a"]\n    float3[] x = [(',
            "points: authored as string[], expected point3f[]",
        ),
        (
            "int[] faceVertexCounts = [4, 4, 4, 4, 4, 4]",
            "float[] faceVertexCounts = [4.5]",
            "faceVertexCounts: authored as float[], expected int[]",
        ),
        (
            "int[] faceVertexCounts = [4, 4, 4, 4, 4, 4]",
            "int[] faceVertexCounts = [4, 4]",
            "sum to len(faceVertexIndices)",
        ),
    ):
        path.write_text(text.format(**good).replace(old, new))
        with pytest.raises(SceneFormatError) as info:
            read_usd_cage(path)
        assert expected in one_line(info.value)

    counts = np.array([3, 4, 5, 3])
    indices = np.arange(counts.sum())
    expected = []
    start = 0
    for c in counts:
        expected += [(indices[start], indices[start + k], indices[start + k + 1]) for k in range(1, c - 1)]
        start += c
    np.testing.assert_array_equal(_fan_triangulate(counts, indices), np.array(expected))


def test_camera_types_and_image_limits(tmp_path):
    template = (
        '#usda 1.0\ndef Camera "Cam" {{\n    float focalLength = {focal}\n'
        "    custom uniform int warpcage:imageWidth = {width}\n"
        "    custom uniform int warpcage:imageHeight = 48\n}}\n"
    )
    path = tmp_path / "cam.usda"
    path.write_text(template.format(focal=50, width=64))
    assert read_usd_camera(path).width == 64
    path.write_text(template.format(focal='"long"', width=64).replace("float focalLength", "string focalLength"))
    with pytest.raises(SceneFormatError, match=r"/Cam\.focalLength: authored as string, expected float"):
        read_usd_camera(path)
    path.write_text(
        template.format(focal=50, width=64).replace("int warpcage:imageWidth = 64", 'string warpcage:imageWidth = "64"')
    )
    with pytest.raises(SceneFormatError, match=r"imageWidth: authored as string, expected an int"):
        read_usd_camera(path)
    path.write_text(template.format(focal=50, width=0))
    with pytest.raises(SceneFormatError, match="must be positive"):
        read_usd_camera(path)
    path.write_text(template.format(focal=50, width=100_000))
    with pytest.raises(LimitError, match="imageWidth: camera image side, pixels: 100,000"):
        read_usd_camera(path)
    path.write_text(template.format(focal=50, width=64))
    with limits_overridden(max_image_pixels=64 * 48 - 1), pytest.raises(LimitError, match="max_image_pixels"):
        read_usd_cameras(path)
    with pytest.raises(LimitError, match="argument width"):
        read_usd_camera(path, width=10**6, height=10)


def test_unicode_names_read_and_are_named_in_errors(tmp_path):
    path = tmp_path / "named.usda"
    body = "\n".join(f"    {line}" for line in GOOD.values()).replace(
        "float[] opacities = [0.5, 0.5]", "float[] opacities = [0.5]"
    )
    path.write_text(
        '#usda 1.0\ndef Xform "Sc\u00e8ne" {\n    def ParticleField3DGaussianSplat "\u661f" {\n'
        + body
        + "\n    }\n}\n",
        encoding="utf-8",
    )
    with pytest.raises(SceneFormatError) as info:
        read_usd_splats(path)
    assert "/Sc\u00e8ne/\u661f.opacities: has 1 entries" in one_line(info.value)
    assert len(read_usd_splats(path, strict=False)) == 2


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")
def test_dependency_that_is_not_a_regular_file_is_refused_without_blocking(tmp_path):
    os.mkfifo(tmp_path / "pipe.usda")  # opening it for reading would block forever
    os.mkdir(tmp_path / "folder.usda")
    for name in ("pipe.usda", "folder.usda"):
        path = tmp_path / "stage.usda"
        path.write_text(f"#usda 1.0\n(\n    subLayers = [@./{name}@]\n)\n")
        with pytest.raises(SceneFormatError, match=f"sublayer @./{name}@ is not a regular file"):
            read_usd_splats(path)
    with pytest.raises(SceneFormatError, match="is not a regular file"):
        read_usd_splats(tmp_path / "pipe.usda")


def test_time_sample_count_is_bounded(tmp_path, rng):
    frames = [random_splats(rng, 3) for _ in range(3)]
    path = tmp_path / "anim.usdc"
    write_usd_animation(path, frames=frames)
    assert len(read_usd_time_codes(path)) == 3
    with limits_overridden(max_frames=2), pytest.raises(LimitError, match="time samples: 3"):
        read_usd_time_codes(path)


# ---------------------------------------------------------------- OpenUSD crashes stay in a child process
def _crashing_crate(tmp_path) -> str:
    """A crate file that makes OpenUSD 26.11 segfault (the first section's first byte changed), if it does."""
    from warpcage.usd_io import add_usd_cage, create_usd_stage

    stage = create_usd_stage()
    add_usd_cage(stage, cube_cage(), "/Scene/Cage")
    path = tmp_path / "cage.usdc"
    save_usd_stage(stage, path)
    data = bytearray(path.read_bytes())
    data[88] = 239
    path.write_bytes(bytes(data))
    probe = subprocess.run(
        [sys.executable, "-c", "import sys\nfrom pxr import Usd\nUsd.Stage.Open(sys.argv[1])", str(path)],
        capture_output=True,
        env=dict(os.environ, TMPDIR=str(tmp_path)),
        check=False,
    )
    if probe.returncode >= 0:
        pytest.skip("this OpenUSD does not crash on the corrupted crate file")
    return str(path)


def test_crate_that_crashes_usd_is_refused_under_confinement(tmp_path):
    path = _crashing_crate(tmp_path)
    with pytest.raises(SceneFormatError, match=r"cage\.usdc: USD crashed \(signal \d+\) reading the file"):
        read_usd_cage(path, confine=tmp_path)
    assert Sdf.Layer.Find(path) is None  # never opened in this process


def test_canary_reports_crash_memory_and_lets_good_files_through(tmp_path, rng, monkeypatch):
    path = tmp_path / "good.usdc"
    splats = random_splats(rng, 6)
    write_usd_splats(splats, path)
    np.testing.assert_array_equal(read_usd_splats(path, confine=tmp_path).means, splats.means)
    monkeypatch.setattr(usd_dependencies, "_CANARY", "import os\nos.abort()")
    assert len(read_usd_splats(path, confine=tmp_path)) == 6  # unchanged since it passed: no second child
    monkeypatch.setattr(usd_dependencies, "_CANARY_PASSED", set())  # forget it: the child runs (and crashes)
    with pytest.raises(SceneFormatError, match="USD crashed"):
        read_usd_splats(path, confine=tmp_path)
    monkeypatch.setattr(usd_dependencies, "_CANARY", "import sys\nsys.exit(7)")
    with pytest.raises(SceneFormatError, match="GiB to read the file"):
        read_usd_splats(path, confine=tmp_path)
    assert len(read_usd_splats(path)) == 6  # unconfined reads do not run the canary


# ---------------------------------------------------------------- writers leave no partial output
def test_failed_usdz_write_leaves_the_old_file_and_no_temporaries(tmp_path, rng, monkeypatch):
    path = tmp_path / "scene.usdz"
    write_usd_splats(random_splats(rng, 3), path)
    before = path.read_bytes()
    monkeypatch.setattr(UsdUtils, "CreateNewUsdzPackage", lambda *args: False)
    with pytest.raises(SceneFormatError, match=r"scene\.usdz: UsdUtils\.CreateNewUsdzPackage failed"):
        write_usd_splats(random_splats(rng, 4), path)
    assert os.listdir(tmp_path) == ["scene.usdz"] and path.read_bytes() == before


# ---------------------------------------------------------------- fuzz: only project errors, nothing printed
@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    folder = tmp_path_factory.mktemp("seeds")
    rng = np.random.default_rng(7)
    splats = random_splats(rng, 6)
    frames = {}
    for ext in ("usda", "usdc"):
        camera = Camera.framing(splats.means, up=(0, 0, 1), width=32, height=24, fov_y_degrees=45)
        write_usd_splats(splats, folder / f"seed.{ext}", cage=cube_cage(), cameras={"cam": camera})
        frames[ext] = (folder / f"seed.{ext}").read_bytes()
    return frames


mutations = st.lists(
    st.tuples(st.integers(0, 10**6), st.integers(0, 255), st.sampled_from(["set", "cut", "dup"])),
    min_size=1,
    max_size=6,
)


def _mutate(data: bytes, edits) -> bytes:
    out = bytearray(data)
    for position, value, how in edits:
        i = position % max(len(out), 1)
        if how == "set" and out:
            out[i] = value
        elif how == "cut":
            del out[i : i + value]
        else:
            out[i:i] = out[i : i + value]
    return bytes(out)


def _read_everything(path: str, confine) -> None:
    for reader in (read_usd_splats, read_usd_cage, read_usd_cameras, validate_usd):
        try:
            reader(path, confine=confine)
        except WarpcageError as exc:
            one_line(exc)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=mutations)
def test_fuzz_text_layers(tmp_path, seeds, capfd, edits):
    path = tmp_path / "fuzz.usda"
    path.write_bytes(_mutate(seeds["usda"], edits))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WarpcageWarning)
        _read_everything(str(path), None)
        _read_everything(str(path), tmp_path)
    assert capfd.readouterr().err == ""


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=mutations)
def test_fuzz_crate_layers_confined(tmp_path, seeds, capfd, edits):
    path = tmp_path / "fuzz.usdc"
    path.write_bytes(_mutate(seeds["usdc"], edits))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WarpcageWarning)
        try:
            read_usd_splats(str(path), confine=tmp_path)
        except WarpcageError as exc:
            one_line(exc)
    assert capfd.readouterr().err == ""
