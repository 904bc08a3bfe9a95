"""One schema for every config: the dataclasses are the configuration's keys and defaults, every YAML under
configs/ holds only what differs from what it inherits, with one spelling per knob, and a default is written once.

The trees walked: reconstruct (murre.reconstruct.RunOptions and its groups), train (murre.training.config:
TrainOptions, the module group's ModuleOptions / LcmModuleOptions, the release's conditioning; the ``_target_``
groups) and evaluate (murre.benchmarks.config: EvaluateOptions and one dataclass
per benchmark), with every group option, experiment and ablation.  The tests fail when

* a YAML value equals what the file inherits (its schema default, its parent option: the config composed
  without it): :func:`test_no_yaml_restates_what_it_inherits`;
* a key is not in the schema: every option and experiment is built strictly (unknown keys refused);
* one of the knobs num_inference_steps / ensemble_size / knn_k / voxel_size / lr has a literal default in more
  than one place of the code (:data:`ONE_DEFINITION`, :func:`test_each_knob_has_one_literal_default`);
* a knob is spelled in a retired way (:data:`RETIRED_NAMES`)."""
from __future__ import annotations

import ast
import shutil
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from murre.benchmarks.config import BENCHMARK_SCHEMAS, EvaluateOptions, evaluate_config
from murre.depth.conditioning import RELEASE, ConditioningConfig
from murre.depth.options import ModelOptions
from murre.reconstruct import CONFIG_DIR, GROUP_SCHEMAS, RunOptions, load_config, options_from_config, register_configs
from murre.training.config import MODULE_SCHEMAS, TrainOptions, register_resolvers, train_options

REPO = Path(__file__).resolve().parents[1]
MISSING = object()

# The other spellings a knob had: none may appear as a key in configs/ or as a field of a schema dataclass.
# canonical -> retired spellings.  The canonical names are the pipeline's call arguments.
RETIRED_NAMES = {
    "knn_k": ("k", "knn", "num_knn"),
    "use_distance": ("distance_map", "distance"),
    "num_inference_steps": ("steps", "denoising_steps", "num_steps", "default_denoising_steps"),
    "ensemble_size": ("ensemble", "num_ensemble", "default_ensemble_size"),
}
# Keys that have a retired spelling's name but are another knob (optimisation steps of the stand-in VAE fit).
OTHER_KNOBS = {"vae_fit.steps"}

# Where each knob's literal default is written (file, the default): exactly these, nothing else in murre/.
# The first of each is the knob's one default; the others are other knobs of the same name, each with its reason.
ONE_DEFINITION = {
    "num_inference_steps": [("murre/depth/options.py", 10),  # InferenceDefaults: the release's DDIM steps
                            ("murre/training/config.py", 1),  # module=lcm: the distilled student's 1 LCM step
                            ("murre/reconstruct/bench.py", 1)],  # the scaling bench's tiny checkpoint (stored)
    "ensemble_size": [("murre/depth/options.py", 5),  # InferenceDefaults: the release's members
                      ("murre/training/config.py", 1),  # module.validation: one member, validation is cheap
                      ("murre/reconstruct/bench.py", 2)],  # the scaling bench's tiny checkpoint (stored)
    "knn_k": [("murre/depth/knn.py", 3)],  # DEFAULT_KNN_K: the release's k
    "lr": [("murre/training/config.py", 3e-05),  # module.optimizer: the paper's Adam lr
           ("murre/training/config.py", 0.001)],  # vae_fit: the stand-in VAE's own optimiser
    "voxel_size": [],  # fusion.tsdf / fusion.points.voxel_size: null (derived: TsdfOptions.voxel_divisions)
}
# names under which the code writes these knobs (a checkpoint's model_index.json keys are read through
# murre.depth.options.CHECKPOINT_KEYS, the one place their names appear)
KNOB_NAMES = {"num_inference_steps": "num_inference_steps", "default_denoising_steps": "num_inference_steps",
              "ensemble_size": "ensemble_size", "default_ensemble_size": "ensemble_size", "knn_k": "knn_k",
              "DEFAULT_KNN_K": "knn_k", "voxel_size": "voxel_size", "lr": "lr", "learning_rate": "lr"}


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


