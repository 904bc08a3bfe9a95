import numpy as np
import pycolmap

from murre.depth.sparse import ViewPoints, all_view_points, load_view_points, rasterize, save_view_points, sparse_path, view_points
from murre.scene import KnownView, reconstruction_from_views


def _rec_with_points():
    """Two views of a few known 3D points with controlled errors and track lengths."""
    K = np.array([[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]])
    T0 = np.eye(4)[:3]
    T1 = np.eye(4)[:3].copy()
    T1[0, 3] = -0.5
    views = [KnownView("a.png", 80, 60, K, T0), KnownView("b.png", 80, 60, K, T1)]
    rec = reconstruction_from_views(views)
    X = np.array([[0.0, 0.0, 2.0],    # seen by both
                  [0.1, 0.05, 3.0],   # seen by both
                  [0.05, -0.1, 4.0],  # seen by a only (track 1)
                  [0.0, 0.0, -2.0],   # behind a
                  [5.0, 0.0, 1.0]])   # outside a
    errs = [0.5, 2.0, 0.3, 0.1, 0.1]
    seen = [(1, 2), (1, 2), (1,), (1,), (1,)]
    for im_id in (1, 2):
        img = rec.image(im_id)
        cam = rec.camera(img.camera_id)
        pts2d = []
        for x, s in zip(X, seen):
            if im_id in s:
                Xc = img.cam_from_world() * x
                uv = cam.img_from_cam(Xc[None])[0] if Xc[2] > 0 else np.array([1.0, 1.0])
                pts2d.append(pycolmap.Point2D(uv))
        img.points2D = pycolmap.Point2DList(pts2d)
    for j, (x, s, e) in enumerate(zip(X, seen, errs)):
        track = pycolmap.Track()
        for im_id in s:
            idx = sum(1 for jj in range(j) if im_id in seen[jj])
            track.add_element(im_id, idx)
        pid = rec.add_point3D(x, track)
        rec.points3D[pid].error = e
    return rec, K


def test_view_points_visibility_and_filters():
    rec, K = _rec_with_points()
    vp = view_points(rec, 1)
    # behind-camera and outside-image points dropped, not clamped
    assert len(vp) == 3
    assert np.all(vp.z > 0) and np.all((vp.u >= 0) & (vp.u < 80) & (vp.v >= 0) & (vp.v < 60))
    np.testing.assert_allclose(sorted(vp.z), [2.0, 3.0, 4.0])
    assert sorted(vp.track.tolist()) == [1, 2, 2]
    assert len(vp.filter(max_reprojection_error=1.0)) == 2  # drops error 2.0
    assert len(vp.filter(min_track_length=2)) == 2  # drops the single-view point
    assert len(vp.filter(max_reprojection_error=1.0, min_track_length=2)) == 1
    assert len(view_points(rec, 2)) == 2
    assert [v.name for v in all_view_points(rec)] == ["a.png", "b.png"]
    u = 100 * 0.0 / 2 + 40
    assert np.any(np.isclose(vp.u, u) & np.isclose(vp.z, 2.0))


