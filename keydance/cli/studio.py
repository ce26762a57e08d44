"""Registration of ``keydance studio``: the local web page to pick keys, set the controls and
watch the dance (``keydance.studio``; needs the ``studio`` extra: FastAPI and uvicorn)."""

from __future__ import annotations

import os
import sys

DEFAULT_PORT = 8421


def _studio(args) -> None:
    import socket

    from keydance.errors import KeydanceError

    try:
        import uvicorn

        from keydance.studio.server import create_app
    except ImportError as err:
        raise KeydanceError(f"keydance studio needs the studio extra ({err.name} is not installed): "
                            "pip install 'keydance[studio]'") from None
    from keydance.studio.engine import os_is_loopback

    if args.max_upload_mb <= 0 or args.max_upload_mb > 4096:
        raise KeydanceError(f"--max-upload-mb must be in (0, 4096], got {args.max_upload_mb:g}")
    if not 0 <= args.port <= 65535:
        raise KeydanceError(f"--port must be 0 to 65535, got {args.port}")
    loopback = os_is_loopback(args.host)
    if not loopback:
        print(f"keydance: warning: --host {args.host} is not the loopback: anyone who can reach this machine on "
              f"port {args.port} can use the studio and read the clips named here", file=sys.stderr)
    allowed = ["127.0.0.1", "localhost", "::1", args.host.strip("[]")] if loopback else None
    app = create_app(args.clips, args.checkpoint or (), max_upload=int(args.max_upload_mb * 1024 * 1024),
                     allowed_hosts=allowed)
    app.state.engine.checkpoints.load_all()  # a bad checkpoint is refused now, in one line
    family = socket.AF_INET6 if ":" in args.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host.strip("[]"), args.port))
        sock.listen(128)  # connections wait from now on, before the server's loop takes them
    except OSError as err:
        sock.close()
        raise KeydanceError(f"cannot listen on {args.host}:{args.port} ({err.strerror or err}); "
                            "pass --port 0 for any free port") from None
    port = sock.getsockname()[1]
    shown = f"[{args.host.strip('[]')}]" if family == socket.AF_INET6 else args.host
    url = f"http://{shown}:{port}/"
    print(f"keydance studio at {url} (API documented at {url}docs); Ctrl+C stops it", flush=True)
    if not args.no_browser:
        _open_browser(url)
    config = uvicorn.Config(app, log_level="warning", access_log=False)
    server = uvicorn.Server(config)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()


def _open_browser(url: str) -> None:
    """Open ``url`` where a graphical browser is there; never fail, never a text browser in this
    terminal (no display on Linux, or CI, means none)."""
    import threading
    import webbrowser

    if os.environ.get("CI") or (sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                                          or os.environ.get("WAYLAND_DISPLAY"))):
        return

    def go():
        try:
            webbrowser.open(url, new=2)
        except Exception:  # a missing or broken browser is not the studio's failure
            pass

    threading.Timer(0.5, go).start()


def register(sub) -> None:
    s = sub.add_parser("studio", help="a local web page: pick keys, set the speeds, draw the path, watch the dance",
                       description="Serve the keydance studio on this machine: pick key poses from the clips "
                                   "named here (or uploaded), set each segment's path and speeds, watch and "
                                   "export the dance. Only files under the CLIP paths are read.")
    s.add_argument("clips", nargs="*", metavar="CLIP",
                   help="clips (BVH, .npz, melody folders) or folders of clips to pick keys from")
    s.add_argument("--checkpoint", action="append", metavar="CK",
                   help="a checkpoint (.pt); repeat for several (the first is the default; "
                        "default: checkpoints/melody.pt of this repository)")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1, the loopback)")
    s.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: any free one)")
    s.add_argument("--no-browser", action="store_true", help="do not open the page in a browser")
    s.add_argument("--max-upload-mb", type=float, default=64.0, metavar="MB",
                   help="the largest upload accepted (default 64 MB)")
    s.set_defaults(func=_studio)
