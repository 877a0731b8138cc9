#!/usr/bin/env python3
"""An openpi-compatible policy server for the portal's tests.

It speaks exactly what openpi's ``WebsocketPolicyServer`` speaks, with openpi's own wire code:
``openpi_client.msgpack_numpy`` for every message and the ``websockets`` package for the
socket (no permessage-deflate, no size cap). The server sends its metadata first, then answers
each observation with one reply, adding ``server_timing``; a policy exception goes out as a
text frame with the traceback and the connection closes with 1011. ``GET /healthz`` answers
``OK``. It prints ``port <n>`` once it listens.

The policy is ``hold_policy.HoldPolicy``, the numpy twin of ``tests/fixtures/policies/valid.onnx``,
or with ``--model model.npz`` a model the starter kit trained (``portal_client.learners.policy``:
behaviour cloning or nearest neighbours, numpy only, imported from this checkout's
``clients/python``).
The ``--mode`` makes it misbehave in one way, for the tests of hostile servers.

Run: python policy_server.py [--port 0] [--mode ok] [--model model.npz]
(needs: pip install openpi-client websockets)
"""

import argparse
import asyncio
import http
import logging
import sys
import time
import traceback

from pathlib import Path

import numpy as np
import websockets.asyncio.server as ws_server
import websockets.frames
from openpi_client import msgpack_numpy

from hold_policy import HoldPolicy

MODES = ["ok", "no-metadata", "text-error", "wrong-shape", "nan", "huge-claim", "too-large", "late", "redirect", "error-at-3"]


def main() -> None:
    # Its misbehaving modes break connections on purpose: no tracebacks on the test's output.
    logging.getLogger("websockets").setLevel(logging.CRITICAL)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--mode", choices=MODES, default="ok")
    parser.add_argument("--late-ms", type=int, default=3000, help="how late the late mode replies")
    parser.add_argument("--ping-interval", type=float, default=20.0,
                        help="websockets' keepalive (openpi's default: 20 s, and 20 s to answer)")
    parser.add_argument("--model", metavar="MODEL.npz", help="serve a model the starter kit trained instead")
    parser.add_argument("--api-key", help="answer only clients sending `Authorization: Api-Key <this>` (as a proxy in front of openpi would)")
    args = parser.parse_args()
    asyncio.run(serve(args))


async def serve(args) -> None:
    if args.model:
        sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "clients" / "python" / "src"))
        from portal_client import learners

        policy = learners.policy(args.model)
        metadata = {**policy.metadata, "mode": args.mode}
    else:
        policy = HoldPolicy()
        metadata = {"policy": "hold", "mode": args.mode}
    packer = msgpack_numpy.Packer()

    async def handler(ws):
        if args.mode == "no-metadata":
            await ws.close()
            return
        await ws.send(packer.pack(metadata))
        prev_total = None
        queries = 0
        while True:
            try:
                obs = msgpack_numpy.unpackb(await ws.recv())
            except websockets.ConnectionClosed:
                return
            queries += 1
            start = time.monotonic()
            try:
                if args.mode == "text-error" or (args.mode == "error-at-3" and queries == 3):
                    raise RuntimeError("the policy fell over <script>alert(1)</script>")
                action = policy.infer(obs)
                if args.mode == "wrong-shape":
                    action["actions"] = np.zeros((10, 7), dtype=np.float32)
                if args.mode == "nan":
                    action["actions"][1, 3] = np.nan
                infer_ms = (time.monotonic() - start) * 1000
                action["policy_timing"] = {"infer_ms": infer_ms}
                action["server_timing"] = {"infer_ms": infer_ms}
                if prev_total is not None:
                    action["server_timing"]["prev_total_ms"] = prev_total
                if args.mode == "huge-claim":
                    # A bin that claims 1 GiB in a frame of a few bytes.
                    await ws.send(b"\x81\xa7actions\xc6\x40\x00\x00\x00" + b"\x00" * 16)
                    continue
                if args.mode == "too-large":
                    await ws.send(b"\x00" * (5 << 20))
                    continue
                if args.mode == "late" and queries >= 2:
                    await asyncio.sleep(args.late_ms / 1000)
                await ws.send(packer.pack(action))
                prev_total = (time.monotonic() - start) * 1000
            except websockets.ConnectionClosed:
                return
            except Exception:
                await ws.send(traceback.format_exc())
                await ws.close(code=websockets.frames.CloseCode.INTERNAL_ERROR, reason="Internal server error")
                return

    def process_request(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if args.api_key and request.headers.get("Authorization") != f"Api-Key {args.api_key}":
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "a valid API key is required\n")
        if args.mode == "redirect":
            response = connection.respond(http.HTTPStatus.FOUND, "")
            response.headers["Location"] = "ws://127.0.0.1:1/elsewhere"
            return response
        return None

    async with ws_server.serve(handler, "127.0.0.1", args.port, compression=None, max_size=None,
                               process_request=process_request, ping_interval=args.ping_interval,
                               ping_timeout=args.ping_interval) as server:
        port = server.sockets[0].getsockname()[1]
        print(f"port {port}", flush=True)
        await server.serve_forever()


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:
        sys.exit(0)