def test_point_table_matches_the_points_one_by_one():
    """murre.scene.point_table: the same ids, positions, errors and tracks as looking each point up in pycolmap,
    sorted by id although the points were added in another order (ids 109, 9, 107, 3)."""
    from murre.scene import point_table

    K = np.array([[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]])
    rec = reconstruction_from_views([KnownView(n, 80, 60, K, np.eye(4)[:3]) for n in ("a.png", "b.png", "c.png")])
    for im_id in (1, 2, 3):
        rec.image(im_id).points2D = pycolmap.Point2DList([pycolmap.Point2D(np.array([1.0 + k, 1.0])) for k in range(4)])
    free = {1: 0, 2: 0, 3: 0}
    for pid, x, seen in ((109, [0.3, 0.0, 5.0], (2, 1, 3)), (9, [0.2, 0.1, 6.0], (1,)), (107, [0.0, 0.2, 7.0], (3, 2)),
                         (3, [0.1, 0.1, 8.0], (2, 1))):
        p = pycolmap.Point3D()
        p.xyz, p.error = np.array(x), 0.25 + pid
        for im_id in seen:
            p.track.add_element(im_id, free[im_id])
            free[im_id] += 1
        rec.add_point3D_with_id(pid, p)
    t = point_table(rec)
    want = sorted(rec.points3D)
    assert want == [3, 9, 107, 109] and t.ids.tolist() == want and t.ids.dtype == np.int64
    for row, pid in enumerate(want):
        p = rec.points3D[pid]
        np.testing.assert_array_equal(t.xyz[row], p.xyz)
        assert t.error[row] == p.error and t.track_length[row] == p.track.length()
        assert t.obs_image[t.obs_point == row].tolist() == [e.image_id for e in p.track.elements]
    assert np.all(np.diff(t.obs_point) >= 0) and len(t.obs_point) == sum(t.track_length) == 8
    assert t.rows_seen_in(2).tolist() == [0, 2, 3] and t.rows_seen_in(1).tolist() == [0, 1, 3]
    empty = point_table(pycolmap.Reconstruction())
    assert empty.ids.shape == (0,) and empty.xyz.shape == (0, 3) and empty.obs_image.shape == (0,)


def test_rasterize_pixel_centres_follow_resize():
    # a point at the centre of pixel (col 7, row 3) of a 20x10 image ...
    u, v = np.array([7.5]), np.array([3.5])
    d, m = rasterize(u, v, np.array([2.0]), 20, 10, 20, 10)
    assert m[3, 7] and d[3, 7] == 2.0 and m.sum() == 1
    # ... lands on the matching pixel (cv2.resize geometry) of a 2x and a 0.5x resized image
    d2, m2 = rasterize(u, v, np.array([2.0]), 20, 10, 40, 20)
    assert m2[7, 15]  # pixel (15,7) of the 2x image covers source pixel centre (7.5,3.5)*2 = (15, 7) corner
    d3, m3 = rasterize(u, v, np.array([2.0]), 20, 10, 10, 5)
    assert m3[1, 3]
    # consistency with an actual image resize: a single bright pixel resized by INTER_AREA
    import cv2
    img = np.zeros((10, 20), np.float32)
    img[3, 7] = 1
    small = cv2.resize(img, (10, 5), interpolation=cv2.INTER_AREA)
    assert np.unravel_index(small.argmax(), small.shape) == (1, 3)


def test_rasterize_nearest_wins_and_out_of_bounds_dropped():
    u = np.array([5.2, 5.7, -0.1, 20.0, 3.0])
    v = np.array([2.1, 2.9, 1.0, 1.0, 1.0])
    z = np.array([3.0, 2.0, 1.0, 1.0, -1.0])
    d, m = rasterize(u, v, z, 20, 10, 20, 10)
    assert d[2, 5] == 2.0 and m.sum() == 1


def test_save_load_roundtrip(tmp_path):
    rec, _ = _rec_with_points()
    vp = view_points(rec, 1)
    p = save_view_points(vp, sparse_path(tmp_path, "sub dir/a.png"))
    assert p.name == "a.png.npz" and not list(p.parent.glob(".tmp_*"))
    back = load_view_points(p)
    assert back.name == vp.name and (back.width, back.height) == (80, 60)
    for f in ("u", "v", "z", "error", "track"):
        np.testing.assert_array_equal(getattr(back, f), getattr(vp, f))
    dd, mm = back.rasterize(40, 30)
    assert mm.sum() >= 1 and dd.shape == (30, 40)


def test_empty_view():
    vp = ViewPoints("x", 10, 8, *(np.zeros(0) for _ in range(4)), np.zeros(0, np.int64))
    d, m = vp.rasterize()
    assert d.shape == (8, 10) and not m.any()
