"""GridSequences: windows, splits, grid checks, boxes, and DataLoader workers under every start method."""

from __future__ import annotations

import multiprocessing as mp
import pickle

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from pipelines_fixtures import one_torch_thread, registered_test_models, write_dataset, write_shard  # noqa: F401  (autouse fixtures)
from torch.utils.data import DataLoader

from gridgen.errors import ShardError
from gridgen.shards import Shard
from pipelines.data import GridSequences, SplitSpec, coarsen, collate_windows


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("shards"), n_logs=4, n_frames=30, size=16)


def test_window_counts_and_values(data_dir):
    train = GridSequences(data_dir, window=20, split="all", stride=1)
    assert len(train) == 4 * 11
    evals = GridSequences(data_dir, window=20, split="all")
    assert len(evals) == 4 * 1
    item = train[3]
    frames = item["frames"]
    assert frames.dtype == torch.float32 and frames.shape == (20, 2, 16, 16)
    shard = Shard(data_dir / f"{item['log']}.h5")
    expected = shard.masses(item["start"], item["start"] + 20).astype(np.float32) / 255.0
    np.testing.assert_allclose(frames.numpy(), expected, rtol=0, atol=1e-7)
    assert float(frames.min()) >= 0.0 and float(frames.max()) <= 1.0


def test_windows_stay_within_one_log(data_dir):
    ds = GridSequences(data_dir, window=25, stride=1)
    starts = [ds[i]["start"] for i in range(len(ds))]
    assert max(starts) == 30 - 25 and len(ds) == 4 * 6


def test_kitti_split_by_log_name(data_dir):
    spec = SplitSpec.kitti()
    val = GridSequences(data_dir, split="val", split_spec=spec)
    test = GridSequences(data_dir, split="test", split_spec=spec)
    train = GridSequences(data_dir, split="train", split_spec=spec)
    assert val.log_names == ["2011_09_26_drive_0005_sync"]
    assert test.log_names == ["2011_09_26_drive_0015_sync"]
    assert sorted(train.log_names) == ["2011_09_26_drive_0001_sync", "2011_09_26_drive_0002_sync"]
    assert train.stride == 1 and val.stride == 20


def test_ratio_split_is_seeded_and_partitions_logs():
    logs = [f"log{i:02d}" for i in range(50)]
    a = SplitSpec(seed=1).assign(logs)
    assert a == SplitSpec(seed=1).assign(list(reversed(logs)))
    assert a != SplitSpec(seed=2).assign(logs)
    assert sorted(a["train"] + a["val"] + a["test"]) == logs
    assert (len(a["train"]), len(a["val"]), len(a["test"])) == (45, 1, 4)
    few = SplitSpec().assign(["a", "b", "c"])
    assert len(few["train"]) >= 1 and len(few["val"]) == 1 and len(few["test"]) == 1
    with pytest.raises(ValueError, match="sum"):
        SplitSpec(ratios=(0.5, 0.2, 0.2)).assign(logs)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ({"size": 32}, "grid_size"),
        ({"resolution_m": 0.5}, "resolution_m"),
        ({"frame_mode": "world"}, "frame_mode"),
    ],
)
def test_refuses_mixed_grid_configs(tmp_path, override, key):
    write_shard(tmp_path / "a.h5", "a", 25)
    odd = write_shard(tmp_path / "b.h5", "b", 25, **override)
    with pytest.raises(ShardError, match=key) as info:
        GridSequences(tmp_path)
    assert str(odd) in str(info.value)


@pytest.mark.parametrize(
    ("setting", "named"),
    [
        ({"masses.occupied": 0.9}, "masses.occupied = 0.9 (not 0.95)"),
        ({"aging.alpha": 0.8}, "aging.alpha = 0.8 (not 0.9)"),
        ({"ground.method": "band"}, "ground.method = 'band' (not 'mrf')"),
    ],
)
def test_refuses_shards_made_with_other_settings(tmp_path, setting, named):
    """Same geometry, other masses, aging or ground removal: the full configuration digest differs."""
    write_shard(tmp_path / "a.h5", "a", 25)
    odd = write_shard(tmp_path / "b.h5", "b", 25, settings=setting)
    with pytest.raises(ShardError, match="cannot mix grid configurations") as info:
        GridSequences(tmp_path)
    assert str(odd) in str(info.value) and named in str(info.value)


