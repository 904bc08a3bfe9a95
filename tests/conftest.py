"""The suite's shared fixtures, markers and pytest-xdist grouping.

Markers (``make test-fast`` deselects these and ``slow``; ``make test`` runs everything):

* ``realdata`` -- uses ../shared/data (skipped when absent).  Set per module (``pytestmark``) or per test, and
  added here to every test that uses one of the real-capture fixtures below.
* ``multiprocess`` -- starts other processes: a script's real command line, launched or spawned ranks, a run
  that is signalled or fills a disk.  Added here to every test whose code, or a helper function of its module
  or tests/helpers/ that it calls, uses ``subprocess``; set it by hand on a test that starts processes another way.

Under xdist (``make test`` runs ``-n 2 --dist loadgroup``) the tests that share a module-scoped fixture of their
own module run on one worker, so the fixture is built once; the session's expensive inputs (real-capture SfM,
the debug training data, the synthetic scenes reconstructed once) are built once for all workers and sessions
in pytest's cache folder (:mod:`tests.helpers.shared`).
"""
import os
import shutil
from pathlib import Path

import pytest

from tests.helpers.shared import COMPLETE, code_fingerprint, files_fingerprint, shared_build

# xdist workers share the cores: each gets its share of OpenMP threads (set before numpy, torch, open3d load) and
# of OpenCV's own pool (SGBM, remap, resize: OpenCV's pthreads ignore OMP_NUM_THREADS; with 3 workers on 2 cores
# its 2 threads cost 14 % more CPU for the same SGBM, docs/measurements/tests.md); torch's own pool is set to 1
# thread by the tests of tiny models.  Child processes inherit both.
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    _cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    _share = str(max(1, _cores // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    for _var in ("OMP_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        os.environ.setdefault(_var, _share)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("MURRE_SHARED_DATA", REPO.parent / "shared" / "data"))

#: fixtures that read ../shared/data: a test using one is a ``realdata`` test
REALDATA_FIXTURES = {"fountain_sfm"}


def shared_dataset(name: str) -> Path:
    """Path of a real dataset in ../shared/data, or skip the test when it is absent."""
    p = SHARED_DATA / name
    if not p.is_dir():
        pytest.skip(f"real data {p} not available")
    return p


# ------------------------------------------------------------------------------------------ markers, groups
def _starts_processes(fn, seen: set) -> bool:
    """Whether ``fn``'s code names ``subprocess``, directly or through the test suite's own functions it calls
    (its module's helpers, tests/helpers/)."""
    code = getattr(fn, "__code__", None)
    if code is None or fn in seen:
        return False
    seen.add(fn)
    names = set(code.co_names)
    for const in code.co_consts:  # nested functions and lambdas
        if hasattr(const, "co_names"):
            names |= set(const.co_names)
    if "subprocess" in names:
        return True
    found = (fn.__globals__.get(n) for n in names)
    return any(_starts_processes(f, seen) for f in found
               if callable(f) and str(getattr(f, "__module__", "")).startswith("tests."))


def _xdist_group(item) -> str | None:
    """The worker group of a test: the real-capture fixture it uses (all its tests on one worker, none
    waiting for another worker's build), else the first module-scoped fixture of its own module (built once)."""
    names = item.fixturenames  # the closure: fixtures of fixtures included
    for name in names:
        if name in REALDATA_FIXTURES:
            return name
    own = item.module.__name__
    for name in names:
        for fd in item._fixtureinfo.name2fixturedefs.get(name, ()):
            if fd.scope in ("module", "class", "package") and getattr(fd.func, "__module__", None) == own:
                return f"{own}::{name}"
    return None


@pytest.hookimpl(tryfirst=True)  # before -m deselects by the markers added here, and before --ff reorders
def pytest_collection_modifyitems(config, items):
    for item in items:
        fn = getattr(item, "function", None)
        if fn is not None and item.get_closest_marker("multiprocess") is None \
                and _starts_processes(fn, set()):
            item.add_marker(pytest.mark.multiprocess)
        if REALDATA_FIXTURES & set(item.fixturenames):
            item.add_marker(pytest.mark.realdata)
        group = _xdist_group(item) if item.get_closest_marker("xdist_group") is None else None
        if group:
            item.add_marker(pytest.mark.xdist_group(group))
    # the long, indivisible units first, so that the workers do not end on one of them
    heavy = {"realdata": 0, "xdist_group": 1, "multiprocess": 2}
    items.sort(key=lambda it: min((heavy[m.name] for m in it.iter_markers() if m.name in heavy), default=3))


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture
def shared_data():
    return shared_dataset


@pytest.fixture(scope="session")
def fountain_sfm(request):
    """fountain_small imported with its known poses and triangulated (SfmOptions()) once for all workers and
    sessions (pytest's cache; rebuilt when the data or murre's SfM code changes).

    Returns (source folder, scene folder, SfmResult); tests must not modify the scene (copy it)."""
    from murre.scene.importers import import_scene
    from murre.sfm import SfmOptions, run_sfm

    src = shared_dataset("fountain_small")
    key = {"data": files_fingerprint([src]), "code": code_fingerprint("core", "scene", "depth", "sfm")}

    def build(root: Path) -> None:
        import_scene("log", src / "key.log", root / "scene")
        run_sfm(root / "scene", SfmOptions(), log=lambda s: None)

    scene = shared_build(request, "fountain", key, build) / "scene"
    return src, scene, run_sfm(scene, SfmOptions(), log=lambda s: None)  # the stage cache: nothing recomputed


@pytest.fixture(scope="session")
def debug_data(request, tmp_path_factory):
    """The scenes of ``experiment=debug``, rendered and triangulated once for all workers and sessions, and
    copied (mtimes kept: the preparation markers stay valid) to this worker's own folder, which the training
    tests point ``paths.data_dir`` at (a run that prepares another variant writes there, not in the shared
    build)."""
    from tests.helpers.training import prepare_debug_data

    key = {"code": code_fingerprint(), "configs": files_fingerprint([REPO / "configs"])}
    built = shared_build(request, "debug-data", key, prepare_debug_data)
    root = tmp_path_factory.getbasetemp() / "murre_debug_data"
    shutil.copytree(built, root, symlinks=True, ignore=shutil.ignore_patterns(COMPLETE))
    prepare_debug_data(root)  # a check, not a build: every scene is found prepared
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
