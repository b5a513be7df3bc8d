"""Outputs read back by the tools that open them: ``export`` (pycolmap and COLMAP's text format,
nerfstudio's transforms.json schema, Open3D's camera trajectory, the fused PLY), the GLB / OBJ
gravity-aligned +Y up (pygltflib, trimesh), the Foxglove frames of scan.mcap and poses.mcap (mcap
+ the Foxglove schemas), and the model size, one definition everywhere."""

import json
import shutil

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh

from pipeline.io.mcap_io import ScanReader
from pipeline.io.trajectory import read_tum
from tests.helpers import assert_one_line_error, run_cli, tiny_scene
from tests.helpers_mcap import messages, named_frames, parents, reachable, tf_edges, transforms

# tracking on (so the estimated world is the first camera's, not the ground truth's), enough
# first-frame mapping for a mesh with a floor
CFG = ["mapping.iters_first=100", "mapping.iters=4", "tracking.iters=6", "tracking.pixels=256",
       "mapping.pixels=512", "pixeldb.per_frame=500", "slam.checkpoint.every=100",
       "refine.iters=4", "refine.pixels=256", "refine.eval_pixels=64", "texture.size=256",
       "texture.max_faces=4000", "texture.padding=1"]
# nerfstudio's CAMERA_MODEL_TO_TYPE keys (nerfstudio/cameras/cameras.py)
NERFSTUDIO_MODELS = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV",
                     "OPENCV_FISHEYE", "EQUIRECTANGULAR"}


@pytest.fixture(scope="module")
def done_ws(tmp_path_factory):
    """ingest, slam, refine, mesh and texture done on 6 tiny generated frames (read-only)."""
    from pipeline.cli import save_config
    from pipeline.recipes import load_recipe
    from pipeline.stages import ingest, mesh, refine, slam, texture
    from pipeline.workspace import Workspace

    root = tmp_path_factory.mktemp("export")
    cfg = load_recipe("synthetic", CFG)
    ws = Workspace(root / "ws")
    quiet = lambda m: None  # noqa: E731
    scene = tiny_scene(root, frames=6)
    ingest.run(ws, cfg, scene, log=quiet)
    for stage in (slam, refine, mesh, texture):
        stage.run(ws, cfg, log=quiet)
    save_config(ws, cfg)
    return ws.root, scene


def _export(capsys, tmp_path, ws, fmt, *extra):
    out = tmp_path / fmt
    code, stdout, err = run_cli(capsys, "export", ws, "--format", fmt, "--out", out, *extra)
    assert code == 0, err
    assert json.loads((out / "export.json").read_text())["source"] == "refine"
    return out


def _final(ws):
    return read_tum(ws / "refine" / "trajectory.txt")[1]


