"""The ``velodyne-pcap`` reader: a real HDL-32E capture and synthetic captures written in the wire format,
checked against ``velodyne_decoder`` called directly, the simulated returns, and the damage a capture meets
(a cut last packet, a truncated file, a lost revolution, GPS time, another sensor's pcap, no poses)."""

from __future__ import annotations

import dataclasses
import json
import struct
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from conftest import shared_data
from gridgen.cli import app
from gridgen.errors import FrameError, ReaderError
from gridgen.shards import Shard, find_shards
from gridgen.sources import SourceOptions, find_logs
from gridgen.sources.velodyne_pcap import CUT_AZIMUTH_DEG, POSITION_BYTES, Datagram, read_capture
from gridgen.synth.drive import simulate_drive
from gridgen.synth.variation import profile_for
from gridgen.synth.velodyne_pcap_writer import (
    HDL32E,
    VLP16,
    VelodyneLayout,
    beams_for,
    pcap_header,
    pcap_record,
    udp_frame,
    write_velodyne_pcap,
)

vd = pytest.importorskip("velodyne_decoder")
runner = CliRunner()
T0_NS = 1_300_000_000_000_000_000
HOUR_NS = 3_600_000_000_000
REAL = ("velodyne_pcap", "sample_velodyne_hdl32.pcap")


def sweeps_of(layout: VelodyneLayout, n: int, seed: int = 0) -> list:
    """``n`` simulated sweeps of the varied world seen by ``layout``'s beams."""
    beams = beams_for(layout, profile_for("varied", seed, 0).sensor.lidar)
    return list(simulate_drive(seed, n, lidar=beams))


@pytest.fixture(scope="module")
def hdl32() -> list:
    return sweeps_of(HDL32E, 6)


def read(path: Path, **options) -> tuple[list, list[FrameError]]:
    """(frames, frame errors) of one capture, read with identity poses unless told otherwise."""
    (log,) = find_logs([path], SourceOptions(**({"poses": "identity"} | options)), fmt="velodyne-pcap")
    errors: list[FrameError] = []
    return list(log.frames(errors.append)), errors


def decoded(path: Path) -> list:
    """``velodyne_decoder``'s own scans of a capture, cut where the reader cuts them."""
    config = vd.Config(cut_angle=CUT_AZIMUTH_DEG, timestamp_first_packet=True)
    return list(vd.read_pcap(str(path), config, as_pcl_structs=True))


def write(path: Path, frames: Sequence, layout: VelodyneLayout = HDL32E, **kw) -> Path:
    return write_velodyne_pcap(path, [(f.t_ns, f.points) for f in frames], layout, **kw)


# ------------------------------------------------------------------------------------ the real capture


def test_the_real_capture_is_two_whole_revolutions_as_the_decoder_cuts_them() -> None:
    path = shared_data(*REAL)
    frames, errors = read(path)
    assert errors == []  # the partial revolutions at both ends are no damage
    assert [f.index for f in frames] == [1, 2] and [len(f.points) for f in frames] == [57703, 57851]
    scans = decoded(path)
    assert [len(s.points) for s in scans] == [23402, 57703, 57851, 7749]  # 77 + 200 + 200 + 23 packets
    for frame, scan in zip(frames, scans[1:3], strict=True):
        direct = np.stack([scan.points[k] for k in ("x", "y", "z", "intensity")], axis=1)
        np.testing.assert_array_equal(frame.points, direct)
        assert frame.t_ns == round(scan.stamp.device * 1e6) * 1000
        assert len(np.unique(scan.points["ring"])) >= 30  # of 32 lasers (upward ones may see the sky)
    period = (frames[1].t_ns - frames[0].t_ns) * 1e-9
    assert period == pytest.approx(200 * 552.96e-6, abs=2e-6)  # 200 packets a turn: 542 rpm


