"""Clients of the server: the Python client, the fleet replay tool and the load tester."""
