"""The Robot Benchmark Portal starter kit: download a release, train offline, validate,
submit and watch (`docs/get-started.md`)."""

__all__ = ["ApiError", "Client", "Release"]
__version__ = "0.1.0"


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
