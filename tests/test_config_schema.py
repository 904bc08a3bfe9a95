"""One schema: the dataclasses are the configuration's keys and defaults, and every YAML under configs/ holds
only what differs from them, with one spelling per knob (docs/configuration.md has the table of names).

These tests walk the schema (murre.reconstruct.RunOptions and the group dataclasses) and the YAML files;
they fail when a YAML restates a default, names a key the schema does not have, a knob is spelled in two
ways anywhere in configs/ or in a schema dataclass, or one knob has a default in two schema places."""
from __future__ import annotations

from dataclasses import fields, is_dataclass
from pathlib import Path

import pytest
import yaml

from murre.reconstruct import CONFIG_DIR, GROUP_SCHEMAS, ConditioningOptions, RunOptions, load_config, options_from_config

MISSING = object()

# The other spellings a knob had: none may appear as a key in configs/ or as a field of a schema dataclass.
# canonical -> retired spellings.  The canonical names are the pipeline's (diffusers-style call arguments and
# MurrePipeline's config); docs/reconstruct.md, "One schema".
RETIRED_NAMES = {
    "knn_k": ("k", "knn", "num_knn"),
    "use_distance": ("distance_map", "distance"),
    "num_inference_steps": ("steps", "denoising_steps", "num_steps"),
    "ensemble_size": ("ensemble", "num_ensemble"),
}
# Keys that have a retired spelling's name but are another knob (optimisation steps of the stand-in VAE fit).
OTHER_KNOBS = {"vae_fit.steps"}


def _yaml_files() -> list[Path]:
    return sorted(p for p in CONFIG_DIR.rglob("*.yaml"))


def _load(p: Path) -> dict:
    return yaml.safe_load(p.read_text()) or {}


def _leaves(d: dict, prefix: str = ""):
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict) and v:
            yield from _leaves(v, key)
        else:
            yield key, v


def _keys(d, prefix=""):
    """Every key (inner ones too) of a YAML document, dotted."""
    if isinstance(d, dict):
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            yield key
            yield from _keys(v, key)
    elif isinstance(d, list):
        for v in d:
            yield from _keys(v, prefix)


def _schema_value(obj, dotted: str):
    """The schema's default at ``dotted`` (MISSING when the schema has no such key)."""
    cur = obj
    for part in dotted.split("."):
        if is_dataclass(cur):
            if part not in {f.name for f in fields(cur)}:
                return MISSING
            cur = getattr(cur, part)
        elif isinstance(cur, dict):
            if part not in cur:
                return MISSING
            cur = cur[part]
        else:
            return MISSING
    return cur


def _schema_fields(cls, prefix=""):
    for f in fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        yield key, f
        default = getattr(cls(), f.name)
        if is_dataclass(default):
            yield from _schema_fields(type(default), key)


def _group_options(group: str) -> list[str]:
    return ["default"] + sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))


# ------------------------------------------------------------------------------------------ the groups
@pytest.mark.parametrize("group", sorted(GROUP_SCHEMAS))
def test_group_default_is_the_dataclass(group):
    """The ``default`` option of a group is its dataclass (ConfigStore), not a YAML copy of it."""
    assert not (CONFIG_DIR / group / "default.yaml").exists(), f"configs/{group}/default.yaml restates the schema"
    run = options_from_config(load_config(["scene=/nowhere"]))
    assert getattr(run, group) == GROUP_SCHEMAS[group]()
    top = options_from_config(load_config(["scene=/nowhere"]))
    assert (top.work_dir, top.force, top.progress, top.deterministic, top.conditioning) == \
        (None, [], True, False, ConditioningOptions())


@pytest.mark.parametrize("group", sorted(GROUP_SCHEMAS))
def test_every_group_option_instantiates(group):
    for opt in _group_options(group):
        run = options_from_config(load_config([f"{group}={opt}", "scene=/nowhere"]))  # strict: unknown keys raise
        assert isinstance(getattr(run, group), GROUP_SCHEMAS[group])


def _group_yamls():
    return [(g, p) for g in sorted(GROUP_SCHEMAS) for p in sorted((CONFIG_DIR / g).glob("*.yaml"))]


@pytest.mark.parametrize("group, path", _group_yamls(), ids=lambda x: x if isinstance(x, str) else x.name)
def test_group_yaml_holds_only_deltas(group, path):
    """Every key of a group option is in the schema and differs from what the option inherits (its defaults
    list: the group's default, i.e. the dataclass, or another option)."""
    doc = _load(path)
    parents = [e for e in doc.pop("defaults", []) if e != "_self_"]
    assert doc, f"{path.name}: an option that changes nothing"
    schema = GROUP_SCHEMAS[group]()
    inherited = getattr(options_from_config(load_config([f"{group}={parents[-1]}", "scene=/x"])), group) \
        if parents else schema
    for key, value in _leaves(doc):
        assert _schema_value(schema, key) is not MISSING, f"{path.name}: {group}.{key} is not in the schema"
        was = _schema_value(inherited, key)
        assert value != was, f"{path.name}: {group}.{key}: {value!r} restates the inherited value"


def test_reconstruct_yaml_holds_only_deltas():
    doc = _load(CONFIG_DIR / "reconstruct.yaml")
    doc.pop("defaults")
    doc.pop("hydra")
    schema = RunOptions()
    for key, value in _leaves(doc):
        was = _schema_value(schema, key)
        assert was is not MISSING, f"reconstruct.yaml: {key} is not in murre.reconstruct.RunOptions"
        assert value != was, f"reconstruct.yaml: {key}: {value!r} restates the dataclass default"