def _compose(config_dir: Path, name: str, overrides, hydra_cfg: bool = False):
    from hydra import compose, initialize_config_dir

    register_resolvers()  # the schema nodes: train's, reconstruct's (evaluate's: importing murre.benchmarks)
    register_configs()
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        return compose(name, overrides=list(overrides), return_hydra_config=hydra_cfg)


# ------------------------------------------------------------------------------------------ reconstruct
@pytest.mark.parametrize("group", sorted(GROUP_SCHEMAS))
def test_group_default_is_the_dataclass(group, monkeypatch):
    """The ``default`` option of a group is its dataclass (ConfigStore), not a YAML copy of it."""
    monkeypatch.delenv("MURRE_CHECKPOINT", raising=False)
    assert not (CONFIG_DIR / group / "default.yaml").exists(), f"configs/{group}/default.yaml restates the schema"
    run = options_from_config(load_config(["scene=/nowhere"]))
    assert getattr(run, group) == GROUP_SCHEMAS[group]()
    assert (run.work_dir, run.force, run.progress, run.deterministic, run.conditioning) == \
        (None, [], True, False, ConditioningConfig())


@pytest.mark.parametrize("group", sorted(GROUP_SCHEMAS))
def test_every_group_option_instantiates(group):
    for opt in _group_options(group):
        run = options_from_config(load_config([f"{group}={opt}", "scene=/nowhere"]))  # strict: unknown keys raise
        assert isinstance(getattr(run, group), GROUP_SCHEMAS[group])


def test_reconstruct_yaml_holds_only_deltas():
    doc = _load(CONFIG_DIR / "reconstruct.yaml")
    doc.pop("defaults")
    doc.pop("hydra")
    schema = RunOptions()
    for key, value in _leaves(doc):
        was = _schema_value(schema, key)
        assert was is not MISSING, f"reconstruct.yaml: {key} is not in murre.reconstruct.RunOptions"
        assert value != was, f"reconstruct.yaml: {key}: {value!r} restates the dataclass default"


def test_one_conditioning_schema():
    """Reconstruct's and training's conditioning are one dataclass with one set of keys: null = the model's own
    (the checkpoint's at inference, the release's for a new model); the release's is method.md's k = 3, the
    distance map on, near outliers dropped, no clip."""
    assert type(RunOptions().conditioning) is ConditioningConfig
    assert type(MODULE_SCHEMAS["default"]().conditioning) is ConditioningConfig
    assert asdict(RELEASE) == {"knn_k": 3, "use_distance": True, "max_depth": None, "keep_near_outliers": False}
    assert ConditioningConfig().resolved() == asdict(RELEASE)
    assert ConditioningConfig(knn_k=1).resolved({"knn_k": 0, "use_distance": False})["use_distance"] is False
    for cls in [*GROUP_SCHEMAS.values(), RunOptions]:  # no other class holds the conditioning's keys
        if cls is not ConditioningConfig:
            assert not {"knn_k", "use_distance", "keep_near_outliers"} & {f.name for f in fields(cls)}, cls


# ------------------------------------------------------------------------------------------ train
def _train(*overrides):
    return _compose(CONFIG_DIR, "train", ["paths.output_dir=/x", *overrides])


def test_train_groups_are_the_dataclasses():
    """configs/train.yaml's module group is murre.training.config's ModuleOptions / LcmModuleOptions and its
    conditioning the release's: no YAML copy of either."""
    assert not (CONFIG_DIR / "module").exists() and not (CONFIG_DIR / "conditioning").exists()
    for name, cls in MODULE_SCHEMAS.items():
        opts = train_options(_train(f"module={name}")).module
        want = cls(conditioning=ConditioningConfig(**asdict(RELEASE)), nonfinite_checkpoint_dir="/x/checkpoints")
        assert opts == want, name
    cfg = _train()
    assert OmegaConf.to_container(cfg.conditioning) == asdict(RELEASE)
    assert OmegaConf.to_container(cfg.data.conditioning) == asdict(RELEASE)  # the data takes the same node
    assert _train("conditioning.knn_k=1").module.conditioning.knn_k == 1


