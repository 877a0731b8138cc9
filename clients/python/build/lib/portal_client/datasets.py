"""Listing and downloading dataset releases.

A download is resumable (a partial file continues with an HTTP ``Range`` request) and every
file is checked against the SHA-256 of the release's manifest; a release directory also gets
``manifest.json`` (the release's API answer) so the loader knows the splits.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path, PurePosixPath

from tqdm import tqdm

from .api import ApiError, Client

CHUNK = 1 << 20


class ChecksumError(Exception):
    pass


def published(client: Client) -> list[dict]:
    return [r for r in client.releases() if r.get("state") == "published"]


def _safe_relative(path: str) -> PurePosixPath:
    """A manifest path as a path inside the release directory; anything that could escape
    it (absolute, `..`, backslashes) is refused."""
    p = PurePosixPath(path)
    if p.is_absolute() or not p.parts or any(part in ("..", "") for part in p.parts) or "\\" in path:
        raise ValueError(f"the manifest names an unsafe path: {path!r}")
    return p


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def download(client: Client, name: str, version: str, dest: str | os.PathLike, *,
             include: list[str] | None = None) -> Path:
    """Downloads release ``name``/``version`` into ``dest`` (created), skipping files that are
    already complete, resuming partial ones, verifying every file. ``include`` limits it to
    paths starting with one of the given prefixes (e.g. ``["lerobot/"]``). Returns ``dest``."""
    manifest = client.release(name, version)
    if manifest.get("state") != "published":
        raise ApiError(409, "not_published", f"{name} {version} is {manifest.get('state')}, not published")
    root = Path(dest)
    root.mkdir(parents=True, exist_ok=True)
    files = [f for f in manifest["files"] if not include or any(f["path"].startswith(p) for p in include)]
    total = sum(f["bytes"] for f in files)
    bar = tqdm(total=total, unit="B", unit_scale=True, desc=f"{name} {version}", disable=not client.progress)
    try:
        for f in files:
            _fetch(client, f, root, bar)
    finally:
        bar.close()
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return root


def _fetch(client: Client, f: dict, root: Path, bar) -> None:
    target = root / _safe_relative(f["path"])
    want = f["sha256"].lower()
    if target.exists() and target.stat().st_size == f["bytes"] and sha256_of(target) == want:
        bar.update(f["bytes"])
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    part = target.with_name(target.name + ".part")
    for attempt in range(2):
        have = part.stat().st_size if part.exists() else 0
        if have > f["bytes"]:
            part.unlink()
            have = 0
        headers = {"Range": f"bytes={have}-"} if 0 < have < f["bytes"] else {}
        if have < f["bytes"]:
            res = client.request("GET", f["url"], stream=True, ok=(200, 206), headers=headers)
            with res:
                # A server that ignores the range sends everything again: start over.
                mode = "ab" if res.status_code == 206 else "wb"
                if mode == "wb":
                    bar.update(-have)
                with open(part, mode) as out:
                    for block in res.iter_content(CHUNK):
                        out.write(block)
                        bar.update(len(block))
        got = sha256_of(part)
        if part.stat().st_size == f["bytes"] and got == want:
            os.replace(part, target)
            return
        # A corrupt partial file: drop it and download the whole file once more.
        bar.update(-part.stat().st_size)
        part.unlink()
        if attempt == 1:
            raise ChecksumError(f"{f['path']}: SHA-256 {got} does not match the manifest's {want}")
