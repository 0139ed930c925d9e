"""Synthetic pair generator: determinism and annotation consistency."""
import numpy as np
import pytest

from objcd_ros.data import CATEGORIES, SynthConfig, generate_location, generate_pair
from objcd_ros.data.camera import SET_YAW_RANGES, PoseOffset, camera_pose
from objcd_ros.geometry import symmetric_epipolar_distance

CFG = SynthConfig(width=256, height=128, min_area=20)


@pytest.fixture(scope="module")
def samples():
    return [s for loc in range(3) for s in generate_location(11, loc, (1, 2, 3, 4), CFG)]


def test_same_seed_same_pair_alone_or_in_a_group(samples):
    alone = generate_pair(11, 1, 3, CFG)
    grouped = next(s for s in samples if s.scene_id == "000001" and s.set_id == 3)
    for f in ("image0", "image1", "instances0", "instances1", "boxes0", "boxes1", "labels0", "labels1",
              "matches", "changed0", "changed1", "T_0to1", "F"):
        np.testing.assert_array_equal(getattr(alone, f), getattr(grouped, f), err_msg=f)


def test_different_seed_differs():
    a, b = generate_pair(1, 0, 2, CFG), generate_pair(2, 0, 2, CFG)
    assert not np.array_equal(a.image0, b.image0)


def test_fields_have_the_documented_types(samples):
    s = samples[0]
    H, W = CFG.height, CFG.width
    for v in (0, 1):
        assert getattr(s, f"image{v}").shape == (H, W, 3) and getattr(s, f"image{v}").dtype == np.uint8
        assert getattr(s, f"instances{v}").shape == (H, W)
        b = getattr(s, f"boxes{v}")
        assert b.dtype == np.float32 and b.shape[1] == 4
        assert getattr(s, f"labels{v}").dtype == np.int64
        assert getattr(s, f"change_mask{v}").dtype == bool
    assert s.matches.shape[1] == 2 and s.K0.shape == (3, 3) and s.T_0to1.shape == (4, 4) and s.F.shape == (3, 3)


def test_correspondences_are_the_same_instance(samples):
    for s in samples:
        assert len(s.matches) > 0
        np.testing.assert_array_equal(s.ids0[s.matches[:, 0]], s.ids1[s.matches[:, 1]])
        # and every instance annotated in both views is matched
        common = set(s.ids0.tolist()) & set(s.ids1.tolist())
        assert len(common) == len(s.matches)


def test_boxes_are_the_visible_pixels_of_each_instance(samples):
    for s in samples:
        for v in (0, 1):
            inst, boxes, ids = (getattr(s, f"{k}{v}") for k in ("instances", "boxes", "ids"))
            for box, iid in zip(boxes, ids):
                ys, xs = np.nonzero(inst == iid)
                assert len(xs) >= CFG.min_area
                np.testing.assert_array_equal(box, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])


def test_change_masks_cover_exactly_the_changed_objects(samples):
    n_changed = 0
    for s in samples:
        for v in (0, 1):
            inst, ids, ch = (getattr(s, f"{k}{v}") for k in ("instances", "ids", "changed"))
            np.testing.assert_array_equal(getattr(s, f"change_mask{v}"), np.isin(inst, ids[ch]))
            n_changed += int(ch.sum())
        kinds0, kinds1 = s.meta["change0"], s.meta["change1"]
        assert all(c == (k in ("removed", "replaced")) for c, k in zip(s.changed0, kinds0))
        assert all(c == (k in ("added", "replaced")) for c, k in zip(s.changed1, kinds1))
        assert "added" not in kinds0 and "removed" not in kinds1
    assert n_changed > 0


def test_true_fundamental_matrix_holds_for_projected_points(samples):
    for s in samples:
        if s.set_id == 1:
            assert np.allclose(s.F, 0) and np.allclose(s.T_0to1, np.eye(4))
            continue
        ys, xs = np.nonzero(s.depth0 > 0)
        pick = np.random.default_rng(0).choice(len(xs), 300, replace=False)
        u0 = np.stack([xs[pick] + 0.5, ys[pick] + 0.5], 1)
        z = s.depth0[ys[pick], xs[pick]].astype(np.float64)
        X0 = np.c_[(u0 - s.K0[:2, 2]) / np.diag(s.K0)[:2] * z[:, None], z]
        X1 = X0 @ s.T_0to1[:3, :3].T + s.T_0to1[:3, 3]
        front = X1[:, 2] > 0.5
        u1 = X1[front, :2] / X1[front, 2:] * np.diag(s.K1)[:2] + s.K1[:2, 2]
        err = symmetric_epipolar_distance(s.F, u0[front], u1)
        assert np.max(err) < 1e-3
        # a wrong F (another pair's) does not fit
        assert np.median(symmetric_epipolar_distance(s.F.T, u0[front], u1)) > 0.1


