"""Where a drive's per-shot arrays live: in memory, or in memory-mapped scratch files.

    store = ShotStore.for_drive(project, n_points)   # [memory] shots: "auto", "ram" or "disk"
    x = store.keep(x_scanner)                        # on disk: a read-only np.memmap of it

A drive's shots (scanner points, times, the navigation at each shot, node indices and
fractions: about 92 B a shot) are written once, as they are read, and never changed. On disk
they are files in a temporary folder that the operating system pages in while a stage reads
them and drops under memory pressure, so no stage holds a whole drive in the process's own
memory: the association and the export go through a run in chunks, the factors take the
patches' sample shots. The tiles' Dask workers on the same machine (or on a file system they
share) map the same files: a tile goes to its worker as file names and shot indices, not as
copies of its shots (:func:`mapped_state`).

The folder is removed when the store is closed, or once neither it nor any array of it is in
use, and at exit.
"""

from __future__ import annotations

import shutil
import tempfile
import weakref
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from graphcal.config import Project
from graphcal.errors import ConfigError, InputError


class StoreWriter:
    """Writes a store's files into ``folder``, their names starting with ``tag``. Picklable: a
    Dask worker that reads a run writes into the store of the process that asked for it."""

    on_disk = True

    def __init__(self, folder: str | None, tag: str, parent: str | None) -> None:
        self.folder, self.tag, self.parent = folder, tag, parent
        self.files = 0  # arrays kept, and their bytes
        self.bytes = 0
        self._made = 0

    def check_room(self, n_bytes: int, source: str, n_points: int) -> None:
        """Refuse to store a file whose ``n_points`` (``n_bytes`` in the store) would not fit in
        the folder: a corrupt count in a LAZ header, or a folder too small for the drive."""
        free = shutil.disk_usage(self._ensure_folder()).free
        if n_bytes > free:
            raise InputError(f"{source}: its header counts {n_points:,} points, "
                             f"{n_bytes / 1e9:,.1f} GB in the shot store, more than the "
                             f"{free / 1e9:,.1f} GB free in {self.folder}; if the count is wrong "
                             "the file is corrupt (export it again), else give [memory] "
                             "scratch_dir a folder with room")

    def _ensure_folder(self) -> str:
        """The folder the files go to (made when needed, by a store)."""
        return str(self.folder)

    def empty(self, shape: tuple[int, ...], dtype: Any) -> NDArray[Any]:
        """A new array to fill (a writable map of a new file); :meth:`seal` it."""
        path = self._new_file()
        try:
            return np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
        except OSError as exc:
            raise self._full(exc) from None

    def seal(self, array: NDArray[Any]) -> NDArray[Any]:
        """A filled :meth:`empty` array, read-only from here on."""
        if not isinstance(array, np.memmap):
            return array
        array.flush()
        self.files += 1
        self.bytes += array.nbytes
        return self._mapped(str(array.filename))

    def discard(self, array: NDArray[Any]) -> None:
        """Drop the file of an :meth:`empty` array no longer needed (a scratch one)."""
        if isinstance(array, np.memmap) and array.filename is not None:
            Path(array.filename).unlink(missing_ok=True)

    def keep(self, array: NDArray[Any]) -> NDArray[Any]:
        """A read-only memory map of a copy of ``array``."""
        path = self._new_file()
        try:
            np.save(path, np.ascontiguousarray(array))
        except OSError as exc:
            raise self._full(exc) from None
        self.files += 1
        self.bytes += array.nbytes
        return self._mapped(str(path))

    def _new_file(self) -> Path:
        self._made += 1
        return Path(self._ensure_folder()) / f"{self.tag}{self._made:05d}.npy"

    def _full(self, exc: OSError) -> ConfigError:
        free = shutil.disk_usage(self.folder).free if self.folder else 0
        return ConfigError(f"[memory] scratch_dir {self.parent or tempfile.gettempdir()}: cannot "
                           f"write the shot store ({exc.strerror}; {free / 1e9:.1f} GB free, a "
                           "drive needs about 92 B a point); give a folder with room, or "
                           "shots = \"ram\"")

    def _mapped(self, path: str) -> np.memmap:
        return _map(path)


