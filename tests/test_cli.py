"""murre.core.cli: the entry points' one wrapper (run in-process here; the signal handlers it installs are
checked in a child process by tests/test_reliability.py)."""
from __future__ import annotations

import pytest
from hydra.core.override_parser.overrides_parser import OverridesParser

from murre.core import cli
from murre.core.errors import ConfigError, SceneError


def test_run_returns_mains_status_and_turns_usage_errors_into_one_line(capsys):
    assert cli.run(lambda argv: 0, ["x"]) == 0
    assert cli.run(lambda argv: None, ["x"]) == 0
    assert cli.run(lambda argv: 3, ["x"]) == 3

    def bad(argv):
        raise SceneError(f"{argv[0]}: scene folder does not exist\nmore detail")

    assert cli.run(bad, ["/nowhere"]) == 2
    assert capsys.readouterr().err == "error: /nowhere: scene folder does not exist\n"

    def defect(argv):
        raise RuntimeError("a bug")

    with pytest.raises(RuntimeError):  # anything else keeps its traceback
        cli.run(defect, ["x"])

    def plain(argv):
        raise ValueError("bad value")

    assert cli.run(plain, ["x"], catch=(ValueError,)) == 2
    assert capsys.readouterr().err == "error: bad value\n"


def test_run_prints_the_doc_for_help_or_no_arguments(capsys):
    called = []
    for argv in ([], ["-h"], ["--help"]):
        assert cli.run(called.append, argv, doc="usage: x SCENE") == 0
        assert capsys.readouterr().out == "usage: x SCENE\n"
    assert called == []
    assert cli.run(called.append, ["SCENE"], doc="usage: x SCENE") == 0 and called == [["SCENE"]]


def test_usage_errors_exit_2_inside_a_hydra_app(capsys):
    with pytest.raises(SystemExit) as e:
        with cli.usage_errors():
            raise ConfigError("fusion.method must be one of ('both', 'tsdf', 'points'), got 'x'")
    assert e.value.code == 2
    assert capsys.readouterr().err == "error: fusion.method must be one of ('both', 'tsdf', 'points'), got 'x'\n"


@pytest.mark.parametrize("path", ["/data/my scene", "a,b", "it's", "x=y", "back\\slash", "end\\", "q\\'", "a\\\\'b", "[1,2]", "null", "${x}"])
def test_quote_override_keeps_the_path_verbatim(path):
    """Read back by Hydra's own override parser, the quoted value is the path as typed."""
    (ov,) = OverridesParser.create().parse_overrides([f"scene={cli.quote_override(path)}"])
    assert ov.value() == path


def test_is_override(tmp_path, monkeypatch):
    for word in ("model.checkpoint=/m", "+a.b=1", "++a=1", "~model.seed", "force=[depth]", "work_dir=W", "fusion=coarse"):
        assert cli.is_override(word), word
    for word in ("--names", "/data/scene", "x.png", "scene", "-h"):
        assert not cli.is_override(word), word
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scene=1").mkdir()
    assert not cli.is_override("scene=1")  # an existing folder with '=' in its name is a path


def test_options_from_argv_keeps_a_scene_path_verbatim(tmp_path):
    """scripts/run_sfm.py, fuse.py, predict_depth.py: the scene folder reaches the config as typed (a backslash
    was doubled: 'a\\b' became 'a\\\\b', another folder)."""
    from murre.reconstruct import options_from_argv

    for name in ("a\\b", "it's here", "x,y", "end\\"):
        scene = tmp_path / name
        scene.mkdir()
        got, opts = options_from_argv([str(scene), "progress=false"], "usage")
        assert got == scene and opts.scene == str(scene) and opts.progress is False
