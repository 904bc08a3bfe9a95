"""scripts/export_pipeline.py: a training checkpoint becomes a folder MurrePipeline.from_pretrained loads,
predicting exactly what the training module's pipeline predicts (EMA or raw weights)."""
import importlib.util
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from murre.depth.pipeline import MurrePipeline
from murre.training.run import run
from tests.helpers.training import compose, debug_overrides

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("export_pipeline", REPO / "scripts" / "export_pipeline.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _predict(pipe, batch):
    img = ((batch["image"][0] + 1) / 2).clamp(0, 1)
    out = pipe(img, batch["sparse_depth"][0, 0].numpy(), num_inference_steps=2, ensemble_size=1,
               processing_resolution=0, generator=torch.Generator().manual_seed(0), show_progress_bar=False)
    return out.depth


def test_export_round_trip(debug_data, tmp_path, capsys):
    parts = run(compose(debug_overrides(debug_data, tmp_path, "trainer.max_steps=2", "module.ema.enabled=true",
                                        "module.ema.decay=0.5", "module.ema.warmup=false", "module.inference.ensemble_size=2")))
    module, dm = parts["module"], parts["datamodule"]
    ckpt = tmp_path / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    script = _script()
    assert script.main([str(ckpt), str(tmp_path / "ema"), "--steps", "3"]) == 0
    assert script.main([str(ckpt), str(tmp_path / "raw"), "--weights", "raw"]) == 0
    assert "from_pretrained" in capsys.readouterr().out
    pipe = MurrePipeline.from_pretrained(tmp_path / "ema", device="cpu", dtype="fp32")
    assert pipe.config.default_denoising_steps == 3 and pipe.config.default_ensemble_size == 2
    assert pipe.scheduler.config.prediction_type == module.hparams.prediction_type
    batch = default_collate([dm.val_sets[0][(0, 0)]])
    module.eval()
    with module.ema.swapped(module.unet):
        want_ema = _predict(module.pipeline, batch)
    want_raw = _predict(module.pipeline, batch)
    np.testing.assert_allclose(_predict(pipe, batch), want_ema, rtol=1e-5, atol=1e-5)
    raw = MurrePipeline.from_pretrained(tmp_path / "raw", device="cpu", dtype="fp32")
    np.testing.assert_allclose(_predict(raw, batch), want_raw, rtol=1e-5, atol=1e-5)
    assert not np.allclose(want_ema, want_raw)


def test_export_errors_are_one_line(tmp_path, capsys):
    script = _script()
    assert script.main([str(tmp_path / "missing.ckpt"), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "missing.ckpt" in err and len(err.splitlines()) == 1
    bad = tmp_path / "bad.ckpt"
    torch.save({"state_dict": {}}, bad)
    assert script.main([str(bad), str(tmp_path / "out")]) == 2
    assert "not a Murre training checkpoint" in capsys.readouterr().err
