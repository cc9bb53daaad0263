"""The ``ouster`` reader: real Ouster captures (pcap + metadata JSON, OSF) against what ``ouster.sdk`` itself
decodes from them, through ``gridgen convert``, ``inspect --verify``, ``export --points`` and ``stream``; and
small captures written with the SDK's own OSF writer and pcap recorder (a made-up street seen by an OS-1-64)
for the reader contract and every breakage: metadata of another sensor, a Velodyne pcap, a pcap without
metadata, a truncated pcap, a damaged or truncated OSF, no poses."""

from __future__ import annotations

import json
import os
import struct
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import shared_data
from gridgen.cli import app
from gridgen.errors import FrameError, ReaderError
from gridgen.shard_info import verify
from gridgen.shards import Shard, find_shards
from gridgen.sources import SourceOptions, find_logs
from gridgen.sources.ouster import OUSTER_HINT, OusterSource, scan_pcap

try:  # ./run installs ouster-sdk, so under CI a missing SDK fails instead of skipping
    from ouster.sdk import core, osf, pcap
    from ouster.sdk.util import frame_to_packets
except ImportError:
    if os.environ.get("CI"):
        raise
    core = osf = pcap = frame_to_packets = None  # the contract test imports this module all the same

NO_SDK = "ouster-sdk is not installed (pip install --no-deps 'ouster-sdk==1.0.1' more-itertools)"
pytestmark = pytest.mark.skipif(core is None, reason=NO_SDK)

runner = CliRunner()
T0_NS = 1_300_000_000_000_000_000
SPEED_MPS = 5.0
REAL_PCAP = "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
REAL_JSON = "OS-1-128_v2.3.0_1024x10.json"
REAL_OSF = "OS-1-128_v2.3.0_1024x10_lb_n3.osf"
REAL_POSES = "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt"
TEN_SCANS = "osf_fw_3.2_10scans.osf"


# ----------------------------------------------------------------------------------- synthetic captures


def sensor_info(mode: str = "_512x10"):
    """The SDK's design-value OS-1-64 in the given mode, sending RNG19_RFL8_SIG16_NIR16 packets (whose
    header carries the initialization id) to ports 7502/7503; the profile is set in its configuration too,
    so that its metadata JSON reads back with it."""
    info = core.SensorInfo.from_default(getattr(core.LidarMode, mode))
    profile = core.UDPProfileLidar.RNG19_RFL8_SIG16_NIR16
    info.format.udp_profile_lidar = info.config.udp_profile_lidar = profile
    info.init_id = 17
    info.config.udp_port_lidar, info.config.udp_port_imu = 7502, 7503
    return info


def street_ranges(info, nan: bool = False) -> np.ndarray:
    """(H, W) uint32 ranges in mm of a made-up street seen from 1.7 m up: the ground, walls at |y| = 8 m
    and a parked van, each pixel's ray cast with the sensor's own beam directions (``XYZLut``); every 13th
    pixel without a return (range 0, how Ouster writes a lost return) with ``nan``."""
    h, w = info.format.pixels_per_column, info.format.columns_per_frame
    lut = core.XYZLut(info)
    near, far = lut(np.full((h, w), 1000, np.uint32)), lut(np.full((h, w), 2000, np.uint32))
    direction = (far - near) / 1000.0  # metres per mm of range
    origin = near - 1000.0 * direction
    with np.errstate(divide="ignore", invalid="ignore"):
        hits = [np.where(direction[..., 2] < 0, (-1.7 - origin[..., 2]) / direction[..., 2], np.inf)]
        for wall in (-8.0, 8.0):
            t = (wall - origin[..., 1]) / direction[..., 1]
            hits.append(np.where(t > 0, t, np.inf))
        t = (6.0 - origin[..., 0]) / direction[..., 0]  # the van's rear face: x = 6 m, 2 < y < 4, z < 0.5
        y, z = origin[..., 1] + t * direction[..., 1], origin[..., 2] + t * direction[..., 2]
        hits.append(np.where((t > 0) & (y > 2) & (y < 4) & (z < 0.5), t, np.inf))
    ranges = np.min(hits, axis=0)
    ranges = np.where(ranges < 30_000, np.round(ranges), 0).astype(np.uint32)
    if nan:
        ranges.reshape(-1)[::13] = 0
    return ranges


