"""A tf buffer for offline logs: every /tf and /tf_static transform, looked up at any time in the log.

Each child frame has one parent (the tf tree rule). A dynamic transform is interpolated between its
two nearest samples (linear translation, quaternion slerp); a static one holds at every time. A lookup
chains child -> parent transforms up to the common ancestor of the two frames. It never extrapolates:
a time outside a transform's samples is an error, as is a chain that does not connect the frames.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from gridgen.errors import GridgenError
from gridgen.geometry import invert, matrix_to_quaternion, slerp, transform_matrix


class TfError(GridgenError, LookupError):
    """A transform cannot be looked up (unknown frame, broken chain, time outside the samples)."""


class TfExtrapolationError(TfError):
    """The frames are connected, but a transform on the chain has no samples around the asked time."""


@dataclass
class _Edge:
    """The transform parent <- child: static, or time-stamped samples (sorted on first lookup)."""

    parent: str
    static: bool
    times: list[int] = field(default_factory=list)
    translations: list[np.ndarray] = field(default_factory=list)
    rotations: list[np.ndarray] = field(default_factory=list)
    _arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Samples as time-sorted arrays (times, (K, 3) translations, (K, 4) quaternions x, y, z, w)."""
        if self._arrays is None:
            t = np.asarray(self.times, dtype=np.int64)
            order = np.argsort(t, kind="stable")
            self._arrays = (
                t[order],
                np.asarray(self.translations, dtype=np.float64).reshape(-1, 3)[order],
                np.asarray(self.rotations, dtype=np.float64).reshape(-1, 4)[order],
            )
        return self._arrays


def frame_name(name: str) -> str:
    """tf frame ids with and without the ROS 1 leading slash are the same frame."""
    return name[1:] if name.startswith("/") else name