@pytest.mark.parametrize("experiment", [None] + sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml")))
def test_every_experiment_is_in_the_schema(experiment):
    """Every experiment composes and passes the strict schema (an unknown key is refused, naming it)."""
    opts = train_options(_train(*([f"experiment={experiment}"] if experiment else [])))
    assert isinstance(opts, TrainOptions) and type(opts.module).__name__.endswith("ModuleOptions")


@pytest.mark.parametrize("group", ["paths", "train_model", "data", "trainer", "callbacks", "logger"])
def test_every_train_group_option_is_in_the_schema(group):
    for opt in sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml")):
        train_options(_train(f"{group}={opt}", "paths.data_dir=/d"))


def test_a_misspelt_training_key_is_one_line():
    from murre.core.errors import ConfigError

    with pytest.raises(ConfigError, match=r"module\.optimzer"):
        train_options(_train("+module.optimzer.lr=1e-4"))
    with pytest.raises(ConfigError, match=r"conditioning\.k\b"):
        train_options(_train("+conditioning.k=1"))


# ------------------------------------------------------------------------------------------ evaluate
def _evaluate(*overrides):
    return _compose(CONFIG_DIR, "evaluate", ["data_root=/d", "scene_root=s", "out_dir=o", *overrides])


@pytest.mark.parametrize("name", sorted(BENCHMARK_SCHEMAS))
def test_each_benchmark_is_its_dataclass(name):
    """benchmark=<name> is the benchmark's dataclass (no YAML copy); evaluate.yaml's top level is EvaluateOptions."""
    from murre.benchmarks.harness import to_plain

    cfg = evaluate_config(_evaluate(f"benchmark={name}"), to_plain)
    assert cfg["benchmark"] == asdict(BENCHMARK_SCHEMAS[name]())
    top = {k: v for k, v in cfg.items() if k not in ("benchmark", "recon", "data_root", "scene_root", "out_dir")}
    assert top == {k: v for k, v in asdict(EvaluateOptions()).items() if k in top}


@pytest.mark.parametrize("ablation", sorted(p.stem for p in (CONFIG_DIR / "ablation").glob("*.yaml")))
def test_every_ablation_is_in_the_schema(ablation):
    from murre.benchmarks.harness import to_plain

    evaluate_config(_evaluate(f"ablation={ablation}", "benchmark=replica"), to_plain)


def test_evaluation_knobs_are_reconstructs_own_keys():
    """The evaluation's recon.settings and every ablation variant name a knob by its key in
    configs/reconstruct.yaml (model.num_inference_steps, conditioning.knn_k, sfm.matcher): one name per knob."""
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


# ------------------------------------------------------------------------------------------ no YAML restates
ROOTS = {"reconstruct": ("sfm", "depth", "fusion", "evaluation", "report", "model"),
         "train": ("paths", "train_model", "data", "trainer", "callbacks", "logger", "experiment"),
         "evaluate": ("ablation", "hydra/launcher")}


def _yaml_cases():
    cases = [(root, None, CONFIG_DIR / f"{root}.yaml") for root in ROOTS]
    for root, groups in ROOTS.items():
        cases += [(root, g, p) for g in groups for p in sorted((CONFIG_DIR / g).glob("*.yaml"))]
    return cases


def test_every_yaml_is_walked():
    assert {p for _, _, p in _yaml_cases()} == set(_yaml_files())


def _package(path: Path, group: str | None) -> str:
    head = path.read_text().splitlines()[0]
    if head.startswith("# @package"):
        pkg = head.split()[-1]
        return "" if pkg == "_global_" else pkg
    return "" if group is None else group.replace("/", ".")


def _raw(cfg, key: str):
    """The value at ``key`` as written (interpolations unresolved); MISSING when there is none."""
    cur = OmegaConf.to_container(cfg, resolve=False) if OmegaConf.is_config(cfg) else cfg
    for part in key.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return MISSING
        cur = cur[part]
    return cur


@pytest.fixture(scope="module")
def config_copy(tmp_path_factory):
    dst = tmp_path_factory.mktemp("configs") / "configs"
    shutil.copytree(CONFIG_DIR, dst)
    return dst


def restatements(config_dir: Path, root: str, group: str | None, path: Path) -> list[str]:
    """The values ``path`` (a file of ``config_dir``) sets that equal what the config holds without them: composed
    with the file, and with the file cut to its defaults list (its parents, the schema's node).  A file without
    a parent (a ``_target_`` group's option) inherits nothing: its values are the only ones, and the arguments
    of the class it builds that it writes are the knobs Hydra lets a user override."""
    doc = _load(path)
    hydra_cfg = group == "hydra/launcher"
    body = {k: v for k, v in doc.items() if k != "defaults" and (hydra_cfg or k != "hydra")}
    if not body or ("defaults" not in doc and group in ROOTS["train"][:-1]):
        return []  # (an option of a _target_ group without a parent: nothing to inherit)
    select = [] if group is None else [f"{group}={path.stem}"]  # (nothing is resolved: no paths needed)
    pkg = "hydra.launcher" if hydra_cfg else _package(path, group)
    original = path.read_text()
    head = original.splitlines()[0] + "\n" if original.startswith("# @package") else ""
    try:
        with_file = OmegaConf.to_container(_compose(config_dir, root, select, hydra_cfg), resolve=False)
        path.write_text(head + (yaml.safe_dump({"defaults": doc["defaults"]}) if "defaults" in doc else "{}\n"))
        without = OmegaConf.to_container(_compose(config_dir, root, select, hydra_cfg), resolve=False)
    finally:
        path.write_text(original)
    bad = []
    for key, value in _leaves(body):
        full = f"{pkg}.{key}" if pkg else key
        assert _raw(with_file, full) == value, f"{full} is not what the file says"
        inherited = _raw(without, full)
        if inherited is not MISSING and inherited == value:
            bad.append(f"{full}: {value!r} restates what it inherits")
    return bad


@pytest.mark.parametrize("root, group, path", _yaml_cases(),
                         ids=lambda x: x.relative_to(CONFIG_DIR).as_posix() if isinstance(x, Path) else str(x))
def test_no_yaml_restates_what_it_inherits(root, group, path, config_copy):
    """Each value a YAML sets differs from what the config would hold without it: the schema's default, the
    parent option's value or, for a ``_target_`` node, its class's own default."""
    bad = restatements(config_copy, root, group, config_copy / path.relative_to(CONFIG_DIR))
    assert not bad, f"{path.relative_to(CONFIG_DIR)}: {bad}"


def test_the_walker_catches_a_restated_default(config_copy):
    """The walker itself: a YAML restating its parent's value or a schema default fails it."""
    fusion = config_copy / "fusion" / "restating.yaml"
    fusion.write_text("defaults: [coarse, _self_]\ntsdf: {voxel_divisions: 128, uncertainty_weights: false}\n")
    trainer = config_copy / "trainer" / "restating.yaml"
    trainer.write_text("defaults: [default]\nnum_nodes: 2\nbenchmark: null\n")
    try:
        assert restatements(config_copy, "reconstruct", "fusion", fusion) == \
            ["fusion.tsdf.voxel_divisions: 128 restates what it inherits"]
        assert restatements(config_copy, "train", "trainer", trainer) == []  # benchmark: null differs from false
        trainer.write_text("defaults: [default]\nnum_nodes: 1\n")
        assert restatements(config_copy, "train", "trainer", trainer) == ["trainer.num_nodes: 1 restates what it inherits"]
        model = config_copy / "model" / "restating.yaml"
        model.write_text("defaults: [default, _self_]\nviews_per_batch: 4\n")
        assert restatements(config_copy, "reconstruct", "model", model) == \
            ["model.views_per_batch: 4 restates what it inherits"]  # the schema's default (ModelOptions)
        model.unlink()
    finally:
        fusion.unlink()
        trainer.unlink()
    assert _schema_value(GROUP_SCHEMAS["fusion"](), "tsdf.k") is MISSING
    assert list(_retired_keys({"conditioning": {"k": 3}})) == ["conditioning.k"]


# ------------------------------------------------------------------------------------------ one literal default
def _literal(node):
    if isinstance(node, ast.Constant) and node.value is not None and not isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.operand, ast.Constant):
        return ast.literal_eval(node)
    return None


