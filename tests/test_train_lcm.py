"""LCM distillation: teacher frozen, student trained, target follows it by EMA; the export is an
LCM-scheduler pipeline that predicts in one step."""
import json

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from murre.depth.pipeline import MurrePipeline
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

    # experiment=debug with the LCM module (module=lcm, experiment=lcm's; one experiment per run) and a tiny
    # teacher: its defaults validate and export the student at 1 step
    cfg = compose(debug_overrides(debug_data, tmp_path, "module=lcm", "trainer.max_steps=3",
                                  "trainer.val_check_interval=3", "module.optimizer.lr=1e-3"))
    assert compose(["experiment=lcm", f"paths.output_dir={tmp_path}"]).module._target_ == cfg.module._target_
    parts = run(cfg)
    m = parts["module"]
    assert isinstance(m, MurreLCMModule)
    teacher0 = MurreLCMModule(instantiate_tiny(), lcm=OmegaConf.to_container(cfg.module.lcm)).teacher_unet.state_dict()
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


_SMALL_DATA = ["data.train.synthetic.source.split_file=${paths.splits_dir}/debug_train.txt",
               "data.train.synthetic.source.width=128", "data.train.synthetic.source.height=96",
               "data.train.synthetic.source.num_views=6", "data.min_points=4", "data.augmentation.min_points=4",
               "data.resolution=[32,32]", "data.batch_size=4",
               "data.val.synthetic_val.source.split_file=${paths.splits_dir}/debug_val.txt"]
_TEACHER = ["module.prediction_type=v_prediction", "module.optimizer.lr=2e-3", "logger=none", "threads=1",
            "data.resolution=[32,32]", "data.batch_size=4", "trainer.val_check_interval=100000",
            "callbacks.model_checkpoint.every_n_train_steps=100000", "trainer.enable_progress_bar=false",
            "trainer.enable_model_summary=false"]
_QUIET = ["logger=none", "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false"]


@pytest.fixture(scope="module")
def debug_teacher(debug_data, tmp_path_factory):
    """A debug-size v-prediction teacher trained in-process for 20 steps (fixed seed): its last.ckpt."""
    out = tmp_path_factory.mktemp("lcm_teacher")
    run(compose(debug_overrides(debug_data, out, "trainer.max_steps=20", *_TEACHER)))
    return out / "checkpoints" / "last.ckpt"


@pytest.mark.slow  # the suite's longest in-process test: not in make test-fast
def test_tiny_lcm_student_one_step_moves_towards_the_teachers_many_step_output(debug_data, debug_teacher, tmp_path):
    """The learning proof's direction, shortened (experiment=tiny_lcm as shipped -- consistency distillation plus
    the teacher-output term -- on the debug scenes at 32x32, 20 distillation steps, fixed seed): on the held-out
    views (same initial noise) the student's 1-step output is closer to the teacher's many-step output than the
    teacher's own 1 step is, both to its 10-step single member (what consistency distillation imitates) and to
    its default output (10 steps x 5 members, what the teacher-output term distils); on the training pool the
    1-step output fits the teacher's default output several times better than the teacher's 1 step.  At
    initialisation student and teacher are the same function, so the margins are what the 20 steps learnt.
    Takes > 20 s: 20 distillation steps, then the teacher's 10-step x 5-member outputs on every view."""
    out = tmp_path / "run"
    cfg = compose(["experiment=tiny_lcm", f"paths.data_dir={debug_data}", f"paths.output_dir={out}",
                   f"paths.log_dir={out / 'logs'}", *_QUIET, *_SMALL_DATA, f"teacher.checkpoint={debug_teacher}",
                   f"teacher.cache_dir={tmp_path / 'teachers'}", "trainer.max_steps=20", "module.optimizer.lr=3e-3",
                   "module.lr_scheduler.warmup_steps=0"])
    assert cfg.module.lcm.teacher_output.weight > 0  # the shipped objective
    parts = run(cfg)
    rep = parts["metrics"]["distillation"]
    assert rep["num_views"] == 6
    d, c = rep["closeness_to_teacher_default"], rep["closeness_to_teacher_many_1"]
    assert c["student"] < 0.97 * c["teacher_1"], c
    assert d["student"] < d["teacher_1"], d
    assert rep["student_closer_than_teacher_1"] and rep["student_closer_to_default_than_teacher_1"]
    fit = rep["teacher_output_pool_error"]
    assert fit["student"] < 0.5 * fit["teacher_1"], fit
    rows = rep["rows"]
    assert (rows["student"]["steps"], rows["student"]["ensemble"]) == (1, 1)
    assert (rows["teacher_default"]["steps"], rows["teacher_default"]["ensemble"]) == (10, 5)  # its own defaults
    assert all(np.isfinite(rows[k]["abs_rel"]) for k in rows)
    assert fit["num_samples"] == sum(len(ds) for ds in parts["datamodule"].train_sets)  # views: null = all
    report = json.loads((out / "metrics.json").read_text())
    assert report["distillation"]["closeness_to_teacher_default"] == pytest.approx(d)


