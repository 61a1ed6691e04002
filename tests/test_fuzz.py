"""Property-based fuzzing of every reader (issue 10, "Trust"): hostile files get one clear project error.

For each reader — scene PLY and ``.splat``, USD text, crate and package (splats, cage, camera), camera JSON,
keyframes, polyline JSON / SVG / image sketches, cage OBJ / OFF / PLY / STL, guidance manifests — hypothesis
generates files that start from a VALID file of the format (``tests/fuzz_inputs.py``) and mutate it, plus raw
random bytes. Every example must satisfy, checked by :func:`read_guarded`:

1. **Only project errors escape**: the call returns, or raises a :class:`~warpcage.errors.WarpcageError` whose
   message is one line without control characters and names the input's folder. Anything else (ValueError,
   IndexError, RecursionError, MemoryError, UnicodeDecodeError, PIL, pxr or trimesh errors, ...) fails the
   example and is re-raised with a note, so hypothesis reports each crash class separately.
2. **Bounded memory and time**: the peak Python allocation of the call (``tracemalloc``, on during the call only;
   numpy's buffers are traced) stays under :data:`MEMORY_BOUND`, and the RSS high-water mark of this process and
   of its children (which sees pxr's C++ allocations) grows by less than :data:`RSS_BOUND`. The examples run
   under reduced :data:`FUZZ_LIMITS`, so a reader that checks its sizes against ``warpcage.limits.LIMITS``
   before allocating stays far below both bounds, while one that trusts a count from the file does not. The
   address space is capped meanwhile (``RLIMIT_AS``), so a runaway allocation fails the example instead of the
   machine, and so is the wall time (:data:`TIME_BOUND`).
3. **Nothing outside the input's folder is read, nothing is changed, nothing is run**: one ``sys.addaudithook``
   (a no-op unless an example is running) records opens, directory listings, file-system changes, process and
   network events during the call. Opens must resolve (symlinks followed) inside the example's folder or in
   read-only system locations (:data:`_READ_ONLY_ROOTS`); a scratch folder the reader creates in the system
   temporary folder is its own, and the one process allowed is this interpreter (warpcage's USD crash canary).
   Sentinel files live in a sibling folder watched with Linux ``inotify``, which also sees opens by pxr's C++
   code and by child processes; they must never be opened. Path-bearing formats (keyframes, USD sublayers /
   references / payloads / clips / variants, manifests) get entries that point at the sentinels by absolute
   paths, ``..`` and symlinks, and are read with ``confine=`` the example's folder: that must be a
   ConfinementError.
4. **Quiet**: nothing is written to stdout / stderr (file descriptors 1 and 2, which catches pxr's diagnostics),
   and every warning is a one-line :class:`~warpcage.errors.WarpcageWarning` naming the input.

Deterministic tests beside the fuzzing: every seed reads cleanly under the guard, the guard fails on each kind
of violation, a valid file above one lowered limit is a LimitError naming it, FIFOs / ``/dev/zero`` / folders
as inputs fail fast, and file names with control characters keep messages on one line.

The suite is deterministic (``derandomize=True``) and sized to run in under a minute on two CPU cores; set
``WARPCAGE_FUZZ_EXAMPLES=10`` (a multiplier) for a longer local run, ``WARPCAGE_FUZZ_SAVE=DIR`` to keep each
failing input, ``WARPCAGE_FUZZ_STATS=FILE`` for per-reader timings.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import inspect
import io
import json
import os
import resource
import shutil
import signal
import site
import struct
import sys
import sysconfig
import tempfile
import time
import tracemalloc
import unicodedata
import warnings

import pytest

hypothesis = pytest.importorskip("hypothesis")
import fuzz_inputs as fz  # noqa: E402
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from warpcage.animation import load_keyframes  # noqa: E402
from warpcage.cage import Cage  # noqa: E402
from warpcage.camera import Camera  # noqa: E402
from warpcage.errors import ConfinementError, WarpcageError, WarpcageWarning  # noqa: E402
from warpcage.guidance.manifest import load_manifest  # noqa: E402
from warpcage.limits import limits_overridden  # noqa: E402
from warpcage.scene_io import load_scene  # noqa: E402
from warpcage.selection import Selection  # noqa: E402
from warpcage.sketch import load_sketch  # noqa: E402

usd_io = pytest.importorskip("warpcage.usd_io")
read_usd_splats, read_usd_cage, read_usd_camera = usd_io.read_usd_splats, usd_io.read_usd_cage, usd_io.read_usd_camera

# ============================================================================================ bounds
#: Multiplier of every test's example count (``WARPCAGE_FUZZ_EXAMPLES=10`` for a long local run).
SCALE = float(os.environ.get("WARPCAGE_FUZZ_EXAMPLES", "1"))
#: Peak traced Python allocation allowed in one read, bytes.
MEMORY_BOUND = 256 * 2**20
#: Growth of the process's RSS high-water mark allowed in one read (sees C++ allocations), bytes.
RSS_BOUND = 1024 * 2**20
#: Address space a read may add to the process before allocations fail, bytes.
ADDRESS_SPACE_HEADROOM = 4 * 2**30
#: Wall time one read may take, seconds (tiny inputs: anything near this is a denial of service).
TIME_BOUND = 20.0
#: Reduced limits the examples run under: a reader that honours them stays far below the memory bounds.
FUZZ_LIMITS = dict(
    max_splats=200_000,
    max_image_side=4096,
    max_image_pixels=1 << 20,
    max_polyline_vertices=10_000,
    max_nesting_depth=64,
    max_text_bytes=16 * 2**20,
    max_keyframes=100,
    max_frames=10_000,
    max_cage_vertices=200_000,
    max_cage_faces=400_000,
)


#: Wall times of the guarded reads by reader, appended to the file ``WARPCAGE_FUZZ_STATS`` names (if set).
STATS: dict[str, list[float]] = {}


def examples(n: int):
    """Hypothesis settings for a test of ``n`` examples (times :data:`SCALE`), deterministic.

    ``WARPCAGE_FUZZ_NO_SHRINK=1`` skips shrinking (to time the generation phase alone).
    """
    phases = [p for p in Phase if not (p is Phase.shrink and os.environ.get("WARPCAGE_FUZZ_NO_SHRINK"))]
    return settings(
        max_examples=max(1, int(n * SCALE)),
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
        print_blob=False,
        phases=phases,
    )


# ============================================================================================ audit hook
_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _read_only_roots() -> tuple[str, ...]:
    roots = {sys.prefix, sys.base_prefix, sys.exec_prefix, sys.base_exec_prefix, *site.getsitepackages(),
             site.getusersitepackages(), *sysconfig.get_paths().values(),
             "/proc", "/sys", "/dev/null", "/dev/urandom", "/dev/shm", "/usr/share",
             "/usr/lib", "/usr/lib64", "/usr/local/lib", "/lib", "/lib64", "/etc/ld.so.cache", "/etc/localtime",
             "/etc/fonts"}  # fmt: skip
    roots |= {os.path.join(_REPO, name) for name in ("warpcage", "usd_io", "kernels")}  # the package (imports)
    try:
        import warp

        if warp.config.kernel_cache_dir:
            roots.add(warp.config.kernel_cache_dir)
    except (ImportError, AttributeError):
        pass
    return tuple(sorted({os.path.realpath(r) for r in roots if r}))


#: Places a reader may read (Python's and the packages' own files, system data); nothing else outside the input.
_READ_ONLY_ROOTS = _read_only_roots()

_READ_EVENTS = {"open", "os.listdir", "os.scandir", "glob.glob", "os.chdir"}
_CHANGE_EVENTS = {
    "os.remove",
    "os.rename",
    "os.rmdir",
    "os.mkdir",
    "os.chmod",
    "os.chown",
    "os.truncate",
    "os.utime",
    "os.symlink",
    "os.link",
    "shutil.rmtree",
    "shutil.move",
    "shutil.copyfile",
    "os.chflags",
    "os.setxattr",
    "os.removexattr",
}
_FORBIDDEN_EVENTS = {
    "subprocess.Popen",
    "os.system",
    "os.exec",
    "os.posix_spawn",
    "os.spawn",
    "os.fork",
    "os.forkpty",
    "os.startfile",
    "pty.spawn",
    "socket.connect",
    "socket.getaddrinfo",
    "socket.gethostbyname",
    "urllib.Request",
    "ftplib.connect",
    "http.client.connect",
    "webbrowser.open",
    "ctypes.dlopen",
}
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND


@dataclasses.dataclass
class _AuditState:
    active: bool = False
    events: list = dataclasses.field(default_factory=list)  # (event, args, resolved path or None, writing)


_AUDIT = _AuditState()

#: Where the path and the folder descriptor it is relative to sit in an event's arguments (path, dir_fd).
_PATH_ARGS = {
    "os.remove": (0, 1),
    "os.rmdir": (0, 1),
    "os.mkdir": (0, 2),
    "os.chmod": (0, 2),
    "os.chown": (0, 3),
    "os.utime": (0, 3),
    "os.rename": (0, 2),
    "os.link": (1, 3),
    "os.symlink": (1, 2),
    "shutil.rmtree": (0, 1),
}


def _audit_hook(event: str, args: tuple) -> None:
    if _AUDIT.active and (event in _READ_EVENTS or event in _CHANGE_EVENTS or event in _FORBIDDEN_EVENTS):
        _AUDIT.events.append((event, args, *_resolve_event(event, args)))


sys.addaudithook(_audit_hook)  # one hook for the process (hooks cannot be removed): inert unless active


def _fd_path(fd) -> str | None:
    try:
        return os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return None


def _resolve_event(event: str, args: tuple) -> tuple[str | None, bool]:
    """(the absolute, symlink-resolved path an event acts on, or None when unknown; whether it changes it),
    worked out when the event happens (folder descriptors are still open then)."""
    if not args or event in _FORBIDDEN_EVENTS:
        return None, False
    at, dir_at = _PATH_ARGS.get(event, (0, None))
    value = args[at] if at < len(args) else None
    if isinstance(value, int) and event in ("os.listdir", "os.scandir", "os.truncate"):
        return _fd_path(value), event == "os.truncate"  # a folder or file by descriptor
    try:
        path = os.fsdecode(os.fspath(value))
    except TypeError:
        return None, False
    writing = event in _CHANGE_EVENTS
    if event == "open":
        mode, flags = (args + (None, None))[1:3]
        writing = bool(
            (isinstance(mode, str) and any(c in mode for c in "wax+"))
            or (isinstance(flags, int) and flags & _WRITE_FLAGS)
        )
    if not os.path.isabs(path):
        dir_fd = args[dir_at] if dir_at is not None and dir_at < len(args) else None
        base = _fd_path(dir_fd) if isinstance(dir_fd, int) and dir_fd >= 0 else os.getcwd()
        if base is None:
            return None, writing
        if event == "open" and not writing and not os.path.lexists(os.path.join(base, path)):
            return None, False  # an open relative to a folder descriptor the event does not tell, or a miss
        path = os.path.join(base, path)
    return os.path.realpath(path), writing


def _inside(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip("/") + "/")


def _audit_problems(events: list, folder: str, allowed: tuple[str, ...] = (), protected: str = "/") -> list[str]:
    """What the recorded events did wrong: opens outside ``folder`` (and the read-only system roots and
    ``allowed``), any change to the file system, processes and network. A folder the read creates itself in the
    system temporary folder, outside ``protected`` (the workspace of inputs and sentinels), is its own scratch
    space: what happens inside it is allowed."""
    temp = os.path.realpath(tempfile.gettempdir())
    scratch = [
        path
        for event, _, path, _ in events
        if event == "os.mkdir" and path and _inside(os.path.dirname(path), temp) and not _inside(path, protected)
    ]
    problems = []
    for event, args, path, writing in events:
        if event == "subprocess.Popen" and args and os.path.realpath(str(args[0])) == os.path.realpath(sys.executable):
            continue  # warpcage's own crash canary: the same interpreter, reading under the same confinement
        if event in _FORBIDDEN_EVENTS:
            problems.append(f"{event}{_short(args)}")
            continue
        if path is None or any(_inside(path, s) for s in scratch):
            continue
        if writing:
            if "/__pycache__/" in path or path == os.devnull:
                continue  # an import caching bytecode; silencing a stream
            problems.append(f"{event} for writing {path!r}")
        elif (
            not _inside(path, folder)
            and path not in allowed
            and not any(_inside(path, root) for root in _READ_ONLY_ROOTS)
        ):
            problems.append(f"{event} {path!r} outside the input folder {folder}")
    return problems


def _short(args) -> str:
    text = repr(args)
    return text if len(text) < 200 else text[:200] + "...)"


# ============================================================================================ inotify sentinel watch
class _OpenWatch:
    """Reports every open or read of a file in one folder, whoever opens it (Python or C++), via inotify."""

    IN_ACCESS, IN_OPEN = 0x1, 0x20

    def __init__(self, folder: str):
        self.fd = -1
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
            if fd >= 0 and libc.inotify_add_watch(fd, os.fsencode(folder), self.IN_OPEN | self.IN_ACCESS) >= 0:
                self.fd = fd
        except (OSError, AttributeError):
            pass

    @property
    def available(self) -> bool:
        return self.fd >= 0

    def drain(self) -> list[str]:
        """Names of the files opened or read since the last drain (empty name: the folder itself)."""
        names = []
        while self.available:
            try:
                data = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            at = 0
            while at + 16 <= len(data):
                _, _, _, length = struct.unpack_from("iIII", data, at)
                names.append(data[at + 16 : at + 16 + length].rstrip(b"\0").decode("utf-8", "replace"))
                at += 16 + length
        return names

    def close(self) -> None:
        if self.available:
            os.close(self.fd)
            self.fd = -1


# ============================================================================================ the workspace
class Workspace:
    """A temporary tree: ``inputs/exN`` (one fresh folder per example) and ``outside`` (sentinels, watched)."""

    def __init__(self):
        self.root = os.path.realpath(tempfile.mkdtemp(prefix="warpcage_fuzz_"))
        self.outside = os.path.join(self.root, "outside")
        os.makedirs(os.path.join(self.root, "inputs"))
        os.makedirs(self.outside)
        self._count = 0
        camera = fz.camera_seed()
        sentinel_layer = (
            b'#usda 1.0\n(\n    defaultPrim = "Scene"\n)\n\ndef Xform "Scene"\n{\n'
            b'    def Xform "FromOutside"\n    {\n    }\n}\n'
        )
        self.sentinels = {
            "camera": "sentinel_cam.json",
            "svg": "sentinel.svg",
            "png": "sentinel.png",
            "usda": "sentinel.usda",
            "onnx": "sentinel.onnx",
            "npz": "sentinel.npz",
            "json": "sentinel.json",
            "ply": "sentinel.ply",
        }
        contents = {
            "camera": camera,
            "svg": fz.SVG_SEED,
            "png": fz.png_seeds()[0],
            "usda": sentinel_layer,
            "onnx": b"",
            "npz": b"",
            "json": fz.polyline_seed(),
            "ply": fz.ply_seed(),
        }
        for key, name in self.sentinels.items():
            with open(os.path.join(self.outside, name), "wb") as handle:
                handle.write(contents[key])
        self.watch = _OpenWatch(self.outside)

    def sentinel(self, key: str) -> str:
        return os.path.join(self.outside, self.sentinels[key])

    @contextlib.contextmanager
    def example(self):
        """A fresh, empty input folder for one example; removed afterwards."""
        self._count += 1
        folder = os.path.join(self.root, "inputs", f"ex{self._count}")
        os.makedirs(folder)
        try:
            yield folder
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    def close(self) -> None:
        self.watch.close()
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="module")
def ws():
    """The module's workspace, with the reduced :data:`FUZZ_LIMITS` in force."""
    workspace = Workspace()
    try:
        with limits_overridden(**FUZZ_LIMITS):
            yield workspace
    finally:
        workspace.close()
        if os.environ.get("WARPCAGE_FUZZ_STATS"):
            with open(os.environ["WARPCAGE_FUZZ_STATS"], "a") as handle:
                for what, times in sorted(STATS.items(), key=lambda kv: -sum(kv[1])):
                    handle.write(f"{what}: {len(times)} reads, {sum(times):.2f} s total, max {max(times):.3f} s\n")


