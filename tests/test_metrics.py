"""Tests of pipelines.metrics: pignistic P, MSE, Image Similarity (against brute force and the reference's
algorithm), MOBBM box rasterisation and ratios, Student-t confidence intervals and summaries."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gridgen.frame import BOX_DTYPE
from gridgen.shards import SHARD_BOX_DTYPE
from pipelines import metrics as M

# ---------------------------------------------------------------- NumPy / pure-Python references


def classes(p: np.ndarray) -> np.ndarray:
    """0 occupied (P >= 0.85), 1 unknown (0.20 <= P < 0.85), 2 free (P < 0.20)."""
    p = np.asarray(p, dtype=np.float64)
    return np.where(p >= 0.85, 0, np.where(p >= 0.2, 1, 2))


def brute_distances(mask: np.ndarray) -> np.ndarray:
    """Manhattan distance of every cell to the nearest True cell of mask, over all pairs (chunked)."""
    h, w = mask.shape
    targets = np.argwhere(mask)
    cells = np.argwhere(np.ones_like(mask, dtype=bool))
    out = np.empty(len(cells), dtype=np.int64)
    for start in range(0, len(cells), 512):
        chunk = cells[start : start + 512]
        out[start : start + 512] = np.abs(chunk[:, None, :] - targets[None, :, :]).sum(-1).min(1)
    return out.reshape(h, w)


def brute_directed(l1: np.ndarray, l2: np.ndarray, c: int) -> float:
    """Reference-mode d(m1, m2, c) by brute force: H + W when either map lacks class c."""
    h, w = l1.shape
    a, b = np.argwhere(l1 == c), np.argwhere(l2 == c)
    if len(a) == 0 or len(b) == 0:
        return float(h + w)
    return float(np.abs(a[:, None, :] - b[None, :, :]).sum(-1).min(1).sum()) / len(a)


def brute_by_class(p_pred: np.ndarray, p_true: np.ndarray) -> list[float]:
    lt, lp = classes(p_true), classes(p_pred)
    return [brute_directed(lt, lp, c) + brute_directed(lp, lt, c) for c in range(3)]


def reference_loop_similarity(x_true: np.ndarray, x_hat: np.ndarray) -> float:
    """The reference's algorithm as Python double loops: per-class masks, a two-pass raster distance
    map (forward: left and up neighbours, backward: right and down), per-cell sums, H + W when a class
    is missing; ψ = (occupied + occluded) + free."""
    h, w = x_true.shape

    def masks(m):
        occ, unk, free = np.zeros((h, w)), np.zeros((h, w)), np.zeros((h, w))
        for y in range(h):
            for x in range(w):
                if m[y, x] >= 0.85:
                    occ[y, x] = 1
                elif m[y, x] >= 0.20:
                    unk[y, x] = 1
                else:
                    free[y, x] = 1
        return occ, unk, free

    def distance_map(m):
        d = np.full((h, w), np.inf)
        for y in range(h):
            for x in range(w):
                if m[y, x] == 1:
                    d[y, x] = 0
        for y in range(h):
            for x in range(w):
                if x > 0:
                    d[y, x] = min(d[y, x], d[y, x - 1] + 1)
                if y > 0:
                    d[y, x] = min(d[y, x], d[y - 1, x] + 1)
        for y in range(h - 1, -1, -1):
            for x in range(w - 1, -1, -1):
                if x < w - 1:
                    d[y, x] = min(d[y, x], d[y, x + 1] + 1)
                if y < h - 1:
                    d[y, x] = min(d[y, x], d[y + 1, x] + 1)
        return d

    def directed(m1, m2):
        d = distance_map(m2)
        total, count = 0.0, 0
        for y in range(h):
            for x in range(w):
                if m1[y, x] == 1:
                    count += 1
                    total += d[y, x]
        if count == 0 or total == np.inf:
            return float(h + w)
        return total / count

    t, p = masks(x_true), masks(x_hat)
    per_class = [directed(t[c], p[c]) + directed(p[c], t[c]) for c in range(3)]
    return (per_class[0] + per_class[1]) + per_class[2]


def structured_maps(rng: np.random.Generator, n: int, h: int, w: int) -> np.ndarray:
    """Blocky maps like occupancy grids: coarse random field, upsampled, plus a little noise."""
    coarse = rng.random((n, max(1, h // 8) + 1, max(1, w // 8) + 1))
    fine = np.repeat(np.repeat(coarse, 8, axis=1), 8, axis=2)[:, :h, :w]
    return np.clip(fine + rng.normal(0.0, 0.08, (n, h, w)), 0.0, 1.0)


# ---------------------------------------------------------------- pignistic and MSE


def test_pignistic_of_masses() -> None:
    masses = np.array([[[[0.95]], [[0.0]]], [[[0.0]], [[0.95]]], [[[0.0]], [[0.0]]], [[[0.228]], [[0.734]]]])
    p = M.pignistic(masses)
    assert p.shape == (4, 1, 1)
    np.testing.assert_allclose(p[:, 0, 0], [0.975, 0.025, 0.5, 0.228 + 0.5 * (1 - 0.228 - 0.734)])


def test_pignistic_reads_uint8_masses_as_fractions_of_255() -> None:
    masses = np.zeros((2, 3, 3), dtype=np.uint8)
    masses[0] = 255
    assert np.allclose(M.pignistic(masses), 1.0)
    masses[0], masses[1] = 0, 255
    assert np.allclose(M.pignistic(masses), 0.0)


def test_pignistic_rejects_wrong_channel_axis() -> None:
    with pytest.raises(ValueError, match=r"\(\.\.\., 2, H, W\)"):
        M.pignistic(np.zeros((3, 4, 4)))


def test_mse_per_frame_and_overall() -> None:
    true = np.zeros((2, 3, 2, 2))
    pred = np.zeros((2, 3, 2, 2))
    pred[0, 1, 0, 0] = 1.0  # one cell off by 1 in a 4-cell frame: 1/4
    pred[1, 2] = 0.5  # every cell off by 0.5: 0.25
    per_frame = M.mse_per_frame(pred, true)
    np.testing.assert_allclose(per_frame, [[0, 0.25, 0], [0, 0, 0.25]])
    assert M.mse(pred, true) == pytest.approx(0.5 / 6)
    assert M.mse(pred.tolist(), true.astype(np.float32)) == pytest.approx(0.5 / 6)


def test_mse_rejects_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="share"):
        M.mse(np.zeros((2, 4, 4)), np.zeros((3, 4, 4)))


# ---------------------------------------------------------------- Image Similarity: hand-made maps


def test_image_similarity_hand_made_2x3() -> None:
    # classes of A:  O U F      classes of B:  F F O
    #                F F F                     U F F
    # occupied: A (0,0) and B (0,2) are 2 apart both ways              -> 2 + 2 = 4
    # unknown:  A (0,1) and B (1,0) are 1 + 1 = 2 apart both ways       -> 2 + 2 = 4
    # free: A's (0,2),(1,0),(1,1),(1,2) are 1, 1, 0, 0 from B's free   -> 2/4 = 0.5
    #       B's (0,0),(0,1),(1,1),(1,2) are 1, 1, 0, 0 from A's free   -> 2/4 = 0.5
    # psi = 4 + 4 + 1 = 9
    a = np.array([[0.9, 0.5, 0.1], [0.1, 0.1, 0.1]])
    b = np.array([[0.1, 0.1, 0.9], [0.5, 0.1, 0.1]])
    np.testing.assert_array_equal(M.image_similarity_by_class(a, b), [4.0, 4.0, 1.0])
    assert M.image_similarity(a, b) == 9.0
    assert M.image_similarity(b, a) == 9.0


def test_image_similarity_missing_classes_in_both_modes() -> None:
    # A: O F / F F     B: F F / F F      (H + W = 4)
    # occupied: only A has it -> both directed terms cost 4              -> 8 (both modes)
    # unknown: neither map has it -> 4 + 4 = 8 in reference mode, 0 in absent_free
    # free: A's three free cells are free in B (0); B's (0,0) is 1 from A's (0,1) -> 1/4 = 0.25
    a = np.array([[0.9, 0.1], [0.1, 0.1]])
    b = np.full((2, 2), 0.1)
    np.testing.assert_array_equal(M.image_similarity_by_class(a, b), [8.0, 8.0, 0.25])
    assert M.image_similarity(a, b) == 16.25
    assert M.image_similarity(a, b, mode="paper") == 16.25
    np.testing.assert_array_equal(M.image_similarity_by_class(a, b, "absent_free"), [8.0, 0.0, 0.25])
    assert M.image_similarity(a, b, mode="absent_free") == 8.25


def test_thresholds_are_inclusive_as_the_reference() -> None:
    # 0.85 is occupied, 0.2 is unknown, just below 0.2 is free: one cell of each in both maps, same places
    a = np.array([[0.85, 0.2, 0.19999]])
    np.testing.assert_array_equal(classes(a), [[0, 1, 2]])
    assert M.image_similarity(a, a) == 0.0
    shifted = np.array([[0.2, 0.19999, 0.85]])
    # every class moved: occupied 2 apart, unknown 1, free 1 -> (2 + 2) + (1 + 1) + (1 + 1) = 8
    assert M.image_similarity(a, shifted) == 8.0


def test_reference_quirk_identical_all_unknown_maps_score_1024() -> None:
    unknown = np.full((128, 128), 0.5)
    # occupied and free are missing from both maps: 2 classes x 2 directions x (128 + 128)
    assert M.image_similarity(unknown, unknown) == 1024.0
    assert M.image_similarity(unknown, unknown, mode="absent_free") == 0.0


def test_absent_free_still_charges_a_class_missing_from_one_map() -> None:
    unknown = np.full((128, 128), 0.5)
    one_obstacle = unknown.copy()
    one_obstacle[10, 20] = 0.99
    # occupied present in one map only: 256 + 256; free missing from both: 0; unknown: the obstacle cell
    # of one_obstacle is 1 away from the nearest unknown cell of one_obstacle: 0 + 1 / 16384
    got = M.image_similarity_by_class(one_obstacle, unknown, mode="absent_free")
    np.testing.assert_allclose(got, [512.0, 1.0 / 16384, 0.0], rtol=0, atol=1e-15)
    got_ref = M.image_similarity_by_class(one_obstacle, unknown)
    assert got_ref[0] == 512.0 and got_ref[2] == 512.0


def test_identical_maps_with_all_classes_score_zero() -> None:
    rng = np.random.default_rng(5)
    maps = rng.random((6, 40, 30))
    assert np.all(M.image_similarity(maps, maps) == 0.0)


def test_unknown_mode_is_rejected() -> None:
    with pytest.raises(ValueError, match="absent_free"):
        M.image_similarity(np.zeros((4, 4)), np.zeros((4, 4)), mode="strict")


# ---------------------------------------------------------------- Image Similarity: random maps


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (7, 1), (5, 7), (16, 16), (17, 33), (40, 24)])
def test_image_similarity_matches_brute_force_on_random_maps(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(sum(shape))
    for trial in range(12):
        pred, true = rng.random(shape), rng.random(shape)
        if trial % 3 == 1:  # sparse classes
            pred = np.where(rng.random(shape) < 0.9, 0.5, pred)
        if trial % 3 == 2:
            true = np.where(rng.random(shape) < 0.95, 0.1, true)
        got = M.image_similarity_by_class(pred, true)
        assert got.tolist() == brute_by_class(pred, true)


grid_values = st.sampled_from([0.0, 0.1, 0.19999, 0.2, 0.5, 0.84999, 0.85, 0.9, 1.0])


@st.composite
def map_pairs(draw):
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    cells = st.lists(grid_values, min_size=h * w, max_size=h * w)
    a = np.array(draw(cells)).reshape(h, w)
    b = np.array(draw(cells)).reshape(h, w)
    return a, b


@settings(max_examples=50, deadline=None)
@given(map_pairs())
def test_image_similarity_matches_brute_force_hypothesis(pair) -> None:
    a, b = pair
    got = M.image_similarity_by_class(a, b)
    assert got.tolist() == brute_by_class(a, b)
    # exactly symmetric
    assert M.image_similarity(a, b) == M.image_similarity(b, a)


def test_distance_transform_kernel_matches_brute_force() -> None:
    rng = np.random.default_rng(11)
    for h, w in [(1, 1), (3, 8), (64, 64), (20, 45), (128, 128)]:
        if h * w < 4000:
            lab = rng.integers(0, 3, (h, w))
        else:  # sparse occupied and free cells keep the all-pairs reference cheap
            lab = rng.choice(3, size=(h, w), p=[0.003, 0.994, 0.003])
        seed = np.empty((h, w), dtype=np.uint64)
        sel = np.empty((h, w), dtype=np.uint64)
        counts = np.zeros(3, dtype=np.int64)
        p = np.choose(lab, [0.9, 0.5, 0.1])
        M._classify(p, seed, sel, counts)
        assert counts.tolist() == [int((lab == c).sum()) for c in range(3)]
        out = np.empty((w, h), dtype=np.uint64)
        M._distance_transform(seed, out)
        lanes = out.view(np.int16).reshape(w, h, 4)
        for c in range(3):
            if (lab == c).any() and (lab == c).sum() < 4000:
                np.testing.assert_array_equal(lanes[:, :, c].T, brute_distances(lab == c))


def test_image_similarity_equals_the_reference_loop_exactly() -> None:
    rng = np.random.default_rng(3)
    pred, true = structured_maps(rng, 3, 32, 32), structured_maps(rng, 3, 32, 32)
    pred[2] = 0.5  # all unknown: the penalty branch
    got = M.image_similarity(pred, true)
    want = [reference_loop_similarity(true[k], pred[k]) for k in range(3)]
    assert got.tolist() == want


def test_batches_over_leading_dimensions() -> None:
    rng = np.random.default_rng(8)
    pred, true = structured_maps(rng, 6, 24, 20), structured_maps(rng, 6, 24, 20)
    batched = M.image_similarity(pred.reshape(2, 3, 24, 20), true.reshape(2, 3, 24, 20))
    assert batched.shape == (2, 3)
    one_by_one = [M.image_similarity(pred[k], true[k]) for k in range(6)]
    assert batched.ravel().tolist() == one_by_one
    assert np.asarray(M.image_similarity(pred[0], true[0])).shape == ()
    # nested lists, float32 and float16 are accepted; thresholds apply to the values in float64
    assert float(M.image_similarity(pred[0].tolist(), true[0].tolist())) == one_by_one[0]
    for dtype in (np.float32, np.float16):
        low = pred.astype(dtype)
        np.testing.assert_array_equal(
            M.image_similarity(low, true), M.image_similarity(low.astype(np.float64), true)
        )


def test_large_batches_are_processed_in_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(9)
    pred, true = structured_maps(rng, 7, 16, 12), structured_maps(rng, 7, 16, 12)
    whole = M.image_similarity(pred, true)
    monkeypatch.setattr(M, "_CHUNK", 3)
    np.testing.assert_array_equal(M.image_similarity(pred, true), whole)


def test_metrics_and_report_do_not_import_torch() -> None:
    code = "import sys, pipelines.metrics, pipelines.report; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_symmetry_on_structured_128_maps() -> None:
    rng = np.random.default_rng(21)
    a, b = structured_maps(rng, 4, 128, 128), structured_maps(rng, 4, 128, 128)
    np.testing.assert_array_equal(M.image_similarity(a, b), M.image_similarity(b, a))
    assert np.all(M.image_similarity(a, b) > 0)


# ---------------------------------------------------------------- MOBBM


def boxes(rows: list[dict], dtype=SHARD_BOX_DTYPE) -> np.ndarray:
    table = np.zeros(len(rows), dtype=dtype)
    for k, row in enumerate(rows):
        for name, value in row.items():
            table[k][name] = value
    return table


CAR = {"category": b"car", "x": 1.0, "y": -1.0, "length": 2.0, "width": 1.0, "yaw": 0.0, "moving": True}


def test_box_mask_axis_aligned_by_hand() -> None:
    # 16 x 16 cells of 0.5 m: centres x_i = (i - 7.5) * 0.5. The box spans x in [0, 2] (i = 8..11, centres
    # 0.25 .. 1.75) and y in [-1.5, -0.5] (j = 5, 6, centres -1.25, -0.75): 4 x 2 = 8 cells.
    mask = M.box_mask(boxes([CAR])[0], (16, 16), 0.5, margin_m=0.0)
    expected = np.zeros((16, 16), dtype=bool)
    expected[8:12, 5:7] = True
    np.testing.assert_array_equal(mask, expected)


def test_box_margin_grows_length_and_width() -> None:
    box = boxes([CAR])[0]
    grown = boxes([dict(CAR, length=2.0 + 0.4, width=1.0 + 0.4)])[0]
    np.testing.assert_array_equal(
        M.box_mask(box, (64, 64), 0.1, margin_m=0.4), M.box_mask(grown, (64, 64), 0.1, margin_m=0.0)
    )
    assert M.box_mask(box, (64, 64), 0.1).sum() > M.box_mask(box, (64, 64), 0.1, margin_m=0.0).sum()


def point_in_polygon(px: float, py: float, corners: np.ndarray) -> bool:
    """Even-odd ray casting."""
    inside = False
    n = len(corners)
    for k in range(n):
        (x1, y1), (x2, y2) = corners[k], corners[(k + 1) % n]
        if (y1 > py) != (y2 > py) and px < x1 + (py - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def test_rotated_box_rasterisation_matches_point_in_polygon() -> None:
    rng = np.random.default_rng(4)
    h, w, res = 40, 36, 0.25
    for _ in range(15):
        box = boxes(
            [
                dict(
                    CAR,
                    x=rng.uniform(-3, 3),
                    y=rng.uniform(-3, 3),
                    length=rng.uniform(0.5, 5),
                    width=rng.uniform(0.5, 2.5),
                    yaw=rng.uniform(-np.pi, np.pi),
                )
            ]
        )[0]
        c, s = math.cos(box["yaw"]), math.sin(box["yaw"])
        hl, hw = (box["length"] + 0.4) / 2, (box["width"] + 0.4) / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        corners = local @ np.array([[c, s], [-s, c]]) + [box["x"], box["y"]]
        naive = np.zeros((h, w), dtype=bool)
        for i in range(h):
            for j in range(w):
                naive[i, j] = point_in_polygon((i + 0.5 - h / 2) * res, (j + 0.5 - w / 2) * res, corners)
        np.testing.assert_array_equal(M.box_mask(box, (h, w), res, margin_m=0.4), naive)


def mobbm_scene() -> tuple[np.ndarray, list[np.ndarray]]:
    true = np.full((3, 16, 16), 0.1)
    true[:, 8:12, 5:7] = 0.95  # the car's 8 cells occupied in every target frame
    table = boxes([CAR])
    return true, [table, table, table]


def test_mobbm_perfect_empty_and_half_predictions() -> None:
    true, per_frame = mobbm_scene()
    pred = true.copy()
    pred[1, 8:12, 5:7] = 0.5  # vanished
    pred[2, 8:10, 5:7] = 0.5  # half of the car left (4 of 8 cells)
    pred[2, 0:3, 0:3] = 0.99  # occupied cells outside the box do not count
    ratios = M.mobbm(pred, true, per_frame, resolution_m=0.5, margin_m=0.0)
    assert [r.tolist() for r in ratios] == [[1.0], [0.0], [0.5]]


def test_mobbm_skips_static_non_vehicle_and_invisible_boxes() -> None:
    true, _ = mobbm_scene()
    parked = dict(CAR, moving=False)
    walker = dict(CAR, category=b"Pedestrian")
    elsewhere = dict(CAR, x=-3.0, y=3.0)  # nothing occupied there in the target: skipped
    table = boxes([parked, walker, elsewhere, dict(CAR, category=b"Van")])
    ratios = M.mobbm(true, true, [table] * 3, resolution_m=0.5, margin_m=0.0)
    assert [r.tolist() for r in ratios] == [[1.0]] * 3  # only the van
    everyone = M.mobbm(true, true, [table] * 3, resolution_m=0.5, margin_m=0.0, vehicles_only=False)
    assert [r.tolist() for r in everyone] == [[1.0, 1.0]] * 3
    assert table["moving"].tolist() == [False, True, True, True]  # the caller's table is left alone
    empty = M.mobbm(true, true, [boxes([])] * 3, resolution_m=0.5)
    assert [r.size for r in empty] == [0, 0, 0]


def test_mobbm_accepts_frame_box_dtype_and_checks_lengths() -> None:
    true, _ = mobbm_scene()
    table = boxes([CAR], dtype=BOX_DTYPE)
    assert M.mobbm(true, true, [table] * 3, 0.5)[0].tolist() == [1.0]
    with pytest.raises(ValueError, match="box tables"):
        M.mobbm(true, true, [table] * 2, 0.5)


def test_boxes_by_frame_splits_on_the_frame_field() -> None:
    table = boxes([dict(CAR, frame=3), dict(CAR, frame=5, track_id=2), dict(CAR, frame=3, track_id=7)])
    split = M.boxes_by_frame(table, [3, 4, 5])
    assert [s["track_id"].tolist() for s in split] == [[0, 7], [], [2]]


# ---------------------------------------------------------------- confidence intervals, summaries


@pytest.mark.parametrize(
    ("dof", "t"),
    [
        (1, 12.7062047),
        (2, 4.3026527),
        (3, 3.1824463),
        (4, 2.7764451),
        (10, 2.2281389),
        (30, 2.0422725),
        (100, 1.9839715),
        (101, 1.9837310),
        (1000, 1.9623391),
    ],
)
def test_student_t_quantiles_match_tables(dof: int, t: float) -> None:
    assert M.student_t_quantile(0.975, dof) == pytest.approx(t, abs=2e-7)


def test_mean_ci95_by_hand() -> None:
    # mean 3, sample sd sqrt(2.5), t(0.975, 4) = 2.7764451: half-width 2.7764451 * sqrt(2.5) / sqrt(5)
    mean, half, n = M.mean_ci95([1, 2, 3, np.nan, 4, 5])
    assert (mean, n) == (3.0, 5)
    assert half == pytest.approx(2.7764451 * math.sqrt(2.5) / math.sqrt(5), rel=1e-7)
    assert M.mean_ci95([7.0])[:1] == (7.0,) and math.isnan(M.mean_ci95([7.0])[1])
    assert M.mean_ci95([])[2] == 0


def test_overlapping_windows_interval_by_hand() -> None:
    # one log, lag 1: deviations (-1.5, -0.5, 0.5, 1.5), sum of squares 5, lag-1 products 1.25 counted
    # twice: variance of the mean (5 + 2.5) / 4 / (4 - 2 - 1); 4 windows in blocks of 2 are 2 separate
    # ones, so t(0.975, 1) = 12.7062047
    overlap = M.Overlap(1, ("a",) * 4)
    mean, half, n = M.mean_ci95([1, 2, 3, 4], overlap)
    assert (mean, n, overlap.blocks()) == (2.5, 4, 2)
    assert half == pytest.approx(12.7062047 * math.sqrt(7.5 / 4), rel=1e-7)
    # neighbours of different logs do not overlap: (1, 2 | 3, 4) has only the products within each log
    two = M.Overlap(1, ("a", "a", "b", "b"))
    assert M.mean_ci95([1, 2, 3, 4], two)[1] == pytest.approx(12.7062047 * math.sqrt(8 / 4), rel=1e-7)
    # negatively correlated neighbours never make the interval narrower than the independent one's
    alternating = M.mean_ci95([1, 3, 1, 3], overlap)[1]
    assert alternating == pytest.approx(12.7062047 * np.std([1, 3, 1, 3], ddof=1) / 2, rel=1e-7)
    assert M.mean_ci95([1, 2, 3, 4], M.Overlap(0, ("a",) * 4)) == M.mean_ci95([1, 2, 3, 4])
    assert (M.Overlap.of_windows(["a"] * 5, 20, 5).lag, M.Overlap.of_windows(["a"], 20, 20).lag) == (3, 0)
    # a window without a value counts for nothing: 3 values in blocks of 2 are 2 separate windows, and
    # 2 values 1 apart are 1 (a t of one degree of freedom all the same)
    assert M.Overlap(1, ("a",) * 4).blocks(np.array([True, True, True, False])) == 2
    assert M.Overlap(3, ("a",) * 8).blocks(np.array([True, True] + [False] * 6)) == 1
    with pytest.raises(ValueError, match="3 window logs for 4 values"):
        M.mean_ci95([1, 2, 3, 4], M.Overlap(1, ("a",) * 3))


def test_overlapping_windows_interval_covers() -> None:
    """Windows of 20 frames every 5 of iid frames: the plain t interval treats 37 windows as independent and
    misses the true mean far more often than 5 %, the overlap-aware one does not."""
    rng = np.random.default_rng(0)
    starts = range(0, 181, 5)
    overlap = M.Overlap.of_windows(["log"] * len(starts), 20, 5)
    plain = aware = 0
    trials = 400
    for _ in range(trials):
        frames = rng.normal(size=200)
        values = [frames[s : s + 20].mean() for s in starts]
        mean, half, _ = M.mean_ci95(values)
        plain += abs(mean) <= half
        mean, half, _ = M.mean_ci95(values, overlap)
        aware += abs(mean) <= half
    assert plain / trials < 0.85 and aware / trials >= 0.93


def test_summarize_table_and_ragged() -> None:
    table = np.array([[1.0, 2.0], [3.0, np.nan], [5.0, 4.0]])
    s = M.summarize(table)
    assert s["horizon_s"] == [0.1, 0.2]
    assert s["mean"] == [3.0, 3.0] and s["n"] == [3, 2]
    assert s["overall"]["n"] == 5 and s["overall"]["mean"] == pytest.approx(3.0)
    ragged = M.summarize([np.array([0.5, 1.0]), np.array([]), [0.25]], horizon_s=[0.5, 1.0, 1.5])
    assert ragged["n"] == [2, 0, 1] and math.isnan(ragged["mean"][1])
    assert ragged["overall"]["mean"] == pytest.approx(1.75 / 3)
    with pytest.raises(ValueError, match="horizons"):
        M.summarize(table, horizon_s=[0.1])


def _all_byte_pairs() -> np.ndarray:
    """Every (u_O, u_F) byte pair as uint8 masses of shape (1, 2, 256, 256)."""
    u_o, u_f = np.meshgrid(np.arange(256), np.arange(256), indexing="ij")
    return np.stack([u_o, u_f])[None].astype(np.uint8)


def test_every_byte_pair_is_classified_exactly_however_it_is_read():
    """Classes from exact integers: occupied iff 2·(255 + u_O − u_F) ≥ 0.85·1020, free iff < 0.2·1020."""
    from gridgen.shards import dequantize_masses

    stored = _all_byte_pairs()
    d = stored[0, 0].astype(int) - stored[0, 1].astype(int)
    occupied, free = 255 + d >= 433.5, 255 + d < 102  # P = (255 + d)/510 against 0.85 and 0.20
    exact = M.pignistic(stored)[0]
    read = M.pignistic(dequantize_masses(stored))[0]
    assert np.array_equal(exact, read)
    for p in (exact, read):
        assert np.array_equal(p >= M.OCCUPIED_THRESHOLD, occupied)
        assert np.array_equal(p < M.FREE_THRESHOLD, free)
    assert np.count_nonzero(255 + d == 102) == 256 - 153  # the pairs with P = 0.2 exactly: unknown


def test_a_perfect_prediction_of_every_byte_pair_scores_zero():
    from gridgen.shards import dequantize_masses

    truth = M.pignistic(_all_byte_pairs())
    predicted = M.pignistic(dequantize_masses(_all_byte_pairs()).astype(np.float64))
    assert M.image_similarity(predicted, truth)[0] == 0.0
    assert M.mse_per_frame(predicted, truth)[0] == 0.0


def test_pignistic_leaves_values_off_the_lattice_alone():
    masses = np.array([0.3, 0.1 + 1e-5])[None, :, None, None]
    assert M.pignistic(masses)[0, 0, 0] == 0.3 + 0.5 * (1 - 0.3 - (0.1 + 1e-5))
