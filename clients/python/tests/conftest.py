"""A real portal for the kit's tests: ``portal serve`` on loopback with simulated cells and a
small starter release, started once per session from the binary in ``PORTAL_BIN`` (or the
workspace's ``target/debug/portal``) with a fresh data directory. ``PORTAL_KIT_DATABASE_URL``
puts it on a PostgreSQL database instead of SQLite. ``PORTAL_TEST_URL`` and
``PORTAL_TEST_TOKEN`` point the tests at a portal that is already running instead."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest
import requests

ROOT = Path(__file__).resolve().parents[3]
STARTER_DEMOS = 3
# Demonstrations per task in the portal's private offline-metric set.
OFFLINE_DEMOS = 2


@dataclass
class Portal:
    url: str
    token: str
    admin_token: str | None
    # (endpoint, bucket) when the portal keeps its blobs in S3, and its data directory.
    s3: tuple[str, str] | None = None
    data_dir: Path | None = None


def _binary() -> Path:
    path = Path(os.environ.get("PORTAL_BIN") or ROOT / "target" / "debug" / "portal")
    if not path.exists():
        pytest.fail(f"no portal binary at {path}: run `cargo build` or set PORTAL_BIN")
    return path


def _admin(binary: Path, env: dict, *args: str, stdin: str = "") -> str:
    out = subprocess.run([str(binary), "admin", *args], input=stdin, env=env, capture_output=True, text=True,
                         timeout=120)
    if out.returncode:
        raise RuntimeError(f"portal admin {' '.join(args)} failed: {out.stderr}")
    return out.stdout.strip()


@pytest.fixture(scope="session")
def portal(tmp_path_factory) -> Portal:
    if os.environ.get("PORTAL_TEST_URL"):
        yield Portal(os.environ["PORTAL_TEST_URL"].rstrip("/"), os.environ["PORTAL_TEST_TOKEN"],
                     os.environ.get("PORTAL_TEST_ADMIN_TOKEN"))
        return
    binary = _binary()
    data = tmp_path_factory.mktemp("portal-data")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PORTAL_")}
    env.update({"PORTAL_DATA_DIR": str(data), "PORTAL_LOG_FORMAT": "json", "RUST_LOG": "info"})
    if os.environ.get("PORTAL_KIT_DATABASE_URL"):
        env["PORTAL_DATABASE_URL"] = os.environ["PORTAL_KIT_DATABASE_URL"]
    s3 = os.environ.get("PORTAL_KIT_S3_ENDPOINT")
    if s3:
        # A fresh bucket on the S3-compatible server (moto in CI): every blob goes there.
        bucket = f"portal-kit-{uuid.uuid4().hex[:12]}"
        requests.put(f"{s3}/{bucket}", timeout=30).raise_for_status()
        env.update({"PORTAL_S3_BUCKET": bucket, "PORTAL_S3_ENDPOINT": s3, "PORTAL_S3_REGION": "us-east-1",
                    "PORTAL_S3_ALLOW_HTTP": "true", "PORTAL_S3_ACCESS_KEY_ID": "test",
                    "PORTAL_S3_SECRET_ACCESS_KEY": "test"})
    _admin(binary, env, "create-user", "--email", "researcher@example.org", "--role", "researcher",
           stdin="a long password for tests\n")
    token = _admin(binary, env, "create-token", "--email", "researcher@example.org")
    _admin(binary, env, "create-user", "--email", "admin@example.org", "--role", "admin",
           stdin="a long password for tests\n")
    admin_token = _admin(binary, env, "create-token", "--email", "admin@example.org")
    env.update({"PORTAL_BIND": "127.0.0.1:0", "PORTAL_SIM_CELLS": "2", "PORTAL_BASELINES": "false",
                "PORTAL_STARTER_DEMOS": str(STARTER_DEMOS), "PORTAL_OFFLINE_DEMOS": str(OFFLINE_DEMOS),
                # The tests serve policies on loopback.
                "PORTAL_ALLOW_PRIVATE_POLICY_HOSTS": "true"})
    log = open(data / "serve.log", "w")
    proc = subprocess.Popen([str(binary), "serve"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    lines: queue.Queue[str] = queue.Queue()

    def pump():
        for line in proc.stderr:
            log.write(line)
            log.flush()
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + 120
    addr = None
    while addr is None:
        try:
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.1))
        except queue.Empty:
            proc.kill()
            pytest.fail(f"portal serve did not start; see {data / 'serve.log'}")
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        fields = entry.get("fields", entry)
        if fields.get("message") == "portal listening":
            addr = fields["addr"]
    try:
        yield Portal(f"http://{addr}", token, admin_token, (s3, env["PORTAL_S3_BUCKET"]) if s3 else None, data)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


@pytest.fixture(scope="session")
def starter_release(portal) -> dict:
    """The starter release's manifest, once the portal has recorded and published it."""
    deadline = time.monotonic() + 900
    while time.monotonic() < deadline:
        res = requests.get(f"{portal.url}/api/v1/datasets/toto-sim/2.0.0", timeout=30)
        if res.status_code == 200 and res.json()["state"] == "published":
            return res.json()
        time.sleep(2)
    pytest.fail("the starter release was not published within 15 minutes")
