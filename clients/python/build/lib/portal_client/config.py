"""Where the portal is and which token to use.

Precedence: explicit arguments, then the environment (``PORTAL_URL``, ``PORTAL_TOKEN``), then
the config file (``PORTAL_CLIENT_CONFIG`` or ``~/.config/portal-client/config.toml``), then the
default URL of a portal started on this machine.
"""

from __future__ import annotations

import json
import os
import stat
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

DEFAULT_URL = "http://127.0.0.1:8080"


def config_path() -> Path:
    explicit = os.environ.get("PORTAL_CLIENT_CONFIG")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / "portal-client" / "config.toml"


@dataclass
class Settings:
    url: str
    token: str | None


def _read_file(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path} is not valid TOML: {e}") from e
    unknown = set(data) - {"url", "token"}
    if unknown:
        raise ValueError(f"{path}: unknown settings {sorted(unknown)}; expected url and token")
    return data


def load(url: str | None = None, token: str | None = None) -> Settings:
    file = _read_file(config_path())
    url = url or os.environ.get("PORTAL_URL") or file.get("url") or DEFAULT_URL
    token = token or os.environ.get("PORTAL_TOKEN") or file.get("token")
    return Settings(url=url.rstrip("/"), token=token)


def save(url: str, token: str) -> Path:
    """Writes the config file, readable only by its owner (it holds a secret)."""
    path = config_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    # JSON strings are valid TOML basic strings.
    text = f"url = {json.dumps(url)}\ntoken = {json.dumps(token)}\n"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, stat.S_IRUSR | stat.S_IWUSR)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, stat.S_IRUSR | stat.S_IWUSR)
    return path
