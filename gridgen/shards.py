"""HDF5 sequence shards, format v1: one file per log, written under a temporary name, renamed when complete.

Layout (documented for users in ``data/README.md``):

- file attributes: ``format="gridgen-shard"``, ``format_version=1``, ``log_name``, ``source_format``,
  ``source_path``, ``grid_size``, ``resolution_m``, ``frame_mode``, ``config`` (JSON), ``gridgen_version``,
  ``created_utc``, ``pose_source`` and ``n_frames``;
- ``masses`` uint8 (N, 2, H, W): channel 0 = m_O, 1 = m_F, value round(255·m) with m_O + m_F ≤ 255 kept
  after rounding; one frame per chunk, gzip-compressed;
- ``timestamps_ns`` int64 (N,); ``poses`` float64 (N, 4, 4), the grid frame in the log's world frame;
- optional ``measurements`` uint8 (N, H, W): the sweep's labels (0 unknown, 1 occupied, 2 free, 3 ego);
- optional ``boxes``: table (frame, track_id, category, x, y, length, width, yaw, speed_mps, moving) in the
  grid frame of its frame.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gridgen.config import GridConfig
from gridgen.errors import ShardError

FORMAT = "gridgen-shard"
FORMAT_VERSION = 1
PARTIAL_SUFFIX = ".partial"

SHARD_BOX_DTYPE = np.dtype(
    [
        ("frame", "<i4"),
        ("track_id", "<i8"),
        ("category", "S16"),
        ("x", "<f4"),
        ("y", "<f4"),
        ("length", "<f4"),
        ("width", "<f4"),
        ("yaw", "<f4"),
        ("speed_mps", "<f4"),
        ("moving", "?"),
    ]
)

REQUIRED_ATTRS = (
    "format",
    "format_version",
    "log_name",
    "source_format",
    "source_path",
    "grid_size",
    "resolution_m",
    "frame_mode",
    "config",
    "gridgen_version",
    "created_utc",
)


def quantize_masses(m_o: np.ndarray, m_f: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float masses → (2, H, W) uint8 round(255·m), with m_O + m_F ≤ 255 kept after rounding."""
    if out is None:
        out = np.empty((2, *m_o.shape), dtype=np.uint8)
    q_o = np.rint(np.clip(m_o, 0.0, 1.0) * 255.0)
    q_f = np.rint(np.clip(m_f, 0.0, 1.0) * 255.0)
    np.minimum(q_f, 255.0 - q_o, out=q_f)
    out[0] = q_o
    out[1] = q_f
    return out


def dequantize_masses(masses: np.ndarray) -> np.ndarray:
    """uint8 masses → float32 in [0, 1]."""
    return masses.astype(np.float32) * np.float32(1.0 / 255.0)


def partial_path(path: Path) -> Path:
    """The temporary name a shard is written under until it is complete."""
    return path.with_name(f".{path.name}{PARTIAL_SUFFIX}")


