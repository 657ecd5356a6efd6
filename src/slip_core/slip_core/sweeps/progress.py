"""The one progress bar of the stack (tqdm, on stderr): long offline work shows how far it is."""

from __future__ import annotations

from collections.abc import Iterable

from tqdm import tqdm


def progress(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "", unit: str = "it",
             enabled: bool = True):
    """Return a tqdm bar over iterable (or a manual bar: ``update(n)``), silent when not enabled."""
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=not enabled)
