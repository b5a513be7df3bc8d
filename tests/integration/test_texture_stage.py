"""The texture stage: GLB and OBJ + MTL + PNG that load back with UVs and the texture in trimesh
and open3d, colours that match the mesh, the photometric mode, a kill that leaves no done record,
and bad inputs with one-line errors."""

import json
import shutil

import numpy as np
import pytest
import trimesh

from tests.helpers import assert_one_line_error, kill_cli_after, run_cli, tiny_scene

# mapping-only (ground-truth poses) and enough first-frame mapping for a surface that faces the
# cameras where they saw it, so that the photometric mode has something to see
SLAM = ["mapping.iters_first=100", "mapping.iters=4", "tracking.enabled=false",
        "mapping.pixels=512", "pixeldb.per_frame=500", "slam.checkpoint.every=100"]
SIZE = ["--size", "256", "--set", "texture.max_faces=4000", "--set", "texture.padding=1"]
OUTPUTS = ("mesh_textured.glb", "mesh_textured.obj", "mesh_textured.mtl", "texture.png",
           "texture_stats.json", "preview.png", "mesh_transform.json")


@pytest.fixture(scope="module")
def meshed_ws(tmp_path_factory):
    """A workspace with ingest, slam and mesh done on 6 tiny generated frames (copied per test)."""
    from pipeline.cli import save_config
    from pipeline.recipes import load_recipe
    from pipeline.stages import ingest, mesh, slam
    from pipeline.workspace import Workspace

    root = tmp_path_factory.mktemp("texture-stage")
    cfg = load_recipe("synthetic", SLAM)
    ws = Workspace(root / "ws")
    def quiet(msg: str) -> None:
        pass

    ingest.run(ws, cfg, tiny_scene(root, frames=6), log=quiet)
    slam.run(ws, cfg, log=quiet)
    mesh.run(ws, cfg, log=quiet)
    save_config(ws, cfg)
    return ws.root


def _copy(src, tmp_path, name="ws"):
    shutil.copytree(src, tmp_path / name)
    return tmp_path / name


def _texture_image(mesh: trimesh.Trimesh):
    material = getattr(mesh.visual, "material", None)
    return getattr(material, "baseColorTexture", None) or getattr(material, "image", None)


def test_texture_outputs_load_back_with_uvs_and_texture(meshed_ws, tmp_path, capsys):
    import open3d as o3d
    from trimesh.visual.color import uv_to_color

    from pipeline.io.loaders import load_field
    from pipeline.recipes import load_saved
    from spslam.texturing import bake_field

    ws = _copy(meshed_ws, tmp_path)
    code, out, err = run_cli(capsys, "texture", ws, *SIZE)
    assert code == 0, err
    assert "coverage" in out
    out_dir = ws / "texture"
    assert all((out_dir / n).is_file() for n in OUTPUTS)
    stats = json.loads((out_dir / "texture_stats.json").read_text())
    assert stats["size"] == 256 and stats["mode"] == "field"
    assert stats["mesh"]["decimated"] and stats["mesh"]["faces"] <= 4000
    assert 0.1 < stats["texel_coverage"] < 1.0
    assert stats["texel_coverage"] == pytest.approx(stats["texels"] / 256 ** 2)
    assert stats["texel_coverage_dilated"] > stats["texel_coverage"]
    field = load_field(ws / "slam" / "model.pt", load_saved(ws / "config.yaml"))
    T = np.array(json.loads((out_dir / "mesh_transform.json").read_text())["matrix"])
    for name in ("mesh_textured.glb", "mesh_textured.obj"):
        m = trimesh.load(out_dir / name, force="mesh", process=False)
        assert isinstance(m.visual, trimesh.visual.TextureVisuals), name
        assert m.visual.uv.shape == (len(m.vertices), 2) and len(m.faces) == stats["mesh"]["faces"]
        assert _texture_image(m).size == (256, 256)
        # the texture at a face's UV centroid is the colour field at its 3D centroid (taken
        # back from the file's +Y-up frame into the estimated world)
        uv_c = m.visual.uv[m.faces].mean(axis=1)
        baked = uv_to_color(uv_c, _texture_image(m))[:, :3].astype(float)
        centres = (m.triangles_center - T[:3, 3]) @ T[:3, :3]
        diff = np.abs(baked - bake_field(field, centres))
        assert np.median(diff) < 3.0 and diff.mean() < 6.0, \
            f"{name}: colour difference median {np.median(diff):.1f}, mean {diff.mean():.1f}"
        o = o3d.io.read_triangle_mesh(str(out_dir / name), True)
        assert o.has_triangle_uvs() and o.has_textures(), name
        assert len(o.triangle_uvs) == 3 * len(o.triangles) == 3 * stats["mesh"]["faces"]
        assert np.asarray(o.textures[0]).shape == (256, 256, 3)
    assert (out_dir / "preview.png").read_bytes()[:4] == b"\x89PNG"
    rec = json.loads((ws / "manifest.json").read_text())["stages"]["texture"]
    assert rec["status"] == "done" and rec["inputs"]["source"] == "slam"
    code, out, _ = run_cli(capsys, "texture", ws, *SIZE)
    assert code == 0 and "up to date" in out


