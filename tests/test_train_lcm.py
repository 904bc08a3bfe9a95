"""LCM distillation: teacher frozen, student trained, target follows it by EMA; the export is an
LCM-scheduler pipeline that predicts in one step."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from murre.pipeline import MurrePipeline
from murre.training.lcm import MurreLCMModule, predicted_x0_eps
from murre.training.run import run
from tests.helpers.training import compose, debug_overrides

torch.set_num_threads(1)


@pytest.mark.parametrize("ptype", ["epsilon", "v_prediction", "sample"])
def test_x0_eps_parametrisations_agree(ptype):
    x0, eps = torch.randn(2, 4, 3, 3), torch.randn(2, 4, 3, 3)
    a = torch.tensor([0.9, 0.2]).view(-1, 1, 1, 1)
    x_t = a.sqrt() * x0 + (1 - a).sqrt() * eps
    out = {"epsilon": eps, "sample": x0, "v_prediction": a.sqrt() * eps - (1 - a).sqrt() * x0}[ptype]
    got_x0, got_eps = predicted_x0_eps(out, x_t, a, ptype)
    torch.testing.assert_close(got_x0, x0, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_eps, eps, atol=1e-5, rtol=1e-5)


def test_lcm_distillation_and_export(debug_data, tmp_path):
    from murre.training.export import export_pipeline

    # experiment=debug with the settings of experiment=lcm (one experiment per run) and a tiny teacher
    lcm = compose(["experiment=lcm", f"paths.output_dir={tmp_path}"])
    cfg = compose(debug_overrides(debug_data, tmp_path, f"module_class={lcm.module_class}",
                                  f"+module.lcm={dict(lcm.module.lcm)}".replace("'", ""),
                                  "module.pipeline_defaults.default_denoising_steps=1",
                                  "module.validation.num_inference_steps=1", "trainer.max_steps=3",
                                  "trainer.val_check_interval=3", "module.optimizer.lr=1e-3"))
    parts = run(cfg)
    m = parts["module"]
    assert isinstance(m, MurreLCMModule)
    teacher0 = MurreLCMModule(instantiate_tiny(), lcm=dict(cfg.module.lcm)).teacher_unet.state_dict()
    for k, v in m.teacher_unet.state_dict().items():  # the teacher never moves
        assert torch.equal(v, teacher0[k]), k
    s, tg = dict(m.unet.named_parameters()), dict(m.target_unet.named_parameters())
    moved = [k for k in s if not torch.equal(tg[k], teacher0[k])]
    assert moved and all(not torch.equal(s[k], tg[k]) for k in moved[:3])  # target lags the student
    assert "val/abs_rel" in parts["metrics"] or "val/abs_rel" in parts["trainer"].callback_metrics
    out = export_pipeline(tmp_path / "checkpoints" / "last.ckpt", tmp_path / "lcm")
    pipe = MurrePipeline.from_pretrained(out, device="cpu", dtype="fp32")
    assert type(pipe.scheduler).__name__ == "LCMScheduler" and pipe.config.default_denoising_steps == 1
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    want = {k[len("target_unet."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("target_unet.")}
    for k, v in pipe.unet.state_dict().items():
        assert torch.equal(v, want[k]), k
    batch = parts["datamodule"].val_sets[0][(0, 0)]
    res = pipe(torch.from_numpy((batch["image"] + 1) / 2).clamp(0, 1), batch["sparse_depth"][0], ensemble_size=1,
               processing_resolution=0, generator=torch.Generator().manual_seed(0), show_progress_bar=False)
    assert res.depth.shape == (48, 64) and torch.isfinite(torch.from_numpy(res.depth)).all()


def test_lcm_rejects_a_mismatched_prediction_type():
    comps = instantiate_tiny()
    comps.scheduler_config["prediction_type"] = "v_prediction"
    with pytest.raises(ValueError, match="prediction_type"):
        MurreLCMModule(comps, prediction_type="epsilon")


def instantiate_tiny():
    from murre.training.components import tiny

    return tiny(0)


def _tiny_lcm_overrides(data_dir, out, teacher_cache):
    """experiment=tiny_lcm shortened: the debug scenes at 32x32, a debug-size teacher trained for 60 steps
    (in a subprocess, as the proof trains its own), 80 distillation steps, fixed seed."""
    data = ["data.train.synthetic.source.split_file=${paths.splits_dir}/debug_train.txt",
            "data.train.synthetic.source.width=128", "data.train.synthetic.source.height=96",
            "data.train.synthetic.source.num_views=6", "data.min_points=4", "data.augmentation.min_points=4",
            "data.resolution=[32,32]", "data.batch_size=4"]
    teacher = ["trainer.max_steps=60", "trainer.val_check_interval=100000", "module.prediction_type=v_prediction",
               "module.optimizer.lr=2e-3", "logger=none", "threads=1", "data.resolution=[32,32]",
               "data.batch_size=4", "callbacks.model_checkpoint.every_n_train_steps=100000",
               "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false"]
    quoted = ",".join(f"'{o}'" for o in teacher)
    return ["experiment=tiny_lcm", f"paths.data_dir={data_dir}", f"paths.output_dir={out}",
            f"paths.log_dir={out / 'logs'}", "logger=none", *data,
            "data.val.synthetic_val.source.split_file=${paths.splits_dir}/debug_val.txt",
            f"teacher.cache_dir={teacher_cache}", "teacher.experiment=debug", f"teacher.overrides=[{quoted}]",
            "trainer.max_steps=80", "module.optimizer.lr=1e-3", "module.lr_scheduler.warmup_steps=0",
            "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false"]


def test_tiny_lcm_student_one_step_moves_towards_the_teachers_many_step_output(debug_data, tmp_path):
    """The learning proof's direction, shortened: after distillation the student's 1-step output (same views,
    same initial noise) is closer to the teacher's many-step output than the teacher's own 1 step is;
    at initialisation both are the same function.  Also: the teacher is trained once and then reused."""
    from murre.training.teacher import ensure_teacher

    cfg = compose(_tiny_lcm_overrides(debug_data, tmp_path / "run", tmp_path / "teachers"))
    parts = run(cfg)
    rep = parts["metrics"]["distillation"]
    assert rep["num_views"] == 6
    c = rep["closeness_to_teacher_many_1"]
    assert c["student"] < 0.95 * c["teacher_1"], c
    assert rep["student_closer_than_teacher_1"]
    rows = rep["rows"]
    assert (rows["student"]["steps"], rows["student"]["ensemble"]) == (1, 1)
    assert (rows["teacher_default"]["steps"], rows["teacher_default"]["ensemble"]) == (10, 5)  # its own defaults
    assert all(np.isfinite(rows[k]["abs_rel"]) for k in rows)
    report = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert report["distillation"]["closeness_to_teacher_many_1"] == pytest.approx(c)
    # the cached teacher is found again (same config, same samples): nothing is retrained
    folder = Path(parts["components"].info["path"])
    stamp = (folder / "model_index.json").stat().st_mtime_ns
    spec = OmegaConf.to_container(cfg.teacher, resolve=True)
    again = ensure_teacher(spec, parts["datamodule"], data_dir=str(debug_data), log=lambda s: None)
    assert again == folder and (folder / "model_index.json").stat().st_mtime_ns == stamp
    info = json.loads((folder.parent / "teacher.json").read_text())
    assert "experiment=debug" in info["command"] and "trainer.max_steps=60" in info["command"]


def test_a_hydra_built_tiny_unet_keeps_a_checkpoint_that_loads_weights_only(tmp_path):
    """train_model=tiny_fitted_vae (experiment=tiny_synthetic, the LCM teacher) passes its UNet overrides as
    OmegaConf lists; they must reach the UNet config (and the checkpoint metadata) as plain lists, or
    ``torch.load(weights_only=True)`` (export, ``train_model=murre``, ``teacher.checkpoint=``) refuses the file."""
    from hydra.utils import instantiate

    from murre.training.module import MurreTrainingModule

    cfg = compose(["train_model=tiny_fitted_vae", f"paths.output_dir={tmp_path}"])
    comps = instantiate(cfg.model)
    assert list(comps.unet.config.block_out_channels) == [64, 128, 128]
    meta = MurreTrainingModule(comps).murre_metadata()
    torch.save({"murre": meta}, tmp_path / "m.ckpt")
    back = torch.load(tmp_path / "m.ckpt", map_location="cpu", weights_only=True)
    assert list(back["murre"]["unet_config"]["down_block_types"])[-1] == "CrossAttnDownBlock2D"
