"""The Robot Benchmark Portal starter kit: download a release, train offline, validate,
submit and watch (`docs/get-started.md`)."""

__all__ = ["ApiError", "Client", "Release"]

def _installed_version() -> str:
    # The portal serves the kit as `0.1.0+k<digest of its files>`: the label says which kit
    # this is. A checkout installed with `pip install -e` reports pyproject's plain version;
    # one imported without being installed has none.
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("portal-client")
    except PackageNotFoundError:
        return "0+unknown"


__version__ = _installed_version()


def __getattr__(name: str):
    # Imported when first used: serving a model (portal_client.bc) needs numpy only, not
    # requests or pyarrow.
    if name in ("ApiError", "Client"):
        from . import api

        return getattr(api, name)
    if name == "Release":
        from .loader import Release

        return Release
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
