"""UV atlas, texel rasterisation, baking, photometric blending, seam dilation and the preview
splat (spslam.texturing)."""

import numpy as np
import pytest
import torch
import trimesh

from spslam.texturing import (
    PhotometricBaker,
    bake_field,
    dilate,
    face_normals,
    rasterise,
    surface_points,
    top_down_view,
    unwrap,
)

# the unit square z = 0 as two counter-clockwise triangles, UV = (x, y)
SQUARE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])


def test_rasterise_covers_every_texel_once_at_its_centre():
    size = 16
    texel, face, bary = rasterise(SQUARE_V[:, :2], SQUARE_F, size)
    assert np.array_equal(texel, np.arange(size * size))
    assert set(face.tolist()) == {0, 1}
    np.testing.assert_allclose(bary.sum(axis=1), 1.0)
    assert (bary >= 0).all()
    pts = surface_points(SQUARE_V, SQUARE_F, face, bary)
    row, col = np.divmod(texel, size)
    # texel (row r, column c) has its centre at uv ((c + 0.5) / S, 1 - (r + 0.5) / S)
    np.testing.assert_allclose(pts[:, 0], (col + 0.5) / size, atol=1e-12)
    np.testing.assert_allclose(pts[:, 1], 1.0 - (row + 0.5) / size, atol=1e-12)
    np.testing.assert_allclose(pts[:, 2], 0.0)


def test_rasterise_half_and_degenerate():
    size = 32
    texel, face, _ = rasterise(SQUARE_V[:, :2], SQUARE_F[:1], size)
    assert abs(texel.size - size * size / 2) <= size  # the diagonal's texels are on its edge
    row, col = np.divmod(texel, size)
    assert np.all((col + 0.5) >= (size - row - 0.5) - 1e-9)  # below-right of the diagonal u = v
    flat = np.array([[0, 0], [0.5, 0.5], [1, 1]], float)
    texel, _, _ = rasterise(flat, np.array([[0, 1, 2]]), size)
    assert texel.size == 0
    with pytest.raises(ValueError, match=r"uv \(V, 2\)"):
        rasterise(SQUARE_V, SQUARE_F, size)


def test_unwrap_keeps_faces_and_geometry():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    vmap, faces, uv = unwrap(mesh.vertices, mesh.faces, size=256, padding=2)
    assert faces.shape == mesh.faces.shape
    np.testing.assert_array_equal(vmap[faces], mesh.faces)  # same faces, same order
    assert uv.shape == (len(vmap), 2) and uv.min() >= 0 and uv.max() <= 1
    texel, face, bary = rasterise(uv, faces, 256)
    assert set(face.tolist()) == set(range(len(faces)))  # every face got texels
    pts = surface_points(mesh.vertices[vmap], faces, face, bary)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 1.0, atol=0.2)
    with pytest.raises(ValueError, match="no faces"):
        unwrap(mesh.vertices, np.zeros((0, 3), int))


class _ColourIsPosition:
    """A stand-in field: colour = the point's clipped coordinates."""

    def __init__(self):
        self.volume = type("V", (), {"embeddings": torch.zeros(1), "keys": torch.zeros(1)})()
        self.calls = []

    def color(self, p):
        self.calls.append(p.shape[0])
        return p.clamp(0, 1)


def test_bake_field_batches_queries():
    field = _ColourIsPosition()
    pts = np.random.default_rng(0).random((1000, 3))
    rgb = bake_field(field, pts, chunk=300)
    assert field.calls == [300, 300, 300, 100]
    np.testing.assert_array_equal(rgb, np.round(pts.astype(np.float32) * 255).astype(np.uint8))
    assert bake_field(field, np.zeros((0, 3))).shape == (0, 3)


def test_photometric_depth_test_and_view_angle():
    # a camera at the origin looking down +z at texels on the plane z = 1 (normals towards it)
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.0, 1.5], [0.0, 0.1, 1.0]])
    normals = np.array([[0, 0, -1.0], [0, 0, -1.0], [0, 0, -1.0], [0, 0, 1.0]])
    baker = PhotometricBaker(pts, normals, depth_tolerance=0.05, min_cos=0.2)
    rgb = np.zeros((10, 10, 3), np.uint8)
    rgb[..., 0] = 200
    depth = np.full((10, 10), 1.0, np.float32)
    assert baker.add_view(rgb, depth, np.eye(4), K) == 2
    colours, seen = baker.result()
    # point 2 is occluded (behind the observed depth), point 3 faces away
    np.testing.assert_array_equal(seen, [True, True, False, False])
    np.testing.assert_array_equal(colours[0], [200, 0, 0])
    np.testing.assert_array_equal(colours[2], [0, 0, 0])
    blue = np.zeros_like(rgb)
    blue[..., 2] = 100
    moved = np.eye(4)
    moved[0, 3] = 0.5  # a second, more oblique and more distant view
    baker.add_view(blue, depth, moved, K)
    c = baker.result()[0][0]
    assert c[0] > c[2] > 0  # a weighted blend, the head-on view weighs more


def test_dilate_grows_into_empty_texels():
    img = np.zeros((5, 5, 3), np.uint8)
    mask = np.zeros((5, 5), bool)
    img[2, 2], mask[2, 2] = (90, 60, 30), True
    out, grown = dilate(img, mask, 1)
    assert grown.sum() == 9 and (out[1:4, 1:4] == (90, 60, 30)).all()
    assert (out[0] == 0).all() and mask.sum() == 1  # inputs untouched
    out, grown = dilate(img, mask, 10)
    assert grown.all()


def test_face_normals_and_top_down_view():
    n = face_normals(SQUARE_V, SQUARE_F)
    np.testing.assert_allclose(n, [[0, 0, 1], [0, 0, 1]])
    # two points on the same pixel along the thin axis z: the smaller z wins
    pts = np.array([[0, 0, 0.0], [0, 0, 0.1], [1, 1, 0.05]])
    cols = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    view = top_down_view(pts, cols, size=8, splat=0)
    assert tuple(view[0, 0]) == (255, 0, 0) and tuple(view[7, 7]) == (0, 0, 255)
    assert tuple(view[3, 3]) == (255, 255, 255)
    grown = top_down_view(pts, cols, size=8, splat=1)
    assert tuple(grown[1, 1]) == (255, 0, 0) and tuple(grown[6, 6]) == (0, 0, 255)
    assert tuple(grown[3, 3]) == (255, 255, 255)
