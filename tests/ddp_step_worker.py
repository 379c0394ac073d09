"""torchrun worker of tests/test_training_step.py: one train.train_step under DistributedDataParallel, each
process on its own sample of PAIR -> OUT/grads<rank>.pt; the test compares them with one process's step on both.

    python -m torch.distributed.run --standalone --nproc_per_node=2 tests/ddp_step_worker.py OUT
"""
import os
import sys
from dataclasses import replace

import torch
import torch.distributed as dist

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import bench  # noqa: E402
import config  # noqa: E402
import train  # noqa: E402

PAIR = (2, 5)  # smoke train samples (the third frame of each scene: a history frame two keyframes back)


def pair_config():
    """The smoke preset with GT-QI, without GT-BEV (its contrastive loss contrasts the GT of
    one process's batch, which no single process with both batches reproduces) and without clipping."""
    return replace(config.TRAIN_PRESETS['smoke'], gt_bev_weight=0.0, grad_clip=1e9)


def pair_batch(cfg, items):
    """train.make_batch of the training queues of train samples `items` (epoch 0)."""
    ds, mcfg = train.synthetic_split(cfg, 'train'), config.model_config(cfg)
    return train.make_batch([[ds.sample(j, normalize=False) for j in train.training_queue(i, 0, cfg, mcfg)]
                             for i in items], 'cpu')


def step_gradients(cfg, batch, world=1, wrap=None):
    """One train.train_step of train.py's seeded trainer (wrapped by `wrap`, e.g. in DDP) -> {name: gradient}.
    BatchNorm stays in eval mode, also when the history pass restores the train mode: its batch statistics would
    differ between a batch of two and two batches of one."""
    trainer, optimizer = bench.build_trainer(cfg)
    trainer.train()
    for m in trainer.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.eval()
            m.train = lambda mode=True, m=m: m
    train.train_step(wrap(trainer) if wrap else trainer, optimizer, None, batch, cfg, world)
    return {n: p.grad.clone() for n, p in trainer.named_parameters() if p.grad is not None}


if __name__ == '__main__':
    dist.init_process_group('gloo')
    rank, world = dist.get_rank(), dist.get_world_size()
    torch.set_num_threads(1)
    cfg = pair_config()
    grads = step_gradients(cfg, pair_batch(cfg, [PAIR[rank]]), world, torch.nn.parallel.DistributedDataParallel)
    torch.save(grads, os.path.join(sys.argv[1], f'grads{rank}.pt'))
    print(f'rank {rank} done', flush=True)
    dist.destroy_process_group()
