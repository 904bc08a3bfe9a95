"""Ground-truth and prediction files of the benchmarks are checked before they are scored: a truncated or
corrupt mesh, point cloud, depth map, camera file or trajectory is an error naming the file, never a
smaller surface or a pose that silently drops out (issue 25, BAD 3).  The checkers are imported in the tests
that call them, so that the behaviour tests also run (and fail) on code without them."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from murre.benchmarks.harness import evaluate
from murre.evaluation import Geometry, save_geometry
from murre.evaluation.common import EvaluationError, read_npz_cameras, read_traj
from murre.fusion.ply import write_mesh_ply, write_points_ply
from tests.helpers.benchmarks import box_room, write_replica_fixture

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
ENV = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _cut(path: Path, keep: int) -> Path:
    path.write_bytes(path.read_bytes()[:keep])
    return path


def _compose(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("evaluate", overrides=overrides)


@pytest.fixture
def replica(tmp_path):
    info = write_replica_fixture(tmp_path / "Replica", scan="scan2", gt_name="room1", write_images=False)
    lo, hi = np.array(info["lo"]), np.array(info["hi"])
    save_geometry(tmp_path / "recons" / "room_1" / "mesh.ply", box_room(lo + 0.02, hi - 0.02, 0.1))
    return tmp_path, info


def _replica_args(root: Path) -> list[str]:
    return ["benchmark=replica", f"data_root={root}/Replica", f"pred_root={root}/recons", f"out_dir={root}/out",
            "scenes=[room_1]", "scene_root=unused", "plots=false", "benchmark.protocol.n_samples=20000"]


def test_truncated_gt_mesh_is_an_error_naming_it(replica):
    """It used to exit 0 with F 0.036 instead of 1.000, the row marked "reference"."""
    root, info = replica
    gt = info["gt_path"]
    _cut(gt, gt.stat().st_size // 2)
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "evaluate.py"), *_replica_args(root),
                        f"hydra.run.dir={root / 'hydra'}"], capture_output=True, text=True, timeout=300, env=ENV)
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, err[-2000:])
    last = err.splitlines()[-1]
    assert last.startswith(f"error: {gt}: ground-truth mesh: truncated") and "Traceback" not in err, err
    assert not (root / "out" / "replica.csv").exists()


def test_nan_pose_in_the_trajectory_is_an_error(replica):
    """A NaN pose used to drop out of the frustum culling unnoticed (F 1.000 -> 0.992, exit 0)."""
    root, info = replica
    traj = info["scan_dir"] / "traj.txt"
    lines = traj.read_text().splitlines()
    tok = lines[3].split()
    tok[3] = "nan"
    lines[3] = " ".join(tok)
    traj.write_text("\n".join(lines) + "\n")
    with pytest.raises(EvaluationError, match=rf"{traj}: line 4: pose 3 is not finite"):
        evaluate(_compose(_replica_args(root)), verbose=False)


@pytest.mark.parametrize("content, needle", [
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 0 0 1 0 0 0 0 1\n", "line 2: 11 numbers, a pose takes 16"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 x\n", "line 1: 'x' is not a number"),
    ("\n\n", "trajectory holds no pose"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n" + " ".join(["inf"] * 16) + "\n", "line 2: pose 1 is not finite"),
])
def test_trajectory_lines(tmp_path, content, needle):
    p = tmp_path / "traj.txt"
    p.write_text(content)
    with pytest.raises(EvaluationError, match=needle):
        read_traj(p)


def _polygon_ply(path: Path, order: str = "<") -> Path:
    """A binary PLY written here byte by byte: 5 vertices (double), a quad and a triangle (uchar count, int
    indices), so its face rows have two lengths."""
    V = np.arange(15, dtype=order + "f8").reshape(5, 3)
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    head = (f"ply\nformat {fmt} 1.0\nelement vertex 5\nproperty double x\nproperty double y\nproperty double z\n"
            "element face 2\nproperty list uchar int vertex_indices\nend_header\n").encode()
    quad = bytes([4]) + np.array([0, 1, 2, 3], order + "i4").tobytes()
    tri = bytes([3]) + np.array([0, 3, 4], order + "i4").tobytes()
    path.write_bytes(head + V.tobytes() + quad + tri)
    return path


def test_ply_files_that_agree_with_their_header_pass(tmp_path):
    from murre.fusion.ply import ply_problem

    g = box_room((0, 0, 0), (1, 1, 1), 0.25)
    save_geometry(tmp_path / "o3d_mesh.ply", g)  # Open3D's writer (double vertices, uint indices)
    save_geometry(tmp_path / "o3d_points.ply", Geometry(g.vertices, None))
    write_mesh_ply(tmp_path / "murre_mesh.ply", g.vertices, g.faces, colors=np.full((len(g.vertices), 3), 0.5))
    write_points_ply(tmp_path / "murre_points.ply", g.vertices, colors=np.zeros((len(g.vertices), 3)))
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(g.vertices), o3d.utility.Vector3iVector(g.faces))
    assert o3d.io.write_triangle_mesh(str(tmp_path / "ascii.ply"), m, write_ascii=True)
    _polygon_ply(tmp_path / "poly_le.ply")
    _polygon_ply(tmp_path / "poly_be.ply", ">")
    for p in sorted(tmp_path.glob("*.ply")):
        assert ply_problem(p) is None, (p.name, ply_problem(p))


@pytest.mark.parametrize("name", ["o3d_mesh.ply", "murre_points.ply", "poly_le.ply", "poly_be.ply", "ascii.ply"])
@pytest.mark.parametrize("damage", ["half", "minus1", "plus2"])
def test_ply_whose_data_does_not_match_its_header(tmp_path, name, damage):
    from murre.evaluation.common import check_geometry_file
    from murre.fusion.ply import ply_problem

    g = box_room((0, 0, 0), (1, 1, 1), 0.25)
    p = tmp_path / name
    if name == "o3d_mesh.ply":
        save_geometry(p, g)
    elif name == "murre_points.ply":
        write_points_ply(p, g.vertices, colors=np.zeros((len(g.vertices), 3)))
    elif name == "ascii.ply":
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(g.vertices), o3d.utility.Vector3iVector(g.faces))
        o3d.io.write_triangle_mesh(str(p), m, write_ascii=True)
    else:
        _polygon_ply(p, "<" if name == "poly_le.ply" else ">")
    size = p.stat().st_size
    if damage == "half":
        _cut(p, size // 2)
    elif damage == "minus1":
        _cut(p, size - (3 if name == "ascii.ply" else 1))  # ascii: the last line loses its last index
    else:
        p.write_bytes(p.read_bytes() + (b"\n9 9 9\n" if name == "ascii.ply" else b"\x00\x01"))
    problem = ply_problem(p)
    assert problem is not None
    if damage != "plus2":
        assert "truncated" in problem or "no end_header" in problem, problem
    with pytest.raises(EvaluationError, match=f"{p}: mesh: "):
        check_geometry_file(p, "mesh")


def test_obj_and_stl_files(tmp_path):
    import open3d as o3d

    from murre.evaluation.common import geometry_problem

    m = o3d.geometry.TriangleMesh.create_box()
    m.compute_vertex_normals()
    for name in ("box.obj", "box.stl"):
        assert o3d.io.write_triangle_mesh(str(tmp_path / name), m)
        p = tmp_path / name
        assert geometry_problem(p) is None
        data = p.read_bytes()
        cut = data.index(b"\nf ") + 1 + 4 if name == "box.obj" else len(data) - 10  # inside the first face / last triangle
        _cut(p, cut)
        assert geometry_problem(p), name
    obj = tmp_path / "far.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n")  # its fourth vertex was cut off
    assert "refers to vertex 4, the file has 3 vertices" in geometry_problem(obj)


def test_truncated_camera_file(tmp_path):
    p = tmp_path / "cameras.npz"
    np.savez(p, world_mat_0=np.eye(4), scale_mat_0=np.eye(4))
    _cut(p, p.stat().st_size // 2)
    with pytest.raises(EvaluationError, match=f"{p}: cannot read camera file"):
        read_npz_cameras(p)
    np.savez(p, world_mat_0=np.full((4, 4), np.nan))
    with pytest.raises(EvaluationError, match="world_mat_0 is not finite"):
        read_npz_cameras(p)


def test_truncated_dtu_mat_and_waymo_prediction(tmp_path):
    from murre.benchmarks.dtu import load_dtu_gt
    from murre.benchmarks.waymo import _read_prediction
    from tests.helpers.benchmarks import write_dtu_fixture

    info = write_dtu_fixture(tmp_path / "dtu", n_views=2, write_images=False)
    obs = info["gt_root"] / "ObsMask" / "ObsMask24_10.mat"
    _cut(obs, obs.stat().st_size // 2)
    with pytest.raises(EvaluationError, match=f"{obs}: cannot read DTU ground truth"):
        load_dtu_gt(info["gt_root"], 24)
    pred = tmp_path / "000_0.npy"
    np.save(pred, np.ones((8, 12), np.float32))
    _cut(pred, pred.stat().st_size - 7)
    with pytest.raises(EvaluationError, match=f"{pred}: cannot read depth prediction"):
        _read_prediction(pred)
    np.save(pred, np.ones((3, 8, 12), np.float32))
    with pytest.raises(EvaluationError, match=r"must be a 2-D numeric array, got shape \(3, 8, 12\)"):
        _read_prediction(pred)
