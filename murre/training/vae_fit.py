"""Fit a small VAE on the training data, then freeze it: the CPU stand-in for Stable Diffusion's VAE.

SD's VAE cannot be downloaded here and a random VAE is not an autoencoder, so the tiny learning proof
first fits an ``AutoencoderKL`` on the same frames the UNet trains on, with the inputs the codec will
give it: images in [-1, 1] and normalised GT depth maps as ``2n - 1`` replicated to 3 channels
(:func:`murre.depth.model.codec.encode_depth`).  Loss: MSE reconstruction (of the posterior sample) +
``kl_weight`` x KL, as latent-diffusion VAEs are trained (minus the perceptual/GAN terms).  Afterwards
``scaling_factor`` is set to 1 / std of the latent means (SD's 0.18215 plays that role), and the
model is saved as a diffusers folder.  The result is cached under a fingerprint of the architecture,
the settings and the frame list, so a rerun reuses it.
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from murre.depth.model.codec import decode_depth, encode_depth
from murre.training.config import VaeFitOptions

__all__ = ["fit_vae", "codec_depth_error"]


def _collect(datasets: Sequence, num_samples: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    sizes = [len(d) for d in datasets]
    total = sum(sizes)
    images, depths = [], []
    for j in range(num_samples):
        k = int(rng.integers(0, total))
        sid = 0
        while k >= sizes[sid]:
            k -= sizes[sid]
            sid += 1
        s = datasets[sid][(k, int(rng.integers(0, 2 ** 31 - 1)))]
        images.append(torch.from_numpy(s["image"]))
        depths.append(torch.from_numpy(s["depth"]))
    return torch.stack(images), torch.stack(depths)


def codec_depth_error(vae, depths: torch.Tensor, batch_size: int = 32) -> float:
    """Mean |decode(encode(n)) - n| over normalised depth maps (B, 1, H, W): how well the codec carries depth."""

    errs = []
    with torch.no_grad():
        for s in range(0, len(depths), batch_size):
            d = depths[s:s + batch_size]
            errs.append((decode_depth(vae, encode_depth(vae, d)) - d).abs().mean().item())
    return float(np.mean(errs))


_D = VaeFitOptions  # the defaults: configs/train.yaml's vae_fit schema


def fit_vae(datasets: Sequence, out_dir: Path | str, vae_config: dict, steps: int = _D.steps,
            batch_size: int = _D.batch_size, lr: float = _D.lr, kl_weight: float = _D.kl_weight,
            num_samples: int = _D.num_samples, seed: int = _D.seed, depth_fraction: float = _D.depth_fraction,
            loss: str = _D.loss, log_every: int = _D.log_every, log: Callable[[str], None] = print,
            max_seconds: float | None = _D.max_seconds) -> Path:
    """Train (or reuse) a VAE and return the folder it was saved to (``out_dir/<fingerprint>/vae``).

    ``depth_fraction``: share of depth maps in each batch (the rest are images); ``loss``: ``mse`` or ``l1``
    reconstruction (L1 keeps depth edges sharper).
    """
    if loss not in ("mse", "l1"):
        raise ValueError(f"loss must be mse or l1, got {loss!r}")
    from diffusers import AutoencoderKL

    keys = [f.key for d in datasets for f in d.frames]
    fp = hashlib.sha1(json.dumps({"vae": vae_config, "steps": steps, "batch": batch_size, "lr": lr, "kl": kl_weight,
                                  "depth_fraction": depth_fraction, "loss": loss,
                                  "n": num_samples, "seed": seed, "frames": keys,
                                  "res": [list(d.resolution) for d in datasets]},
                                 sort_keys=True, default=list).encode()).hexdigest()[:12]
    folder = Path(out_dir) / fp
    vae_dir = folder / "vae"
    if (vae_dir / "config.json").is_file() and (folder / "fit_info.json").is_file():
        info = json.loads((folder / "fit_info.json").read_text())
        log(f"[vae] reusing the fitted VAE in {vae_dir} (depth codec error {info.get('codec_depth_mae', float('nan')):.4f})")
        return vae_dir

    t0 = time.perf_counter()
    images, depths = _collect(datasets, num_samples, seed)
    log(f"[vae] fitting a VAE on {len(images)} images + {len(depths)} depth maps "
        f"({images.shape[-2]}x{images.shape[-1]}), {steps} steps")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        vae = AutoencoderKL(**vae_config)
        vae.train()
        opt = torch.optim.AdamW(vae.parameters(), lr=lr, weight_decay=0.0)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.05)
        g = torch.Generator().manual_seed(seed)
        half = min(batch_size, max(0, int(round(batch_size * depth_fraction))))
        losses = []
        for step in range(steps):
            ii = torch.randint(0, len(images), (batch_size - half,), generator=g)
            di = torch.randint(0, len(depths), (half,), generator=g)
            x = torch.cat([images[ii], (depths[di] * 2.0 - 1.0).expand(-1, 3, -1, -1)])
            post = vae.encode(x).latent_dist
            z = post.mean + post.std * torch.randn(post.mean.shape, generator=g)
            rec = vae.decode(z).sample
            rec_loss = F.l1_loss(rec, x) if loss == "l1" else F.mse_loss(rec, x)
            total = rec_loss + kl_weight * post.kl().mean()
            opt.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
            opt.step()
            sched.step()
            losses.append(float(total.detach()))
            if log_every and (step + 1) % log_every == 0:
                log(f"[vae] step {step + 1}/{steps}: loss {np.mean(losses[-log_every:]):.5f}")
            if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
                log(f"[vae] time budget reached after {step + 1} steps")
                break
    vae.eval()
    with torch.no_grad():
        means = torch.cat([vae.encode(torch.cat([images[s:s + 32], (depths[s:s + 32] * 2 - 1).expand(-1, 3, -1, -1)]))
                           .latent_dist.mean for s in range(0, min(len(images), 256), 32)])
    scaling = float(1.0 / means.std().clamp_min(1e-6))
    vae.register_to_config(scaling_factor=scaling)
    mae = codec_depth_error(vae, depths[:128])
    vae_dir.mkdir(parents=True, exist_ok=True)
    vae.save_pretrained(vae_dir, safe_serialization=True)
    info = {"fingerprint": fp, "steps": len(losses), "final_loss": float(np.mean(losses[-50:])),
            "scaling_factor": scaling, "codec_depth_mae": mae, "seconds": round(time.perf_counter() - t0, 1)}
    (folder / "fit_info.json").write_text(json.dumps(info, indent=2) + "\n")
    log(f"[vae] done in {info['seconds']} s: loss {info['final_loss']:.5f}, scaling factor {scaling:.4f}, "
        f"depth codec error (mean |n - decode(encode(n))|) {mae:.4f}")
    return vae_dir
