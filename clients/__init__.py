"""Clients of the server: the Python client (``client``: sync and async), the fleet replay tool
(``replay``, ``drivemamba replay``) and the load tester (``loadtest``, ``drivemamba loadtest``).

The client's names are imported on first use (PEP 562): the client reads the server's pydantic
schemas, which pull in torch, and ``drivemamba --help`` imports this package for its commands.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivemamba.clients.client import AsyncDriveMambaClient, DriveMambaClient, ServerError, Stream

__all__ = ["AsyncDriveMambaClient", "DriveMambaClient", "ServerError", "Stream"]


def __getattr__(name: str):
    if name in __all__:
        return getattr(importlib.import_module("drivemamba.clients.client"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
