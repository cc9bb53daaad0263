"""ICP: sensor poses estimated by scan-to-scan registration (``--poses icp``), for logs that record none.
The conversion (and the export of a log's sweeps) applies it through :func:`posed_frames`; its settings,
:class:`IcpSettings`, are the ``[icp]`` section of the grid configuration (``gridgen.config``).

``estimate_poses(frames)`` registers each sweep onto the previous one (point-to-plane ICP, coarse to
fine, seeded with a constant-velocity guess) and chains the relative motions, so that the first
sweep's sensor frame is the world. open3d's ICP is used when the optional extra is installed;
otherwise a NumPy solver with a numba voxel-hash nearest-neighbour search does the same job.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator

import numba
import numpy as np

from gridgen.config import GridConfig, IcpSettings
from gridgen.errors import FrameError, FrameErrorHandler, raise_error
from gridgen.frame import Frame
from gridgen.geometry import crop_range
from gridgen.sources.base import ESTIMATED_POSES, KISS_ICP_SETTINGS, LogSource, SourceOptions

_KEY_OFFSET = 1 << 20  # cell indices in [-2^20, 2^20) pack into one int64
_KEY_BASE = 1 << 21


def have_open3d() -> bool:
    """Whether the optional open3d extra is importable."""
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


def estimate_poses(
    frames: Iterable[Frame], settings: IcpSettings | None = None, on_error: FrameErrorHandler = raise_error
) -> Iterator[Frame]:
    """The same frames with ``sensor_pose`` replaced by ICP odometry (first sweep = world origin).

    A sweep that cannot be registered (too few correspondences) goes to ``on_error`` and is
    dropped; the next sweep is then registered against the last good one. The conversion applies it
    through :func:`posed_frames` when ``poses="icp"``.
    """
    return _estimate(frames, settings or IcpSettings(), on_error)


def _estimate(frames: Iterable[Frame], settings: IcpSettings, on_error: FrameErrorHandler) -> Iterator[Frame]:
    register = _register_open3d if _use_open3d(settings) else register_numpy
    previous: np.ndarray | None = None
    pose = np.eye(4)
    velocity = np.eye(4)  # last relative motion, the next initial guess (constant velocity)
    skipped = 0
    for frame in frames:
        points = crop_range(
            frame.points[:, :3].astype(np.float64), settings.min_range_m, settings.max_range_m
        )
        if previous is not None:
            guess = np.linalg.matrix_power(velocity, skipped + 1)
            try:
                relative, matched = register(points, previous, guess, settings)
                if matched < settings.min_correspondences:
                    raise FrameError(
                        frame.source,
                        f"ICP lost track: only {matched} correspondences",
                        frame=frame.index,
                    )
            except FrameError as err:
                on_error(err)
                if too_sparse(previous, settings) or skipped + 1 >= settings.max_lost_sweeps:
                    pose = pose @ guess  # dead-reckon to this sweep and register the next ones against it
                    previous, skipped = points, 0
                else:
                    skipped += 1
                continue
            pose = pose @ relative
            velocity = _fractional_motion(relative, skipped + 1)
            skipped = 0
        previous = points
        yield dataclasses.replace(frame, sensor_pose=pose.copy())


def too_sparse(points: np.ndarray, settings: IcpSettings) -> bool:
    """Whether a reference sweep has too few registration targets (after downsampling) to ever match."""
    return len(voxel_downsample(points, settings.voxel_m / 2)) < settings.min_correspondences


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel: the centroid of the points in it."""
    if len(points) == 0:
        return points.reshape(0, 3)
    keys = cell_keys(np.floor(points / voxel).astype(np.int64))
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    for axis in range(3):
        sums[:, axis] = np.bincount(inverse, weights=points[:, axis], minlength=len(counts))
    return sums / counts[:, None]


def cell_keys(cells: np.ndarray) -> np.ndarray:
    """Pack (N, 3) integer cell indices into one int64 key each."""
    c = cells + _KEY_OFFSET
    return (c[:, 0] * _KEY_BASE + c[:, 1]) * _KEY_BASE + c[:, 2]