def street_scan(info, k: int, t_s: float, nan: bool = False, posed: bool = True):
    """Scan ``k`` of the street, its middle column at ``T0_NS + t_s``, driven along x at ``SPEED_MPS``."""
    w = info.format.columns_per_frame
    scan = core.LidarFrame(info)
    scan.field("RANGE")[:] = street_ranges(info, nan)
    scan.field("REFLECTIVITY")[:] = 40 + (np.arange(scan.h)[:, None] % 50)
    scan.frame_id = k
    period_ns = 1e9 / info.config.lidar_mode.fps
    columns = T0_NS + round(t_s * 1e9) + np.round((np.arange(w) - w // 2) * period_ns / w).astype(np.int64)
    scan.timestamp[:] = columns
    scan.measurement_id[:] = np.arange(w)
    scan.status[:] = 1
    scan.packet_timestamp[:] = columns[:: info.format.columns_per_packet]
    if posed:
        poses = np.broadcast_to(np.eye(4), (w, 4, 4)).copy()
        poses[:, 0, 3] = SPEED_MPS * (columns - T0_NS) * 1e-9
        scan.body_to_world[:] = poses
    return scan


def write_osf(
    path: Path, times_s: Sequence[float], *, nan: bool = False, posed: bool = True, info=None
) -> Path:
    """An OSF file of street scans (the SDK's own writer) with ``times_s`` in the scans' column timestamps,
    recorded at 10 Hz: the message stamps only increase (the writer refuses any other), as a recorder's."""
    info = info or sensor_info()
    path.parent.mkdir(parents=True, exist_ok=True)
    with osf.Writer(str(path), info) as writer:
        for k, t in enumerate(times_s):
            writer.save(0, street_scan(info, k, t, nan, posed), T0_NS + k * 100_000_000)
    return path


def write_pcap(path: Path, times_s: Sequence[float], *, info=None, meta: bool = True) -> Path:
    """A pcap of street scans (the SDK turns each into its UDP packets, recorded as a sensor's would be),
    with the sensor's metadata JSON beside it (``<stem>.json``) when ``meta``."""
    info = info or sensor_info()
    path.parent.mkdir(parents=True, exist_ok=True)
    packets = [p for k, t in enumerate(times_s) for p in frame_to_packets(street_scan(info, k, t), info)]
    pcap.record(packets, str(path))
    if meta:
        path.with_suffix(".json").write_text(info.to_json_string())
    return path


def osf_example(folder: Path, times_s: Sequence[float], *, nan: bool = False, missing: bool = False) -> Path:
    """The reader contract's log: an OSF file with per-column poses; ``missing``: without poses."""
    if core is None:
        pytest.skip(NO_SDK)
    return write_osf(Path(folder) / "street.osf", times_s, nan=nan, posed=not missing)


READER_EXAMPLES = {"ouster": osf_example}


def sweeps(path: Path, **options) -> tuple[list, list[FrameError]]:
    """(frames, frame errors) of the one Ouster capture at ``path``."""
    (log,) = find_logs([path], SourceOptions(**options), fmt="ouster")
    errors: list[FrameError] = []
    return list(log.frames(errors.append)), errors


def sdk_scans(path: Path, meta: Path | None = None) -> list:
    """The capture's scans as ``ouster.sdk`` itself decodes them."""
    kwargs = {"meta": [str(meta)]} if meta is not None else {}
    source = pcap.PcapFrameSetSource(str(path), **kwargs) if meta else osf.OsfFrameSetSource(str(path))
    return [frames[0] for frames in source]


def sdk_points(scan) -> np.ndarray:
    """x, y, z of the scan's returns (range > 0) from the SDK's ``XYZLut``, float64."""
    return core.XYZLut(scan.sensor_info)(scan)[scan.field("RANGE") > 0]


def convert(*args: object) -> tuple[int, str]:
    result = runner.invoke(app, ["convert", *[str(a) for a in args], "--workers", "1"])
    assert "Traceback" not in result.output, result.output
    return result.exit_code, result.output


# ------------------------------------------------------------------------------------ synthetic tests


def test_an_osf_reads_back_as_written(tmp_path) -> None:
    times = [0.0, 0.1, 0.2, 0.35]
    path = write_osf(tmp_path / "a.osf", times, nan=True)
    frames, errors = sweeps(path)
    assert not errors and [f.t_ns for f in frames] == [T0_NS + round(t * 1e9) for t in times]
    for frame, scan in zip(frames, sdk_scans(path), strict=True):
        np.testing.assert_allclose(frame.points[:, :3], sdk_points(scan), rtol=0, atol=1e-5)
        np.testing.assert_array_equal(frame.points[:, 3], scan.field("REFLECTIVITY")[scan.field("RANGE") > 0])
        middle = scan.body_to_world[scan.w // 2]
        np.testing.assert_allclose(frame.sensor_pose, middle @ scan.sensor_info.sensor_to_body)
        assert frame.sensor_pose[0, 3] == pytest.approx(SPEED_MPS * (frame.t_ns - T0_NS) * 1e-9)
        assert 0.8 * scan.w * scan.h < len(frame.points) < 0.95 * scan.w * scan.h  # nan: every 13th lost


def test_a_pcap_decodes_as_the_sdk_decodes_it_and_takes_a_pose_file(tmp_path) -> None:
    times = [0.0, 0.1, 0.2]
    path = write_pcap(tmp_path / "cap" / "drive.pcap", times)
    with pytest.raises(ReaderError, match=r"a pcap holds no poses; pass --pose-file .*--poses icp"):
        sweeps(path)
    poses = tmp_path / "poses.txt"
    poses.write_text("".join(f"1 0 0 {k} 0 1 0 0 0 0 1 0\n" for k in range(2)))
    frames, errors = sweeps(path, pose_file=poses)  # two lines for three scans: the third is named
    assert [f.t_ns for f in frames] == [T0_NS + round(t * 1e9) for t in times[:2]]
    assert [f.sensor_pose[0, 3] for f in frames] == [0.0, 1.0]
    assert [(e.frame, e.problem) for e in errors] == [(2, "no pose line (pose file has only 2 lines)")]
    identity, errors = sweeps(path, poses="identity")
    assert not errors and [f.t_ns for f in identity] == [T0_NS + round(t * 1e9) for t in times]
    assert all(np.array_equal(f.sensor_pose, np.eye(4)) for f in identity)
    for frame, scan in zip(identity, sdk_scans(path, path.with_suffix(".json")), strict=True):
        np.testing.assert_allclose(frame.points[:, :3], sdk_points(scan), rtol=0, atol=1e-5)


def velodyne_like_pcap(path: Path, packets: int = 20) -> Path:
    """A libpcap file of Ethernet/IPv4/UDP datagrams of 1206 bytes to port 2368, as a Velodyne sends."""
    body = bytearray(b"\xd4\xc3\xb2\xa1" + struct.pack("<HHiIII", 2, 4, 0, 0, 65535, 1))
    for k in range(packets):
        udp = struct.pack(">HHHH", 2368, 2368, 1214, 0) + bytes(1206)
        ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), k, 0, 64, 17, 0, bytes(4), bytes(4)) + udp
        frame = bytes(12) + b"\x08\x00" + ip
        body += struct.pack("<IIII", k, 0, len(frame), len(frame)) + frame
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(bytes(body))
    return path


def test_only_pcaps_with_ouster_metadata_are_ouster_and_forcing_one_says_why(tmp_path) -> None:
    ours = write_pcap(tmp_path / "a" / "x_run1.pcap", [0.0, 0.1])
    (tmp_path / "a" / "x_run1.json").rename(tmp_path / "a" / "x.json")  # the folder's only Ouster JSON
    (tmp_path / "a" / "notes.json").write_text('{"driver": "me"}')
    bare = write_pcap(tmp_path / "b" / "bare.pcap", [0.0, 0.1], meta=False)
    velodyne = velodyne_like_pcap(tmp_path / "c" / "hdl32.pcap")
    (tmp_path / "c" / "hdl32.json").write_text(sensor_info().to_json_string())
    osf_file = write_osf(tmp_path / "d" / "y.osf", [0.0])
    assert OusterSource.find(tmp_path) == [ours, osf_file]
    assert scan_pcap(velodyne).looks_like_velodyne() and not scan_pcap(ours).looks_like_velodyne()
    code, text = convert(bare, "-o", tmp_path / "out", "--format", "ouster", "--poses", "identity")
    assert code == 1 and f"{bare}: no Ouster metadata JSON beside this pcap (looked for bare.json" in text
    code, text = convert(velodyne, "-o", tmp_path / "out", "--format", "ouster", "--poses", "identity")
    assert code == 1 and f"{velodyne}: this pcap holds Velodyne packets" in text and "velodyne-pcap" in text


def test_metadata_of_another_sensor_is_one_line(tmp_path) -> None:
    path = write_pcap(tmp_path / "drive.pcap", [0.0, 0.1, 0.2])
    meta = path.with_suffix(".json")
    cases = {
        "_1024x10": "columns 97.7 µs apart, but the capture's columns are 195.3 µs apart",
        "_512x20": "columns 97.7 µs apart, but the capture's columns are 195.3 µs apart",
    }
    for mode, needle in cases.items():
        meta.write_text(sensor_info(mode).to_json_string())
        with pytest.raises(ReaderError, match=needle) as caught:
            sweeps(path, poses="identity")
        assert str(caught.value).startswith(f"{path}: the metadata {meta} describes an OS-1-64 of")
    other = json.loads(sensor_info().to_json_string())
    other["lidar_data_format"]["pixels_per_column"] = 32  # a 32-beam sensor: packets of another size
    other["beam_intrinsics"]["beam_altitude_angles"] = other["beam_intrinsics"]["beam_altitude_angles"][:32]
    other["beam_intrinsics"]["beam_azimuth_angles"] = other["beam_intrinsics"]["beam_azimuth_angles"][:32]
    other["lidar_data_format"]["pixel_shift_by_row"] = other["lidar_data_format"]["pixel_shift_by_row"][:32]
    meta.write_text(json.dumps(other))
    with pytest.raises(ReaderError, match=r"whose lidar packets are \d+ bytes; the capture holds \d+-byte"):
        sweeps(path, poses="identity")
    other = json.loads(sensor_info().to_json_string())
    other["sensor_info"]["initialization_id"] = 4242
    meta.write_text(json.dumps(other))
    with pytest.raises(ReaderError, match="carry another initialization id than"):
        sweeps(path, poses="identity")


def test_a_truncated_pcap_keeps_the_scans_before_the_cut_and_names_the_cut_one(tmp_path) -> None:
    path = write_pcap(tmp_path / "drive.pcap", [0.0, 0.1, 0.2, 0.3])
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.6)])
    frames, errors = sweeps(path, poses="identity")
    assert [f.index for f in frames] == [0, 1]
    (error,) = errors
    assert error.frame == 2 and "the capture is truncated: it ends inside packet record" in error.problem
    assert str(error).startswith(f"{path} frame 2: ")


