"""LCM distillation: teacher frozen, student trained, target follows it by EMA; the export is an
LCM-scheduler pipeline that predicts in one step."""
import pytest
import torch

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