def literal_defaults(root: Path) -> dict[str, list[tuple[str, object]]]:
    """knob -> [(file, value)] for every literal default of a knob in ``root/murre``: function parameters,
    dataclass fields and constants, dict entries and keyword arguments named as the knob (KNOB_NAMES)."""
    found: dict[str, list] = {k: [] for k in ONE_DEFINITION}
    for p in sorted((root / "murre").rglob("*.py")):
        rel = p.relative_to(root).as_posix()

        def add(name, value_node):
            v = _literal(value_node)
            if name in KNOB_NAMES and v is not None:
                found[KNOB_NAMES[name]].append((rel, v))

        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = node.args
                pos = a.posonlyargs + a.args
                for arg, d in zip(pos[len(pos) - len(a.defaults):], a.defaults):
                    add(arg.arg, d)
                for arg, d in zip(a.kwonlyargs, a.kw_defaults):
                    if d is not None:
                        add(arg.arg, d)
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value is not None:
                add(node.target.id, node.value)
            elif isinstance(node, ast.Assign):
                for t in node.targets:
                    if isinstance(t, ast.Name):
                        add(t.id, node.value)
            elif isinstance(node, ast.Dict):
                for k, v in zip(node.keys, node.values):
                    if isinstance(k, ast.Constant) and isinstance(k.value, str):
                        add(k.value, v)
            elif isinstance(node, ast.Call):
                for kw in node.keywords:
                    if kw.arg:
                        add(kw.arg, kw.value)
    return found


