"""Every training config composes and instantiates; experiment=paper encodes the paper's recipe."""
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from murre.training.config import CONFIG_DIR, accumulation_steps
from tests.helpers.training import compose

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]


def _options(group):
    return sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))


def _base(tmp_path, *extra):
    return [f"paths.output_dir={tmp_path / 'out'}", f"paths.data_dir={tmp_path / 'data'}", *extra]


@pytest.mark.parametrize("experiment", _options("experiment"))
def test_experiments_compose_and_resolve(tmp_path, experiment):
    cfg = compose(_base(tmp_path, f"experiment={experiment}"))
    OmegaConf.resolve(cfg)  # every interpolation (paths, accumulation, ...) resolves
    assert cfg.trainer._target_ == "pytorch_lightning.Trainer" and cfg.trainer.use_distributed_sampler is False


def test_paper_recipe(tmp_path):
    cfg = compose(_base(tmp_path, "experiment=paper"))
    OmegaConf.resolve(cfg)
    t = cfg.trainer
    assert cfg.data.batch_size * t.accumulate_grad_batches * t.devices * t.num_nodes == 128
    assert (t.devices, t.precision, t.max_epochs, t.accelerator) == (8, "bf16-mixed", 50, "gpu")
    assert "ddp_strategy" in t.strategy._target_
    assert list(cfg.data.resolution) == [384, 512]
    assert set(cfg.data.train) == {"hypersim", "kenburns"}
    assert cfg.module.optimizer._target_ == "torch.optim.Adam" and cfg.module.optimizer.lr == 3e-5
    assert cfg.module.prediction_type == "epsilon" and cfg.module.lr_scheduler.name == "constant"
    assert cfg.model._target_.endswith("from_stable_diffusion")
    # fewer GPUs keep the effective batch through accumulation
    cfg4 = compose(_base(tmp_path, "experiment=paper", "trainer.devices=4"))
    assert OmegaConf.to_container(cfg4.trainer, resolve=True)["accumulate_grad_batches"] == 2


def test_accumulation_resolver():
    assert accumulation_steps(None, 16, 8, 1) == 1
    assert accumulation_steps(128, 8, 8, 1) == 2
    assert accumulation_steps(128, 16, 4, 2) == 1
    with pytest.raises(ValueError, match="not a multiple"):
        accumulation_steps(128, 12, 8, 1)


@pytest.mark.parametrize("data", _options("data"))
def test_data_configs_instantiate(tmp_path, data):
    cfg = compose(_base(tmp_path, f"data={data}"))
    dm = instantiate(cfg.data)
    assert dm.train_entries and all(hasattr(e["source"], "frames") for e in dm.train_entries.values())
    assert dm.conditioning == {"knn_k": 3, "use_distance": True, "max_depth": None, "keep_near_outliers": False}


@pytest.mark.parametrize("trainer", _options("trainer"))
def test_trainer_configs_instantiate(tmp_path, trainer):
    cfg = compose(_base(tmp_path, f"trainer={trainer}"))
    if cfg.trainer.accelerator == "gpu" and not torch.cuda.is_available():
        # build everything but on CPU (the strategy object is instantiated as configured)
        cfg.trainer.accelerator, cfg.trainer.precision = "cpu", "32-true"
        if cfg.trainer.strategy != "auto":
            OmegaConf.set_struct(cfg, False)
            cfg.trainer.strategy.backend = "gloo"
    tr = instantiate(cfg.trainer, logger=False, callbacks=[])
    assert tr.max_steps == cfg.trainer.max_steps


@pytest.mark.parametrize("group", ["callbacks", "logger"])
def test_callback_and_logger_configs_instantiate(tmp_path, group):
    for option in _options(group):
        cfg = compose(_base(tmp_path, f"{group}={option}"))
        node = cfg.get(group) or {}
        if group == "callbacks":
            objs = [instantiate(c) for c in node.values() if c and "_target_" in c]
            assert option == "none" or objs
        elif "_target_" in node:
            assert instantiate(node) is not None


def test_train_model_configs_instantiate(tmp_path):
    from murre.depth.model.tiny import save_tiny_release, save_tiny_stable_diffusion

    sd = save_tiny_stable_diffusion(tmp_path / "sd2")
    rel = save_tiny_release(tmp_path / "murre")
    assert sorted(_options("train_model")) == ["murre", "sd2", "sd2_random", "tiny", "tiny_fitted_vae"]
    for option, extra in [("tiny", []), ("tiny_fitted_vae", []), ("sd2", [f"paths.sd2={sd}"])]:
        comps = instantiate(compose(_base(tmp_path, f"train_model={option}", *extra)).model)
        assert comps.unet.config.in_channels == 13 and comps.unet.conv_in.in_channels == 13
        assert comps.empty_text_embedding.shape[-1] == comps.unet.config.cross_attention_dim
        assert comps.empty_text_embedding.shape[:2] == (1, 2)  # start + end token (sd2: the real one, unpadded)
    import os

    os.environ["MURRE_CHECKPOINT"] = str(rel)
    try:
        comps = instantiate(compose(_base(tmp_path, "train_model=murre")).model)
        assert comps.unet.config.in_channels == 13
    finally:
        del os.environ["MURRE_CHECKPOINT"]
    # the SD2-size builder: composed and importable (instantiating it allocates 865M parameters)
    cfg = compose(_base(tmp_path, "train_model=sd2_random"))
    from hydra.utils import get_method

    assert callable(get_method(cfg.model._target_))