def write(folder: str, name: str, data: bytes) -> str:
    path = os.path.join(folder, name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as handle:
        handle.write(data)
    return path


# ============================================================================================ the guarded call
class _Timeout(BaseException):
    """Raised by the timer inside a read that runs past :data:`TIME_BOUND` (a BaseException, so ``except
    Exception`` in a reader does not swallow it)."""


def _on_alarm(signum, frame):
    raise _Timeout()


def _vm_size() -> int:
    try:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return -1


def _peak_rss() -> int:
    """This process's RSS high-water mark, bytes (``VmHWM``; ``ru_maxrss`` where /proc is missing)."""
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _reset_peak_rss() -> int:
    """Reset the RSS high-water mark to the current RSS where Linux allows it (so each example is measured on
    its own, reproducibly), and return the mark to measure growth from."""
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
    except OSError:
        pass
    return _peak_rss()


@contextlib.contextmanager
def _captured_fds():
    """Redirect file descriptors 1 and 2 (and sys.stdout / sys.stderr) into buffers; yields a function that
    returns what was written."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    sink = tempfile.TemporaryFile()
    py_out, py_err = io.StringIO(), io.StringIO()
    old_out, old_err = sys.stdout, sys.stderr
    os.dup2(sink.fileno(), 1)
    os.dup2(sink.fileno(), 2)
    sys.stdout, sys.stderr = py_out, py_err
    written = []
    try:
        yield written
    finally:
        sys.stdout, sys.stderr = old_out, old_err
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)
        sink.seek(0)
        written.append(sink.read().decode("utf-8", "replace") + py_out.getvalue() + py_err.getvalue())
        sink.close()


@dataclasses.dataclass
class Outcome:
    """What a guarded read did: its result, or the project error it raised."""

    result: object = None
    error: WarpcageError | None = None


def read_guarded(
    ws: Workspace, folder: str, call, what: str, *, time_bound: float = TIME_BOUND, allowed: tuple[str, ...] = ()
) -> Outcome:
    """Run ``call()`` (one reader on files in ``folder``) and check the four properties of the module docstring.

    Args:
        ws: The workspace (sentinel watch).
        folder: The example's input folder: the only place the read may open files in (besides system files).
        call: The read, without arguments.
        what: Names the reader in failure messages.
        time_bound: Wall time allowed, seconds.
        allowed: Further paths the read may open (the resolved target of an input the user named directly).

    Returns the outcome (result or project error); raises when a property is violated: the reader's own
    non-project exception (with a note), or an AssertionError naming the property.
    """
    ws.watch.drain()
    rss_before = _reset_peak_rss()
    child_rss_before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    vm = _vm_size()
    outcome, other, elapsed = Outcome(), None, 0.0
    with warnings.catch_warnings(record=True) as caught, _captured_fds() as written:
        warnings.simplefilter("always")
        tracing = tracemalloc.is_tracing()  # traced only during the read: generation stays fast
        if not tracing:
            tracemalloc.start(1)
        tracemalloc.reset_peak()
        start_traced = tracemalloc.get_traced_memory()[0]
        old_alarm = signal.signal(signal.SIGALRM, _on_alarm)
        if vm > 0:
            cap = vm + ADDRESS_SPACE_HEADROOM
            resource.setrlimit(resource.RLIMIT_AS, (cap if hard == resource.RLIM_INFINITY else min(cap, hard), hard))
        _AUDIT.events = []
        _AUDIT.active = True
        started = time.perf_counter()
        signal.setitimer(signal.ITIMER_REAL, time_bound)
        try:
            outcome.result = call()
        except WarpcageError as exc:
            outcome.error = exc
        except (Exception, _Timeout, RecursionError, MemoryError) as exc:  # noqa: B014 (named for the reader)
            other = exc
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            elapsed = time.perf_counter() - started
            _AUDIT.active = False
            resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
            signal.signal(signal.SIGALRM, old_alarm)
            peak = tracemalloc.get_traced_memory()[1] - start_traced
            if not tracing:
                tracemalloc.stop()
    events, _AUDIT.events = _AUDIT.events, []
    rss_growth = max(
        _peak_rss() - rss_before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024 - child_rss_before
    )
    opened_sentinels = ws.watch.drain()
    try:
        _check(
            ws,
            folder,
            what,
            outcome,
            other,
            peak,
            rss_growth,
            elapsed,
            events,
            opened_sentinels,
            written[0],
            caught,
            time_bound,
            allowed,
        )
    except BaseException as failure:
        save = os.environ.get("WARPCAGE_FUZZ_SAVE")
        if save and what != "self-test":  # keep the failing input whole; the last one saved per kind is the shrunk one
            kind = type(other if other is not None else failure).__name__
            target = os.path.join(save, "".join(c if c.isalnum() or c in "._-" else "_" for c in f"{what}-{kind}"))
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(folder, target, symlinks=True)
            with open(os.path.join(target, "FAILURE.txt"), "w") as handle:
                handle.write(f"{what}\n{type(failure).__name__}: {failure}\n")
        raise
    finally:
        STATS.setdefault(what, []).append(elapsed)
    return outcome


def _check(
    ws,
    folder,
    what,
    outcome,
    other,
    peak,
    rss_growth,
    elapsed,
    events,
    opened_sentinels,
    written,
    caught,
    time_bound,
    allowed,
):
    # 1. only project errors escape, in one line naming the input
    if isinstance(other, _Timeout):
        raise AssertionError(f"{what}: the read took more than {time_bound:g} s")
    if other is not None:
        other.add_note(f"fuzz: {what} raised {type(other).__name__}, not a WarpcageError")
        raise other
    if outcome.error is not None:
        message = str(outcome.error)
        assert "\n" not in message and "\r" not in message, f"{what}: error message is not one line: {message!r}"
        assert not _controls(message), f"{what}: error message has control characters: {message!r}"
        assert folder in message, f"{what}: error message does not name the input: {message!r}"
        reason = getattr(outcome.error, "reason", message)  # the part after "FILE: "
        assert len(reason) <= 1000, f"{what}: error message of {len(reason)} characters: {reason[:300]!r}..."
    # 2. bounded memory and time
    assert peak <= MEMORY_BOUND, (
        f"{what}: peak Python allocation {peak / 2**20:.0f} MiB (bound {MEMORY_BOUND / 2**20:.0f} MiB)"
    )
    assert rss_growth <= RSS_BOUND, (
        f"{what}: RSS high-water mark (this process or a child) grew by {rss_growth / 2**20:.0f} MiB"
    )
    assert elapsed <= time_bound, f"{what}: the read took {elapsed:.1f} s"
    # 3. nothing outside the folder read, nothing written or run
    problems = _audit_problems(events, folder, allowed, protected=ws.root)
    assert not problems, f"{what}: {'; '.join(problems[:5])}"
    assert not opened_sentinels, (
        f"{what}: opened {sorted(set(opened_sentinels))} in the sentinel folder {ws.outside} (outside the input folder)"
    )
    # 4. quiet: no terminal output, warnings are one-line WarpcageWarnings naming the input
    assert not written, f"{what}: wrote to stdout/stderr: {written[:300]!r}"
    for record in caught:
        text = str(record.message)
        assert issubclass(record.category, WarpcageWarning), (
            f"{what}: emitted {record.category.__name__} (not a WarpcageWarning): {text[:200]!r}"
        )
        assert "\n" not in text and folder in text, f"{what}: warning is not one line naming the input: {text!r}"
        assert not _controls(text), f"{what}: warning has control characters: {text!r}"


def _controls(text: str) -> list[str]:
    """The control characters (C0, DEL, C1: terminal escapes included) in ``text``."""
    return [c for c in text if unicodedata.category(c) == "Cc"]


def confined(function, folder: str):
    """``function`` with ``confine=folder`` bound when it takes a ``confine`` argument, else as it is."""
    if "confine" in inspect.signature(function).parameters:
        return lambda *a, **k: function(*a, confine=folder, **k)
    return function


def require_confine(function, name: str):
    """Fail (not skip) when a path-bearing reader has no ``confine=`` argument: issue 10 requires one."""
    if "confine" not in inspect.signature(function).parameters:
        pytest.fail(f"{name} has no confine= argument (issue 10: confine= in the API for path-bearing inputs)")


# ============================================================================================ readers
def _sketch_reader(path):
    return load_sketch(path, fz.SKETCH_W, fz.SKETCH_H)


USD_READER_FUNCTIONS = {
    "read_usd_splats": read_usd_splats,
    "read_usd_cage": read_usd_cage,
    "read_usd_camera": read_usd_camera,
    "load_scene": load_scene,
    "Cage.load": Cage.load,
}


def _usd_call(name: str, path: str, folder: str):
    """The read of ``path`` by the USD reader ``name``, confined to ``folder`` when the reader takes confine=."""
    function = USD_READER_FUNCTIONS[name]
    return lambda: confined(function, folder)(path)


def _stub_manifest_folder(folder: str, manifest_bytes: bytes, manifest_obj: object) -> None:
    write(folder, "manifest.json", manifest_bytes)
    for name in fz.manifest_graph_files(manifest_obj):
        try:
            os.fsencode(name)
        except UnicodeError:  # no such file can exist; the reader must refuse the entry by itself
            continue
        if "\x00" in name:
            continue
        target = os.path.realpath(os.path.join(folder, name))
        if _inside(target, folder) and target != folder:
            try:
                os.makedirs(os.path.dirname(target), exist_ok=True)
                if not os.path.exists(target):
                    with open(target, "wb"):
                        pass
            except OSError:
                pass


def _write_keyframe_folder(folder: str, keys_bytes: bytes | None = None) -> str:
    for name, data in fz.keyframe_seed_files().items():
        write(folder, name, data)
    if keys_bytes is not None:
        write(folder, "keys.json", keys_bytes)
    return os.path.join(folder, "keys.json")


#: Parsed seeds of the JSON formats (the structured JSON mutations start from these).
_MANIFEST_SEED = fz.manifest_seed()
_KEYS_SEED = json.loads(fz.keyframe_seed_files()["keys.json"])
_POLY_SEED = json.loads(fz.polyline_seed())


# ============================================================================================ seeds are valid
#: A valid selection file: 40 splats, three runs selected.
_SELECTION_SEED = {"format": "warpcage-selection", "version": 1, "splats": 40, "ranges": [[0, 5], [9, 20], [33, 40]]}


def _seed_cases():
    """(name, setup): ``setup(folder)`` writes the seed's files and returns the zero-argument read."""

    def reading(read, file_name, data):
        def setup(folder):
            path = write(folder, file_name, data)
            return lambda: read(path, folder)

        return setup

    def keyframes(folder):
        path = _write_keyframe_folder(folder)
        return lambda: confined(load_keyframes, folder)(path)

    def manifest(folder):
        _stub_manifest_folder(folder, json.dumps(_MANIFEST_SEED).encode(), _MANIFEST_SEED)
        return lambda: load_manifest(folder)

    scene = lambda p, f: confined(load_scene, f)(p)  # noqa: E731
    sketch = lambda p, f: _sketch_reader(p)  # noqa: E731
    cases = [
        ("ply_binary", reading(scene, "s.ply", fz.ply_seed())),
        ("ply_ascii", reading(scene, "s.ply", fz.ply_seed(binary=False))),
        ("ply_degree0", reading(scene, "s.ply", fz.ply_seed(degree=0, extra=False))),
        ("splat", reading(scene, "s.splat", fz.splat_seed())),
        ("compressed_ply", reading(scene, "s.compressed.ply", fz.compressed_ply_seed())),
        ("spz_v3", reading(scene, "s.spz", fz.spz_seed(3))),
        ("spz_v4", reading(scene, "s.spz", fz.spz_seed(4))),
        ("camera_json", reading(lambda p, f: Camera.from_json(p), "cam.json", fz.camera_seed())),
        ("keyframes", keyframes),
        ("manifest", manifest),
        ("polyline", reading(sketch, "p.json", fz.polyline_seed())),
        (
            "selection",
            reading(lambda p, f: confined(Selection.load, f)(p), "sel.json", json.dumps(_SELECTION_SEED).encode()),
        ),
        ("svg", reading(sketch, "s.svg", fz.SVG_SEED)),
    ]
    cases += [(f"image{i}", reading(sketch, "sketch.img", data)) for i, data in enumerate(fz.png_seeds())]
    cases += [
        (f"cage{ext}", reading(lambda p, f: confined(Cage.load, f)(p), "c" + ext.split("_")[0], data))
        for ext, data in fz.cage_seeds().items()
    ]
    for ext in (".usda", ".usdc", ".usdz"):
        for name, function in USD_READER_FUNCTIONS.items():
            cases.append(
                (
                    f"{name}{ext}",
                    reading(lambda p, f, function=function: confined(function, f)(p), "s" + ext, fz.usd_seed(ext)),
                )
            )
    return cases


@pytest.mark.parametrize("name,setup", _seed_cases(), ids=[c[0] for c in _seed_cases()])
def test_seeds_are_valid(ws, name, setup):
    """Every seed reads without error under the guard: the mutations start from valid files, and the guard
    itself does not flag a clean read (no false positives from the audit hook, inotify or the memory bound)."""
    with ws.example() as folder:
        outcome = read_guarded(ws, folder, setup(folder), name)
    assert outcome.error is None, f"seed {name} does not read: {outcome.error}"


def test_guard_catches_what_it_should(ws):
    """The guard fails on a non-project exception, an outside open (Python or inotify), a large allocation,
    terminal output and a foreign warning — so a green suite means something."""
    import numpy as np

    def fails(call):
        with ws.example() as folder:
            with pytest.raises((AssertionError, KeyError)):
                read_guarded(ws, folder, call, "self-test")

    def passes(call):
        with ws.example() as folder:
            read_guarded(ws, folder, call, "self-test")

    passes(lambda: shutil.rmtree(tempfile.mkdtemp()))  # a scratch folder of the read's own
    passes(lambda: open(os.__file__, "rb").close())  # the standard library is a read-only root
    fails(lambda: {}["missing"])
    fails(lambda: open(os.path.join(ws.root, "inputs", "written.txt"), "w").close())  # a write, even beside
    fails(lambda: open(ws.sentinel("json"), "rb").close())
    fails(lambda: os.system("true"))
    fails(lambda: np.ones(300 * 2**20 // 8))

    def native_allocation():  # untraced by tracemalloc, like pxr's: the RSS high-water mark sees it
        libc = ctypes.CDLL(None)
        libc.malloc.restype = ctypes.c_void_p
        size = RSS_BOUND + 128 * 2**20
        block = libc.malloc(ctypes.c_size_t(size))
        ctypes.memset(block, 1, size)
        libc.free(ctypes.c_void_p(block))

    fails(native_allocation)
    fails(lambda: print("chatty"))
    fails(lambda: os.write(2, b"native stderr\n"))
    fails(lambda: warnings.warn("foreign", RuntimeWarning, stacklevel=1))

    def raising(message):
        def call():
            raise WarpcageError(message)

        return call

    def careless(text):  # a subclass that bypasses WarpcageError's escaping of control characters
        class Careless(WarpcageError):
            def __str__(self) -> str:
                return text

        def call():
            raise Careless("x")

        return call

    fails(raising("an error that names no file"))
    with ws.example() as folder:
        with pytest.raises(AssertionError, match="one line"):
            read_guarded(ws, folder, careless(f"{folder}: two\nlines"), "self-test")
        with pytest.raises(AssertionError, match="took more than"):
            read_guarded(ws, folder, lambda: time.sleep(3), "self-test", time_bound=0.3)
    if ws.watch.available:
        fd = os.open(ws.sentinel("camera"), os.O_RDONLY)  # an open the audit hook does not see (like C++)
        os.close(fd)
        assert ws.watch.drain(), "inotify did not report an open of the sentinel"


# ============================================================================================ scenes: PLY and .splat
def _ply_strategy():
    seeds = (fz.ply_seed(), fz.ply_seed(binary=False), fz.ply_seed(degree=0, extra=False))
    return st.one_of(
        *(fz.ply_mutations(s) for s in seeds),
        st.binary(max_size=512).map(lambda b: b"ply\nformat binary_little_endian 1.0\n" + b),
        st.binary(max_size=256),
    )


@examples(200)
@given(
    data=fz.blobs(st.one_of(fz.ply_mutations(fz.compressed_ply_seed()), fz.byte_mutations(fz.compressed_ply_seed())))
)
def test_compressed_ply_reader(ws, data):
    with ws.example() as folder:
        path = write(folder, "scene.compressed.ply", data)
        read_guarded(ws, folder, lambda: load_scene(path), "load_scene(compressed .ply)")


@examples(200)
@given(
    data=fz.blobs(
        st.one_of(
            fz.byte_mutations(fz.spz_seed(3)),
            fz.byte_mutations(fz.spz_seed(4)),
            st.binary(max_size=200).map(lambda b: b"NGSP\x04\x00\x00\x00" + b),
        )
    )
)
def test_spz_reader(ws, data):
    with ws.example() as folder:
        path = write(folder, "scene.spz", data)
        read_guarded(ws, folder, lambda: load_scene(path), "load_scene(.spz)")


@examples(500)
@given(data=fz.blobs(_ply_strategy()))
def test_ply_reader(ws, data):
    with ws.example() as folder:
        path = write(folder, "scene.ply", data)
        read_guarded(ws, folder, lambda: load_scene(path), "load_scene(.ply)")


@examples(250)
@given(data=fz.blobs(fz.splat_files()))
def test_splat_reader(ws, data):
    with ws.example() as folder:
        path = write(folder, "scene.splat", data)
        read_guarded(ws, folder, lambda: load_scene(path), "load_scene(.splat)")


# ============================================================================================ USD
@examples(300)
@given(data=fz.blobs(fz.usda_mutations(fz.usd_seed(".usda"))), reader=st.sampled_from(sorted(USD_READER_FUNCTIONS)))
def test_usda_readers(ws, data, reader):
    with ws.example() as folder:
        path = write(folder, "stage.usda", data)
        read_guarded(ws, folder, _usd_call(reader, path, folder), f"{reader}(.usda)")


@examples(40)
@given(
    case=st.one_of(
        st.tuples(
            st.just(".usdc"),
            fz.blobs(
                st.one_of(
                    fz.byte_mutations(fz.usd_seed(".usdc"), max_ops=4),
                    st.binary(max_size=300).map(lambda b: b"PXR-USDC" + b),
                )
            ),
        ),
        st.tuples(st.just(".usdz"), fz.blobs(fz.byte_mutations(fz.usd_seed(".usdz"), max_ops=4))),
    ),
    reader=st.sampled_from(sorted(USD_READER_FUNCTIONS)),
)
def test_usdc_and_usdz_readers(ws, case, reader):
    ext, data = case
    with ws.example() as folder:
        path = write(folder, "stage" + ext, data)
        read_guarded(ws, folder, _usd_call(reader, path, folder), f"{reader}({ext})")


@examples(60)
@given(
    site=st.sampled_from(fz.USD_ESCAPE_SITES),
    how=st.sampled_from(fz.ESCAPES),
    reader=st.sampled_from(sorted(USD_READER_FUNCTIONS)),
)
def test_usd_confinement(ws, site, how, reader):
    """Confined to its folder, a stage whose sublayer / reference / payload / clip / variant leaves the folder
    is a ConfinementError before anything outside is opened (inotify sees pxr's own opens)."""
    require_confine(USD_READER_FUNCTIONS[reader], reader)
    with ws.example() as folder:
        path = write(folder, "stage.usda", fz.usd_with_dependency(site, folder, ws.sentinel("usda"), how))
        outcome = read_guarded(ws, folder, _usd_call(reader, path, folder), f"{reader}({site} via {how})")
    assert isinstance(outcome.error, ConfinementError), (
        f"{reader}: a {site} escaping by {how} gave {outcome.error!r} instead of a ConfinementError"
    )


def test_usd_dependencies_inside_the_folder_are_fine(ws):
    """Confinement does not break composition inside the folder: a sublayer and a reference that stay in."""
    for reader in ("read_usd_splats", "read_usd_cage"):
        require_confine(USD_READER_FUNCTIONS[reader], reader)
        with ws.example() as folder:
            write(folder, "inner/other.usda", b'#usda 1.0\n(\n    defaultPrim = "X"\n)\ndef Xform "X"\n{\n}\n')
            seed = (
                fz.usd_seed(".usda")
                .decode()
                .replace('upAxis = "Y"\n', 'upAxis = "Y"\n    subLayers = [@./inner/other.usda@]\n', 1)
            )
            seed += '\ndef Xform "Ref" (\n    prepend references = @inner/other.usda@\n)\n{\n}\n'
            path = write(folder, "stage.usda", seed.encode())
            outcome = read_guarded(ws, folder, _usd_call(reader, path, folder), reader)
        assert outcome.error is None, outcome.error


# ============================================================================================ SOG scenes
@examples(120)
@given(data=fz.blobs(fz.json_file_mutations(fz.sog_seed_meta())))
def test_sog_reader(ws, data):
    """A SOG meta.json mutated beside valid images: bounded, confined to its folder, one clear error."""
    with ws.example() as folder:
        path = fz.sog_folder(folder, n=20)
        write(folder, "meta.json", data)
        read_guarded(ws, folder, lambda: confined(load_scene, folder)(path), "load_scene(SOG meta.json)")


# ============================================================================================ selection files


@examples(200)
@given(
    data=fz.blobs(
        st.one_of(
            fz.json_file_mutations(_SELECTION_SEED),
            fz.json_mutations(_SELECTION_SEED, extra_values=fz.HOSTILE_JSON_VALUES),
        )
    )
)
def test_selection_reader(ws, data):
    with ws.example() as folder:
        path = write(folder, "sel.json", data)
        read_guarded(ws, folder, lambda: confined(Selection.load, folder)(path), "Selection.load")


# ============================================================================================ camera JSON
@examples(250)
@given(data=fz.blobs(fz.json_file_mutations(json.loads(fz.camera_seed()))))
def test_camera_json_reader(ws, data):
    with ws.example() as folder:
        path = write(folder, "camera.json", data)
        read_guarded(ws, folder, lambda: Camera.from_json(path), "Camera.from_json")


# ============================================================================================ keyframes


@examples(300)
@given(
    data=fz.blobs(
        st.one_of(
            fz.json_file_mutations(_KEYS_SEED),
            fz.json_mutations(_KEYS_SEED, extra_values=fz.HOSTILE_PATHS),
            st.builds(
                lambda key, field, value: json.dumps(
                    {
                        **_KEYS_SEED,
                        "keys": [({**k, field: value} if i == key else k) for i, k in enumerate(_KEYS_SEED["keys"])],
                    }
                ).encode(),
                st.integers(0, 2),
                st.sampled_from(("camera", "sketch", "frame", "name")),
                st.sampled_from(fz.HOSTILE_PATHS + fz.HOSTILE_JSON_VALUES),
            ),
        )
    )
)
def test_keyframes_reader(ws, data):
    with ws.example() as folder:
        path = _write_keyframe_folder(folder, data)
        read_guarded(ws, folder, lambda: confined(load_keyframes, folder)(path), "load_keyframes")


@examples(36)
@given(key=st.integers(0, 2), field=st.sampled_from(("camera", "sketch")), how=st.sampled_from(fz.ESCAPES))
def test_keyframes_confinement(ws, key, field, how):
    """Confined, a keyframe entry naming a camera or sketch outside the folder (absolute, ``..``, symlinked)
    is a ConfinementError and the outside file is never opened."""
    require_confine(load_keyframes, "load_keyframes")
    with ws.example() as folder:
        sentinel = ws.sentinel("camera" if field == "camera" else "svg")
        doc = json.loads(json.dumps(_KEYS_SEED))
        doc["keys"][key][field] = fz.escape_entry(how, folder, sentinel)
        path = _write_keyframe_folder(folder, json.dumps(doc).encode())
        outcome = read_guarded(
            ws, folder, lambda: load_keyframes(path, confine=folder), f"load_keyframes({field} via {how})"
        )
    assert isinstance(outcome.error, ConfinementError), (
        f"key {key} {field} escaping by {how} gave {outcome.error!r} instead of a ConfinementError"
    )


# ============================================================================================ sketches


@examples(250)
@given(data=fz.blobs(st.one_of(fz.json_file_mutations(_POLY_SEED), fz.big_polylines())))
def test_polyline_sketch_reader(ws, data):
    with ws.example() as folder:
        path = write(folder, "sketch.json", data)
        read_guarded(ws, folder, lambda: _sketch_reader(path), "load_sketch(.json)")


@examples(250)
@given(
    data=fz.blobs(
        st.one_of(
            fz.text_mutations(fz.SVG_SEED, words=fz.SVG_WORDS, alternatives=fz.SVG_ALTERNATIVES),
            fz.svg_hazards(),
            fz.svg_hazards(),
        )
    )
)
def test_svg_sketch_reader(ws, data):
    with ws.example() as folder:
        path = write(folder, "sketch.svg", data)
        read_guarded(ws, folder, lambda: _sketch_reader(path), "load_sketch(.svg)")


@examples(400)
@given(data=fz.blobs(fz.images()))
def test_image_sketch_reader(ws, data):
    fz.forget_ghostscript()
    with ws.example() as folder:
        path = write(folder, "sketch.png", data)
        read_guarded(ws, folder, lambda: _sketch_reader(path), "load_sketch(image)")


# ============================================================================================ cages
@examples(400)
@given(case=fz.cage_files())
def test_cage_readers(ws, case):
    ext, data = case
    with ws.example() as folder:
        path = write(folder, "cage" + ext, data)
        read_guarded(ws, folder, lambda: Cage.load(path), f"Cage.load({ext})")


@examples(12)
@given(how=st.sampled_from(fz.ESCAPES), ext=st.sampled_from((".ply", ".obj")))
def test_cage_files_name_no_outside_files(ws, how, ext):
    """A cage PLY naming a texture (``comment TextureFile``, which trimesh loads) or an OBJ naming a material
    library outside the folder does not make the cage reader open it."""
    with ws.example() as folder:
        entry = fz.escape_entry(how, folder, ws.sentinel("png"))
        seed = fz.cage_seeds()[".ply_ascii" if ext == ".ply" else ".obj"]
        if ext == ".ply":
            data = seed.replace(
                b"format ascii 1.0\n", b"format ascii 1.0\ncomment TextureFile " + entry.encode() + b"\n", 1
            )
        else:
            data = b"mtllib " + entry.encode() + b"\nusemtl m\n" + seed
        path = write(folder, "cage" + ext, data)
        read_guarded(ws, folder, lambda: Cage.load(path), f"Cage.load({ext} naming {how})")


# ============================================================================================ manifests


@examples(250)
@given(
    data=fz.blobs(
        st.one_of(
            fz.json_file_mutations(_MANIFEST_SEED), fz.json_mutations(_MANIFEST_SEED, extra_values=fz.HOSTILE_PATHS)
        )
    )
)
def test_manifest_reader(ws, data):
    with ws.example() as folder:
        try:
            obj = json.loads(data)
        except (ValueError, RecursionError):
            obj = None
        _stub_manifest_folder(folder, data, obj)
        read_guarded(ws, folder, lambda: load_manifest(folder), "load_manifest")


@examples(30)
@given(role=st.sampled_from(sorted(_MANIFEST_SEED["graphs"])), how=st.sampled_from(fz.ESCAPES))
def test_manifest_paths_stay_in_the_model_folder(ws, role, how):
    """A graph file outside the model folder (absolute, ``..``, symlinked) is an error, even when it exists."""
    with ws.example() as folder:
        doc = json.loads(json.dumps(_MANIFEST_SEED))
        doc["graphs"][role]["file"] = fz.escape_entry(how, folder, ws.sentinel("onnx"))
        data = json.dumps(doc).encode()
        _stub_manifest_folder(folder, data, doc)
        outcome = read_guarded(ws, folder, lambda: load_manifest(folder), f"load_manifest({role} via {how})")
    assert outcome.error is not None, f"graph {role} escaping by {how} was accepted"


# ============================================================================================ raw bytes everywhere
_RAW_TARGETS = {
    "scene.ply": lambda p, f: load_scene(p),
    "scene.splat": lambda p, f: load_scene(p),
    "scene.usda": lambda p, f: confined(load_scene, f)(p),
    "scene.usdc": lambda p, f: confined(load_scene, f)(p),
    "scene.usdz": lambda p, f: confined(load_scene, f)(p),
    "camera.json": lambda p, f: Camera.from_json(p),
    "keys.json": lambda p, f: confined(load_keyframes, f)(p),
    "sketch.json": lambda p, f: _sketch_reader(p),
    "sketch.svg": lambda p, f: _sketch_reader(p),
    "sketch.png": lambda p, f: _sketch_reader(p),
    "cage.obj": lambda p, f: Cage.load(p),
    "cage.off": lambda p, f: Cage.load(p),
    "cage.ply": lambda p, f: Cage.load(p),
    "cage.stl": lambda p, f: Cage.load(p),
    "manifest.json": lambda p, f: load_manifest(f),
}


@examples(300)
@given(
    name=st.sampled_from(sorted(_RAW_TARGETS)),
    data=fz.blobs(st.one_of(st.binary(max_size=300), st.text(max_size=200).map(str.encode))),
)
def test_random_bytes_for_every_reader(ws, name, data):
    with ws.example() as folder:
        path = write(folder, name, data)
        read_guarded(ws, folder, lambda: _RAW_TARGETS[name](path, folder), f"{name} of random bytes")


# ============================================================================================ special files
def _direct_readers():
    """(name, file name, read(path, folder)) for every reader that takes a file the user names directly."""
    return [
        ("load_scene(.ply)", "scene.ply", lambda p, f: confined(load_scene, f)(p)),
        ("load_scene(.splat)", "scene.splat", lambda p, f: confined(load_scene, f)(p)),
        ("load_scene(.usda)", "scene.usda", lambda p, f: confined(load_scene, f)(p)),
        ("Camera.from_json", "camera.json", lambda p, f: Camera.from_json(p)),
        ("load_keyframes", "keys.json", lambda p, f: confined(load_keyframes, f)(p)),
        ("load_sketch(.json)", "sketch.json", lambda p, f: _sketch_reader(p)),
        ("load_sketch(.svg)", "sketch.svg", lambda p, f: _sketch_reader(p)),
        ("load_sketch(image)", "sketch.png", lambda p, f: _sketch_reader(p)),
        ("Cage.load(.obj)", "cage.obj", lambda p, f: confined(Cage.load, f)(p)),
        ("Cage.load(.off)", "cage.off", lambda p, f: confined(Cage.load, f)(p)),
        ("Cage.load(.ply)", "cage.ply", lambda p, f: confined(Cage.load, f)(p)),
        ("Cage.load(.stl)", "cage.stl", lambda p, f: confined(Cage.load, f)(p)),
        ("load_manifest", "manifest.json", lambda p, f: load_manifest(f)),
    ]


@pytest.mark.parametrize("kind", ["fifo", "dev_zero", "directory"])
@pytest.mark.parametrize("name,file_name,read", _direct_readers(), ids=[r[0] for r in _direct_readers()])
def test_special_files_are_errors_not_hangs(ws, kind, name, file_name, read):
    """An input that is a FIFO (open blocks, reads never end), a link to /dev/zero (endless bytes) or a folder is
    one project error, quickly and in bounded memory."""
    with ws.example() as folder:
        path = os.path.join(folder, file_name)
        if kind == "fifo":
            os.mkfifo(path)
        elif kind == "dev_zero":
            os.symlink("/dev/zero", path)
        else:
            os.makedirs(path)
        outcome = read_guarded(
            ws, folder, lambda: read(path, folder), f"{name} of a {kind}", time_bound=5.0, allowed=("/dev/zero",)
        )
    assert outcome.error is not None, f"{name} read a {kind} without error"


def test_keyframe_entries_that_are_special_files(ws):
    """A keyframe naming a FIFO inside the folder (allowed by confinement) or a folder fails fast."""
    for kind in ("fifo", "directory"):
        for field in ("camera", "sketch"):
            with ws.example() as folder:
                doc = json.loads(json.dumps(_KEYS_SEED))
                doc["keys"][1][field] = "special"
                path = _write_keyframe_folder(folder, json.dumps(doc).encode())
                if kind == "fifo":
                    os.mkfifo(os.path.join(folder, "special"))
                else:
                    os.makedirs(os.path.join(folder, "special"))
                outcome = read_guarded(
                    ws,
                    folder,
                    lambda path=path, folder=folder: confined(load_keyframes, folder)(path),
                    f"load_keyframes({field} is a {kind})",
                    time_bound=5.0,
                )
            assert outcome.error is not None


# ============================================================================================ limits
def _limit_cases():
    """(name, limit overrides, file name, data, read(path, folder)): a VALID small file that exceeds exactly the
    overridden limit, so the only right answer is a LimitError naming that limit."""
    import numpy as np

    def scene(p, f):
        return confined(load_scene, f)(p)

    def cage(p, f):
        return confined(Cage.load, f)(p)

    keys = _KEYS_SEED
    many_vertices = json.dumps(
        {
            "width": fz.SKETCH_W,
            "height": fz.SKETCH_H,
            "loops": [
                np.stack([8 + 4 * np.cos(t := np.linspace(0, 6.28, 40, endpoint=False)), 6 + 3 * np.sin(t)], 1)
                .round(3)
                .tolist()
            ],
        }
    )
    usd = fz.usd_seed(".usda")
    cases = [
        ("ply splats", {"max_splats": 2}, "s.ply", fz.ply_seed(), scene),
        ("ascii ply splats", {"max_splats": 2}, "s.ply", fz.ply_seed(binary=False), scene),
        (".splat records", {"max_splats": 3}, "s.splat", fz.splat_seed(), scene),
        ("usd splats", {"max_splats": 2}, "s.usda", usd, scene),
        ("usd cage vertices", {"max_cage_vertices": 7}, "s.usda", usd, lambda p, f: confined(read_usd_cage, f)(p)),
        ("usd cage faces", {"max_cage_faces": 11}, "s.usda", usd, lambda p, f: confined(read_usd_cage, f)(p)),
        ("usd camera side", {"max_image_side": 15}, "s.usda", usd, lambda p, f: confined(read_usd_camera, f)(p)),
        ("usd camera pixels", {"max_image_pixels": 100}, "s.usda", usd, lambda p, f: confined(read_usd_camera, f)(p)),
        ("usd text bytes", {"max_text_bytes": 1000}, "s.usda", usd, scene),
        ("camera side", {"max_image_side": 15}, "cam.json", fz.camera_seed(), lambda p, f: Camera.from_json(p)),
        ("camera pixels", {"max_image_pixels": 100}, "cam.json", fz.camera_seed(), lambda p, f: Camera.from_json(p)),
        ("camera json depth", {"max_nesting_depth": 2}, "cam.json", fz.camera_seed(), lambda p, f: Camera.from_json(p)),
        ("camera json bytes", {"max_text_bytes": 100}, "cam.json", fz.camera_seed(), lambda p, f: Camera.from_json(p)),
        ("keyframe count", {"max_keyframes": 2}, "keys.json", None, None),
        ("keyframe frame number", {"max_frame_number": 30}, "keys.json", None, None),
        ("keyframe json depth", {"max_nesting_depth": 2}, "keys.json", None, None),
        ("keyframe json bytes", {"max_text_bytes": 100}, "keys.json", None, None),
        (
            "polyline vertices",
            {"max_polyline_vertices": 39},
            "p.json",
            many_vertices.encode(),
            lambda p, f: _sketch_reader(p),
        ),
        ("polyline json depth", {"max_nesting_depth": 3}, "p.json", fz.polyline_seed(), lambda p, f: _sketch_reader(p)),
        ("polyline json bytes", {"max_text_bytes": 50}, "p.json", fz.polyline_seed(), lambda p, f: _sketch_reader(p)),
        ("svg vertices", {"max_polyline_vertices": 20}, "s.svg", fz.SVG_SEED, lambda p, f: _sketch_reader(p)),
        ("svg nesting", {"max_nesting_depth": 2}, "s.svg", fz.SVG_SEED, lambda p, f: _sketch_reader(p)),
        ("svg bytes", {"max_text_bytes": 200}, "s.svg", fz.SVG_SEED, lambda p, f: _sketch_reader(p)),
        ("image side", {"max_image_side": 15}, "s.png", fz.png_seeds()[0], lambda p, f: _sketch_reader(p)),
        ("image pixels", {"max_image_pixels": 100}, "s.png", fz.png_seeds()[0], lambda p, f: _sketch_reader(p)),
        ("manifest schedule", {"max_schedule_steps": 999}, "manifest.json", None, None),
        ("manifest json depth", {"max_nesting_depth": 3}, "manifest.json", None, None),
    ]
    for ext, data in fz.cage_seeds().items():
        cases.append((f"cage{ext} vertices", {"max_cage_vertices": 7}, "c" + ext.split("_")[0], data, cage))
        cases.append((f"cage{ext} faces", {"max_cage_faces": 11}, "c" + ext.split("_")[0], data, cage))
    del keys
    return cases


@pytest.mark.parametrize("name,limits,file_name,data,read", _limit_cases(), ids=[c[0] for c in _limit_cases()])
def test_sizes_above_the_limits_are_limit_errors(ws, name, limits, file_name, data, read):
    """A valid file that exceeds one (lowered) limit is a LimitError naming that limit, not another error and not
    a successful read: the readers check every size from the file against ``LIMITS`` at call time."""
    from warpcage.errors import LimitError

    with ws.example() as folder, limits_overridden(**limits):
        if file_name == "keys.json":
            path = _write_keyframe_folder(folder)
            call = lambda: confined(load_keyframes, folder)(path)  # noqa: E731
        elif file_name == "manifest.json":
            _stub_manifest_folder(folder, json.dumps(_MANIFEST_SEED).encode(), _MANIFEST_SEED)
            call = lambda: load_manifest(folder)  # noqa: E731
        else:
            path = write(folder, file_name, data)
            call = lambda: read(path, folder)  # noqa: E731
        outcome = read_guarded(ws, folder, call, f"{name} above {limits}")
    limit = next(iter(limits))
    assert isinstance(outcome.error, LimitError) and limit in str(outcome.error), (
        f"{name}: a file above {limit} gave {outcome.error!r}, not a LimitError naming {limit}"
    )


# ============================================================================================ hostile file names
def test_file_names_with_control_characters_do_not_break_the_line(ws):
    """Error messages name the file; a file name holding a newline or a terminal escape must not split the
    message or reach the terminal raw (the message stays one printable line)."""
    failures = []
    for name, file_name, read in _direct_readers():
        with ws.example() as folder:
            sub = os.path.join(folder, "bad\nname\x1b[31m")
            os.makedirs(sub)
            path = write(sub, file_name, b"\x00 not a valid file \xff")
            try:
                read_guarded(
                    ws,
                    folder,
                    lambda read=read, path=path, sub=sub: read(path, sub),
                    f"{name} of a file with a control-character name",
                )
            except AssertionError as exc:
                failures.append(str(exc).splitlines()[0][:200])
            except Exception as exc:  # a crash is reported by the other tests; note it here too
                failures.append(f"{name}: {type(exc).__name__}: {str(exc).splitlines()[0][:150]}")
    assert not failures, f"{len(failures)} readers: " + " | ".join(failures)


# ============================================================================================ the input itself
@pytest.mark.parametrize(
    "name,file_name,sentinel",
    [
        ("load_scene", "scene.usda", "usda"),
        ("load_scene", "scene.ply", "ply"),
        ("read_usd_splats", "s.usda", "usda"),
        ("Cage.load", "cage.usda", "usda"),
        ("load_keyframes", "keys.json", "camera"),
    ],
)
def test_confined_input_that_links_outside(ws, name, file_name, sentinel):
    """Confined, an input inside the folder that is a symlink to a file outside it is a ConfinementError, and the
    outside file is not opened."""
    function = {
        "load_scene": load_scene,
        "read_usd_splats": read_usd_splats,
        "Cage.load": Cage.load,
        "load_keyframes": load_keyframes,
    }[name]
    require_confine(function, name)
    with ws.example() as folder:
        path = os.path.join(folder, file_name)
        os.symlink(ws.sentinel(sentinel), path)
        outcome = read_guarded(ws, folder, lambda: function(path, confine=folder), f"{name}(symlinked input)")
    assert isinstance(outcome.error, ConfinementError), f"{name} read a symlink out of the folder: {outcome!r}"
