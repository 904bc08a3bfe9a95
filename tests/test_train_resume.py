"""Checkpoints resume exactly: N steps straight == N/2 + resume + N/2 (weights, EMA, optimizer, LR
schedule, step, data position), also across an epoch boundary; the checkpoint carries what export needs."""
import pytest
import torch

from murre.training.run import run
from tests.helpers.training import compose, debug_overrides

torch.set_num_threads(1)


def _cfg(data, out, *extra):
    # 3 batches per epoch: 4 steps cross an epoch boundary; validation every 2 batches swaps the EMA in and out
    return compose(debug_overrides(data, out, "data.batches_per_epoch=3", "module.ema.enabled=true",
                                   "module.ema.decay=0.9", "module.lr_scheduler.warmup_steps=3",
                                   "callbacks.model_checkpoint.every_n_train_steps=1", "data.augmentation.point_dropout=1.0",
                                   *extra))


def _state(parts):
    m = parts["module"]
    opt = parts["trainer"].optimizers[0].state_dict()
    return ({k: v.detach().clone() for k, v in m.unet.state_dict().items()}, [s.clone() for s in m.ema.shadow], opt,
            parts["trainer"].lr_scheduler_configs[0].scheduler.last_epoch, parts["trainer"].global_step)


@pytest.fixture(scope="module")
def straight(debug_data, tmp_path_factory):
    """The 4-step run both splits resume towards (one run for the module: it does not depend on the split)."""
    return _state(run(_cfg(debug_data, tmp_path_factory.mktemp("straight"), "trainer.max_steps=4")))


@pytest.mark.parametrize("split", [2, 3])  # mid-epoch, and exactly at the end of epoch 0
def test_resume_equals_straight_run(debug_data, straight, tmp_path, split):
    """Two training runs (to the split, and resumed from its checkpoint) against the module's straight run."""
    run(_cfg(debug_data, tmp_path / "half", f"trainer.max_steps={split}"))
    ckpt = tmp_path / "half" / "checkpoints" / f"step{split:08d}.ckpt"
    state = torch.load(ckpt, map_location="cpu", weights_only=True)  # plain tensors and types only
    assert state["global_step"] == split and state["murre_position"] == [(split - 1) // 3, (split - 1) % 3]
    assert {"murre", "murre_ema", "murre_rng", "optimizer_states", "lr_schedulers"} <= set(state)
    resumed = _state(run(_cfg(debug_data, tmp_path / "resumed", "trainer.max_steps=4", f"ckpt_path={ckpt}")))
    w_a, ema_a, opt_a, lr_a, step_a = straight
    w_b, ema_b, opt_b, lr_b, step_b = resumed
    assert step_a == step_b == 4 and lr_a == lr_b
    for k in w_a:
        assert torch.equal(w_a[k], w_b[k]), k
    assert all(torch.equal(a, b) for a, b in zip(ema_a, ema_b))
    for sid in opt_a["state"]:
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(opt_a["state"][sid][key], opt_b["state"][sid][key])