def test_boxes_are_relative_to_window(data_dir):
    ds = GridSequences(data_dir, window=20, stride=5, with_boxes=True)
    item = ds[1]
    boxes = item["boxes"]
    assert item["start"] == 5 and len(boxes) == 20
    assert sorted(boxes["frame"].tolist()) == list(range(20))
    full = Shard(data_dir / f"{item['log']}.h5").boxes
    np.testing.assert_array_equal(boxes["x"], full["x"][5:25])
    batch = collate_windows([ds[0], ds[1]])
    assert batch["frames"].shape == (2, 20, 2, 16, 16)
    assert len(batch["boxes"]) == 2 and batch["start"].tolist() == [0, 5]


def test_no_shards_is_an_error(tmp_path):
    with pytest.raises(ShardError, match="no shards"):
        GridSequences(tmp_path)


@pytest.mark.parametrize("method", ["fork", "spawn", "forkserver"])
def test_dataloader_workers(data_dir, method):
    ds = GridSequences(data_dir, window=20, stride=3, with_boxes=True)
    ds[0]  # opens a file in the parent: workers must not reuse its handle
    reference = [ds[i]["frames"] for i in range(len(ds))]
    loader = DataLoader(
        ds,
        batch_size=2,
        num_workers=2,
        collate_fn=collate_windows,
        multiprocessing_context=mp.get_context(method),
    )
    got = torch.cat([b["frames"] for b in loader])
    assert torch.equal(got, torch.stack(reference))


def test_pickles_without_open_file(data_dir):
    ds = GridSequences(data_dir, window=20)
    ds[0]
    clone = pickle.loads(pickle.dumps(ds))
    assert torch.equal(clone[0]["frames"], ds[0]["frames"])


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([2, 4]))
def test_coarsened_masses_are_valid_and_conservative(seed, factor):
    """m_O = the block's largest m_O, m_F = its smallest m_F; still m_O + m_F ≤ 255 for valid masses."""
    rng = np.random.default_rng(seed)
    m_o = rng.integers(0, 256, (3, 8, 8))
    m_f = (rng.uniform(0, 1, (3, 8, 8)) * (255 - m_o)).astype(int)
    masses = np.stack([m_o, m_f], axis=1).astype(np.uint8)
    coarse = coarsen(masses, factor)
    assert coarse.shape == (3, 2, 8 // factor, 8 // factor) and coarse.dtype == np.uint8
    assert (coarse[:, 0].astype(int) + coarse[:, 1] <= 255).all()
    for i in range(8 // factor):
        for j in range(8 // factor):
            block = masses[:, :, i * factor : (i + 1) * factor, j * factor : (j + 1) * factor]
            assert np.array_equal(coarse[:, 0, i, j], block[:, 0].max(axis=(1, 2)))
            assert np.array_equal(coarse[:, 1, i, j], block[:, 1].min(axis=(1, 2)))


def test_pool_and_crop_shape_the_windows_and_the_grid(data_dir):
    full = GridSequences(data_dir, window=5, split="all")
    pooled = GridSequences(data_dir, window=5, split="all", pool=2)
    cropped = GridSequences(data_dir, window=5, split="all", pool=2, crop=4, with_poses=True)
    assert pooled.grid["grid_size"] == 8 and pooled.grid["resolution_m"] == 2 * full.grid["resolution_m"]
    assert cropped.grid["grid_size"] == 4
    item = cropped[1]
    shard = Shard(data_dir / f"{item['log']}.h5")
    raw = shard.masses(item["start"], item["start"] + 5)
    expected = coarsen(raw, 2)[..., 2:6, 2:6].astype(np.float32) / 255.0
    np.testing.assert_allclose(item["frames"].numpy(), expected, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(item["poses"].numpy(), shard.poses[item["start"] : item["start"] + 5])
    assert collate_windows([item, item])["poses"].shape == (2, 5, 4, 4)
    with pytest.raises(ValueError, match="pool = 3"):
        GridSequences(data_dir, window=5, pool=3)
    with pytest.raises(ValueError, match="crop = 5"):
        GridSequences(data_dir, window=5, crop=5)