def test_the_walker_catches_a_restated_default(tmp_path, monkeypatch):
    """The walker itself: a YAML restating a default, or with a key of another spelling, fails it."""
    restated = {"tsdf": {"voxel_divisions": 128, "uncertainty_weights": True}}
    inherited = GROUP_SCHEMAS["fusion"]()
    same = [k for k, v in _leaves(restated) if v == _schema_value(inherited, k)]
    assert same == ["tsdf.uncertainty_weights"]
    assert _schema_value(inherited, "tsdf.k") is MISSING
    assert list(_retired_keys({"conditioning": {"k": 3}})) == ["conditioning.k"]


# ------------------------------------------------------------------------------------------ one name per knob
def _retired_keys(doc):
    retired = {old: new for new, olds in RETIRED_NAMES.items() for old in olds}
    for key in _keys(doc):
        if key.rsplit(".", 1)[-1] in retired and key not in OTHER_KNOBS:
            yield key


@pytest.mark.parametrize("path", _yaml_files(), ids=lambda p: p.relative_to(CONFIG_DIR).as_posix())
def test_one_spelling_per_knob_in_every_yaml(path):
    bad = list(_retired_keys(_load(path)))
    assert not bad, f"{path.relative_to(CONFIG_DIR)}: {bad} use a retired spelling (RETIRED_NAMES)"


def test_one_spelling_and_one_default_per_knob_in_the_schema():
    """No schema field uses a retired spelling, and a knob that appears in several places of the schema has a
    default in at most one of them (the others are null: 'inherit')."""
    retired = {old for olds in RETIRED_NAMES.values() for old in olds}
    defaults: dict[str, list[str]] = {}
    for key, f in _schema_fields(RunOptions):
        name = key.rsplit(".", 1)[-1]
        assert name not in retired, f"RunOptions.{key} uses a retired spelling"
        if name in RETIRED_NAMES:
            value = _schema_value(RunOptions(), key)
            if value is not None:
                defaults.setdefault(name, []).append(key)
    for name, where in defaults.items():
        assert len(where) == 1, f"{name} has a default in {where}"
    assert "knn_k" in defaults  # the walk does reach the nested dataclasses


def test_evaluation_knobs_are_reconstructs_own_keys():
    """The evaluation's recon.settings and every ablation variant name a knob by its key in
    configs/reconstruct.yaml (model.num_inference_steps, conditioning.knn_k, sfm.matcher): one name per knob,
    no translation table (evaluate.yaml's recon.keys is gone)."""
    from omegaconf import OmegaConf

    from murre.benchmarks.harness import dotted

    evaluate = _load(CONFIG_DIR / "evaluate.yaml")
    assert "keys" not in evaluate["recon"], "evaluate.yaml: recon.keys (a translation table) is back"
    recon = OmegaConf.to_container(load_config(["scene=/x"]))
    knobs = {k: "evaluate.yaml recon.settings" for k in dotted(evaluate["recon"]["settings"])}
    assert {"model.checkpoint", "conditioning.knn_k", "sfm.matcher"} <= set(knobs)
    for p in sorted((CONFIG_DIR / "ablation").glob("*.yaml")):
        for name, variant in _load(p)["ablation"]["variants"].items():
            knobs.update({k: f"ablation/{p.name} {name}" for k in dotted(variant)})
    for key, where in knobs.items():
        node = recon
        for part in key.split("."):
            assert isinstance(node, dict) and part in node, f"{where}: {key} is not a key of configs/reconstruct.yaml"
            node = node[part]


# ------------------------------------------------------------------------------------------ training
def _train_yaml_files() -> list[Path]:
    return [CONFIG_DIR / "train.yaml"] + sorted((CONFIG_DIR / "experiment").glob("*.yaml"))


def test_train_conditioning_is_the_dataclass():
    """configs/train.yaml's conditioning comes from murre.depth.conditioning.ConditioningConfig (the schema node
    conditioning/default); method.md's values: k = 3 neighbours, the distance map on, near outliers dropped.
    No training YAML restates one of its defaults, and a misspelt key is refused when composing."""
    from dataclasses import asdict

    from omegaconf import OmegaConf

    from murre.depth.conditioning import ConditioningConfig
    from tests.helpers.training import compose

    want = {"knn_k": 3, "use_distance": True, "max_depth": None, "keep_near_outliers": False}
    assert asdict(ConditioningConfig()) == want
    cfg = compose(["paths.output_dir=/x"])
    assert OmegaConf.to_container(cfg.conditioning) == want
    assert OmegaConf.to_container(cfg.data.conditioning) == want  # the data takes the same node
    assert compose(["paths.output_dir=/x", "conditioning.knn_k=1"]).conditioning.knn_k == 1
    with pytest.raises(Exception, match="conditioning.k"):
        compose(["paths.output_dir=/x", "conditioning.k=1"])
    for p in _train_yaml_files():
        doc = _load(p)
        for key, value in _leaves(doc.get("conditioning") or {}, "conditioning"):
            field = key.split(".", 1)[1]
            assert field in want, f"{p.relative_to(CONFIG_DIR)}: {key} is not a ConditioningConfig field"
            assert value != want[field], f"{p.relative_to(CONFIG_DIR)}: {key}: {value!r} restates the default"
    with pytest.raises(ValueError, match="unknown key"):
        ConditioningConfig.from_mapping({"k": 3})
