"""KISS-ICP LiDAR odometry (``--poses kiss-icp``): sensor poses for logs that record none, from the
field's standard LiDAR odometry (the optional ``kiss-icp`` extra, module ``kiss_icp``).

``estimate_poses_kiss(frames, settings)`` feeds every sweep to one ``kiss_icp.kiss_icp.KissICP``
(scan-to-local-map registration with an adaptive threshold) and reads ``last_pose`` after each
``register_frame``; the first sweep's sensor frame is the world, as with ``--poses icp``. Of the ``[icp]``
settings only the range crop applies (``KISS_ICP_SETTINGS``: ``min_range_m`` and ``max_range_m`` become
KISS's ``data.min_range`` / ``data.max_range``); the voxel size is KISS's own default (max range / 100)
and every other KISS setting keeps its default. gridgen's frames carry no per-point times, so KISS's
deskewing is off and each sweep goes in with no timestamps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from gridgen.config import IcpSettings
from gridgen.errors import FrameError, FrameErrorHandler, UsageError, raise_error
from gridgen.frame import Frame
from gridgen.geometry import crop_range

INSTALL_HINT = "--poses kiss-icp needs the kiss-icp extra: pip install 'gridgen[kiss-icp]'"
MIN_POINTS = 50  # a sweep with fewer points in range gives KISS nothing to register


def have_kiss_icp() -> bool:
    """Whether the optional kiss-icp extra is importable."""
    try:
        import kiss_icp.kiss_icp  # noqa: F401
    except ImportError:
        return False
    return True


def require_kiss_icp() -> None:
    """Raise a one-line UsageError naming the extra when kiss_icp cannot be imported."""
    if not have_kiss_icp():
        raise UsageError(INSTALL_HINT)


def kiss_config(settings: IcpSettings) -> Any:
    """The ``KISSConfig`` for ``settings``: its range crop, deskew off, KISS's defaults otherwise."""
    require_kiss_icp()
    from kiss_icp.config import KISSConfig
    from kiss_icp.config.config import DataConfig

    config = KISSConfig(
        data=DataConfig(max_range=settings.max_range_m, min_range=settings.min_range_m, deskew=False)
    )
    if config.mapping.voxel_size is None:  # KISS's own default, as its load_config sets it
        config.mapping.voxel_size = float(config.data.max_range / 100.0)
    return config


def estimate_poses_kiss(
    frames: Iterable[Frame], settings: IcpSettings | None = None, on_error: FrameErrorHandler = raise_error
) -> Iterator[Frame]:
    """The same frames with ``sensor_pose`` replaced by KISS-ICP odometry (first sweep = world origin).

    A sweep with fewer than ``MIN_POINTS`` finite points in range goes to ``on_error`` and is dropped.
    Raises the one-line UsageError of :func:`require_kiss_icp` at once (not on the first sweep).
    """
    config = kiss_config(settings or IcpSettings())
    return _estimate(frames, config, on_error)


def _estimate(frames: Iterable[Frame], config: Any, on_error: FrameErrorHandler) -> Iterator[Frame]:
    from kiss_icp.kiss_icp import KissICP

    odometry = KissICP(config)
    no_times = np.empty(0)
    world_from_first: np.ndarray | None = None
    for frame in frames:
        points = crop_range(
            frame.points[:, :3].astype(np.float64), config.data.min_range, config.data.max_range
        )  # the readers' points are finite
        if len(points) < MIN_POINTS:
            on_error(
                FrameError(
                    frame.source,
                    f"KISS-ICP: only {len(points)} points within {config.data.min_range:g}-"
                    f"{config.data.max_range:g} m",
                    frame=frame.index,
                )
            )
            continue
        odometry.register_frame(points, no_times)
        pose = np.asarray(odometry.last_pose, dtype=np.float64)
        if world_from_first is None:  # KISS starts at the identity; make it exact whatever its version
            world_from_first = np.linalg.inv(pose)
        yield dataclasses.replace(frame, sensor_pose=world_from_first @ pose)
