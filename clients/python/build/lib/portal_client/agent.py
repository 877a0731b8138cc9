"""``portal-client serve-policy``: serve a policy to the portal without being reachable.

The agent dials *out* to the portal (``/api/v1/submissions/{id}/agent``, your API token) and
keeps that control socket open. For each session the portal needs (the submission's check,
then one per trial) it is told to open a session socket, on which it serves exactly what an
openpi policy server serves: its metadata first, then one reply per observation. It serves

* a Python object with an ``infer(obs: dict) -> dict`` method (``--policy file.py:Name`` or
  ``--policy package.module:name``; a class is instantiated with no arguments; its
  ``metadata`` attribute, if any, is the session's first frame),
* a model the starter kit trained (``--model model.npz``, :func:`portal_client.learners.policy`), or
* a local openpi-compatible server (``--forward ws://127.0.0.1:8000``), one fresh connection
  to it per session, frames passed through unchanged.

An exception in ``infer`` goes to the portal as openpi's servers send it: the traceback as a
text frame, then close code 1011. The trial then counts as the policy's failure. The agent
reconnects by itself (backing off) when the control socket drops.
"""

from __future__ import annotations

import asyncio
import importlib
import importlib.util
import json
import sys
import time
import traceback
from pathlib import Path

import websockets
from websockets.asyncio.client import connect

from . import wire

SUBPROTOCOL = "portal.agent.v1"


def load_policy(spec: str):
    """``file.py:Name`` or ``module:name``; a class is instantiated with no arguments."""
    where, _, name = spec.rpartition(":")
    if not where or not name:
        raise ValueError(f"--policy wants file.py:Name or module:name, not {spec!r}")
    if where.endswith(".py"):
        path = Path(where).resolve()
        module_spec = importlib.util.spec_from_file_location(path.stem, path)
        if module_spec is None or module_spec.loader is None:
            raise ValueError(f"cannot load {path}")
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[path.stem] = module
        module_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(where)
    obj = getattr(module, name)
    policy = obj() if isinstance(obj, type) else obj
    if not callable(getattr(policy, "infer", None)):
        raise ValueError(f"{spec} has no infer(obs) method")
    return policy


def _ws(url: str) -> str:
    return "wss://" + url[len("https://"):] if url.startswith("https://") else "ws://" + url[len("http://"):] if url.startswith("http://") else url


async def serve(url: str, token: str, submission: int, *, policy=None, forward: str | None = None,
                metadata: dict | None = None, log=print) -> None:
    """Serves ``submission`` until interrupted (or refused for good: wrong submission or token)."""
    if (policy is None) == (forward is None):
        raise ValueError("give exactly one of a policy object (--policy) or a server to forward to (--forward)")
    base = _ws(url.rstrip("/"))
    headers = {"Authorization": f"Bearer {token}"}
    backoff = 1.0
    while True:
        try:
            async with connect(f"{base}/api/v1/submissions/{submission}/agent", additional_headers=headers,
                               subprotocols=[SUBPROTOCOL], compression=None, max_size=1 << 16) as control:
                log(f"serving submission #{submission} to {url}")
                backoff = 1.0
                async for text in control:
                    message = json.loads(text)
                    kind = message.get("type")
                    if kind == "open":
                        asyncio.ensure_future(_session(base, headers, submission, message["session"], policy, forward, metadata, log))
                    elif kind == "checked":
                        log(f"the portal's check passed (median round trip {message['round_trip_ms']:.1f} ms): trials start")
                    elif kind == "check_failed":
                        log(f"the portal's check failed: {message['reason']}")
        except websockets.InvalidStatus as e:
            status = e.response.status_code
            if status in (400, 401, 403, 404, 409, 422):
                body = e.response.body.decode(errors="replace") if e.response.body else ""
                raise SystemExit(f"the portal refused the agent (HTTP {status}): {body.strip()}") from None
            log(f"the portal answered HTTP {status}; reconnecting in {backoff:.0f} s")
        except (OSError, websockets.ConnectionClosed, websockets.InvalidHandshake) as e:
            log(f"the connection to the portal dropped ({e}); reconnecting in {backoff:.0f} s")
        await asyncio.sleep(backoff)
        backoff = min(backoff * 2, 30.0)


async def _session(base, headers, submission, session, policy, forward, metadata, log) -> None:
    url = f"{base}/api/v1/submissions/{submission}/agent/sessions/{session}"
    try:
        async with connect(url, additional_headers=headers, compression=None, max_size=None) as portal:
            if forward:
                async with connect(forward, compression=None, max_size=None) as local:
                    await _pipe(portal, local)
            else:
                await _serve_object(portal, policy, metadata or getattr(policy, "metadata", None) or {})
    except (OSError, websockets.ConnectionClosed, websockets.InvalidHandshake) as e:
        log(f"session {session[:8]} ended: {e}")


async def _pipe(portal, local) -> None:
    async def copy(src, dst):
        async for frame in src:
            await dst.send(frame)
        await dst.close()

    done, pending = await asyncio.wait([asyncio.ensure_future(copy(local, portal)), asyncio.ensure_future(copy(portal, local))],
                                       return_when=asyncio.FIRST_COMPLETED)
    for task in pending:
        task.cancel()
    for task in done:
        if task.exception() and not isinstance(task.exception(), websockets.ConnectionClosed):
            raise task.exception()


async def _serve_object(portal, policy, metadata: dict) -> None:
    await portal.send(wire.packb(metadata))
    prev_total = None
    async for frame in portal:
        start = time.monotonic()
        try:
            obs = wire.unpackb(frame)
            action = dict(policy.infer(obs))
            infer_ms = (time.monotonic() - start) * 1000
            action["server_timing"] = {"infer_ms": infer_ms, **({"prev_total_ms": prev_total} if prev_total is not None else {})}
            action.setdefault("policy_timing", {"infer_ms": infer_ms})
            await portal.send(wire.packb(action))
        except Exception:
            await portal.send(traceback.format_exc())
            await portal.close(code=1011, reason="Internal server error")
            return
        prev_total = (time.monotonic() - start) * 1000
