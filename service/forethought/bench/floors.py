"""The bench's floors: the cheapest HTTP endpoint and zenoh queryable that do comparable work.

* HTTP: a FastAPI app on uvicorn whose one route reads the body, parses it with the same wire
  model the service uses (:class:`~forethought_client.wire.SafeActionsRequest`) and returns a
  constant payload as large as the service's answer.
* zenoh: a queryable that replies a constant payload of that size.

Run as ``python -m forethought.bench.floors http --port P --reply-bytes N`` or
``... zenoh --listen tcp/127.0.0.1:P --reply-bytes N``; each prints ``ready`` when it serves.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType

from fastapi import FastAPI, Request, Response

from forethought_client.wire import SafeActionsRequest


def floor_app(reply: bytes) -> FastAPI:
    app = FastAPI()

    @app.post("/floor")
    async def floor(request: Request) -> Response:
        SafeActionsRequest.model_validate_json(await request.body())
        return Response(reply, media_type="application/json")

    return app


def _reply(size: int) -> bytes:
    return b'"' + b"x" * max(0, size - 2) + b'"'


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="forethought.bench.floors")
    parser.add_argument("kind", choices=["http", "zenoh"])
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--listen", default="tcp/127.0.0.1:7500")
    parser.add_argument("--reply-bytes", type=int, default=1500)
    args = parser.parse_args(argv)
    reply = _reply(args.reply_bytes)
    if args.kind == "http":
        import uvicorn

        config = uvicorn.Config(
            floor_app(reply), host="127.0.0.1", port=args.port, log_level="warning", access_log=False
        )
        server = uvicorn.Server(config)
        print("ready", flush=True)
        server.run()
        return 0
    import zenoh

    from forethought.server.zenoh_adapter import session_config

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    with zenoh.open(session_config("peer", [args.listen], [])) as session:
        attachment = b"floor"

        def on_query(query: zenoh.Query) -> None:
            query.reply(
                query.key_expr, reply, encoding=zenoh.Encoding.APPLICATION_JSON, attachment=attachment
            )

        session.declare_queryable("floor/**", on_query, complete=True)
        print("ready", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
