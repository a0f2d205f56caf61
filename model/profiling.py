"""Wall-clock time per named section of a forward pass, for the per-module runtime table.

The model wraps its stages in ``section(name)``; with no timer installed (the default, and
always while tracing or exporting) that is a no-op context, so it costs nothing and leaves no
trace in an exported graph.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from collections.abc import Iterator

_active: SectionTimer | None = None


class SectionTimer:
    """Collects seconds per section name while installed with ``with SectionTimer() as t:``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._previous: SectionTimer | None = None

    def __enter__(self) -> SectionTimer:
        global _active
        self._previous, _active = _active, self
        return self

    def __exit__(self, *exc) -> None:
        global _active
        _active = self._previous


@contextlib.contextmanager
def _timed(timer: SectionTimer, name: str) -> Iterator[None]:
    start = time.perf_counter()
    try:
        yield
    finally:
        timer.seconds[name] += time.perf_counter() - start


def section(name: str) -> contextlib.AbstractContextManager:
    """Time the enclosed code under ``name`` if a SectionTimer is installed."""
    return _timed(_active, name) if _active is not None else contextlib.nullcontext()
