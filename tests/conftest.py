import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("MURRE_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_dataset(name: str) -> Path:
    """Path of a real dataset in ../shared/data, or skip the test when it is absent."""
    p = SHARED_DATA / name
    if not p.is_dir():
        pytest.skip(f"real data {p} not available")
    return p


@pytest.fixture
def shared_data():
    return shared_dataset


@pytest.fixture(scope="session")
def fountain_sfm(tmp_path_factory):
    """fountain_small imported with its known poses and triangulated once per test session.

    Returns (source folder, scene folder, SfmResult); tests must not modify the scene."""
    from murre.scene.importers import import_scene
    from murre.sfm import SfmOptions, run_sfm

    src = shared_dataset("fountain_small")
    scene = tmp_path_factory.mktemp("fountain")
    import_scene("log", src / "key.log", scene)
    res = run_sfm(scene, SfmOptions(), log=lambda s: None)
    return src, scene, res


@pytest.fixture(scope="session")
def debug_data(tmp_path_factory):
    """The scenes of ``experiment=debug``, rendered and triangulated once per session (the folder the
    training tests point ``paths.data_dir`` at)."""
    from tests.helpers.training import prepare_debug_data

    root = tmp_path_factory.getbasetemp() / "murre_debug_data"
    prepare_debug_data(root)
    return root


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models gain nothing from threads; on a shared 2-core machine one thread is faster and steadier.
    Use with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
