"""`gridnerf view RUN`: a live web viewer of a trained run (gridnerf.viewer, on viser); and the server options
and start-up that `gridnerf train --viewer` shares (add_server_args, start_training_viewer)."""
from __future__ import annotations

import ipaddress
import sys
import time

from ..errors import ConfigError, GridNerfError
from .report import PROG

HOST_HELP = ("address to listen on (default 127.0.0.1: this machine only). 0.0.0.0 serves every network "
             "interface: the viewer has NO authentication, so anyone who can reach the port sees the run "
             "and its training images")


def add_server_args(p, port_help: str = "port to serve on (default 7007; the next free one if taken)") -> None:
    p.add_argument("--port", type=int, default=7007, metavar="P", help=port_help)
    p.add_argument("--host", default="127.0.0.1", metavar="ADDR", help=HOST_HELP)


def register(sub) -> None:
    p = sub.add_parser("view", help="live web viewer of a run (viser): fly through the field in a browser",
                       description="Serve a trained run's field to a browser: renders follow the browser's "
                                   "camera (previews while it moves, full resolution when still), with the "
                                   "training cameras, scene box and occupied cells. Ctrl-C stops it.")
    p.add_argument("run", metavar="RUN")
    add_server_args(p)
    p.add_argument("--device", metavar="DEV")
    p.add_argument("--max-seconds", type=float, metavar="S", help="stop serving after S seconds (default: "
                                                                   "until Ctrl-C)")
    p.set_defaults(func=cmd_view)


def check_server_args(args) -> None:
    """--port in range, --host an address; and the viewer extra installed."""
    if not 1 <= args.port <= 65535:
        raise ConfigError(f"--port must be in 1..65535, not {args.port}")
    if args.host != "localhost":
        try:
            ipaddress.ip_address(args.host)
        except ValueError:
            raise ConfigError(f"--host {args.host!r}: expected an IP address such as 127.0.0.1 or 0.0.0.0") from None
    import importlib.util

    if importlib.util.find_spec("viser") is None:
        raise GridNerfError("the viewer needs viser: pip install 'gridnerf[viewer]'")


def announce(viewer, args, what: str) -> None:
    """Print where the viewer is (stdout), saying so when the port moved and warning when it is public."""
    moved = f" (port {args.port} was in use)" if viewer.port != args.port else ""
    print(f"{what}: {viewer.url}{moved}", flush=True)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"{PROG}: warning: the viewer listens on {args.host}:{viewer.port} without authentication",
              file=sys.stderr)


def start_training_viewer(args, trainer, run):
    """`train --viewer`: a TrainingViewer of trainer, announced; None without --viewer."""
    if not getattr(args, "viewer", False):
        return None
    check_server_args(args)
    from ..viewer.training import TrainingViewer

    viewer = TrainingViewer(trainer, run, args.host, args.port)
    announce(viewer, args, "viewer (while training)")
    return viewer


def cmd_view(args) -> int:
    from ..rundir import RunDir
    from .runs import load_run
    from ..rundir import VISIBILITY_HEAD

    check_server_args(args)
    if args.max_seconds is not None and args.max_seconds < 0:
        raise ConfigError(f"--max-seconds must be >= 0, not {args.max_seconds}")
    run = RunDir(args.run)
    trainer = load_run(run, args.device, training_views=True)
    head = None
    head_path = run.path / VISIBILITY_HEAD  # `gridnerf distill`'s (or a joint run's) head: visibility, relit outputs
    if head_path.is_file():
        from ..visibility import load_head

        head = load_head(head_path, trainer.aabb, trainer.device).eval()
    from ..viewer import open_viewer

    viewer = open_viewer(trainer, run, args.host, args.port, head=head)
    t0 = time.monotonic()
    try:
        announce(viewer, args, f"viewing {run.path} (step {trainer.global_step})")
        print("Ctrl-C stops the viewer", flush=True)
        viewer.wait(args.max_seconds)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    print(f"viewer stopped after {time.monotonic() - t0:.0f} s, {viewer.frames_rendered} frames rendered")
    return 0