class ShotStore(StoreWriter):
    """Keeps per-shot arrays in memory (``directory`` None) or as memory-mapped ``.npy`` files
    in a temporary folder under ``directory`` ("" for the system's temporary folder)."""

    def __init__(self, directory: str | None = None) -> None:
        super().__init__(None, "", directory)
        self._removal: weakref.finalize | None = None  # of the folder, once it is made

    @classmethod
    def for_drive(cls, project: Project, n_points: int) -> ShotStore:
        """The store the project's ``[memory]`` section asks for, for a drive of ``n_points``."""
        cfg = project.config.memory
        disk = cfg.shots == "disk" or (cfg.shots == "auto" and n_points > cfg.auto_disk_points)
        return cls(cfg.scratch_dir or "") if disk else cls()

    @property
    def on_disk(self) -> bool:  # type: ignore[override]
        return self.parent is not None

    @property
    def where(self) -> str:
        """For the protocol: where the shots are, and how much of them."""
        if not self.on_disk:
            return "in memory"
        folder = self.parent or tempfile.gettempdir()
        return (f"memory-mapped scratch files in {folder} ({self.bytes / 1e9:.2f} GB, removed at "
                "the end)")

    def empty(self, shape: tuple[int, ...], dtype: Any) -> NDArray[Any]:
        return super().empty(shape, dtype) if self.on_disk else np.empty(shape, dtype)

    def keep(self, array: NDArray[Any]) -> NDArray[Any]:
        """``array`` itself in memory; on disk a read-only memory map of a copy of it."""
        return super().keep(array) if self.on_disk else array

    def writer(self, tag: str) -> StoreWriter:
        """A writer of files into this store (its names start with ``tag``, unique per writer),
        for another process; :meth:`adopt` what it sends back."""
        return StoreWriter(self._ensure_folder(), tag, self.parent)

    def adopt(self, array: Any) -> Any:
        """A memory map another process wrote with :meth:`writer`, as one of this store's."""
        if not is_mapped(array):
            return array
        self.files += 1
        self.bytes += array.nbytes
        return self._mapped(getattr(array, _WHOLE))

    def _ensure_folder(self) -> str:
        if self._removal is None:
            parent = self.parent or None
            try:
                self.folder = tempfile.mkdtemp(prefix="graphcal-shots-", dir=parent)
            except OSError as exc:
                raise ConfigError(f"[memory] scratch_dir {parent or tempfile.gettempdir()}: "
                                  f"cannot make the shot store there ({exc.strerror}); give a "
                                  "writable folder, or shots = \"ram\"") from None
            # Removed when the store is collected (a drive whose reading failed half-way) or at
            # exit, without TemporaryDirectory's warning about an implicit clean-up.
            self._removal = weakref.finalize(self, shutil.rmtree, self.folder, True)
        return str(self.folder)

    def _mapped(self, path: str) -> np.memmap:
        mapped = _map(path)
        mapped.graphcal_store = self  # the folder stays while an array of it is in use
        return mapped

    def close(self) -> None:
        """Remove the folder (memory maps still open keep their data until they are dropped)."""
        if self._removal is not None:
            self._removal()


def mapped_state(array: NDArray[Any] | None) -> Any:
    """What to pickle of an array: a memory map of a whole ``.npy`` file as its file name (the
    receiver maps the same file), anything else as itself."""
    path = getattr(array, _WHOLE, None)  # views of the map do not carry it
    return _Mapped(path) if path is not None else array


def mapped_dict(state: dict[str, Any]) -> dict[str, Any]:
    """An object's ``__dict__`` to pickle, each memory map of a store as its file name."""
    return {k: mapped_state(v) for k, v in state.items()}


def restored_dict(state: dict[str, Any]) -> dict[str, Any]:
    """The ``__dict__`` of :func:`mapped_dict`'s result."""
    return {k: restored(v) for k, v in state.items()}


def is_mapped(array: Any) -> bool:
    """Whether ``array`` is a whole file of a store (see :meth:`ShotStore.keep`)."""
    return getattr(array, _WHOLE, None) is not None


def restored(state: Any) -> Any:
    """The array of :func:`mapped_state`'s result."""
    return _map(state.path) if isinstance(state, _Mapped) else state


_WHOLE = "graphcal_store_file"


def _map(path: str) -> np.memmap:
    array = np.load(path, mmap_mode="r")
    setattr(array, _WHOLE, path)
    return array


class _Mapped:
    __slots__ = ("path",)

    def __init__(self, path: str) -> None:
        self.path = path

    def __getstate__(self) -> str:
        return self.path

    def __setstate__(self, path: str) -> None:
        self.path = path