def test_photometric_mode(meshed_ws, tmp_path, capsys):
    ws = _copy(meshed_ws, tmp_path)
    code, out, err = run_cli(capsys, "texture", ws, *SIZE, "--mode", "photometric",
                             "--set", "texture.frame_stride=2")
    assert code == 0, err
    assert "seen by the frames" in out
    stats = json.loads((ws / "texture" / "texture_stats.json").read_text())
    assert stats["mode"] == "photometric" and stats["photometric_seen"] > 0.5
    rec = json.loads((ws / "manifest.json").read_text())["stages"]["texture"]
    assert {"trajectory", "scan"} <= set(rec["inputs"])


def test_killed_texture_leaves_no_done_record_and_reruns_identically(meshed_ws, tmp_path,
                                                                      capsys):
    ws_a = _copy(meshed_ws, tmp_path, "ws_a")
    code, _, err = run_cli(capsys, "texture", ws_a, *SIZE)
    assert code == 0, err
    ws_b = _copy(meshed_ws, tmp_path, "ws_b")

    # killed once the GLB and OBJ are in the temp folder, before the MTL and the stats
    kill_cli_after(["texture", ws_b, *SIZE], "pipeline.stages.texture:_write_obj", calls=1)
    (tmp,) = ws_b.glob(".tmp-texture-*")
    assert (tmp / "mesh_textured.obj").is_file() and not (tmp / "mesh_textured.mtl").exists()
    rec = json.loads((ws_b / "manifest.json").read_text())["stages"]["texture"]
    assert rec["status"] == "running" and not (ws_b / "texture").exists()
    code, out, err = run_cli(capsys, "status", ws_b)
    assert "interrupted" in out
    code, out, err = run_cli(capsys, "texture", ws_b, *SIZE)
    assert code == 0, err
    assert json.loads((ws_b / "manifest.json").read_text())["stages"]["texture"]["status"] == \
        "done"
    assert not any(ws_b.glob(".tmp-texture-*"))
    for name in OUTPUTS:
        assert (ws_a / "texture" / name).read_bytes() == (ws_b / "texture" / name).read_bytes(), \
            name


def test_texture_bad_inputs_are_one_line(meshed_ws, tmp_path, capsys):
    code, _, err = run_cli(capsys, "texture", tmp_path / "empty-ws")
    assert_one_line_error(code, err, "slam")
    ws = _copy(meshed_ws, tmp_path)
    code, _, err = run_cli(capsys, "texture", ws, "--set", "texture.mode=paint")
    assert_one_line_error(code, err, "texture.mode")
    trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int)).export(
        ws / "mesh" / "mesh.ply")
    code, _, err = run_cli(capsys, "texture", ws, *SIZE)
    assert_one_line_error(code, err, "mesh.ply", "no faces")
    assert json.loads((ws / "manifest.json").read_text())["stages"]["texture"]["status"] == \
        "failed"
    shutil.copyfile(meshed_ws / "mesh" / "mesh.ply", ws / "mesh" / "mesh.ply")
    (ws / "slam" / "model.pt").write_bytes(b"garbage")
    code, _, err = run_cli(capsys, "texture", ws, *SIZE)
    assert_one_line_error(code, err, "model.pt", "unreadable model")
    assert not (ws / "texture").exists()
    ws2 = _copy(meshed_ws, tmp_path, "no-mesh")
    shutil.rmtree(ws2 / "mesh")
    data = json.loads((ws2 / "manifest.json").read_text())
    del data["stages"]["mesh"]
    (ws2 / "manifest.json").write_text(json.dumps(data))
    code, _, err = run_cli(capsys, "texture", ws2, *SIZE)
    assert_one_line_error(code, err, "mesh")