class TfBuffer:
    """Transforms of a whole log, for lookups at any time it covers."""

    def __init__(self) -> None:
        self._edges: dict[str, _Edge] = {}

    def __len__(self) -> int:
        return len(self._edges)

    def add(
        self,
        parent: str,
        child: str,
        t_ns: int,
        translation: Iterable[float],
        rotation: Iterable[float],
        static: bool = False,
    ) -> None:
        """Record the pose of ``child`` in ``parent`` at ``t_ns`` (rotation as quaternion x, y, z, w).

        A static transform replaces any earlier samples of that edge and holds at every time. Raises
        TfError for a second parent of ``child``, ValueError for a non-finite or zero quaternion sample.
        """
        t = np.asarray(list(translation), dtype=np.float64)
        q = np.asarray(list(rotation), dtype=np.float64)
        if t.shape != (3,) or q.shape != (4,) or not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise ValueError(f"bad transform {parent!r} -> {child!r} at {t_ns} ns: {t}, {q}")
        if not np.linalg.norm(q) > 0:
            raise ValueError(f"zero quaternion in transform {parent!r} -> {child!r} at {t_ns} ns")
        parent, child = frame_name(parent), frame_name(child)
        if parent == child:
            raise TfError(f"transform from frame {child!r} to itself")
        edge = self._edges.get(child)
        if edge is None:
            edge = self._edges[child] = _Edge(parent, static)
        elif edge.parent != parent:
            raise TfError(f"frame {child!r} has two parents: {edge.parent!r} and {parent!r}")
        elif edge.static and not static:
            return  # a transform also latched on /tf_static: the static one wins
        elif static and not edge.static:
            edge.static = True
        if static:  # a re-published static transform replaces the old one
            edge.times, edge.translations, edge.rotations = [0], [t], [q]
        else:
            edge.times.append(int(t_ns))
            edge.translations.append(t)
            edge.rotations.append(q)
        edge._arrays = None

    def add_matrix(
        self, parent: str, child: str, t_ns: int, transform: np.ndarray, static: bool = False
    ) -> None:
        """:meth:`add` for a 4x4 transform parent <- child."""
        transform = np.asarray(transform, dtype=np.float64)
        self.add(parent, child, t_ns, transform[:3, 3], matrix_to_quaternion(transform[:3, :3]), static)

    @property
    def frames(self) -> set[str]:
        """Every frame named by some transform."""
        return set(self._edges) | {e.parent for e in self._edges.values()}

    def parent(self, frame: str) -> str | None:
        """Parent of ``frame`` (None at a root or for an unknown frame)."""
        edge = self._edges.get(frame_name(frame))
        return edge.parent if edge else None

    def ancestors(self, frame: str) -> list[str]:
        """``frame`` then its parent, grandparent, ... up to its root."""
        chain = [frame_name(frame)]
        while (up := self.parent(chain[-1])) is not None:
            if up in chain:
                raise TfError(f"tf loop: {' -> '.join([*chain, up])}")
            chain.append(up)
        return chain

    def root(self, frame: str) -> str:
        """The root of the tree that holds ``frame``."""
        return self.ancestors(frame)[-1]

    def roots(self) -> list[str]:
        """Roots of every tree in the buffer, sorted."""
        return sorted({self.root(f) for f in self.frames})

    def time_range(self, child: str) -> tuple[int, int] | None:
        """First and last sample time of the dynamic transform into ``child`` (None when static)."""
        edge = self._edges.get(frame_name(child))
        if edge is None or edge.static:
            return None
        times = edge.arrays()[0]
        return int(times[0]), int(times[-1])

    def _edge_at(self, child: str, t_ns: int) -> np.ndarray:
        """The transform parent <- child at ``t_ns`` (4x4)."""
        edge = self._edges[child]
        times, trans, rots = edge.arrays()
        if edge.static:
            return transform_matrix(trans[0], rots[0])
        i = int(np.searchsorted(times, t_ns, side="left"))
        if i < len(times) and times[i] == t_ns:
            return transform_matrix(trans[i], rots[i])
        if i == 0 or i == len(times):
            raise TfExtrapolationError(
                f"no transform {edge.parent!r} -> {child!r} at {t_ns} ns: it is known from {times[0]} "
                f"to {times[-1]} ns (no extrapolation)"
            )
        t0, t1 = int(times[i - 1]), int(times[i])
        u = (t_ns - t0) / (t1 - t0)
        translation = (1 - u) * trans[i - 1] + u * trans[i]
        return transform_matrix(translation, slerp(rots[i - 1], rots[i], u))

    def lookup(self, target: str, source: str, t_ns: int) -> np.ndarray:
        """The 4x4 transform target <- source at ``t_ns`` (maps points in ``source`` into ``target``)."""
        target, source = frame_name(target), frame_name(source)
        known = self.frames
        for name in (target, source):
            if name not in known:
                listing = ", ".join(sorted(known)) or "none"
                raise TfError(f"frame {name!r} is not in the tf tree (frames: {listing})")
        up_source = self.ancestors(source)
        up_target = self.ancestors(target)
        common = next((f for f in up_source if f in up_target), None)
        if common is None:
            raise TfError(
                f"no tf chain from {source!r} to {target!r}: {source!r} leads to root {up_source[-1]!r} "
                f"({' -> '.join(up_source)}), {target!r} to root {up_target[-1]!r} "
                f"({' -> '.join(up_target)})"
            )
        common_from_source = self._chain(up_source, common, t_ns)
        common_from_target = self._chain(up_target, common, t_ns)
        return invert(common_from_target) @ common_from_source

    def _chain(self, ancestors: list[str], stop: str, t_ns: int) -> np.ndarray:
        """The transform stop <- ancestors[0], composed edge by edge."""
        out = np.eye(4)
        for child in ancestors:
            if child == stop:
                break
            out = self._edge_at(child, t_ns) @ out
        return out


__all__ = ["TfBuffer", "TfError", "TfExtrapolationError", "frame_name"]
