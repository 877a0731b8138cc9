"""The Robot Benchmark Portal starter kit: download a release, train offline, validate,
submit and watch (`docs/get-started.md`)."""

from .api import ApiError, Client
from .loader import Release

__all__ = ["ApiError", "Client", "Release"]
__version__ = "0.1.0"