def test_a_truncated_osf_fails_whole_in_one_line(tmp_path) -> None:
    path = write_osf(tmp_path / "a.osf", [0.0, 0.1, 0.2])
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.6)])
    code, text = convert(path, "-o", tmp_path / "out")
    assert code == 1 and f"{path}: truncated or damaged OSF (its metadata is lost)" in text
    assert not (tmp_path / "out").exists() or not find_shards(tmp_path / "out")


def test_a_missing_sdk_is_one_line_with_the_install_command(tmp_path, monkeypatch) -> None:
    import builtins

    import gridgen.sources.ouster as reader

    path = write_osf(tmp_path / "a.osf", [0.0, 0.1])
    real_import = builtins.__import__

    def no_ouster(name, *args, **kwargs):
        if name.startswith("ouster"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(reader, "_SDK", None)
    monkeypatch.setattr(builtins, "__import__", no_ouster)
    code, text = convert(path, "-o", tmp_path / "out")
    assert code == 1 and f"{path}: {OUSTER_HINT}" in text and "pip install --no-deps" in OUSTER_HINT


# ------------------------------------------------------------------------------------------- real data


def real(name: str) -> Path:
    return shared_data("ouster", name)


@pytest.mark.realdata
@pytest.mark.parametrize(
    ("name", "scans", "shape"),
    [(REAL_PCAP, 3, (128, 1024)), (REAL_OSF, 3, (128, 1024)), (TEN_SCANS, 10, None)],
)
def test_real_captures_give_the_sdks_scans_point_for_point(name, scans, shape) -> None:
    path = real(name)
    meta = real(REAL_JSON) if name.endswith(".pcap") else None
    frames, errors = sweeps(path, poses="identity")
    reference = sdk_scans(path, meta)
    assert not errors and len(frames) == len(reference) == scans
    for frame, scan in zip(frames, reference, strict=True):
        if shape is not None:
            assert (scan.h, scan.w) == shape
        expected = sdk_points(scan)
        assert frame.points.dtype == np.float32 and frame.points.shape == (len(expected), 4)
        assert np.abs(frame.points[:, :3] - expected).max() < 1e-5  # float32 rounding of the SDK's float64
        assert frame.t_ns == int(scan.timestamp[scan.w // 2])
    assert np.all(np.diff([f.t_ns for f in frames]) == pytest.approx(1e8, rel=0.01))  # 10 Hz


@pytest.mark.realdata
def test_the_real_pcap_and_osf_of_the_same_scans_agree() -> None:
    from_pcap, _ = sweeps(real(REAL_PCAP), poses="identity")
    from_osf, _ = sweeps(real(REAL_OSF), poses="identity")
    assert [len(f.points) for f in from_pcap] == [107647, 107357, 107532]
    for a, b in zip(from_pcap, from_osf, strict=True):
        assert a.t_ns == b.t_ns
        np.testing.assert_array_equal(a.points, b.points)


@pytest.mark.realdata
def test_the_real_bad_crc32_osf_is_one_line(tmp_path) -> None:
    path = real("bad_crc32.osf")
    frames, errors = sweeps(path, poses="identity")
    assert frames == [] and [e.frame for e in errors] == [0]
    assert str(errors[0]) == (
        f"{path} frame 0: damaged OSF chunk (bad CRC-32 or layout; the SDK says: Invalid chunk at file "
        "offset 0); 1 scan lost"
    )
    code, text = convert(path, "-o", tmp_path / "out", "--poses", "identity")
    assert code == 1 and "damaged OSF chunk (bad CRC-32" in text and "bad_crc32.osf frame 0" in text, text
    assert f"{path}: no usable frame in this log" in text


@pytest.mark.realdata
def test_the_real_osfs_have_no_poses_so_auto_refuses(tmp_path) -> None:
    for name in (REAL_OSF, TEN_SCANS):
        code, text = convert(real(name), "-o", tmp_path / "out")
        assert code == 1 and "holds no poses" in text and "--poses icp or --poses identity" in text, text


@pytest.fixture(scope="module")
def real_shards(tmp_path_factory) -> dict[str, Path]:
    """Shards of the real pcap (with its KITTI poses) and of the 10-scan OSF (identity poses)."""
    out = tmp_path_factory.mktemp("ouster_shards")
    shards = {}
    for name, extra in ((REAL_PCAP, ["--pose-file", real(REAL_POSES)]), (TEN_SCANS, ["--poses", "identity"])):
        start = time.perf_counter()
        code, text = convert(real(name), "-o", out / name, *extra)
        print(f"{name}: decode + convert {time.perf_counter() - start:.2f} s")
        assert code == 0, text
        (shards[name],) = find_shards(out / name)
    return shards


# fractions of the last grid's cells that are occupied / free (m > 0.5) for each real capture:
# an OS-1-128 on a street (measured 0.110 / 0.690), an 8-beam OS-0 that sees far less (0.035 / 0.191)
CELL_FRACTIONS = {REAL_PCAP: ((0.05, 0.2), (0.5, 0.85)), TEN_SCANS: ((0.01, 0.08), (0.08, 0.4))}


@pytest.mark.realdata
def test_real_captures_convert_to_shards_that_verify_and_show_the_street(real_shards) -> None:
    kitti = np.loadtxt(real(REAL_POSES)).reshape(-1, 3, 4)
    for name, n in ((REAL_PCAP, 3), (TEN_SCANS, 10)):
        assert verify(real_shards[name]).ok
        with Shard(real_shards[name]) as shard:
            assert len(shard) == n and shard.attrs["source_format"] == "ouster"
            last = shard.masses()[-1].astype(np.float32) / 255
            poses = shard.poses
        (occ_lo, occ_hi), (free_lo, free_hi) = CELL_FRACTIONS[name]
        occupied, free = float((last[0] > 0.5).mean()), float((last[1] > 0.5).mean())
        assert occ_lo < occupied < occ_hi and free_lo < free < free_hi, (name, occupied, free)
        if name == REAL_PCAP:  # the pose file's motion reaches the shard
            np.testing.assert_allclose(
                poses[:, :3, 3] - poses[0, :3, 3], kitti[:, :, 3] - kitti[0, :, 3], atol=1e-6
            )


@pytest.mark.realdata
def test_export_points_takes_the_real_pcaps_sweeps(real_shards, tmp_path) -> None:
    pytest.importorskip("foxglove")
    from mcap.reader import make_reader

    shard = real_shards[REAL_PCAP]
    out = tmp_path / "points.mcap"
    result = runner.invoke(app, ["export", str(shard), "--points", str(real(REAL_PCAP)), "--out", str(out)])
    assert result.exit_code == 0, result.output
    with out.open("rb") as f:
        counts = {c.topic: 0 for c in make_reader(f).get_summary().channels.values()}
        f.seek(0)
        for _, channel, _ in make_reader(f).iter_messages(topics=["/points"]):
            counts[channel.topic] += 1
    assert counts["/points"] == 3


@pytest.mark.realdata
def test_stream_replays_the_real_osf(tmp_path) -> None:
    pytest.importorskip("torch")
    from pipelines_fixtures import save_tiny_prednet

    run = save_tiny_prednet(tmp_path / "run" / "best.pt").parent
    args = [
        real(TEN_SCANS),
        "--checkpoint",
        run,
        "--rate",
        "0",
        "--horizon",
        "2",
        "--poses",
        "identity",
        "--no-compile",
    ]
    result = runner.invoke(app, ["stream", *map(str, args), "--out", str(tmp_path / "s.mcap"), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["sweeps"] == 10 and summary["skipped"] == 0


@pytest.mark.realdata
def test_the_real_velodyne_pcap_is_not_ouster_even_beside_ouster_metadata(tmp_path) -> None:
    velodyne = shared_data("velodyne_pcap", "sample_velodyne_hdl32.pcap")
    assert OusterSource.find(velodyne.parent) == []
    (tmp_path / "hdl32.pcap").symlink_to(velodyne)
    (tmp_path / "hdl32.json").symlink_to(real(REAL_JSON))
    assert OusterSource.find(tmp_path) == [] and scan_pcap(velodyne).looks_like_velodyne()
    code, text = convert(tmp_path / "hdl32.pcap", "-o", tmp_path / "out", "--format", "ouster")
    assert code == 1 and "this pcap holds Velodyne packets" in text, text