def test_the_real_capture_converts_into_a_shard_that_shows_the_scene(tmp_path) -> None:
    path = shared_data(*REAL)
    out = tmp_path / "shards"
    done = runner.invoke(app, ["convert", str(path), "-o", str(out), "--poses", "identity", "--quiet"])
    assert done.exit_code == 0, done.output
    (shard_path,) = find_shards(out)
    verified = runner.invoke(app, ["inspect", str(shard_path), "--verify"])
    assert verified.exit_code == 0, verified.output
    with Shard(shard_path) as shard:
        assert len(shard) == 2 and shard.attrs["source_format"] == "velodyne-pcap"
        masses = shard.masses().astype(float) / 255
        size, cell = masses.shape[-1], float(shard.attrs["resolution_m"])
    occupied, free = masses[:, 0], masses[:, 1]
    ij = (np.arange(size) - size / 2 + 0.5) * cell
    r = np.hypot(*np.meshgrid(ij, ij, indexing="ij"))
    near = (r > 3) & (r < 8)
    assert (occupied > 0.5).mean() > 0.01  # walls and objects
    assert (free[:, near] > 0.5).mean() > 0.5  # the floor around the sensor
    assert (occupied[:, near] > 0.5).mean() < 0.2


# ------------------------------------------------------------------------------- synthetic captures


def decoder_offsets(model) -> np.ndarray:
    """Each laser's vertical offset (m) in the decoder's default calibration of ``model``."""
    lasers = yaml.safe_load(vd.Calibration.default_calibs[model].to_string())["lasers"]
    return np.array([laser.get("vert_offset_correction", 0.0) for laser in lasers])


@pytest.mark.parametrize("layout, model", [(HDL32E, "HDL32E"), (VLP16, "VLP16")])
def test_decoded_returns_are_the_simulated_ones_within_the_encoding(layout, model, tmp_path) -> None:
    """The simulated sensor's rays start at its origin, the decoder puts each laser its calibrated vertical
    offset above it: with that added back, every return is the simulated one to the 2 mm distance step."""
    frames = sweeps_of(layout, 2)
    path = write(tmp_path / "v.pcap", frames, layout)
    read_frames, errors = read(path)
    scans = decoded(path)
    assert errors == [] and len(scans) == len(read_frames) == 2
    order = np.argsort(layout.elevations_deg, kind="stable")  # ring → laser
    offsets = decoder_offsets(getattr(vd.Model, model))
    for sim, frame, scan in zip(frames, read_frames, scans, strict=True):
        points = scan.points
        assert frame.t_ns == sim.t_ns // 1000 * 1000 and len(points) == len(sim.points) == len(frame.points)
        direct = np.stack([points[k] for k in ("x", "y", "z", "intensity")], axis=1)
        np.testing.assert_array_equal(frame.points, direct)
        xyz = direct[:, :3].astype(np.float64)
        xyz[:, 2] -= offsets[order[points["ring"]]]
        from scipy.spatial import cKDTree

        distance, nearest = cKDTree(xyz).query(sim.points[:, :3])
        assert len(np.unique(nearest)) == len(nearest)  # one decoded return for each simulated one
        assert distance.max() < 0.001 + 1e-5  # half the 2 mm step, plus float32
        intensity = np.clip(np.floor(sim.points[:, 3].astype(np.float64) * 255 + 0.5), 0, 255)
        np.testing.assert_array_equal(direct[nearest, 3], intensity)


def test_a_cut_last_packet_loses_only_the_last_sweep(hdl32, tmp_path) -> None:
    path = write(tmp_path / "cut.pcap", hdl32[:4], cut_last_packet=True)
    frames, errors = read(path)
    assert [f.index for f in frames] == [0, 1, 2]
    (error,) = errors
    assert error.frame == 3 and "a data packet is cut (558 of its 1206 bytes captured)" in str(error)
    assert str(error).startswith(f"{path} frame 3: ")


def test_a_truncated_file_loses_only_the_sweep_it_ends_in(hdl32, tmp_path) -> None:
    path = write(tmp_path / "t.pcap", hdl32[:4])
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * 0.6)])  # inside sweep 2
    frames, errors = read(path)
    assert [f.index for f in frames] == [0, 1]
    (error,) = errors
    assert error.frame == 2 and "the capture is truncated (the file ends inside record" in str(error)
    assert "the sweep covers only" in str(error)