class VoxelHash:
    """Points bucketed by a cubic cell, for exact radius-limited neighbour queries."""

    def __init__(self, points: np.ndarray, cell: float) -> None:
        self.cell = float(cell)
        keys = cell_keys(np.floor(points / self.cell).astype(np.int64))
        order = np.argsort(keys, kind="stable")
        self.points = np.ascontiguousarray(points[order], dtype=np.float64)
        self.order = order
        sorted_keys = keys[order]
        self.keys, starts = np.unique(sorted_keys, return_index=True)
        self.starts = starts.astype(np.int64)
        self.ends = np.append(self.starts[1:], len(sorted_keys)).astype(np.int64)

    def nearest(self, queries: np.ndarray, max_dist: float) -> tuple[np.ndarray, np.ndarray]:
        """Index (into the original points; -1 if none) and squared distance of each query's nearest point
        within ``max_dist`` (which must not exceed the cell size)."""
        if max_dist > self.cell + 1e-12:
            raise ValueError(f"max_dist {max_dist} exceeds the cell size {self.cell}")
        idx, d2 = _nearest_kernel(
            np.ascontiguousarray(queries, dtype=np.float64),
            self.points,
            self.keys,
            self.starts,
            self.ends,
            self.cell,
            max_dist,
        )
        found = idx >= 0
        idx[found] = self.order[idx[found]]
        return idx, d2

    def covariances(self, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Covariance (N, 3, 3) and neighbour count of the points within ``radius`` of each stored point,
        in the original point order."""
        if radius > self.cell + 1e-12:
            raise ValueError(f"radius {radius} exceeds the cell size {self.cell}")
        cov, count = _covariance_kernel(self.points, self.keys, self.starts, self.ends, self.cell, radius)
        out_cov = np.empty_like(cov)
        out_count = np.empty_like(count)
        out_cov[self.order] = cov
        out_count[self.order] = count
        return out_cov, out_count


@numba.njit(cache=True, nogil=True)
def _cell_slot(keys: np.ndarray, cx: int, cy: int, cz: int) -> int:
    """Position of cell (cx, cy, cz) in the sorted unique ``keys``, or -1."""
    key = ((cx + _KEY_OFFSET) * _KEY_BASE + (cy + _KEY_OFFSET)) * _KEY_BASE + (cz + _KEY_OFFSET)
    lo = 0
    hi = keys.shape[0]
    while lo < hi:  # binary search, written out: np.searchsorted costs far more per scalar call here
        mid = (lo + hi) >> 1
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    if lo < keys.shape[0] and keys[lo] == key:
        return lo
    return -1


@numba.njit(cache=True, nogil=True)
def _nearest_kernel(queries, points, keys, starts, ends, cell, max_dist):
    n = queries.shape[0]
    best_idx = np.full(n, -1, dtype=np.int64)
    best_d2 = np.full(n, np.inf)
    limit = max_dist * max_dist
    for i in range(n):
        qx, qy, qz = queries[i, 0], queries[i, 1], queries[i, 2]
        cx = int(np.floor(qx / cell))
        cy = int(np.floor(qy / cell))
        cz = int(np.floor(qz / cell))
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    slot = _cell_slot(keys, cx + dx, cy + dy, cz + dz)
                    if slot < 0:
                        continue
                    for j in range(starts[slot], ends[slot]):
                        ex = points[j, 0] - qx
                        ey = points[j, 1] - qy
                        ez = points[j, 2] - qz
                        d2 = ex * ex + ey * ey + ez * ez
                        if d2 <= limit and d2 < best_d2[i]:
                            best_d2[i] = d2
                            best_idx[i] = j
    return best_idx, best_d2


@numba.njit(cache=True, nogil=True)
def _covariance_kernel(points, keys, starts, ends, cell, radius):
    n = points.shape[0]
    cov = np.zeros((n, 3, 3))
    count = np.zeros(n, dtype=np.int64)
    limit = radius * radius
    s = np.zeros(3)
    ss = np.zeros((3, 3))
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        cx = int(np.floor(px / cell))
        cy = int(np.floor(py / cell))
        cz = int(np.floor(pz / cell))
        s[:] = 0.0
        ss[:, :] = 0.0
        m = 0
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    slot = _cell_slot(keys, cx + dx, cy + dy, cz + dz)
                    if slot < 0:
                        continue
                    for j in range(starts[slot], ends[slot]):
                        e0 = points[j, 0] - px
                        e1 = points[j, 1] - py
                        e2 = points[j, 2] - pz
                        if e0 * e0 + e1 * e1 + e2 * e2 > limit:
                            continue
                        e = (e0, e1, e2)
                        for a in range(3):
                            s[a] += e[a]
                            for b in range(3):
                                ss[a, b] += e[a] * e[b]
                        m += 1
        count[i] = m
        for a in range(3):
            for b in range(3):
                cov[i, a, b] = ss[a, b] / m - (s[a] / m) * (s[b] / m)
    return cov, count


def estimate_normals(
    hashed: VoxelHash, radius: float, min_neighbours: int = 6
) -> tuple[np.ndarray, np.ndarray]:
    """Unit surface normals (N, 3) of the hashed points and whether each is trustworthy (planar enough)."""
    cov, count = hashed.covariances(radius)
    eigenvalues, eigenvectors = np.linalg.eigh(cov)
    normals = eigenvectors[:, :, 0]
    planar = eigenvalues[:, 0] < 0.25 * np.maximum(eigenvalues[:, 1], 1e-12)
    return normals, (count >= min_neighbours) & planar


def register_numpy(
    source: np.ndarray, target: np.ndarray, guess: np.ndarray, settings: IcpSettings
) -> tuple[np.ndarray, int]:
    """Point-to-plane ICP of ``source`` onto ``target`` (both (N, 3) in their own sensor frames).

    Returns the transform mapping source coordinates into target coordinates and the number of
    correspondences of the last iteration.
    """
    src = voxel_downsample(source, settings.voxel_m)
    dst = voxel_downsample(target, settings.voxel_m / 2)
    normals, good = estimate_normals(VoxelHash(dst, settings.normal_radius_m), settings.normal_radius_m)
    transform = guess.copy()
    matched = 0
    for max_dist, iterations in settings.stages:
        hashed = VoxelHash(dst, max_dist)  # cell = search radius: 27 small cells per query
        for _ in range(iterations):
            moved = src @ transform[:3, :3].T + transform[:3, 3]
            idx, _ = hashed.nearest(moved, max_dist)
            use = idx >= 0
            use[use] = good[idx[use]]
            matched = int(use.sum())
            if matched < 6:
                return transform, matched
            step = _point_to_plane_step(moved[use], dst[idx[use]], normals[idx[use]], max_dist / 3)
            transform = step @ transform
            if np.abs(step[:3, 3]).max() < 1e-5 and np.abs(step[:3, :3] - np.eye(3)).max() < 1e-6:
                break
    return transform, matched


def _point_to_plane_step(p: np.ndarray, q: np.ndarray, n: np.ndarray, scale: float) -> np.ndarray:
    """One Gauss-Newton step (Cauchy-weighted) minimising sum (n · (R p + t - q))^2 over a small twist."""
    residual = np.einsum("ij,ij->i", p - q, n)
    jac = np.hstack([np.cross(p, n), n])
    weight = 1.0 / (1.0 + (residual / scale) ** 2)
    jw = jac * weight[:, None]
    try:
        twist = np.linalg.solve(jw.T @ jac + 1e-9 * np.eye(6), -(jw.T @ residual))
    except np.linalg.LinAlgError:
        return np.eye(4)
    step = np.eye(4)
    step[:3, :3] = _rotation_from_vector(twist[:3])
    step[:3, 3] = twist[3:]
    return step


def _rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation by angle |w| about axis w/|w|."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * (kx @ kx)


def _fractional_motion(relative: np.ndarray, steps: int) -> np.ndarray:
    """The per-sweep motion when ``relative`` spans ``steps`` sweeps (linear in the rotation vector)."""
    if steps == 1:
        return relative
    r = relative[:3, :3]
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = np.linalg.norm(axis)
    out = np.eye(4)
    if norm > 1e-12:
        out[:3, :3] = _rotation_from_vector(axis / norm * angle / steps)
    out[:3, 3] = relative[:3, 3] / steps
    return out


def _use_open3d(settings: IcpSettings) -> bool:
    if settings.backend == "numpy":
        return False
    if settings.backend == "open3d" and not have_open3d():
        raise ImportError("IcpSettings(backend='open3d') needs the open3d extra: pip install -e '.[open3d]'")
    return have_open3d()


def _register_open3d(
    source: np.ndarray, target: np.ndarray, guess: np.ndarray, settings: IcpSettings
) -> tuple[np.ndarray, int]:
    """The same coarse-to-fine point-to-plane registration with open3d."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)).voxel_down_sample(settings.voxel_m)
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)).voxel_down_sample(settings.voxel_m / 2)
    dst.estimate_normals(o3d.geometry.KDTreeSearchParamRadius(settings.normal_radius_m))
    transform = guess.copy()
    result = None
    for max_dist, iterations in settings.stages:
        result = reg.registration_icp(
            src,
            dst,
            max_dist,
            transform,
            reg.TransformationEstimationPointToPlane(reg.CauchyLoss(max_dist / 3)),
            reg.ICPConvergenceCriteria(max_iteration=iterations),
        )
        transform = np.asarray(result.transformation)
    matched = len(result.correspondence_set) if result is not None else 0
    return transform, matched


