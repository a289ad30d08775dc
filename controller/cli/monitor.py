"""``rths monitor [RUN_DIR]``: the live page of a running test, or a finished run with a time slider."""
from __future__ import annotations

import argparse
import threading
from pathlib import Path

from rths_common import cliutil
from rths_common.errors import ConfigError


def cmd_monitor(args: argparse.Namespace) -> int:
    import os

    from controller.monitor import channel, server

    # the page is for people; the loop and the rig simulator on the same cores come first
    os.nice(args.nice)
    if args.run_dir:
        run_dir = Path(args.run_dir)
        if not (run_dir / "telemetry.schema.json").exists():
            raise ConfigError("not a run folder (no telemetry.schema.json)", source=str(run_dir))
        try:
            srv = server.open_replay(run_dir, args.port)
        except FileNotFoundError as err:
            raise ConfigError(str(err), source=str(run_dir)) from None
        discovery = None
        print(f"monitor of {run_dir} (a finished run: STOP is off)", flush=True)
    else:
        srv, discovery = server.open_live(args.port, Path(args.file) if args.file else None)
        print(f"monitor: tests started now publish here (discovery file {discovery}, mode 0600)", flush=True)
    print(f"open {srv.url}", flush=True)
    print("the token in that URL is needed for every request; Ctrl-C ends the monitor (not the test)", flush=True)
    stop = cliutil.install_stop_handlers()
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True)
    thread.start()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        srv.shutdown()
        srv.server_close()
        srv.source.close()
        if discovery is not None:
            channel.remove_discovery(discovery, srv.token)
    return 0