def test_rendering_is_consistent_across_views(samples):
    """Unchanged surfaces re-projected with depth land on the same instance id."""
    for s in (x for x in samples if x.set_id in (2, 3)):
        ys, xs = np.nonzero(s.instances0 > 0)
        z = s.depth0[ys, xs].astype(np.float64)
        X0 = np.c_[(np.c_[xs, ys] + 0.5 - s.K0[:2, 2]) / np.diag(s.K0)[:2] * z[:, None], z]
        X1 = X0 @ s.T_0to1[:3, :3].T + s.T_0to1[:3, 3]
        u1 = X1[:, :2] / X1[:, 2:] * np.diag(s.K1)[:2] + s.K1[:2, 2]
        ui = np.floor(u1).astype(int)
        ok = (X1[:, 2] > 0.5) & (ui[:, 0] >= 0) & (ui[:, 1] >= 0) & (ui[:, 0] < CFG.width) & (ui[:, 1] < CFG.height)
        ui, X1, i0 = ui[ok], X1[ok], s.instances0[ys[ok], xs[ok]]
        d1 = s.depth1[ui[:, 1], ui[:, 0]]
        visible = np.abs(d1 - X1[:, 2]) < 0.01 * X1[:, 2]  # not occluded in view 1
        slots_unchanged = {int(i) for i, k in zip(s.ids0, s.meta["change0"]) if k == "unchanged"}
        same = np.isin(i0, list(slots_unchanged)) & visible
        assert same.sum() > 100
        agree = np.mean(s.instances1[ui[same, 1], ui[same, 0]] == i0[same])
        assert agree > 0.97


def test_pose_offsets_follow_the_paper_sets():
    rng = np.random.default_rng(0)
    from objcd_ros.data.camera import sample_offset

    for set_id in (2, 3, 4):
        lo, hi = SET_YAW_RANGES[set_id]
        for _ in range(50):
            o = sample_offset(set_id, rng)
            assert lo <= abs(o.yaw_deg) <= hi
            assert abs(o.dx) <= 1 and abs(o.dy) <= 1 and abs(o.roll_deg) <= 5 and abs(o.pitch_deg) <= 5
    assert sample_offset(1, rng) == PoseOffset()


def test_pose_offset_is_applied_in_the_body_frame():
    T0 = camera_pose(0.0, 0.0, 1.5)
    T1 = PoseOffset(dx=1.0, yaw_deg=90.0).apply(T0)
    np.testing.assert_allclose(T1[:3, 3], [1.0, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(T1[:3, 2], [0.0, 1.0, 0.0], atol=1e-12)  # now looks left (+y)


def test_scenes_show_many_objects_of_many_categories(samples):
    counts = [len(s.boxes0) for s in samples] + [len(s.boxes1) for s in samples]
    assert 8 <= np.mean(counts) <= 45
    seen = {CATEGORIES[c] for s in samples for c in np.r_[s.labels0, s.labels1]}
    assert len(seen) >= 8
    # some objects are small and some are cut by the image border
    boxes = np.vstack([s.boxes0 for s in samples])
    area = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
    assert (area < 200).any()
    assert ((boxes[:, 0] == 0) | (boxes[:, 2] == CFG.width) | (boxes[:, 1] == 0)).any()


def test_images_carry_enough_texture_for_image_based_f():
    from objcd_ros.geometry import estimate_fundamental

    inliers = []
    for loc in range(6):  # most pairs; a big occluding car at a large yaw can leave too few
        s = generate_location(5, loc, (3,))[0]  # default 512x256
        est = estimate_fundamental(s.image0, s.image1)
        inliers.append(est.num_inliers if est.ok else 0)
    assert sum(n >= 15 for n in inliers) >= 5 and np.median(inliers) >= 25, inliers


def test_towns_use_disjoint_textures():
    from objcd_ros.data.scene import generate_scene

    from objcd_ros.data.textures import texture_bank

    shared = set(texture_bank()[1]["std_sign"])  # standard sign faces are the same in every town

    def tiles(town):
        scene = generate_scene(np.random.default_rng(4), town=town)
        used = {m.tex for s in scene.slots for ps in s.prims for p in ps for m in p.materials}
        used |= {m.tex for b in scene.layout.buildings for m in b.materials}
        used |= {m.tex for p in scene.clutter for m in p.materials}
        return used - shared

    t1, t2 = tiles(1), tiles(2)
    assert t1 and t2 and not (t1 & t2)
    a = generate_pair(3, 0, 2, SynthConfig(width=128, height=64, town=1))
    b = generate_pair(3, 0, 2, SynthConfig(width=128, height=64, town=2))
    assert not np.array_equal(a.image0, b.image0)