def test_each_knob_has_one_literal_default():
    """num_inference_steps / ensemble_size / knn_k / voxel_size / lr: the code writes each default once
    (ONE_DEFINITION lists where, and the other knobs of the same name with their reason)."""
    got = literal_defaults(REPO)
    for knob, where in ONE_DEFINITION.items():
        assert sorted(got[knob], key=str) == sorted(where, key=str), f"{knob}: literal defaults at {got[knob]}"


def test_the_literal_scan_catches_a_second_default(tmp_path):
    pkg = tmp_path / "murre"
    pkg.mkdir()
    (pkg / "a.py").write_text("from dataclasses import dataclass\n\n@dataclass\nclass A:\n    ensemble_size: int = 5\n"
                              "\n\ndef f(x, num_inference_steps=10, knn_k=None):\n    return {'lr': 3e-5}\n"
                              "\n\nB = dict(voxel_size=0.01)\nDEFAULT_KNN_K = 3\n")
    got = literal_defaults(tmp_path)
    assert got == {"num_inference_steps": [("murre/a.py", 10)], "ensemble_size": [("murre/a.py", 5)],
                   "knn_k": [("murre/a.py", 3)], "lr": [("murre/a.py", 3e-5)], "voxel_size": [("murre/a.py", 0.01)]}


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


@pytest.mark.parametrize("schema", [RunOptions, TrainOptions, *MODULE_SCHEMAS.values(), EvaluateOptions,
                                    *BENCHMARK_SCHEMAS.values(), ModelOptions],
                         ids=lambda c: c.__name__)
def test_one_spelling_and_one_default_per_knob_in_the_schema(schema):
    """No schema field uses a retired spelling, and a knob that appears in several places of the schema has a
    default in at most one of them (the others are null: 'inherit')."""
    retired = {old for olds in RETIRED_NAMES.values() for old in olds}
    defaults: dict[str, list[str]] = {}
    obj = schema()
    for key, f in _schema_fields(schema):
        name = key.rsplit(".", 1)[-1]
        assert name not in retired, f"{schema.__name__}.{key} uses a retired spelling"
        if name in RETIRED_NAMES and _schema_value(obj, key) is not None and not key.startswith("validation."):
            defaults.setdefault(name, []).append(key)
    for name, where in defaults.items():
        assert len(where) == 1, f"{name} has a default in {where}"
