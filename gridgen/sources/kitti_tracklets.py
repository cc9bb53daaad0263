"""KITTI raw ``tracklet_labels.xml`` (boost serialisation) → per-frame boxes in the velodyne frame."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gridgen.errors import ReaderError

POSE_FIELDS = ("tx", "ty", "tz", "rx", "ry", "rz")


@dataclass(frozen=True)
class Tracklet:
    """One labelled object: its class, size and one pose row (tx, ty, tz, rx, ry, rz) per frame."""

    track_id: int
    category: str
    height: float
    width: float
    length: float
    first_frame: int
    poses: np.ndarray  # (n, 6) float64; tz is the bottom of the box, as in KITTI

    @property
    def frames(self) -> range:
        return range(self.first_frame, self.first_frame + len(self.poses))


def read_tracklets(path: str | Path) -> list[Tracklet]:
    """Parse a tracklet file; a malformed file raises ReaderError naming it and the tracklet."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise ReaderError(path, f"cannot parse tracklet XML: {exc}") from exc
    container = root.find("tracklets")
    if container is None:
        raise ReaderError(path, "no <tracklets> element (not a KITTI tracklet file)")
    tracklets = []
    for track_id, item in enumerate(container.findall("item")):
        try:
            tracklets.append(_parse_item(track_id, item))
        except (TypeError, ValueError, AttributeError, KeyError) as exc:
            raise ReaderError(path, f"tracklet {track_id} is malformed: {exc}") from exc
    declared = container.findtext("count")
    if declared is not None and int(declared) != len(tracklets):
        raise ReaderError(path, f"declares {declared} tracklets but holds {len(tracklets)}")
    return tracklets


def _parse_item(track_id: int, item: ET.Element) -> Tracklet:
    poses_el = item.find("poses")
    rows = []
    for pose in poses_el.iterfind("item"):
        fields = {child.tag: child.text for child in pose}
        rows.append([float(fields[k]) for k in POSE_FIELDS])
    return Tracklet(
        track_id=track_id,
        category=item.findtext("objectType").strip(),
        height=float(item.findtext("h")),
        width=float(item.findtext("w")),
        length=float(item.findtext("l")),
        first_frame=int(item.findtext("first_frame")),
        poses=np.asarray(rows, dtype=np.float64).reshape(-1, 6),
    )