def icp_settings(pairs: Iterable[tuple[str, object]]) -> IcpSettings:
    """The defaults with ``--icp KEY=VALUE`` pairs (``SourceOptions.icp``) applied, coerced like a file's."""
    return GridConfig().with_icp(pairs).icp


def posed_frames(log: LogSource, on_error: FrameErrorHandler = raise_error) -> Iterator[Frame]:
    """A log's checked sweeps with the poses the conversion uses: the log's own, or with ``poses="icp"``
    (``"kiss-icp"``) an ICP (KISS-ICP) estimate under the log's ``icp`` settings (checked after it)."""
    if log.options.poses not in ESTIMATED_POSES:
        return log.frames(on_error)
    settings = icp_settings(log.options.icp)
    if log.options.poses == "kiss-icp":
        from gridgen.kiss_odometry import estimate_poses_kiss

        estimated = estimate_poses_kiss(log.read_frames(on_error), settings, on_error)
    else:
        estimated = estimate_poses(log.read_frames(on_error), settings, on_error)
    return log.checked(estimated, on_error)


def mode_settings(settings: IcpSettings, poses: str) -> IcpSettings:
    """The settings pose mode ``poses`` uses: all of them for ``icp``, the range crop for ``kiss-icp``
    (the rest at their defaults), so that a shard records and digests only what shaped its poses."""
    if poses == "kiss-icp":
        return IcpSettings(**{key: getattr(settings, key) for key in KISS_ICP_SETTINGS})
    return settings


def estimated_pose_settings(config: GridConfig, source: SourceOptions) -> tuple[GridConfig, SourceOptions]:
    """The grid configuration and reader options of a command whose poses are estimated, with one set of ICP
    settings (the configuration's ``[icp]``, then ``source.icp`` over it, cut to what the pose mode uses) in
    both; ``--poses kiss-icp`` without its library is refused here, up front (not once per log)."""
    if source.poses == "kiss-icp":
        from gridgen.kiss_odometry import require_kiss_icp

        require_kiss_icp()
    config = config.with_icp(source.icp)
    config = dataclasses.replace(config, icp=mode_settings(config.icp, source.poses))
    return config, dataclasses.replace(source, icp=config.icp.changes())