def test_a_lost_revolution_is_named_and_the_rest_keep_their_frames(hdl32, tmp_path) -> None:
    path = write(tmp_path / "m.pcap", hdl32, drop=[2])
    frames, errors = read(path)
    assert [f.index for f in frames] == [0, 1, 3, 4, 5]
    assert [f.t_ns // 1000 for f in frames] == [s.t_ns // 1000 for k, s in enumerate(hdl32) if k != 2]
    (error,) = errors
    assert error.frame == 2 and "no packets of this revolution in the capture" in str(error)


def test_packets_lost_mid_sweep_lose_that_sweep_alone(hdl32, tmp_path) -> None:
    path = write(tmp_path / "g.pcap", hdl32[:4])
    records = split_records(path.read_bytes())
    del records[2 * 181 + 60 : 2 * 181 + 100]  # 40 packets (22 ms) in the middle of sweep 2
    path.write_bytes(pcap_header() + b"".join(records))
    frames, errors = read(path)
    assert [f.index for f in frames] == [0, 1, 3]
    assert [e.frame for e in errors] == [2, 2]  # the part before the gap, and the part after it
    assert "packets missing: a 0.023 s gap in the packets in this sweep" in str(errors[0])
    assert "starts mid-revolution after a 0.023 s gap in the packets" in str(errors[1])


def test_a_data_packet_cut_inside_the_capture_loses_its_sweep(hdl32, tmp_path) -> None:
    """A packet captured short mid-capture (a snap length) leaves a hole in its revolution: that sweep goes,
    however whole the revolution's packet times look."""
    path = write(tmp_path / "c.pcap", hdl32[:4])
    records = split_records(path.read_bytes())
    k = 2 * 181 + 90  # a packet in the middle of sweep 2, captured with 600 of its 1248 frame bytes
    header = bytearray(records[k][:16])
    struct.pack_into("<I", header, 8, 600)
    records[k] = bytes(header) + records[k][16 : 16 + 600]
    path.write_bytes(pcap_header() + b"".join(records))
    frames, errors = read(path)
    assert [f.index for f in frames] == [0, 1, 3]
    (error,) = errors
    assert error.frame == 2 and "a data packet is cut" in str(error) and "lost its points" in str(error)


def test_a_velodyne_capture_beside_ouster_metadata_is_read_as_velodyne(hdl32, tmp_path) -> None:
    """Other traffic before the first data packets and an Ouster JSON in the folder: one rule says which
    reader a pcap belongs to, so velodyne-pcap reads it and the ouster reader leaves it alone."""
    from gridgen.sources.ouster import OusterSource
    from gridgen.sources.velodyne_pcap import VelodynePcapSource

    path = write(tmp_path / "roof_velodyne.pcap", hdl32[:2])
    other = split_records(foreign_pcap(tmp_path / "other.pcap").read_bytes())[:40]
    (tmp_path / "other.pcap").unlink()
    path.write_bytes(pcap_header() + b"".join(other) + b"".join(split_records(path.read_bytes())))
    (tmp_path / "front_ouster.json").write_text(json.dumps({"beam_altitude_angles": [0.0] * 16}))
    assert VelodynePcapSource.claims(path) and not OusterSource.claims(path)
    (log,) = find_logs([tmp_path], SourceOptions(poses="identity"))
    assert isinstance(log, VelodynePcapSource)


def split_records(raw: bytes) -> list[bytes]:
    """The records of a little-endian microsecond libpcap file (its header dropped)."""
    records, offset = [], 24
    while offset < len(raw):
        incl = struct.unpack_from("<I", raw, offset + 8)[0]
        records.append(raw[offset : offset + 16 + incl])
        offset += 16 + incl
    return records


def test_gps_time_sets_the_hour_when_the_capture_clock_is_off(hdl32, tmp_path) -> None:
    """Position packets (PPS locked, GPRMC) give the hour; the decoder alone takes it from the computer."""
    second = (hdl32[0].t_ns // 10**9 + 1) * 10**9  # the sweeps cross a whole second: a position packet
    sweeps = [dataclasses.replace(f, t_ns=second + (k - 1.5) * 100_000_000) for k, f in enumerate(hdl32[:3])]
    path = write(tmp_path / "gps.pcap", sweeps, gps=True, clock_offset_ns=2 * HOUR_NS)
    position = [d for d in read_capture(path) if isinstance(d, Datagram) and d.size == POSITION_BYTES]
    assert position and {d.port for d in position} == {8308}
    frames, errors = read(path)
    assert errors == [] and [f.t_ns for f in frames] == [int(s.t_ns) // 1000 * 1000 for s in sweeps]
    direct = [round(s.stamp.device * 1e6) * 1000 for s in decoded(path)]
    assert direct == [f.t_ns + 2 * HOUR_NS for f in frames]
    clean, _ = read(write(tmp_path / "plain.pcap", sweeps))
    assert [len(f.points) for f in frames] == [len(f.points) for f in clean]


# ------------------------------------------------------------------------------- not what it should be


def foreign_pcap(path: Path, size: int = 3392, port: int = 7502, model: int | None = None) -> Path:
    """A pcap of 40 datagrams of ``size`` bytes to ``port`` (an Ouster's by default); ``model``: Velodyne-
    sized packets with that model byte."""
    records = []
    for k in range(40):
        payload = bytearray(size)
        if model is not None:
            payload[-1], payload[-2] = model, 0x37
            for block in range(12):
                struct.pack_into("<HH", payload, 100 * block, 0xEEFF, (k * 12 + block) * 15 % 36000)
        records.append(pcap_record(T0_NS + k * 552_960, udp_frame(bytes(payload), port)))
    path.write_bytes(pcap_header() + b"".join(records))
    return path


def failure(path: Path, *args: object) -> str:
    """The one line of ``gridgen ARGS`` naming ``path`` (the command fails, with no traceback)."""
    done = runner.invoke(app, [str(a) for a in args])
    assert done.exit_code in (1, 2) and "Traceback" not in done.output, done.output
    lines = [line for line in done.output.splitlines() if f"{path}: " in line]
    assert len(lines) == 1, done.output
    return lines[0]


def test_another_sensors_pcap_is_not_claimed_and_says_why(tmp_path) -> None:
    path = foreign_pcap(tmp_path / "ouster.pcap")
    from gridgen.sources.velodyne_pcap import VelodynePcapSource

    assert not VelodynePcapSource.detect(path) and not VelodynePcapSource.claims(path)
    line = failure(
        path, "convert", path, "-o", tmp_path / "o", "--format", "velodyne-pcap", "--poses", "identity"
    )
    assert f"{path}: not a Velodyne capture: no 1206-byte data packets" in line
    assert "3392-byte to port 7502" in line


def test_an_unknown_model_and_an_empty_capture_are_one_line(tmp_path) -> None:
    unknown = foreign_pcap(tmp_path / "velarray.pcap", size=1206, port=2368, model=0x31)
    line = failure(unknown, "convert", unknown, "-o", tmp_path / "o", "--poses", "identity")
    assert f"{unknown}: cannot decode the Velodyne packets" in line and "Velarray" in line
    empty = tmp_path / "empty" / "empty.pcap"
    empty.parent.mkdir()
    empty.write_bytes(pcap_header())
    line = failure(empty, "convert", empty, "-o", tmp_path / "o2", "--poses", "identity")
    assert line.endswith(f"{empty}: empty capture (a pcap header and no packets)"), line
    pcapng = tmp_path / "ng.pcap"
    pcapng.write_bytes(b"\x0a\x0d\x0d\x0a" + bytes(40))
    line = failure(pcapng, "convert", pcapng, "-o", tmp_path / "o3", "--format", "velodyne-pcap")
    assert "a pcapng file; save the capture as libpcap (.pcap)" in line


def test_poses_auto_is_refused_without_a_pose_file(hdl32, tmp_path) -> None:
    path = write(tmp_path / "p.pcap", hdl32[:2])
    with pytest.raises(ReaderError, match=r"records no poses: pass --poses icp .*or --poses identity"):
        read(path, poses="auto")
    line = failure(path, "convert", path, "-o", tmp_path / "o")
    assert "--poses icp" in line and "--poses identity" in line and str(path) in line
    write_poses(path, hdl32[:2])
    frames, _ = read(path, poses="auto")
    np.testing.assert_allclose(frames[1].sensor_pose, hdl32[1].velo_pose, atol=1e-6)


def write_poses(path: Path, frames: Sequence) -> Path:
    """``<name>.poses.txt`` beside a capture: each sweep's velodyne pose, KITTI format."""
    lines = [" ".join(f"{v:.9e}" for v in f.velo_pose[:3].reshape(-1)) for f in frames]
    poses = path.with_name(path.stem + ".poses.txt")
    poses.write_text("\n".join(lines) + "\n")
    return poses


def test_without_the_decoder_the_extra_is_named(hdl32, tmp_path, monkeypatch) -> None:
    path = write(tmp_path / "x.pcap", hdl32[:2])
    monkeypatch.setitem(sys.modules, "velodyne_decoder", None)
    with pytest.raises(ReaderError, match=r"pip install 'gridgen\[velodyne\]'"):
        read(path)


# ---------------------------------------------------------------------------------- synth, export, stream


def test_gridgen_synth_writes_captures_the_reader_reads(tmp_path) -> None:
    done = runner.invoke(
        app, ["synth", str(tmp_path), "--format", "velodyne-pcap", "--drives", "1", "--frames", "2"]
    )
    assert done.exit_code == 0, done.output
    (path,) = sorted(tmp_path.rglob("*.pcap"))
    frames, errors = read(path)
    assert errors == [] and len(frames) == 2 and min(len(f.points) for f in frames) > 10_000


def test_export_points_and_stream_replay_a_capture(hdl32, tmp_path) -> None:
    pytest.importorskip("foxglove")
    path = write(tmp_path / "logs" / "drive.pcap", hdl32)
    write_poses(path, hdl32)
    shards = tmp_path / "shards"
    done = runner.invoke(app, ["convert", str(path), "-o", str(shards), "--set", "grid.size=64", "--quiet"])
    assert done.exit_code == 0, done.output
    (shard,) = find_shards(shards)
    out = tmp_path / "points.mcap"
    done = runner.invoke(app, ["export", str(shard), "--points", str(path), "-o", str(out)])
    assert done.exit_code == 0, done.output
    from mcap.reader import make_reader

    with open(out, "rb") as fh:
        times = [m.log_time for _, c, m in make_reader(fh).iter_messages() if c.topic == "/points"]
    assert times == Shard(shard).timestamps_ns.tolist() and len(times) == len(hdl32)
    report = stream_capture(path, tmp_path)
    assert report.sweeps == len(hdl32) and report.dropped == 0
    assert report.seconds >= 0.5 * 0.98  # 5 periods of 0.1 s, replayed at the recorded rate


def stream_capture(path: Path, tmp_path: Path):
    """``gridgen stream``'s engine on a capture at its recorded rate, with a tiny PredNet checkpoint."""
    pytest.importorskip("torch")
    from pipelines_fixtures import save_tiny_prednet

    from pipelines.stream import StreamOptions, stream

    run = save_tiny_prednet(tmp_path / "run" / "best.pt").parent
    options = StreamOptions(rate=1.0, horizon=2, out=tmp_path / "s.mcap", compile=False, policy="queue")
    return stream(path, run, options)


# --------------------------------------------------------------------------------- the reader contract


def with_nans(points: np.ndarray) -> np.ndarray:
    out = np.array(points, dtype=np.float32)
    out[::13, :3] = np.nan
    return out


_CONTRACT: list = []


def contract_capture(
    folder: Path, times_s: Sequence[float], *, nan: bool = False, missing: bool = False
) -> Path:
    """A capture of simulated HDL-32E sweeps at ``times_s`` with its pose file beside it; ``nan``: every
    13th return lost (a Velodyne reports a missing return as distance 0); ``missing``: sweep 2's lost."""
    if len(_CONTRACT) < len(times_s):
        _CONTRACT[:] = sweeps_of(HDL32E, len(times_s), seed=1)
    frames = _CONTRACT[: len(times_s)]
    sweeps = [
        (T0_NS + round(t * 1e9), with_nans(f.points) if nan else f.points)
        for f, t in zip(frames, times_s, strict=True)
    ]
    path = write_velodyne_pcap(Path(folder) / "capture.pcap", sweeps, drop=[2] if missing else [])
    write_poses(path, frames)
    return path


READER_EXAMPLES = {"velodyne-pcap": contract_capture}
