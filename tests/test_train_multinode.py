"""Multi-node training config (docs/scale-out.md, "Training on many GPUs and nodes"): experiment=paper with
trainer=ddp trainer.num_nodes=N composes, keeps the paper's effective batch, and the Trainer it instantiates
takes its ranks from a SLURM allocation's environment (2 nodes x 2 tasks, the process of global rank 3)."""
from __future__ import annotations

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from tests.helpers.training import compose

SLURM = {"SLURM_NTASKS": "4", "SLURM_NTASKS_PER_NODE": "2", "SLURM_NNODES": "2", "SLURM_NODEID": "1",
         "SLURM_PROCID": "3", "SLURM_LOCALID": "1", "SLURM_JOB_NAME": "murre_train", "SLURM_JOB_ID": "4242",
         "SLURM_NODELIST": "gpu[07-08]", "SLURM_JOB_NODELIST": "gpu[07-08]", "SLURM_STEP_NUM_TASKS": "4"}


def _base(tmp_path, *extra):
    return [f"paths.output_dir={tmp_path / 'out'}", f"paths.data_dir={tmp_path / 'data'}", *extra]


def test_paper_recipe_on_several_nodes_composes(tmp_path):
    one = compose(_base(tmp_path, "experiment=paper", "trainer=ddp"))
    four = compose(_base(tmp_path, "experiment=paper", "trainer=ddp", "trainer.num_nodes=2", "trainer.devices=2"))
    big = compose(_base(tmp_path, "experiment=paper", "trainer=ddp", "trainer.num_nodes=4", "data.batch_size=4"))
    OmegaConf.resolve(one)
    OmegaConf.resolve(four)
    OmegaConf.resolve(big)
    eff = lambda c: c.data.batch_size * c.trainer.accumulate_grad_batches * c.trainer.devices * c.trainer.num_nodes
    assert (one.trainer.accumulate_grad_batches, four.trainer.accumulate_grad_batches) == (1, 2)
    assert big.trainer.num_nodes == 4 and big.trainer.devices == 8 and big.trainer.accumulate_grad_batches == 1
    assert eff(four) == eff(big) == eff(one) == one.effective_batch_size == 128
    bad = compose(_base(tmp_path, "experiment=paper", "trainer=ddp", "trainer.num_nodes=4"))
    with pytest.raises(Exception, match="not a multiple"):
        OmegaConf.resolve(bad)


def test_trainer_reads_ranks_from_slurm(tmp_path, monkeypatch):
    from pytorch_lightning.plugins.environments import SLURMEnvironment

    for k in [k for k in __import__("os").environ if k.startswith(("SLURM_", "TORCHELASTIC_", "LOCAL_RANK", "WORLD_SIZE"))]:
        monkeypatch.delenv(k)
    for k, v in SLURM.items():
        monkeypatch.setenv(k, v)
    cfg = compose(_base(tmp_path, "trainer=ddp_cpu", "trainer.num_nodes=2", "trainer.devices=2"))
    tr = instantiate(cfg.trainer, logger=False, callbacks=[])
    env = tr.strategy.cluster_environment
    assert isinstance(env, SLURMEnvironment)
    assert (tr.world_size, tr.global_rank, tr.node_rank, tr.local_rank) == (4, 3, 1, 1)
    assert env.main_address == "gpu07"  # rank 0's node: the first of the allocation
    assert not torch.distributed.is_initialized()  # nothing was launched
