"""Clients of the server: the Python client (sync and async); the fleet replay tool and the load
tester come next."""

from drivemamba.clients.client import AsyncDriveMambaClient, DriveMambaClient, ServerError, Stream

__all__ = ["AsyncDriveMambaClient", "DriveMambaClient", "ServerError", "Stream"]