class ShardWriter:
    """Streams grids into a shard; only a complete shard ever carries its final name.

    Use as a context manager: on a clean exit the file is flushed, fsynced and renamed; on an exception the
    temporary file is removed. Frames are buffered in blocks so memory stays flat in log length.
    """

    def __init__(
        self,
        path: str | Path,
        config: GridConfig,
        *,
        log_name: str,
        source_format: str,
        source_path: str,
        store_measurements: bool = False,
        attrs: dict[str, Any] | None = None,
        compression_level: int = 4,
        block: int = 32,
    ) -> None:
        self.path = Path(path)
        self.config = config
        self.store_measurements = store_measurements
        self._tmp = partial_path(self.path)
        self._size = config.grid.size
        self._block = block
        self._n = 0
        self._boxes: list[np.ndarray] = []
        self._buf_masses = np.empty((block, 2, self._size, self._size), dtype=np.uint8)
        self._buf_labels = np.empty((block, self._size, self._size), dtype=np.uint8)
        self._buf_t = np.empty(block, dtype=np.int64)
        self._buf_pose = np.empty((block, 4, 4), dtype=np.float64)
        self._fill = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = h5py.File(self._tmp, "w")
        self._init_file(log_name, source_format, source_path, attrs or {}, compression_level)

    def _init_file(
        self, log_name: str, source_format: str, source_path: str, attrs: dict[str, Any], level: int
    ) -> None:
        from gridgen import __version__

        f = self._file
        h = w = self._size
        f.attrs.update(
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "log_name": log_name,
                "source_format": source_format,
                "source_path": source_path,
                "grid_size": h,
                "resolution_m": self.config.grid.resolution_m,
                "frame_mode": self.config.grid.frame_mode,
                "config": self.config.to_json(),
                "gridgen_version": __version__,
                "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "pose_source": "log",
            }
        )
        for key, value in attrs.items():
            f.attrs[key] = value
        gz = {"compression": "gzip", "compression_opts": level}
        f.create_dataset(
            "masses", (0, 2, h, w), maxshape=(None, 2, h, w), dtype=np.uint8, chunks=(1, 2, h, w), **gz
        )
        f.create_dataset("timestamps_ns", (0,), maxshape=(None,), dtype=np.int64, chunks=(1024,))
        f.create_dataset("poses", (0, 4, 4), maxshape=(None, 4, 4), dtype=np.float64, chunks=(256, 4, 4))
        if self.store_measurements:
            f.create_dataset(
                "measurements", (0, h, w), maxshape=(None, h, w), dtype=np.uint8, chunks=(1, h, w), **gz
            )

    def __len__(self) -> int:
        return self._n + self._fill

    def append(
        self,
        m_o: np.ndarray,
        m_f: np.ndarray,
        t_ns: int,
        pose: np.ndarray,
        labels: np.ndarray | None = None,
        boxes: np.ndarray | None = None,
    ) -> None:
        """Add one frame: float masses (H, W), its time, the grid pose (4, 4), labels and grid-frame boxes."""
        k = self._fill
        quantize_masses(m_o, m_f, out=self._buf_masses[k])
        self._buf_t[k] = t_ns
        self._buf_pose[k] = pose
        if self.store_measurements:
            if labels is None:
                raise ShardError(f"{self.path}: store_measurements is on but frame {len(self)} has no labels")
            self._buf_labels[k] = labels
        if boxes is not None and len(boxes):
            table = np.zeros(len(boxes), dtype=SHARD_BOX_DTYPE)
            table["frame"] = len(self)
            for name in SHARD_BOX_DTYPE.names[1:]:
                table[name] = boxes[name]
            self._boxes.append(table)
        self._fill += 1
        if self._fill == self._block:
            self._flush()

    def _flush(self) -> None:
        if not self._fill:
            return
        f, n, k = self._file, self._n, self._fill
        names = ["masses", "timestamps_ns", "poses"] + (["measurements"] if self.store_measurements else [])
        buffers = [self._buf_masses, self._buf_t, self._buf_pose, self._buf_labels]
        for name, buf in zip(names, buffers, strict=False):
            ds = f[name]
            ds.resize(n + k, axis=0)
            ds[n : n + k] = buf[:k]
        self._n += k
        self._fill = 0

    def close(self) -> Path:
        """Finish the shard: write the box table, flush, fsync and rename to the final name."""
        self._flush()
        f = self._file
        boxes = np.concatenate(self._boxes) if self._boxes else np.zeros(0, dtype=SHARD_BOX_DTYPE)
        f.create_dataset("boxes", data=boxes, maxshape=(None,), chunks=True if len(boxes) else None)
        f.attrs["n_frames"] = self._n
        f.flush()
        f.close()
        with open(self._tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop the unfinished shard."""
        try:
            self._file.close()
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class Shard:
    """Read access to one shard; the HDF5 file is opened on first use (safe to pickle before that)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file: h5py.File | None = None
        with h5py.File(self.path, "r") as f:
            self.attrs = {k: _plain(v) for k, v in f.attrs.items()}
            check_attrs(self.path, self.attrs)
            if "masses" not in f:
                raise ShardError(f"{self.path}: no 'masses' dataset")
            self._len = int(f["masses"].shape[0])

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_file"] = None
        return state

    @property
    def file(self) -> h5py.File:
        """The open HDF5 file (opened lazily, once per process)."""
        if self._file is None:
            self._file = h5py.File(self.path, "r")
        return self._file

    def __len__(self) -> int:
        return self._len

    @property
    def config(self) -> GridConfig:
        """The configuration the grids were made with."""
        return GridConfig.from_json(self.attrs["config"])

    @property
    def log_name(self) -> str:
        return str(self.attrs["log_name"])

    def masses(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """uint8 (n, 2, H, W) masses of frames [start, stop)."""
        return self.file["masses"][start:stop]

    def grids(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """float32 (n, 2, H, W) masses in [0, 1] of frames [start, stop)."""
        return dequantize_masses(self.masses(start, stop))

    @property
    def timestamps_ns(self) -> np.ndarray:
        return self.file["timestamps_ns"][:]

    @property
    def poses(self) -> np.ndarray:
        return self.file["poses"][:]

    @property
    def has_measurements(self) -> bool:
        return "measurements" in self.file

    def measurements(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """uint8 (n, H, W) measurement labels (only with ``--store-measurements``)."""
        if not self.has_measurements:
            raise ShardError(f"{self.path}: no measurements stored (convert with --store-measurements)")
        return self.file["measurements"][start:stop]

    @property
    def boxes(self) -> np.ndarray:
        """The whole box table (empty when the log had no labels)."""
        return self.file["boxes"][:] if "boxes" in self.file else np.zeros(0, dtype=SHARD_BOX_DTYPE)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> Shard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_attrs(path: Path, attrs: dict[str, Any]) -> None:
    """Refuse a file that is not a gridgen shard of a supported version, naming what is wrong."""
    if attrs.get("format") != FORMAT:
        raise ShardError(f"{path}: not a gridgen shard (format attribute is {attrs.get('format')!r})")
    if int(attrs.get("format_version", -1)) != FORMAT_VERSION:
        raise ShardError(f"{path}: shard format version {attrs.get('format_version')} is not supported")
    missing = [k for k in REQUIRED_ATTRS if k not in attrs]
    if missing:
        raise ShardError(f"{path}: missing attributes {', '.join(missing)}")


def find_shards(root: str | Path) -> list[Path]:
    """Every complete shard (``*.h5``, not a temporary file) at or below ``root``, sorted."""
    root = Path(root)
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*.h5") if not p.name.startswith("."))


def iter_shards(root: str | Path) -> Iterator[Shard]:
    """Open every shard under ``root``."""
    for path in find_shards(root):
        yield Shard(path)


def _plain(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value
