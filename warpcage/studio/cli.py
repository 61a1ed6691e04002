"""``warpcage studio``: the command's flags and its handler (imported only when the command runs)."""

from __future__ import annotations

import argparse
import os

from ..errors import WarpcageError

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``studio`` command's arguments to ``parser``."""
    parser.add_argument("scene", nargs="?", help="scene file (read only; default: the one the project records)")
    parser.add_argument("--project", help="project folder holding the studio's state (default: ./<scene>_studio)")
    parser.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0 picks a free one)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--device", default=None, help="Warp device for renders and jobs, e.g. cpu or cuda:0")


def run(args: argparse.Namespace) -> int:
    """Serve the studio until interrupted; prints the URL with the session token."""
    try:
        import uvicorn
    except ImportError:
        raise WarpcageError('the studio needs its extra: pip install "warpcage[studio]"') from None
    from .project import Project
    from .server import create_app, new_token
    from .session import StudioSession

    if not 0 <= args.port <= 65535:
        raise WarpcageError(f"--port must be in [0, 65535], got {args.port}")
    if args.scene is None and args.project is None:
        raise WarpcageError("give a SCENE, or --project DIR of an existing project")
    folder = args.project or f"{os.path.splitext(os.path.basename(args.scene))[0]}_studio"
    from ..confine import check_confined

    if args.scene is not None and args.confine is not None:
        check_confined(args.scene, args.confine, what="scene file")
    project = Project(folder, args.scene)
    if args.confine is not None:  # also the scene a reopened project.json names
        check_confined(project.scene_path, args.confine, what="scene file")
    session = StudioSession(project, device=args.device)
    token = new_token()
    config = uvicorn.Config(
        create_app(session, token), host=args.host, port=args.port, log_level="warning", timeout_graceful_shutdown=2
    )
    server = uvicorn.Server(config)
    config.load()
    import socket

    sock = socket.socket(socket.AF_INET6 if ":" in args.host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host, args.port))
    except OSError as exc:
        raise WarpcageError(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}") from None
    port = sock.getsockname()[1]
    shown = f"[{args.host}]" if ":" in args.host else args.host
    print(f"warpcage studio: project {project.root}, {len(session.splats):,} splats", flush=True)
    print(f"open http://{shown}:{port}/?token={token}", flush=True)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warpcage: warning: listening on {args.host}: anyone who can reach it and has the URL can use it")
    server.run(sockets=[sock])
    return 0
