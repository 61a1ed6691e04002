"""The studio's web app: the page's static files and the JSON API (documented in docs/STUDIO.md).

Every ``/api/`` request carries the session token (``X-Warpcage-Token`` header, ``Authorization: Bearer``, or
``?token=``), compared in constant time: 401 without one, 403 with a wrong one. Request bodies are bounded
(:data:`MAX_BODY_BYTES`), every path is inside the project folder, and every failure is a JSON
``{"error": "one line"}`` with a 4xx status (5xx only for a bug).
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import sys
import traceback
from typing import Any, Awaitable, Callable

import numpy as np
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from ..camera import Camera
from ..errors import ConfinementError, LimitError, WarpcageError, failure_line, one_line
from ..json_io import parse_json
from .jobs import JobBusyError
from .session import MAX_SKETCH_SIDE, StudioSession, check_view_size, encode_image

__all__ = ["MAX_BODY_BYTES", "MAX_JSON_BYTES", "create_app", "new_token"]

#: Largest request body (a sketch PNG upload), bytes.
MAX_BODY_BYTES = 8 * 1024 * 1024
#: Largest JSON request body, bytes.
MAX_JSON_BYTES = 1024 * 1024
#: The page's files.
STATIC_FOLDER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")

Handler = Callable[[Request], Awaitable[Response]]


def new_token() -> str:
    """A fresh random session token (``secrets.token_urlsafe``, 32 bytes)."""
    return secrets.token_urlsafe(32)


class _HTTPError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def _status_of(exc: BaseException) -> int:
    if isinstance(exc, _HTTPError):
        return exc.status
    if isinstance(exc, LimitError):
        return 413
    if isinstance(exc, ConfinementError):
        return 403
    if isinstance(exc, JobBusyError):
        return 409
    if isinstance(exc, FileNotFoundError):
        return 404
    return 400


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


async def _body(request: Request, limit: int) -> bytes:
    """The request body, refused (413) beyond ``limit`` bytes, whatever Content-Length says."""
    declared = request.headers.get("content-length")
    if declared is not None and (not declared.isdigit() or int(declared) > limit):
        raise _HTTPError(413, f"request body is larger than the limit of {limit:,} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise _HTTPError(413, f"request body is larger than the limit of {limit:,} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


async def _json(request: Request) -> dict[str, Any]:
    data = await _body(request, MAX_JSON_BYTES)
    value = parse_json(data or b"{}", path=None, what="request body") if data.strip() else {}
    if not isinstance(value, dict):
        raise _HTTPError(400, "the request body must be a JSON object")
    return value


def create_app(session: StudioSession, token: str) -> Starlette:
    """The Starlette app of a session: ``/`` (the page), ``/static/``, and the token-guarded ``/api/``.

    Args:
        session: The studio session (project, scene, jobs).
        token: The secret every API request must carry.
    """

    def guarded(handler: Handler) -> Handler:
        async def endpoint(request: Request) -> Response:
            given = (
                request.headers.get("x-warpcage-token")
                or request.headers.get("authorization", "").removeprefix("Bearer ").strip()
                or request.query_params.get("token")
            )
            if not given:
                return _error(401, "this request needs the session token (see the URL the studio printed)")
            if not secrets.compare_digest(given.encode("utf-8", "replace"), token.encode()):
                return _error(403, "wrong session token")
            try:
                return await handler(request)
            except Exception as exc:  # noqa: BLE001 - every failure is one JSON line
                status = _status_of(exc)
                if status == 400 and not isinstance(exc, (WarpcageError, _HTTPError, OSError, ValueError)):
                    status = 500
                if status == 500:  # a bug: the page gets one line, the terminal the traceback
                    traceback.print_exception(exc, file=sys.stderr)
                return _error(status, one_line(str(exc)) if isinstance(exc, _HTTPError) else failure_line(exc))

        return endpoint

    def work(function: Callable[..., Any], *args: Any) -> Awaitable[Any]:
        return run_in_threadpool(function, *args)

    # -------------------------------------------------------------------------------------- routes
    async def page(request: Request) -> Response:
        return FileResponse(os.path.join(STATIC_FOLDER, "index.html"), headers={"Cache-Control": "no-store"})

    async def state(request: Request) -> Response:
        return JSONResponse(await work(session.state))

    async def settings(request: Request) -> Response:
        body = await _json(request)
        return JSONResponse(await work(session.update_settings, body))

    def camera_of(body: dict[str, Any], default_size: tuple[int, int] = (256, 256), **bounds: int) -> Camera:
        """The camera a body names (a camera, or a view and a size), bounded by ``check_view_size(**bounds)``."""
        if "camera" in body:
            camera = Camera.from_dict(body["camera"])
            check_view_size(camera.width, camera.height, **bounds)  # a given camera is bounded like a named view
            return camera
        width, height = body.get("width", default_size[0]), body.get("height", default_size[1])
        check_view_size(width, height, **bounds)
        return session.view_camera(body.get("view"), width, height)

    async def render(request: Request) -> Response:
        body = await _json(request)
        camera = camera_of(body)
        fmt = body.get("format", "png")
        if fmt not in ("png", "jpeg"):
            raise _HTTPError(400, "format must be png or jpeg")
        frame = body.get("frame")
        if frame is not None and (isinstance(frame, bool) or not isinstance(frame, (int, float))):
            raise _HTTPError(400, "frame must be a number")
        quality = body.get("quality", 85)
        if isinstance(quality, bool) or not isinstance(quality, (int, float)):
            raise _HTTPError(400, "quality must be a number in [1, 95]")

        def draw() -> bytes:
            image = session.render(camera, body.get("pose", "rest"), frame)
            return encode_image(image.rgb, fmt, min(max(int(quality), 1), 95))

        data = await work(draw)
        header = json.dumps(camera.to_dict(), separators=(",", ":"))
        return Response(
            data,
            media_type=f"image/{fmt}",
            headers={"X-Warpcage-Camera": header, "Cache-Control": "no-store"},
        )

    async def sketch_camera(request: Request) -> Response:
        if request.method == "GET":
            camera = await work(session.project.camera)
            return JSONResponse(None if camera is None else camera.to_dict())
        body = await _json(request)
        camera = camera_of(body, side=MAX_SKETCH_SIDE, pixels=MAX_SKETCH_SIDE**2)  # the sketch view's own bound
        await work(session.set_sketch_camera, camera, body.get("view"))
        return JSONResponse(camera.to_dict())

    async def sketch(request: Request) -> Response:
        if request.method == "GET":
            file = session.project.sketch_file()
            if file is None:
                raise _HTTPError(404, "there is no sketch yet")
            return FileResponse(file, headers={"Cache-Control": "no-store"})
        kind = request.headers.get("content-type", "").split(";")[0].strip()
        if kind not in ("image/png", "application/json"):
            raise _HTTPError(415, "send the sketch as image/png (a mask) or application/json (polyline JSON)")
        data = await _body(request, MAX_BODY_BYTES)
        return JSONResponse(await work(session.set_sketch, data, "png" if kind == "image/png" else "json"))

    async def sketch_mask(request: Request) -> Response:
        mask = await work(session.sketch_mask)
        return Response(encode_image(mask[..., None].repeat(3, axis=2)), media_type="image/png")

    async def outline(request: Request) -> Response:
        source = request.query_params.get("source", "sketch")
        if source not in ("sketch", "silhouette"):
            raise _HTTPError(400, "source must be sketch or silhouette")
        try:
            tolerance = float(request.query_params.get("tolerance", "1.0"))
        except ValueError:
            raise _HTTPError(400, "tolerance must be a number") from None
        if not 0.0 <= tolerance <= 100.0:
            raise _HTTPError(400, "tolerance must be in [0, 100] pixels")
        return JSONResponse(await work(session.outline, source, tolerance))

    async def selection(request: Request) -> Response:
        count = await work(session.select, await _json(request))
        return JSONResponse({"count": count})

    async def pins(request: Request) -> Response:
        body = await _json(request)
        pinned = await work(session.set_pin_box, body.get("box"))
        return JSONResponse({"box": session.project.settings["pin_box"], "pinned": pinned})

    async def cage(request: Request) -> Response:
        rest = await work(session.project.cage)
        if rest is None:
            raise _HTTPError(404, "there is no cage yet: press Rebuild cage")
        pinned = session.project.pinned_vertices(rest)
        deformed = session.deformed_cage
        # the deformation of this cage only (not of one built before it with as many vertices)
        same = deformed is not None and np.array_equal(deformed.faces, rest.faces)
        return JSONResponse(
            {
                "vertices": rest.vertices.tolist(),
                "faces": rest.faces.tolist(),
                "pinned": [] if pinned is None else pinned.tolist(),
                "deformed": deformed.vertices.tolist() if same else None,  # type: ignore[union-attr]
            }
        )

    def job_response(job: Any) -> JSONResponse:
        return JSONResponse(job.snapshot(), status_code=202)

    async def cage_rebuild(request: Request) -> Response:
        body = await _json(request)
        return job_response(await work(session.start_cage, body.get("faces")))

    async def deform(request: Request) -> Response:
        body = await _json(request)
        return job_response(await work(session.start_deform, body.get("iterations"), body.get("control")))

    async def animate(request: Request) -> Response:
        body = await _json(request)
        return job_response(await work(session.start_animate, body.get("iterations")))

    async def job(request: Request) -> Response:
        current = session.jobs.current
        return JSONResponse(None if current is None else current.snapshot())

    async def cancel(request: Request) -> Response:
        current = session.jobs.current
        if current is None or current.status != "running":
            raise _HTTPError(409, "no job is running")
        current.cancel()
        return JSONResponse(current.snapshot())

    async def preview(request: Request) -> Response:
        current = session.jobs.current
        if current is None or current.preview is None:
            raise _HTTPError(404, "no preview yet")
        return Response(current.preview, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def events(request: Request) -> Response:
        once = request.query_params.get("once") is not None

        async def stream():
            last = None
            while True:
                current = session.jobs.current
                text = json.dumps(None if current is None else current.snapshot())
                if text != last:
                    yield f"data: {text}\n\n"
                    last = text
                if once or await request.is_disconnected():
                    return
                await asyncio.sleep(0.25)

        return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-store"})

    async def keyframes(request: Request) -> Response:
        if request.method == "GET":
            return JSONResponse(await work(session.project.keyframes))
        body = await _json(request)
        frame = body.get("frame")
        if isinstance(frame, bool) or not isinstance(frame, (int, float)):
            raise _HTTPError(400, "frame must be a number")
        return JSONResponse(await work(session.add_keyframe, frame))

    async def keyframe(request: Request) -> Response:
        try:
            frame = float(request.path_params["frame"])
        except ValueError:
            raise _HTTPError(400, "the frame must be a number") from None
        return JSONResponse(await work(session.remove_keyframe, frame))

    async def export(request: Request) -> Response:
        body = await _json(request)
        formats = body.get("formats", ["ply", "spz", "usd", "cage"])
        if not isinstance(formats, list) or not all(isinstance(f, str) for f in formats):
            raise _HTTPError(400, "formats must be a list of names")
        return JSONResponse({"files": await work(session.export, formats)})

    async def files(request: Request) -> Response:
        path = session.project.inside(request.path_params["path"])
        if not os.path.isfile(path):
            raise _HTTPError(404, f"{request.path_params['path']}: no such file in the project")
        return FileResponse(path, headers={"Cache-Control": "no-store"})

    api = [
        Route("/api/state", guarded(state), methods=["GET"]),
        Route("/api/settings", guarded(settings), methods=["PUT"]),
        Route("/api/render", guarded(render), methods=["POST"]),
        Route("/api/sketch-camera", guarded(sketch_camera), methods=["GET", "PUT"]),
        Route("/api/sketch", guarded(sketch), methods=["GET", "PUT"]),
        Route("/api/sketch/mask.png", guarded(sketch_mask), methods=["GET"]),
        Route("/api/outline", guarded(outline), methods=["GET"]),
        Route("/api/selection", guarded(selection), methods=["PUT"]),
        Route("/api/pins", guarded(pins), methods=["PUT"]),
        Route("/api/cage", guarded(cage), methods=["GET"]),
        Route("/api/cage/rebuild", guarded(cage_rebuild), methods=["POST"]),
        Route("/api/deform", guarded(deform), methods=["POST"]),
        Route("/api/animate", guarded(animate), methods=["POST"]),
        Route("/api/job", guarded(job), methods=["GET"]),
        Route("/api/job/cancel", guarded(cancel), methods=["POST"]),
        Route("/api/job/preview.png", guarded(preview), methods=["GET"]),
        Route("/api/events", guarded(events), methods=["GET"]),
        Route("/api/keyframes", guarded(keyframes), methods=["GET", "POST"]),
        Route("/api/keyframes/{frame}", guarded(keyframe), methods=["DELETE"]),
        Route("/api/export", guarded(export), methods=["POST"]),
        Route("/api/files/{path:path}", guarded(files), methods=["GET"]),
    ]

    async def unknown_api(request: Request) -> Response:
        return _error(404, f"no such API route: {request.method} {request.url.path}")

    routes = [
        Route("/", page, methods=["GET"]),
        Mount("/static", app=StaticFiles(directory=STATIC_FOLDER), name="static"),
        *api,
        Route("/api/{rest:path}", guarded(unknown_api), methods=["GET", "POST", "PUT", "DELETE"]),
    ]
    return Starlette(routes=routes)
