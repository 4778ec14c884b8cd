"""The model a server is serving, swapped atomically by ``/admin/reload``."""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

M = TypeVar("M")


class ModelSlot(Generic[M]):
    """``current`` is read per batch; :meth:`swap` replaces it atomically (a batch
    already running finishes on the old one)."""

    def __init__(self, model: M | None = None) -> None:
        self._model = model
        self._lock = threading.Lock()
        self.error: str | None = None  # why the last load failed, while none is loaded
        self.warmed = False
        self.reload_lock = threading.Lock()  # one reload at a time

    @property
    def current(self) -> M | None:
        return self._model

    def swap(self, model: M) -> M | None:
        with self._lock:
            old, self._model = self._model, model
            self.error = None
            return old
