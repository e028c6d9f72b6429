"""Bounded tables of the most recent entries (the per-session memos a replica keeps: held
trackers, costs, local records, owners): an OrderedDict whose oldest entries drop beyond a limit."""

from __future__ import annotations

from collections import OrderedDict


def put_recent(table: OrderedDict, key, value, limit: int) -> None:
    """table[key] = value as the most recent entry, dropping the oldest beyond `limit`."""
    table[key] = value
    table.move_to_end(key)
    while len(table) > limit:
        table.popitem(last=False)
