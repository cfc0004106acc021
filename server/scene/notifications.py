"""Toasts in the browser for the client that clicked a panel button."""

from __future__ import annotations

from typing import Any

#: Seconds a toast stays: errors longer, so they can be read.
INFO_SECONDS = 6.0
ERROR_SECONDS = 12.0


def notify(event: Any, title: str, body: str, *, error: bool = False) -> None:
    """A toast for the client behind a viser GUI ``event`` (nothing when there is none):
    green for information, red for an ``error``."""
    client = getattr(event, "client", None)
    if client is None:
        return
    client.add_notification(title, body,
                            auto_close_seconds=ERROR_SECONDS if error else INFO_SECONDS,
                            color="red" if error else "green")
