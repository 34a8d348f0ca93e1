"""Mappings that keep a movie's per-frame meshes on disk, so memory does not grow with frames.

A movie of a few hundred frames of 100k-vertex surfaces holds gigabytes of meshes if every
wrap stays in memory until the end. :class:`SpillDict` keeps the ``keep`` values used last in
memory and the others pickled in a folder (exact: the bytes that went in come back, unlike a
round trip through OBJ text). :class:`WrapStore` maps each time index to ``(mesh, report)``
with the reports (small) in memory and the meshes in a :class:`SpillDict`. Both behave as plain
dictionaries when no folder is given.
"""

from __future__ import annotations

import os
import pickle
from collections import OrderedDict
from collections.abc import Iterator, MutableMapping
from pathlib import Path
from typing import Any

__all__ = ["SpillDict", "WrapStore"]


class SpillDict(MutableMapping):
    """A dictionary whose values live in a folder, the ``keep`` used last also in memory.

    Parameters
    ----------
    folder : path, optional
        Where values are pickled (created if needed; one file per key). None: every value
        stays in memory (a plain dictionary).
    keep : int
        How many values, the most recently set or read, stay in memory as well (>= 0).

    Notes
    -----
    Keys must be ints or short strings (they name the files). The files are removed when a
    key is deleted and by :meth:`clear`; the folder itself belongs to the caller.
    """

    def __init__(self, folder: str | os.PathLike | None = None, *, keep: int = 4):
        if keep < 0:
            raise ValueError(f"SpillDict: keep must be >= 0, got {keep}")
        self.folder = None if folder is None else Path(folder)
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
        self.keep = int(keep)
        self._keys: dict[Any, None] = {}  # insertion order of the keys
        self._memory: OrderedDict[Any, Any] = OrderedDict()  # least recently used first

    def _path(self, key) -> Path:
        return self.folder / f"{key}.pickle"

    def _remember(self, key, value) -> None:
        self._memory[key] = value
        self._memory.move_to_end(key)
        if self.folder is not None:
            while len(self._memory) > self.keep:
                self._memory.popitem(last=False)

    def __setitem__(self, key, value) -> None:
        if self.folder is not None:
            tmp = self._path(key).with_suffix(".tmp")
            with open(tmp, "wb") as fh:
                pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, self._path(key))
        self._keys[key] = None
        self._remember(key, value)

    def __getitem__(self, key):
        if key in self._memory:
            self._memory.move_to_end(key)
            return self._memory[key]
        if key not in self._keys:
            raise KeyError(key)
        with open(self._path(key), "rb") as fh:
            value = pickle.load(fh)
        self._remember(key, value)
        return value

    def __delitem__(self, key) -> None:
        del self._keys[key]
        self._memory.pop(key, None)
        if self.folder is not None:
            self._path(key).unlink(missing_ok=True)

    def __contains__(self, key) -> bool:
        return key in self._keys

    def __iter__(self) -> Iterator:
        return iter(list(self._keys))

    def __len__(self) -> int:
        return len(self._keys)

    def pop(self, key, *default):
        if key not in self._keys and default:
            return default[0]
        value = self[key]
        del self[key]
        return value

    def __repr__(self) -> str:
        where = "memory" if self.folder is None else str(self.folder)
        return f"SpillDict({len(self)} values, {len(self._memory)} in memory, {where})"


class WrapStore(MutableMapping):
    """Time index -> ``(mesh, report)``: reports in memory, meshes in a :class:`SpillDict`.

    Parameters
    ----------
    folder : path, optional
        Where the meshes are pickled; None keeps everything in memory.
    keep : int
        Meshes kept in memory as well (the most recently used).
    """

    def __init__(self, folder: str | os.PathLike | None = None, *, keep: int = 4):
        self.meshes = SpillDict(folder, keep=keep)
        self.reports: dict[int, dict] = {}

    def __setitem__(self, t, value) -> None:
        mesh, rep = value
        self.meshes[t] = mesh
        self.reports[t] = rep

    def __getitem__(self, t):
        if t not in self.reports:
            raise KeyError(t)
        return self.meshes[t], self.reports[t]

    def __delitem__(self, t) -> None:
        del self.meshes[t]
        del self.reports[t]

    def __contains__(self, t) -> bool:
        return t in self.reports

    def __iter__(self) -> Iterator:
        return iter(list(self.reports))

    def __len__(self) -> int:
        return len(self.reports)

    def mesh(self, t):
        """Frame ``t``'s mesh (read back from disk unless it is among the last used)."""
        if t not in self.reports:
            raise KeyError(t)
        return self.meshes[t]

    def report(self, t) -> dict:
        """Frame ``t``'s report, without reading its mesh."""
        return self.reports[t]

    def set_report(self, t, report: dict) -> None:
        """Replace frame ``t``'s report, keeping its mesh (not written again)."""
        if t not in self.reports:
            raise KeyError(t)
        self.reports[t] = report

    def pop(self, t, *default):
        if t not in self.reports and default:
            return default[0]
        value = self[t]
        del self[t]
        return value

    def __repr__(self) -> str:
        return f"WrapStore({len(self)} frames; meshes: {self.meshes!r})"