def test_teacher_output_pool_is_the_teachers_pipeline_output(debug_data, debug_teacher, tmp_path):
    """The teacher-output targets are what MurrePipeline itself outputs at (steps, members): same DDIM sampler,
    same member noise, decode and pixel-wise median (checked by decoding the stored latent target against the
    pipeline's normalised depth run with the same noise)."""
    from torch.utils.data import default_collate

    from murre.depth.model.codec import decode_depth, encode_depth
    from murre.training.components import from_murre
    from murre.training.teacher import ensure_teacher

    folder = ensure_teacher({"checkpoint": str(debug_teacher), "cache_dir": str(tmp_path)})
    to = {"weight": 1.0, "num_inference_steps": 3, "ensemble_size": 3, "views": 3, "seed": 5, "batch_size": 6}  # 2 views per batch
    m = MurreLCMModule(from_murre(str(folder)), lcm={"num_ddim_timesteps": 10, "teacher_output": to},
                       prediction_type="v_prediction")
    cfg = compose(debug_overrides(debug_data, tmp_path / "x", *_SMALL_DATA))
    from hydra.utils import instantiate

    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("fit")
    pool = m.build_teacher_output_pool(dm.train_sets, log=lambda s: None)
    assert pool["cond"].shape[0] == 3 and pool["target"].shape[1:] == (4, 16, 16)
    teacher = MurrePipeline.from_pretrained(folder, device="cpu", dtype="fp32")
    ds = dm.train_sets[0]
    for j, i in enumerate(range(3)):
        s = ds[(i, 5 + i)]
        b = default_collate([s])
        cond, _ = m.encode_batch(b)
        torch.testing.assert_close(cond, pool["cond"][j:j + 1], atol=1e-5, rtol=1e-5)
        # the pool's member noise: batches of 2 views x 3 members from generator(seed * 1000003 + first index)
        first = (j // 2) * 2
        g = torch.Generator().manual_seed(5 * 1_000_003 + first)
        n = min(2, 3 - first)
        noise = torch.randn((n * 3, 4, 16, 16), generator=g)[(j - first) * 3:(j - first + 1) * 3]
        out = teacher(torch.from_numpy((s["image"] + 1) / 2).clamp(0, 1), s["sparse_depth"][0], ensemble_size=3,
                      num_inference_steps=3, processing_resolution=0, latents=noise, show_progress_bar=False,
                      max_depth=m.conditioning.get("max_depth"))
        want = encode_depth(m.vae, torch.from_numpy(out.depth_normalized)[None, None].float())
        torch.testing.assert_close(pool["target"][j:j + 1], want, atol=2e-3, rtol=1e-3)
        assert decode_depth(m.vae, pool["target"][j:j + 1]).shape[-2:] == (32, 32)


@pytest.mark.multiprocess  # ensure_teacher starts scripts/train.py
def test_the_teacher_is_trained_once_then_reused(debug_data, tmp_path):
    """Without teacher.checkpoint the teacher is trained by scripts/train.py (a subprocess, fixed steps) and cached
    under a fingerprint of its config and samples: the second call finds it and retrains nothing; another
    override is another teacher.  Takes > 20 s: the teacher's training is a real scripts/train.py process."""
    from hydra.utils import instantiate

    from murre.training.teacher import ensure_teacher

    cfg = compose(debug_overrides(debug_data, tmp_path / "x", *_SMALL_DATA))
    dm = instantiate(cfg.data)
    spec = {"experiment": "debug", "cache_dir": str(tmp_path / "teachers"),
            "overrides": ["trainer.max_steps=2", *_TEACHER]}
    folder = ensure_teacher(spec, dm, data_dir=str(debug_data), log=lambda s: None)
    stamp = (folder / "model_index.json").stat().st_mtime_ns
    again = ensure_teacher(spec, dm, data_dir=str(debug_data), log=lambda s: None)
    assert again == folder and (folder / "model_index.json").stat().st_mtime_ns == stamp
    info = json.loads((folder.parent / "teacher.json").read_text())
    assert "experiment=debug" in info["command"] and "trainer.max_steps=2" in info["command"]
    assert MurrePipeline.from_pretrained(folder, device="cpu", dtype="fp32").config.default_denoising_steps == 10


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
