"""Shared fixtures. Scenes are session-scoped and shared: copy them (shutil.copytree) before modifying."""

from __future__ import annotations

from pathlib import Path

import pytest

from stars_gs_ns.synthetic.tiny import make_tiny_scene


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """Tiny synthetic scene: binary COLMAP model in ``sparse/0``, ``images/``, ``gt/mesh.ply`` (10 views, 64x48)."""
    return make_tiny_scene(tmp_path_factory.mktemp("tiny_scene") / "scene")


@pytest.fixture(scope="session")
def tiny_scene_text(tmp_path_factory) -> Path:
    """Same scene with a text COLMAP model in ns-process-data's layout ``colmap/sparse/0``."""
    return make_tiny_scene(
        tmp_path_factory.mktemp("tiny_scene_text") / "scene", text_model=True, model_dir="colmap/sparse/0"
    )
