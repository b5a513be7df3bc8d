import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("SPSLAM_DATA", REPO.parent / "shared" / "data"))

os.environ.setdefault("SPSLAM_NO_PROGRESS", "1")


@pytest.fixture(scope="session", autouse=True)
def scene_cache(tmp_path_factory):
    """The session's folder of generated test scenes (:func:`tests.helpers.tiny_scene`)."""
    from tests import helpers

    helpers._CACHE["root"] = tmp_path_factory.mktemp("scene-cache")
    yield helpers._CACHE["root"]
    helpers._CACHE.clear()


@pytest.fixture
def shared_data():
    """The real recordings folder, or skip with a reason."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real recordings not present at {SHARED_DATA} (set SPSLAM_DATA)")
    return SHARED_DATA
