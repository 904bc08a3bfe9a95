"""The Lightning module: objective, conditioning path shared with inference, loss falls on a fixed batch,
prediction types, masking, EMA, validation logging, non-finite loss handling."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from murre.training.components import tiny
from murre.training.ema import EMA
from murre.training.module import MurreTrainingModule, NonFiniteLossError, latent_mask, masked_mse, training_target
from tests.helpers.training import compose, debug_overrides

torch.set_num_threads(1)


def _batch(B=2, H=32, W=32, seed=0, invalid_left=False):
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, H), torch.linspace(0, 1, W), indexing="ij")
    depth = (0.2 + 0.6 * xx)[None, None].repeat(B, 1, 1, 1)
    valid = torch.ones(B, 1, H, W, dtype=torch.bool)
    if invalid_left:
        valid[..., : W // 2] = False
    return {"image": torch.rand((B, 3, H, W), generator=g) * 2 - 1, "dense": depth + 0.05 * torch.randn(
        (B, 1, H, W), generator=g), "distance": torch.rand((B, 1, H, W), generator=g) * 0.3, "depth": depth,
        "depth_valid": valid, "position": torch.zeros(B, 2, dtype=torch.long)}


def test_unet_input_is_the_pipelines_condition_then_noisy_latent():
    m = MurreTrainingModule(tiny(0))
    b = _batch()
    cond, gt = m.encode_batch(b)
    ref = m.pipeline.encode_conditions(b["image"], b["dense"], b["distance"], batch_size=2)
    torch.testing.assert_close(cond, ref)
    layout = m.pipeline.layout
    assert cond.shape[1] == layout.condition_channels and layout.in_channels == 13
    seen = {}
    orig = m.unet.forward

    def spy(x, t, **kw):
        seen["x"], seen["t"] = x, t
        return orig(x, t, **kw)

    m.unet.forward = spy
    m.compute_loss(b, (0, 0))
    x = seen["x"]
    torch.testing.assert_close(x[:, layout.image], ref[:, layout.image])
    torch.testing.assert_close(x[:, layout.dense], ref[:, layout.dense])
    torch.testing.assert_close(x[:, layout.distance], ref[:, layout.distance])
    noise = x[:, layout.noisy]  # the DDPM forward process applied to the GT depth latent
    assert not torch.allclose(noise, gt)


def test_optimizer_is_named_by_its_class():
    """module.optimizer is a Hydra ``_target_`` (any torch optimizer with its own arguments), built partially
    and applied to the trainable UNet parameters; the retired ``name`` key and unknown classes are one line."""
    m = MurreTrainingModule(tiny(0), optimizer={"_target_": "torch.optim.AdamW", "lr": 1e-4, "weight_decay": 0.01,
                                                "betas": [0.8, 0.9]})
    opt = m.configure_optimizers()["optimizer"]
    assert type(opt) is torch.optim.AdamW
    g = opt.param_groups[0]
    assert (g["lr"], g["weight_decay"], g["betas"], g["eps"]) == (1e-4, 0.01, (0.8, 0.9), 1e-8)
    assert sum(p.numel() for p in g["params"]) == sum(p.numel() for p in m.unet.parameters() if p.requires_grad)
    assert type(MurreTrainingModule(tiny(0)).configure_optimizers()["optimizer"]) is torch.optim.Adam  # the default
    with pytest.raises(ValueError, match=r"unknown config key\(s\) module.optimizer.name"):  # the schema's
        MurreTrainingModule(tiny(0), optimizer={"name": "adam"})
    with pytest.raises(ValueError, match="torch.optim.Adamx"):
        MurreTrainingModule(tiny(0), optimizer={"_target_": "torch.optim.Adamx"}).configure_optimizers()


def test_loss_falls_on_a_fixed_batch():
    torch.manual_seed(0)
    m = MurreTrainingModule(tiny(0), optimizer={"lr": 2e-3})
    opt = m.configure_optimizers()["optimizer"]
    b = _batch(B=4)
    m.train()

    def loss_at(pos):
        return m.compute_loss(b, pos)[0]

    with torch.no_grad():
        start = np.mean([loss_at((0, i)).item() for i in range(4)])
    for step in range(40):
        loss = loss_at((0, step % 4))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        end = np.mean([loss_at((0, i)).item() for i in range(4)])
    assert end < 0.6 * start, (start, end)
    assert all(not p.requires_grad for p in m.vae.parameters()) and not m.vae.training


@pytest.mark.parametrize("ptype", ["epsilon", "v_prediction", "sample"])
def test_target_follows_prediction_type(ptype):
    m = MurreTrainingModule(tiny(0), prediction_type=ptype)
    assert m.noise_scheduler.config.prediction_type == ptype
    assert m.pipeline.scheduler.config.prediction_type == ptype  # inference interprets the output the same way
    lat, noise = torch.randn(2, 4, 8, 8), torch.randn(2, 4, 8, 8)
    t = torch.tensor([10, 900])
    tgt = training_target(m.noise_scheduler, lat, noise, t)
    a = m.noise_scheduler.alphas_cumprod[t].view(-1, 1, 1, 1)
    want = {"epsilon": noise, "sample": lat, "v_prediction": a.sqrt() * noise - (1 - a).sqrt() * lat}[ptype]
    torch.testing.assert_close(tgt, want)


def test_latent_mask_and_masked_loss():
    valid = torch.ones(1, 1, 8, 8, dtype=torch.bool)
    valid[..., :3] = False
    mk = latent_mask(valid, 2, 0.5)
    assert mk.shape == (1, 1, 4, 4)
    assert mk[..., 0].sum() == 0 and mk[..., 1].sum() == 4 and mk[..., 2:].all()
    pred, tgt = torch.zeros(1, 4, 4, 4), torch.ones(1, 4, 4, 4)
    tgt[..., 0] = 100.0  # a huge error only where the mask is 0 does not count
    assert masked_mse(pred, tgt, mk).item() == pytest.approx(1.0)
    assert masked_mse(pred, tgt, torch.zeros_like(mk)).item() == 0.0
    m = MurreTrainingModule(tiny(0))
    loss, extra = m.compute_loss(_batch(invalid_left=True), (0, 0))  # left half of the GT invalid
    assert extra["mask_fraction"].item() == pytest.approx(0.5) and torch.isfinite(loss)


def test_ema_math_and_swap():
    lin = torch.nn.Linear(2, 2)
    ema = EMA(lin, decay=0.5, warmup=False)
    w0 = lin.weight.detach().clone()
    with torch.no_grad():
        lin.weight.add_(1.0)
    ema.update(lin, 1)
    torch.testing.assert_close(ema.shadow[0], w0 + 0.5)
    assert not ema.update(lin, 1)  # once per step
    with ema.swapped(lin):
        torch.testing.assert_close(lin.weight, w0 + 0.5)
    torch.testing.assert_close(lin.weight, w0 + 1.0)
    state = ema.state_dict()
    ema2 = EMA(lin, decay=0.5)
    ema2.load_state_dict(state)
    torch.testing.assert_close(ema2.shadow[0], w0 + 0.5)
    assert EMA(lin, decay=0.999).current_decay() == pytest.approx(0.1)  # warm-up (1 + n) / (10 + n)


def test_fit_logs_validation_beside_knn_and_images(debug_data, tmp_path):
    from murre.training.run import run

    cfg = compose(debug_overrides(debug_data, tmp_path, "logger=tensorboard", "module.ema.enabled=true",
                                  "validate_before_training=true", "trainer.max_steps=2"))
    out = run(cfg)
    m = out["metrics"]
    for key in ("val/abs_rel", "val/delta1", "val/knn_abs_rel", "val/knn_delta1"):
        assert np.isfinite(m["untrained"][key]), key
    metrics = out["trainer"].callback_metrics
    assert "train/loss" in metrics and "val/abs_rel" in metrics and "val/knn_abs_rel" in metrics
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ev = EventAccumulator(str(tmp_path / "tensorboard"), size_guidance={"images": 0})
    ev.Reload()
    assert any(t.startswith("val/image") for t in ev.Tags()["images"])
    assert "val/knn_abs_rel" in ev.Tags()["scalars"] and "train/loss" in ev.Tags()["scalars"]
    report = json.loads((tmp_path / "metrics.json").read_text())
    assert report["global_step"] == 2


def test_nonfinite_loss_stops_with_message_and_checkpoint(debug_data, tmp_path, monkeypatch):
    from murre.training.run import run

    real = MurreTrainingModule.compute_loss

    def poisoned(self, batch, position=(0, 0)):
        loss, extra = real(self, batch, position)
        return (loss * float("nan") if self.global_step >= 1 else loss), extra

    monkeypatch.setattr(MurreTrainingModule, "compute_loss", poisoned)
    cfg = compose(debug_overrides(debug_data, tmp_path, "trainer.max_steps=3", "callbacks=none"))
    with pytest.raises(NonFiniteLossError, match=r"loss is nan at global step 1.*checkpoint") as err:
        run(cfg)
    ckpt = Path(str(err.value).split("checkpoint of the last good state: ")[1].split(".ckpt")[0] + ".ckpt")
    assert ckpt.is_file() and ckpt.parent == tmp_path / "checkpoints"
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert state["global_step"] == 1 and "murre" in state


@pytest.mark.parametrize("name, warm, total", [("constant", 0, None), ("constant", 4, None), ("linear", 2, 10),
                                               ("cosine", 3, 11)])
def test_lr_schedule_is_diffusers_and_differs_from_the_earlier_one_in_the_warmup(name, warm, total):
    """module.lr_scheduler is diffusers.optimization.get_scheduler's.  Written out independently here: its warm-up
    ramps as step / warmup (step 0 at LR 0), then linear / cosine decay to 0 at total_steps.  The earlier
    hand-written schedule ramped as (step + 1) / warmup: the intended difference is that one step of warm-up; from
    the end of the warm-up to total_steps both are equal."""
    import math

    from murre.training.config import LrSchedulerOptions
    from murre.training.module import lr_schedule

    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=2.0)
    sched = lr_schedule(opt, LrSchedulerOptions(name=name, warmup_steps=warm, total_steps=total), total)
    steps = range((total or 8) + 1)
    got = []
    for _ in steps:
        got.append(opt.param_groups[0]["lr"] / 2.0)
        opt.step()
        sched.step()

    def diffusers_formula(s):
        if s < warm:
            return s / warm
        if name == "constant":
            return 1.0
        r = (s - warm) / (total - warm)
        return 1.0 - r if name == "linear" else 0.5 * (1.0 + math.cos(math.pi * r))

    def earlier(s):  # murre's LambdaLR before (min_lr_ratio 0, as every config had)
        f = min(1.0, (s + 1) / warm) if warm > 0 else 1.0
        if name != "constant" and total > warm:
            r = min(1.0, max(0.0, (s - warm) / (total - warm)))
            f *= 0.5 * (1 + math.cos(math.pi * r)) if name == "cosine" else 1.0 - r
        return f

    np.testing.assert_allclose(got, [diffusers_formula(s) for s in steps], atol=1e-12)
    for s in steps:
        want = earlier(s) - (1.0 / warm if s < warm else 0.0)  # one step of warm-up later
        assert got[s] == pytest.approx(want, abs=1e-12), s
    with pytest.raises(ValueError, match="total_steps"):
        lr_schedule(opt, LrSchedulerOptions(name="cosine", warmup_steps=5), None)
