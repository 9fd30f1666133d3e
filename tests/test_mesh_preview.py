"""Top-down mesh previews for scenes without ground truth: site frame, height grid, shading, file."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from stars_gs_ns.export.mesh_preview import height_grid, hillshade, site_frame, write_mesh_preview


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_site_frame_finds_the_vertical_and_its_sign_from_the_cameras():
    rng = np.random.default_rng(0)
    local = np.c_[rng.uniform(-50, 50, 4000), rng.uniform(-30, 30, 4000), rng.normal(0, 1.0, 4000)]
    R = _rotation(1)  # columns: the site's true axes in the arbitrary (COLMAP-like) frame
    points = local @ R.T + [5.0, -2.0, 3.0]
    cameras_above = (np.c_[rng.uniform(-40, 40, 20), rng.uniform(-20, 20, 20), np.full(20, 60.0)]) @ R.T + [5, -2, 3]
    axes, origin = site_frame(points, cameras_above)
    assert np.allclose(axes @ axes.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(axes), 1.0)
    assert axes[2] @ R[:, 2] > 0.999  # up, with the cameras' sign
    assert abs(axes[0] @ R[:, 0]) > 0.999  # the longest horizontal extent comes first
    assert np.linalg.norm(origin - [5.0, -2.0, 3.0]) < 1.0
    cameras_below = points.mean(0) - 60 * R[:, 2]
    assert site_frame(points, cameras_below[None])[0][2] @ R[:, 2] < -0.999
    # a few far SfM outliers (0.5 %, off the ground plane) must not tilt the frame
    outliers = (rng.normal(0, 1, (20, 3)) * 400) @ R.T
    axes_o, origin_o = site_frame(np.r_[points, outliers], cameras_above)
    assert axes_o[2] @ R[:, 2] > 0.999 and np.linalg.norm(origin_o - origin) < 0.5


def test_height_grid_is_the_highest_point_per_cell():
    xs, ys = np.meshgrid(np.arange(0.05, 10, 0.1), np.arange(0.05, 6, 0.1))
    ground = np.c_[xs.ravel(), ys.ravel(), np.zeros(xs.size)]
    box = ground[(ground[:, 0] > 2) & (ground[:, 0] < 4) & (ground[:, 1] > 2) & (ground[:, 1] < 3)] + [0, 0, 5.0]
    keep = ~((ground[:, 0] > 7) & (ground[:, 0] < 8) & (ground[:, 1] > 4) & (ground[:, 1] < 5))  # a hole
    grid, extent = height_grid(np.r_[ground[keep], box], np.eye(3), np.zeros(3), cell=0.5)
    assert grid.shape == (12, 20) and extent == pytest.approx((0.05, 10.05, 0.05, 6.05))
    # cell (row, col) covers v in [0.05 + 0.5 row, ...), u in [0.05 + 0.5 col, ...)
    assert np.all(grid[4:5, 4:7] == 5.0)  # inside the box's footprint: its top, not the ground under it
    assert grid[0, 0] == 0.0 and grid[10, 18] == 0.0
    assert np.isnan(grid[8:9, 14:15]).all()  # no point fell there
    assert np.nansum(grid == 5.0) < (np.isfinite(grid)).sum() / 10


def test_hillshade_lights_slopes_facing_the_light():
    u, v = np.meshgrid(np.arange(20.0), np.arange(20.0))
    flat = hillshade(np.zeros((20, 20)), 1.0)
    assert np.allclose(flat, np.sin(np.radians(45)))
    # light from azimuth 0 (+v): a surface rising towards -v faces it, rising towards +v faces away
    toward, away = hillshade(-v, 1.0, azimuth_deg=0.0), hillshade(v, 1.0, azimuth_deg=0.0)
    assert toward.mean() > flat.mean() > away.mean()
    assert np.allclose(hillshade(u * 0 + np.nan, 1.0), flat)  # all empty: flat, no NaN


def test_preview_png_is_written_and_bad_meshes_fail_without_touching_the_old_one(tmp_path):
    ground = trimesh.creation.box(extents=(40, 30, 0.5))
    house = trimesh.creation.box(extents=(6, 6, 8)).apply_translation((5, 0, 4))
    path = tmp_path / "site.ply"
    trimesh.util.concatenate([ground, house]).export(path)
    png = write_mesh_preview(path, tmp_path / "preview.png", cameras=np.array([[0.0, 0.0, 100.0]]), title="site")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    before = png.read_bytes()
    empty = tmp_path / "empty.ply"
    trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), int)).export(empty)
    with pytest.raises(ValueError, match="nothing to draw"):
        write_mesh_preview(empty, png)
    assert png.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp file left


def test_a_far_floater_does_not_shrink_the_site(tmp_path, monkeypatch):
    import stars_gs_ns.export.mesh_preview as mp

    seen = {}
    real = mp.height_grid

    def spy(points, axes, origin, cell):
        grid, extent = real(points, axes, origin, cell)
        seen["extent"] = extent
        return grid, extent

    monkeypatch.setattr(mp, "height_grid", spy)
    ground = trimesh.creation.box(extents=(40, 30, 0.5))
    for _ in range(5):
        ground = ground.subdivide()  # 12,288 triangles
    floater = trimesh.creation.box(extents=(1, 1, 1)).apply_translation((2000, 0, 30))  # 12 triangles
    mesh = trimesh.util.concatenate([ground, floater])
    png = mp.draw_mesh_preview(mesh.vertices, mesh.faces, tmp_path / "p.png", cameras=np.array([[0.0, 0.0, 100.0]]))
    u0, u1, v0, v1 = seen["extent"]
    assert png.exists() and max(u1 - u0, v1 - v0) < 60  # the 40 m site, not 2 km