def test_colmap_model_reads_in_pycolmap_with_the_final_poses(done_ws, tmp_path, capsys):
    pycolmap = pytest.importorskip("pycolmap")
    ws, _ = done_ws
    out = _export(capsys, tmp_path, ws, "colmap")
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    reader, poses = ScanReader(ws / "ingest" / "scan.mcap"), _final(ws)
    K = reader.info.K
    cam = rec.cameras[1]
    assert (cam.model.name, cam.width, cam.height) == ("PINHOLE", reader.info.width,
                                                       reader.info.height)
    np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    assert len(rec.images) == len(poses) and len(rec.points3D) == 0
    frames = {f.index: f.rgb for f in reader}
    for image in rec.images.values():
        i = int(image.name[6:12])
        cam_from_world = image.cam_from_world()
        c2w = np.linalg.inv(np.vstack([cam_from_world.matrix(), [0, 0, 0, 1]]))
        np.testing.assert_allclose(c2w, poses[i], atol=1e-6)
        png = cv2.cvtColor(cv2.imread(str(out / "images" / image.name)), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(png, frames[i])


def test_colmap_text_follows_the_format_rules(done_ws, tmp_path, capsys):
    """images.txt: two lines per image (the second, the 2D points, empty here), IMAGE_ID QW QX QY
    QZ TX TY TZ CAMERA_ID NAME with the world-to-camera rotation as a unit Hamilton quaternion;
    the camera centre -R^T t is the trajectory's position."""
    from scipy.spatial.transform import Rotation

    ws, _ = done_ws
    out = _export(capsys, tmp_path, ws, "colmap", "--every", "2")
    lines = (out / "sparse" / "0" / "images.txt").read_text().split("\n")
    body = [ln for ln in lines if not ln.startswith("#")]
    poses = _final(ws)
    rows = body[0::2][: len(range(0, len(poses), 2))]
    assert all(ln == "" for ln in body[1::2])
    for n, (row, i) in enumerate(zip(rows, range(0, len(poses), 2), strict=True), 1):
        f = row.split()
        assert len(f) == 10 and int(f[0]) == n and f[8] == "1" and f[9] == f"frame_{i:06d}.png"
        q = np.array([float(v) for v in f[1:5]])
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        t = np.array([float(v) for v in f[5:8]])
        np.testing.assert_allclose(R.T, poses[i][:3, :3], atol=1e-9)
        np.testing.assert_allclose(-R.T @ t, poses[i][:3, 3], atol=1e-9)
    cams = [ln for ln in (out / "sparse" / "0" / "cameras.txt").read_text().splitlines()
            if not ln.startswith("#")]
    assert len(cams) == 1 and cams[0].split()[:2] == ["1", "PINHOLE"]
    points = (out / "sparse" / "0" / "points3D.txt").read_text().splitlines()
    assert points and all(ln.startswith("#") for ln in points)


def test_nerfstudio_transforms_as_its_dataparser_reads_them(done_ws, tmp_path, capsys):
    ws, _ = done_ws
    out = _export(capsys, tmp_path, ws, "nerfstudio")
    meta = json.loads((out / "transforms.json").read_text())
    reader, poses = ScanReader(ws / "ingest" / "scan.mcap"), _final(ws)
    K = reader.info.K
    assert meta["camera_model"] in NERFSTUDIO_MODELS
    assert [meta[k] for k in ("fl_x", "fl_y", "cx", "cy")] == [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    assert (meta["w"], meta["h"]) == (reader.info.width, reader.info.height)
    assert all(meta[k] == 0 for k in ("k1", "k2", "p1", "p2"))
    assert len(meta["frames"]) == len(poses)
    frames = {f.index: f for f in reader}
    for i, fr in enumerate(meta["frames"]):
        gl = np.array(fr["transform_matrix"])
        np.testing.assert_allclose(gl @ np.diag([1, -1, -1, 1]), poses[i], atol=1e-6)
        rgb = cv2.cvtColor(cv2.imread(str(out / fr["file_path"])), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(rgb, frames[i].rgb)
        depth = cv2.imread(str(out / fr["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        metres = depth * meta["depth_unit_scale_factor"]  # how nerfstudio scales them
        valid = frames[i].depth > 0
        np.testing.assert_array_equal(depth[~valid], 0)
        assert np.abs(metres[valid] - frames[i].depth[valid]).max() <= 0.0005 + 1e-7
    cloud = o3d.io.read_point_cloud(str(out / meta["ply_file_path"]))
    assert len(cloud.points) > 100 and cloud.has_colors()


def test_open3d_camera_trajectory_reads_back(done_ws, tmp_path, capsys):
    ws, _ = done_ws
    out = _export(capsys, tmp_path, ws, "open3d")
    traj = o3d.io.read_pinhole_camera_trajectory(str(out / "camera_trajectory.json"))
    reader, poses = ScanReader(ws / "ingest" / "scan.mcap"), _final(ws)
    assert len(traj.parameters) == len(poses)
    for p, pose in zip(traj.parameters, poses, strict=True):
        np.testing.assert_allclose(np.linalg.inv(p.extrinsic), pose, atol=1e-6)
        np.testing.assert_allclose(p.intrinsic.intrinsic_matrix, reader.info.K)
        assert (p.intrinsic.width, p.intrinsic.height) == (reader.info.width, reader.info.height)
    intr = o3d.io.read_pinhole_camera_intrinsic(str(out / "camera_intrinsic.json"))
    np.testing.assert_allclose(intr.intrinsic_matrix, reader.info.K)
    assert len(list((out / "color").glob("*.png"))) == len(list((out / "depth").glob("*.png")))


def test_fused_ply_lies_on_the_ground_truth_surface(done_ws, tmp_path, capsys):
    """The cloud, taken into the ground-truth world by the trajectory's alignment, lies on the
    generated room's mesh."""
    from pipeline.io.frames import align_worlds

    ws, scene = done_ws
    out = _export(capsys, tmp_path, ws, "ply", "--voxel", "0.05")
    cloud = trimesh.load(out / "points.ply")
    assert isinstance(cloud, trimesh.PointCloud) and len(cloud.vertices) > 100
    assert cloud.colors.shape[0] == len(cloud.vertices)
    pts = np.asarray(cloud.vertices)
    valid = sum(int((f.depth > 0).sum()) for f in ScanReader(ws / "ingest" / "scan.mcap"))
    assert len(pts) < valid / 2  # merged per voxel, not every pixel of every frame
    _, gt = read_tum(scene / "groundtruth.txt")
    A = align_worlds(_final(ws), gt)
    gt_mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(
        str(scene / "mesh.ply")))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(gt_mesh)
    d = rc.compute_distance((pts @ A[:3, :3].T + A[:3, 3]).astype(np.float32)).numpy()
    assert np.median(d) < 0.02 and np.percentile(d, 90) < 0.05


def test_export_bad_inputs_are_one_line(done_ws, tmp_path, capsys):
    ws, _ = done_ws
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    code, _, err = run_cli(capsys, "export", ws, "--format", "ply", "--out", busy)
    assert_one_line_error(code, err, str(busy), "not an earlier export")
    assert (busy / "notes.txt").read_text() == "mine"
    fresh = tmp_path / "fresh"
    code, _, err = run_cli(capsys, "ingest", tiny_scene(tmp_path, frames=4), fresh, "--recipe",
                           "synthetic")
    assert code == 0, err
    code, _, err = run_cli(capsys, "export", fresh, "--format", "colmap")
    assert_one_line_error(code, err, "slam")
    assert not (fresh / "export").exists()
    code, _, err = run_cli(capsys, "export", ws, "--format", "gltf")
    assert_one_line_error(code, err, "--format")


def test_export_default_folder_is_replaced_whole(done_ws, tmp_path, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(done_ws[0], ws)
    for every in ("1", "3"):
        code, _, err = run_cli(capsys, "export", ws, "--format", "open3d", "--every", every)
        assert code == 0, err
    out = ws / "export" / "open3d"
    assert sorted(p.name for p in (out / "color").iterdir()) == ["frame_000000.png",
                                                                "frame_000003.png"]
    assert not list(ws.glob("export/.tmp-*"))
    log = (ws / "logs" / "export.log").read_text().splitlines()  # earlier tests' lines too
    assert [ln.split(" ", 2)[2] for ln in log[-2:]] == [
        f"export: {n} frames of the refine trajectory as open3d in {out}" for n in (6, 2)]


def _floor_normal(vertices: np.ndarray) -> np.ndarray:
    """The unit normal (pointing +Y) of the dominant plane among the lowest 20 cm of vertices."""
    low = vertices[vertices[:, 1] < vertices[:, 1].min() + 0.2]
    o3d.utility.random.seed(0)
    plane, inliers = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(low)).segment_plane(
        0.01, 3, 2000)
    assert len(inliers) > 100
    n = np.asarray(plane[:3]) / np.linalg.norm(plane[:3])
    return n * np.sign(n[1])


def test_glb_and_obj_are_gravity_aligned_y_up(done_ws):
    pygltflib = pytest.importorskip("pygltflib")
    ws, _ = done_ws
    tex = ws / "texture"
    gltf = pygltflib.GLTF2().load(str(tex / "mesh_textured.glb"))
    assert gltf.asset.version == "2.0"
    assert all(n.matrix is None and n.rotation is None for n in gltf.nodes)  # no node transform
    glb = trimesh.load(tex / "mesh_textured.glb", force="mesh", process=False)
    acc = gltf.accessors[gltf.meshes[0].primitives[0].attributes.POSITION]
    np.testing.assert_allclose([acc.min, acc.max], glb.bounds, atol=1e-5)
    floor = _floor_normal(np.asarray(glb.vertices))
    assert np.degrees(np.arccos(floor[1])) < 1.0, floor
    obj = trimesh.load(tex / "mesh_textured.obj", force="mesh", process=False)
    np.testing.assert_allclose(obj.bounds, glb.bounds, atol=1e-5)
    record = json.loads((tex / "mesh_transform.json").read_text())
    assert record["up_from"].startswith("ground truth")
    T = np.array(record["matrix"])
    est = trimesh.load(ws / "mesh" / "mesh.ply", force="mesh", process=False)
    moved = est.vertices @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(moved.min(axis=0), glb.bounds[0], atol=0.05)
    # the transform mattered: in the estimated world (the first camera's, y down) up is -y-ish,
    # so the mesh as estimated would be upside down in a glTF viewer
    up_est = T[:3, :3].T @ [0.0, 1.0, 0.0]
    assert np.degrees(np.arccos(up_est[1])) > 90


def test_foxglove_frames_line_up_and_poses_mcap_holds_the_final_trajectory(done_ws):
    ws, _ = done_ws
    scan = messages(ws / "ingest" / "scan.mcap")
    final = messages(ws / "refine" / "poses.mcap")
    both = scan + final
    assert named_frames(both) <= reachable(tf_edges(both))
    assert named_frames(scan) <= reachable(tf_edges(scan))
    assert all(len(p) == 1 for p in parents(both).values())
    gt = transforms(scan, "world", "camera_gt")
    world = transforms(final, "world", "refine_world")
    cams = transforms(final, "refine_world", "camera_refine")
    poses = _final(ws)
    for i, pose in enumerate(poses):
        np.testing.assert_allclose(cams[i], pose, atol=1e-6)  # the refined trajectory
        aligned = world[i] @ cams[i]
        assert np.linalg.norm(aligned[:3, 3] - gt[i][:3, 3]) < 0.03  # the same "world"
    slam = messages(ws / "slam" / "poses.mcap")
    slam_cams = transforms(slam, "slam_world", "camera_slam")
    _, slam_poses = read_tum(ws / "slam" / "trajectory.txt")
    np.testing.assert_allclose(slam_cams[len(poses) - 1], slam_poses[-1], atol=1e-6)


def test_model_size_is_one_number(done_ws):
    """The slam log and summary, and eval's run metrics, count the same thing: the saved model's
    parameters at 4 bytes."""
    from pipeline.io.loaders import load_field
    from pipeline.recipes import load_saved
    from pipeline.report.run_metrics import model_size

    ws, _ = done_ws
    rec = json.loads((ws / "manifest.json").read_text())["stages"]["slam"]["result"]
    field = load_field(ws / "slam" / "model.pt", load_saved(ws / "config.yaml"))
    size = model_size(field)
    assert rec["model_mb"] == size["model_mb"] and rec["model_params"] == size["model_params"]
    assert size["model_params"] == sum(p.numel() for p in field.parameters())
