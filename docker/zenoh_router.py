"""A zenoh router from the Python package, started as zenohd is: ``--config FILE [--listen EP]...``.

The router image of docker/router.Dockerfile runs this where the official zenohd image cannot be
pulled. Each ``--listen`` replaces the configuration's listen endpoints, as zenohd's own option
does. It runs with zenoh's own runtime layout (no ZENOH_RUNTIME), prints ``ready`` once the
session is open, and closes it on SIGTERM or SIGINT (it is the container's PID 1, which the kernel
gives no default signal handling).
"""

import argparse
import json
import signal
import threading

import zenoh


def main() -> int:
    parser = argparse.ArgumentParser(prog="zenoh_router")
    parser.add_argument("-c", "--config", required=True, help="zenoh JSON5 configuration (router mode)")
    parser.add_argument("-l", "--listen", action="append", default=None, metavar="ENDPOINT")
    args = parser.parse_args()
    config = zenoh.Config.from_file(args.config)
    config.insert_json5("mode", '"router"')
    if args.listen:
        config.insert_json5("listen/endpoints", json.dumps(args.listen))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    session = zenoh.open(config)
    print(f"ready: router listening on {args.listen or 'the configured endpoints'}", flush=True)
    while not stop.wait(1.0):
        pass
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
