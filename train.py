"""The one training / evaluation script of CLIP-BEVFormer: `python train.py --tiny`.

Top to bottom, as the paper trains: the data (BEVFormer's training queue on synthetic nuScenes-shaped scenes or a
dataroot) -> the training model (BEVFormer + the GT flow of CLIP-BEVFormer) and its loss, Eq. (6): L = L_base +
L_GT-BEV + L_GT-QI -> one optimization step (AdamW, warm-up + cosine, clipping) -> the loop -> the evaluation of the
val split (evaluate.py) -> run management (sessions, checkpoints, logs) -> the command line, main last.

    python train.py --tiny                      # CLIP-BEVFormer: BEVFormer + GT-BEV + GT-QI (MLP encoder), CPU
    python train.py --tiny --baseline           # exactly BEVFormer (Eq. 1's loss), same data / steps / recipe
    python train.py --tiny --resume             # continue runs/tiny-clip from its checkpoint.pt
    python train.py --eval-only --ckpt runs/tiny-clip/checkpoint.pt --mask-camera random   # paper Table 3
    python train.py --tiny --dataroot data/nuscenes --version v1.0-mini  # a nuScenes dataroot (nuscenes_data.py)
    torchrun --nproc_per_node=2 train.py --smoke  # the same script under DistributedDataParallel
    torchrun --nproc_per_node=2 --max-restarts=3 train.py --smoke --resume=auto  # a killed worker: restart, resume

Every field of config.py's TrainConfig and of bevformer.py's BEVFormerConfig can be set with `--key=value`
(type-checked against the default; unknown keys are rejected).

Shape legend: B samples per step (per process), T frames of the training queue (T - 1 history frames + the
current one), N cameras, (H, W) the padded image size, Q BEV queries, C width, Nq learned queries,
G GT queries (padded per batch), Ld decoder layers, K classes.
"""
import argparse
import glob
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import asdict, replace
from typing import NamedTuple

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

import bevformer
import evaluate
import export
import nuscenes_data
import nuscenes_metrics
import scenes
from config import (BOOKKEEPING, HISTORIES, MODEL_FIELDS, TRAIN_FIELDS, TRAIN_PRESETS, TrainConfig, UsageError,
                    build_model, config_from_checkpoint, load_checkpoint, model_config, parse_override, rng_state,
                    save_checkpoint, set_rng_state, source_commit, variant_name)
from gt_bev import GTBEV, LMGTEncoder, build_gt_encoder
from gt_qi import GTQueries, build_self_attn_mask, gt_qi_loss, split_outputs
from matcher import HungarianMatcher, detection_losses
from utils import Parser, keep_losses, peak_rss_mb, write_json


#### Data: the training queue (BF CustomNuScenesDataset.prepare_train_data + union2one) ####


def queue_indices(i, queue_length, rng, history='random', gap=1):
    """The frames of sample i's training queue, clamped >= 0. history 'random' (BF prepare_train_data):
    queue_length - 1 random frames of the queue_length previous ones, sorted, then i; 'last': i - gap·(queue_length
    - 1), ..., i - gap, i (the gap to the last history frame is then always `gap` keyframes, as at inference).
    gap > 1 (BEVFormerConfig.history_gap) needs history 'last'."""
    if history not in HISTORIES:
        raise ValueError(f"history must be one of {', '.join(HISTORIES)}, got {history!r}")
    if not isinstance(gap, int) or gap < 1 or (gap > 1 and history != 'last'):
        raise ValueError(f"gap must be an int >= 1 (> 1 only with history 'last'), got {gap!r} with {history!r}")
    if history == 'last':
        return [max(0, c) for c in range(i - gap * (queue_length - 1), i + 1, gap)]
    cand = list(range(i - queue_length, i))
    rng.shuffle(cand)
    return [max(0, c) for c in sorted(cand[1:])] + [i]


def training_queue(i, epoch, cfg, mcfg):
    """Dataset indices of sample i's queue at an epoch (model config mcfg: queue_length, history_gap), its random
    pick seeded by (seed, epoch, i), so a run (and experiments.py rebuilding its first batch) always draws the same
    queue for the same sample."""
    return queue_indices(i, mcfg.queue_length, np.random.default_rng([cfg.seed, epoch, i]), cfg.history,
                         mcfg.history_gap)


class FrameCache:
    """Rendered training frames (uint8 images + metadata), rendered once and kept while memory allows."""

    def __init__(self, ds, cache_mb):
        self.ds, self.frames = ds, {}
        H, W = ds.img_shape
        self.capacity = max(0, int(cache_mb * 2 ** 20 // (6 * 3 * H * W)))

    def __getitem__(self, i):
        s = self.frames.get(i)
        if s is None:
            s = self.ds.sample(i, normalize=False)
            if len(self.frames) < self.capacity:
                self.frames[i] = s
        return s


def training_gt(sample, device):
    """The last frame's GT for training: boxes seen in some camera (num_pts > 0, nuScenes' valid flag)."""
    keep = torch.as_tensor(sample['num_pts']) > 0
    boxes = torch.as_tensor(sample['gt_boxes'], dtype=torch.float32)[keep].reshape(-1, 9)
    # nuScenes has no velocity for an object annotated once (NaN): train it as 0, as BEVFormer does, so the
    # box keeps its position, size and heading terms (a non-finite target code drops the whole box in matcher.py)
    boxes[:, 7:9] = torch.nan_to_num(boxes[:, 7:9], nan=0.0)
    labels = torch.as_tensor(sample['gt_labels'], dtype=torch.int64)[keep]
    return boxes.to(device), labels.to(device)


def queue_can_bus(frames):
    """T frames (time order) -> can_bus (T, 18) float32 in the model's delta form, each frame against the one before
    (BF union2one), and exists (T,) bool: the frame before is of the same scene."""
    cb = torch.stack([torch.as_tensor(f['can_bus'], dtype=torch.float64) for f in frames])           # (T, 18)
    ex = torch.tensor([t > 0 and f['scene_token'] == frames[t - 1]['scene_token'] for t, f in enumerate(frames)])
    return bevformer.can_bus_deltas(cb, cb.roll(1, 0), ex).float(), ex


def make_batch(queues, device):
    """queues: B lists of T frames (time order) -> the batch dict of one training step."""
    img = torch.empty((len(queues), len(queues[0])) + tuple(queues[0][0]['img'].shape), dtype=torch.float32)
    for b, frames in enumerate(queues):
        for t, f in enumerate(frames):
            scenes.normalize_images(f['img'], f['valid_shape'], out=img[b, t])
    l2i = [torch.stack([torch.as_tensor(f['lidar2img']) for f in frames]).float() for frames in queues]
    cbs, exists = zip(*(queue_can_bus(frames) for frames in queues))
    gt_boxes, gt_labels = map(list, zip(*(training_gt(frames[-1], device) for frames in queues)))
    scene_text = [frames[-1].get('scene_description', '') for frames in queues]  # the LM 'scene' GT format
    return {'img': img.to(device),                            # (B, T, N, 3, H, W)
            'lidar2img': torch.stack(l2i).to(device),         # (B, T, N, 4, 4)
            'can_bus': torch.stack(cbs).to(device),           # (B, T, 18)
            'exists': torch.stack(exists).to(device),         # (B, T)
            'gt_boxes': gt_boxes, 'gt_labels': gt_labels,     # B x (G_b, 9), B x (G_b,)
            'gt_scenes': scene_text}                          # B strings


def step_items(step, rank, world, cfg, n):
    """Dataset indices of this process at a step: an epoch-wise permutation seeded by (seed, epoch), cut into
    global batches of world x batch_size and dealt to the ranks (a stateless distributed sampler)."""
    per_step = world * cfg.batch_size
    steps_per_epoch = n // per_step
    if steps_per_epoch == 0:
        raise UsageError(f'the train split has {n} samples, fewer than one global batch of {per_step}')
    epoch, k = divmod(step, steps_per_epoch)
    perm = np.random.default_rng([cfg.seed, epoch]).permutation(n)
    start = k * per_step + rank * cfg.batch_size
    return epoch, perm[start:start + cfg.batch_size].tolist()


#### The training model: BEVFormer + the GT flow, Eq. (6) ####


class NonFinite(Exception):
    """The run diverged (a NaN/inf in the model outputs or the loss): stop without writing a checkpoint."""


def encode_queue(model, batch):
    """The current frame's BEV (B, Q, C) of a batch of training queues, Eq. (1)'s z_bev: the history frames
    without grad, in eval mode (BF obtain_history_bev), then the current frame."""
    img, l2i, cb, exists = batch['img'], batch['lidar2img'], batch['can_bus'], batch['exists']
    prev_bev = model.history_bev(img[:, :-1], l2i[:, :-1], cb[:, :-1], exists[:, :-1]) if img.shape[1] > 1 else None
    return model.encode(img[:, -1], l2i[:, -1], cb[:, -1], prev_bev, exists[:, -1] if prev_bev is not None else None)


class CLIPBEVFormer(nn.Module):
    """Training-time CLIP-BEVFormer. `model` is the inference BEVFormer and nothing else; the GT encoder and
    logit scale (GT-BEV, gt_bev.py) and the GT-query projection (GT-QI, gt_qi.py) sit beside it and are only
    built when their loss weight is > 0 (so the baseline trains exactly BEVFormer).

    forward(batch) -> dict of named loss terms (weights applied in `total_loss`).
    """

    def __init__(self, model, cfg, lm_cache_dir=''):
        super().__init__()
        mcfg = model.cfg
        self.model, self.cfg = model, cfg
        self.matcher = HungarianMatcher(cost_class=cfg.cls_weight, cost_bbox=cfg.bbox_weight)
        use_enc = cfg.gt_bev_weight > 0 or cfg.gt_qi_weight > 0  # one GT encoder (Eq. 2) feeds both modules
        encoder = build_gt_encoder(  # the MLP, or a frozen LM + trained projection (only that is a parameter here)
            cfg.gt_encoder, cfg.gt_format, cfg.gt_encoder_path, mcfg.num_classes, mcfg.embed_dims, mcfg.pc_range,
            lm_cache_dir, cfg.gt_round) if use_enc else None
        self.gt_bev = GTBEV(mcfg.num_classes, mcfg.embed_dims, mcfg.pc_range, cfg.gt_pool_grid,
                            encoder) if use_enc else None
        if self.gt_bev is not None and cfg.gt_bev_weight == 0:
            self.gt_bev.logit_scale.requires_grad_(False)  # GT-QI only: λ unused
        self.gt_qi = GTQueries(mcfg.embed_dims, mcfg.pc_range, cfg.gt_qi_reference) if cfg.gt_qi_weight > 0 else None

    def gt_modules(self):
        return {name: m for name, m in (('gt_bev', self.gt_bev), ('gt_qi', self.gt_qi)) if m is not None}

    def forward(self, batch, num_norm=None):
        m = self.model
        gt_boxes, gt_labels = batch['gt_boxes'], batch['gt_labels']
        gt_codes = [bevformer.encode_boxes(b) for b in gt_boxes]
        B = batch['img'].shape[0]
        bev = encode_queue(m, batch)                                                             # Eq. (1)

        if self.gt_bev is not None:
            beta, batch_index, boxes_cat, _ = self.gt_bev.encode(gt_labels, gt_boxes, batch.get('gt_scenes'))  # Eq. (2)
        if self.gt_qi is None:
            out = m.decode(bev)                                                                  # learned queries
            outs = [out]
        else:  # Eq. (5): [learned ‖ GT] queries in one pass; the mask keeps them apart (DESIGN.md U)
            gtq = self.gt_qi(beta, batch_index, boxes_cat, B, m.query_reference)
            queries = [torch.cat(pair, 1) for pair in zip(m.learned_queries(B), (gtq['query'], gtq['query_pos'],
                                                                                  gtq['reference_points']))]
            Nq = m.cfg.num_query
            outs = split_outputs(m.decode_queries(bev, *queries, build_self_attn_mask(Nq, gtq['valid'])), Nq)
            out, gt_out = outs
        if not all(torch.isfinite(o['cls_logits']).all() and torch.isfinite(o['box_code']).all() for o in outs):
            raise NonFinite('non-finite model outputs (the matcher cannot assign them)')

        loss_kw = dict(weight_cls=self.cfg.cls_weight, weight_bbox=self.cfg.bbox_weight, code_weights=m.cfg.code_weights)
        losses = detection_losses(out['cls_logits'], out['box_code'], gt_labels, gt_codes, matcher=self.matcher,
                                  num_norm=num_norm, **loss_kw)                                  # L_base, Eq. (1)
        if self.cfg.gt_bev_weight > 0:                                                           # Eq. (3)-(4)
            losses['loss_gt_bev'] = self.gt_bev.loss(m.bev_map(bev), boxes_cat, batch_index, beta)
        if self.gt_qi is not None:
            losses.update(gt_qi_loss(gt_out, gt_labels, gt_codes, gtq['valid'], num_norm=num_norm, **loss_kw))
        return losses


def loss_weight(key, cfg):
    """Eq. (6): L = L_base + w_bev·L_GT-BEV + w_qi·L_GT-QI (every decoder layer of L_base / L_GT-QI weighs 1)."""
    if key == 'loss_gt_bev':
        return cfg.gt_bev_weight
    if key.startswith('gt_qi.'):
        return cfg.gt_qi_weight
    return 1.0


def total_loss(losses, cfg):
    return sum(loss_weight(k, cfg) * v for k, v in losses.items())


#### One optimization step ####


def lr_factor(step, cfg):
    """The learning-rate multiplier at a step (pure): linear warm-up from warmup_ratio, then cosine to
    min_lr_ratio at schedule_steps, then flat. Official: warm-up per iteration, cosine per epoch (DESIGN.md O22, H)."""
    progress = min(step, cfg.schedule_steps) / max(cfg.schedule_steps, 1)
    factor = cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    if step < cfg.warmup_steps:
        factor *= 1 - (1 - step / cfg.warmup_steps) * (1 - cfg.warmup_ratio)
    return factor


def make_optimizer(trainer, cfg):
    """AdamW, backbone lr x backbone_lr_mult (BF paramwise_cfg img_backbone lr_mult 0.1); frozen params left out."""
    backbone, rest = [], []
    for name, p in trainer.named_parameters():
        if p.requires_grad:
            (backbone if name.startswith('model.img_backbone.') else rest).append(p)
    groups = [{'params': rest, 'lr': cfg.lr}, {'params': backbone, 'lr': cfg.lr * cfg.backbone_lr_mult}]
    # foreach: one multi-tensor update for all parameters instead of a Python loop over them (bit-identical)
    return torch.optim.AdamW([g for g in groups if g['params']], lr=cfg.lr, weight_decay=cfg.weight_decay,
                             foreach=True)


def train_step(ddp, optimizer, scheduler, batch, cfg, world=1):
    """One optimization step on a batch (train.py's loop and bench.py's timings): the loss terms and their
    Eq. (6) sum, backward, gradient clipping, AdamW, the lr schedule -> (losses dict, total loss).

    ddp: the CLIPBEVFormer trainer, or its DistributedDataParallel wrapper. The loss is normalized by the
    number of GT boxes, averaged over the processes (BEVFormer's reduce_mean, sync_cls_avg_factor).
    Raises NonFinite before the optimizer touches the weights if the loss or the gradient norm is not finite.
    """
    num_gt = torch.tensor(float(sum(len(b) for b in batch['gt_labels'])), device=batch['img'].device)
    if world > 1:
        dist.all_reduce(num_gt)
        num_gt = num_gt / world
    losses = ddp(batch, num_norm=num_gt.clamp(min=1.0))
    loss = total_loss(losses, cfg)
    if not math.isfinite(loss.item()):
        bad = {k: v.item() for k, v in losses.items() if not math.isfinite(v.item())}
        raise NonFinite(f'non-finite loss {bad or loss.item()}')
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_(ddp.parameters(), cfg.grad_clip)
    if not math.isfinite(gnorm.item()):
        raise NonFinite('non-finite gradient norm')
    optimizer.step()
    if scheduler is not None:  # None: a fixed lr (bench.py's timings)
        scheduler.step()
    return losses, loss


#### The training loop ####


def train_loop(s, trainer, ddp, optimizer, scheduler, start, train_ds):
    """Steps start..cfg.steps: batch, train_step, progress, checkpoints -> (the last step, the step times in s), or
    None when the run diverged (NonFinite: stopped without writing a checkpoint)."""
    cfg = s.cfg
    frames = FrameCache(train_ds, cfg.cache_mb)
    step_times, t_loop, step = [], time.time(), start
    trainer.train()
    while step < cfg.steps:
        t0 = time.time()
        epoch, items = step_items(step, s.rank, s.world, cfg, len(train_ds))
        batch = make_batch([[frames[j] for j in training_queue(i, epoch, cfg, s.mcfg)] for i in items], s.device)
        try:
            losses, loss = train_step(ddp, optimizer, scheduler, batch, cfg, s.world)
        except NonFinite as e:
            s.log(f'error: {e} at step {step}; stopping without writing a checkpoint (the last good one is kept)')
            return None
        step += 1
        step_times.append(time.time() - t0)
        if step % cfg.log_every == 0 or step == cfg.steps:
            log_step(s, step, start, t_loop, losses, loss, scheduler)
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            states = [rng_state(s.device)]  # this process's RNG, every process's in the checkpoint
            if s.world > 1:
                states = [None] * s.world
                dist.all_gather_object(states, rng_state(s.device))
            if s.master:
                save_checkpoint(s.ckpt_path, trainer, optimizer, scheduler, step, cfg, s.args.preset, states)
    s.log(f'trained {step - start} steps in {time.time() - t_loop:.0f} s; evaluating the val split')
    return step, step_times


def log_step(s, step, start, t_loop, losses, loss, scheduler):
    """The progress line (the last layer's terms by name) and a losses.jsonl row with every term."""
    rate = (step - start) / (time.time() - t_loop)
    terms = {k: v.item() for k, v in losses.items() if '.d' not in k and not k.startswith('d')}
    eta = (s.cfg.steps - step) / rate
    s.log(f'step {step}/{s.cfg.steps} | loss {loss.item():.4f} | ' + ' '.join(f'{k} {v:.4f}' for k, v in terms.items())
          + f' | lr {scheduler.get_last_lr()[0]:.2e} | {rate:.2f} it/s | ETA {int(eta // 60)}:{int(eta % 60):02d}')
    if s.master:
        with open(os.path.join(s.out_dir, 'losses.jsonl'), 'a') as f:
            f.write(json.dumps({'step': step, 'loss': loss.item(), **{k: v.item() for k, v in losses.items()}}) + '\n')


#### Evaluation ####


def mask_tag(mask_camera):
    return '' if mask_camera == 'none' else f'_mask{mask_camera}'


def synthetic_split(cfg, split, official_weights=False):
    """The synthetic 'train' or 'val' split of a run (scenes.py), as its config sets it; with cfg.dataroot, the
    nuScenes version's train or val split (nuscenes_data.py: mini_train / mini_val, train / val), its can_bus
    read as BF's converter does for official weights."""
    if cfg.dataroot:
        try:
            names = nuscenes_data.version_splits(cfg.nusc_version)
            return nuscenes_data.NuScenesDataset(cfg.dataroot, cfg.nusc_version, names[split == 'val'],
                                                 scale=cfg.image_scale, crop_top=cfg.image_crop_top,
                                                 official_can_bus=official_weights)
        except (ValueError, TypeError) as e:
            raise UsageError(str(e)) from None
    return scenes.SyntheticScenes(split, cfg.train_scenes if split == 'train' else cfg.val_scenes,
                                  cfg.frames_per_scene, seed=cfg.data_seed, scale=cfg.image_scale,
                                  crop_top=cfg.image_crop_top)


def run_eval(s, model):
    """A session's evaluation of the val split: results, GT and metrics written to OUT, the summary and the
    velocity diagnostics (evaluate.moving_speed: does the temporal half show?) logged -> (metrics, the
    matched moving cars' speeds)."""
    val = synthetic_split(s.cfg, 'val', s.official)
    if s.cfg.dataroot:
        s.log(f'eval data: {val.describe()}')
    results, gt, metrics = evaluate.evaluate_split(model, val, s.device, s.args.mask_camera, s.cfg.seed, s.log)
    tag = mask_tag(s.args.mask_camera)
    for name, obj in ((f'results_val{tag}', results), ('gt_val', gt), (f'metrics_val{tag}', metrics)):
        write_json(os.path.join(s.out_dir, f'{name}.json'), obj)
    s.log(nuscenes_metrics.format_summary(metrics))
    by_class = evaluate.velocity_by_class(metrics, gt, results)
    moving = {k: v for k, v in by_class['car'].items() if k != 'ave'}    # = moving_speed(gt, results), cars
    s.log(evaluate.format_moving_speed(moving) + '\n' + evaluate.format_velocity_by_class(by_class))
    return metrics, moving


#### Run management: the session, checkpoints, logs, summaries ####


class Session(NamedTuple):
    """One invocation of train.py, resolved (start_session): its command line, config, output folder and
    processes; official: it evaluates an official checkpoint; log writes to stdout and OUT/log.txt on rank 0."""
    args: argparse.Namespace
    cfg: TrainConfig
    mcfg: bevformer.BEVFormerConfig
    out_dir: str
    rank: int
    world: int
    device: torch.device
    log: object
    command: str
    t_start: float
    official: bool

    @property
    def master(self):
        return self.rank == 0

    @property
    def ckpt_path(self):
        return os.path.join(self.out_dir, 'checkpoint.pt')


def setup_distributed(device_name):
    """torchrun sets RANK/WORLD_SIZE/LOCAL_RANK: DDP with gloo on CPU, nccl on CUDA. -> (rank, world, local, device)."""
    if device_name == 'cuda' and not torch.cuda.is_available():
        raise UsageError('--device cuda: CUDA is not available on this machine')
    world = int(os.environ.get('WORLD_SIZE', '1'))
    rank, local = int(os.environ.get('RANK', '0')), int(os.environ.get('LOCAL_RANK', '0'))
    backend = 'nccl' if device_name == 'cuda' else 'gloo'
    attempt = os.environ.get('TORCHELASTIC_RESTART_COUNT')
    if world > 1 and attempt is not None and os.environ.get('GROUP_WORLD_SIZE') == '1':
        # torchrun's key-value store outlives a restart: the new workers would also find the dead ones' keys
        # (peer addresses, barrier counts) and connect to dead ports or hang (pytorch/pytorch#135712). One key
        # space per attempt; on one node every worker has the same restart count, so all of them agree on it.
        store, _, _ = next(dist.rendezvous('env://'))
        dist.init_process_group(backend, store=dist.PrefixStore(f'attempt{attempt}', store), rank=rank,
                                world_size=world)
    elif world > 1:
        dist.init_process_group(backend)
    if device_name == 'cuda':
        torch.cuda.set_device(local)
        return rank, world, local, torch.device('cuda', local)
    return rank, world, local, torch.device('cpu')


def start_session(args, cfg, ckpt, out_dir, argv, t_start):
    """Check the data, join the processes (torchrun), set the threads, open the log -> Session."""
    official = bool(ckpt and ckpt.get('official'))
    if cfg.dataroot:  # a bad dataroot is reported before anything is written (the tables are read once)
        for split in ('val',) if args.eval_only else ('train', 'val'):
            synthetic_split(cfg, split, official)
    rank, world, local, device = setup_distributed(args.device)
    local_world = int(os.environ.get('LOCAL_WORLD_SIZE', str(world)))
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 1) // local_world))
    torch.set_flush_denormal(True)  # CPU: denormal optimizer moments otherwise slow AdamW's sqrt by ~100x
    if rank == 0:
        try:
            os.makedirs(out_dir, exist_ok=True)
        except OSError as e:
            raise UsageError(f'--out {out_dir} cannot be created ({e.strerror or e})') from None
    log_file = os.path.join(out_dir, 'log.txt')

    def log(msg):
        if rank == 0:
            print(msg, flush=True)
            with open(log_file, 'a') as f:
                f.write(msg + '\n')
    command = ' '.join(['python', 'train.py'] + list(argv)) if world == 1 else \
        ' '.join([f'torchrun --nproc_per_node={world}', 'train.py'] + list(argv))
    return Session(args, cfg, model_config(cfg), out_dir, rank, world, device, log, command, t_start, official)


def end_session(s):
    if s.world > 1:
        dist.barrier()
        dist.destroy_process_group()


def resolve_run(args, cfg, explicit):
    """Reconcile the command line with the checkpoint it continues or evaluates -> (cfg, ckpt or None, out_dir).

    Training writes to OUT (--out, default runs/<preset>-<variant>[-s<seed>]). Without --resume it starts
    fresh and refuses an OUT that holds a checkpoint (unless --overwrite); --resume continues OUT/checkpoint.pt,
    which must exist; --resume=auto continues it if it exists and starts fresh if not, so that one command
    serves the first start and every restart (torchrun --max-restarts, a re-submitted job). --eval-only reads
    --ckpt and writes beside it (or to OUT). A checkpoint that is missing, unreadable or not train.py's is a
    UsageError and stays untouched. A continued run takes its config from the checkpoint: what the command
    line sets must agree with it, bookkeeping aside; --eval-only may change every TrainConfig field, not the model.
    """
    if args.eval_only:
        path = args.ckpt or args.onnx
        out_dir = args.out or os.path.dirname(path) or '.'
    else:
        out_dir = args.out or os.path.join('runs', f'{args.preset}-{variant_name(cfg)}'
                                           + (f'-s{cfg.seed}' if cfg.seed else ''))
        path = os.path.join(out_dir, 'checkpoint.pt')
        if not (args.resume is True or (args.resume == 'auto' and os.path.exists(path))):
            if not args.resume and not args.overwrite and os.path.exists(path):
                raise UsageError(f'{path} exists: pass --resume to continue it, --overwrite to start afresh, '
                                 f'or another --out')
            return cfg, None, out_dir
    ckpt = export.onnx_checkpoint(path) if args.onnx else \
        load_checkpoint(path, {k: v for k, v in explicit.items() if k in MODEL_FIELDS})  # the official file's model
    if ckpt.get('official') and not args.eval_only:
        raise UsageError(f'checkpoint {path} is an official BEVFormer checkpoint: evaluate it with --eval-only --ckpt')
    saved = config_from_checkpoint(ckpt, path)
    if args.preset_given and args.preset != ckpt['config']['preset']:
        raise UsageError(f'checkpoint {path} is of preset {ckpt["config"]["preset"]!r}, not {args.preset!r}')
    args.preset = ckpt['config']['preset']
    for key, value in explicit.items():  # what the command line sets must agree with the run, bookkeeping aside
        if key in BOOKKEEPING or (args.eval_only and key not in MODEL_FIELDS):
            continue
        have = saved.model_overrides.get(key, getattr(bevformer.PRESETS[saved.model], key)) \
            if key in MODEL_FIELDS else getattr(saved, key)
        if have != value:
            raise UsageError(f'checkpoint {path} was trained with {key}={have!r}, not {value!r}')
    cfg = replace(saved, **{k: v for k, v in explicit.items()
                            if k in BOOKKEEPING or (args.eval_only and k in TRAIN_FIELDS)})
    return cfg, ckpt, out_dir


def build_training(s, model, ckpt):
    """The trainer (CLIPBEVFormer around the model), AdamW and the schedule, at the checkpoint's state when one is
    continued -> (trainer, its DDP wrapper or itself, optimizer, scheduler, start step)."""
    cfg, device = s.cfg, s.device
    try:  # an LM GT encoder: a missing package, folder or file is one line naming what to install or pass
        lm_cache = os.path.join(os.path.dirname(os.path.abspath(s.out_dir)), 'gt_lm_cache')  # shared by runs beside
        trainer = CLIPBEVFormer(model, cfg, lm_cache).to(device)
    except (ImportError, ValueError) as e:
        raise UsageError(str(e).splitlines()[0]) from None
    optimizer = make_optimizer(trainer, cfg)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, cfg))
    start = 0
    if ckpt is not None:
        try:
            model.load_state_dict(ckpt['model'])
            mods = trainer.gt_modules()
            if set(mods) != set(ckpt['gt_modules']):
                raise UsageError(f'checkpoint {s.ckpt_path} holds GT modules {sorted(ckpt["gt_modules"])}, '
                                 f'this run builds {sorted(mods)}')
            for k, m in mods.items():
                m.load_state_dict(ckpt['gt_modules'][k])
            optimizer.load_state_dict(ckpt['optimizer'])
            scheduler.load_state_dict(ckpt['scheduler'])
        except (RuntimeError, KeyError, ValueError) as e:
            raise UsageError(f'checkpoint {s.ckpt_path} does not fit this run ({str(e).splitlines()[0][:200]})') \
                from None
        start = int(ckpt['step'])
    if s.world > 1:  # every rank read the checkpoint before the process group formed, so before any new write:
        starts = [None] * s.world  # the same file; checked, since a silent mismatch would train on diverged weights
        dist.all_gather_object(starts, start if ckpt is not None else None)
        if len(set(starts)) > 1:
            raise UsageError(f'the processes started from different states of {s.ckpt_path} (steps {starts})')
    torch.manual_seed(cfg.seed * 1000 + 1 + s.rank)   # dropout stream, the same for every variant
    if ckpt is not None and len(ckpt['rng']) == s.world:
        set_rng_state(ckpt['rng'][s.rank], device)
    ddp = trainer if s.world == 1 else nn.parallel.DistributedDataParallel(
        trainer, device_ids=[device.index] if device.type == 'cuda' else None)
    return trainer, ddp, optimizer, scheduler, start


def training_gt_texts(ds):
    """(labels, boxes, scene descriptions) of every sample's training GT, read with ds.meta (no rendering)."""
    for i in range(len(ds)):
        s = ds.meta(i)
        boxes, labels = training_gt(s, 'cpu')
        yield labels, boxes, [s.get('scene_description', '')] * len(labels)


def precompute_lm_features(encoder, ds, master, world, log):
    """The frozen LM's pooled features of every training GT sentence, once (Eq. 2 with an LM): rank 0 reads the
    train split's GT (training_gt_texts) and fills + saves the cache, the other ranks then load it; a training
    step then only runs the trained projection."""
    if master:
        try:
            n, sec = encoder.precompute(training_gt_texts(ds), total=len(ds))
        except ValueError as e:  # e.g. the scene format on samples without a scene description
            raise UsageError(f'GT encoder {encoder.cache.key}: {e}') from None
        log(f'GT encoder {encoder.cache.key}: {n} GT sentences of the train split, {len(encoder.cache.mem)} distinct, '
            f'features ready in {sec:.1f} s ({encoder.backend.truncated} cut at {encoder.backend.max_length} tokens) '
            f'-> {encoder.cache.path}')
    if world > 1:
        dist.barrier()
        encoder.cache.load()


def log_start(s, trainer, train_ds, ckpt, start):
    """The run's header lines (command, configs, sizes, data) and where it starts; stale temp files removed."""
    cfg, log = s.cfg, s.log
    log(f'{s.command}\nconfig: {json.dumps(asdict(cfg))}\nmodel: {json.dumps(asdict(s.mcfg))}')
    log(f'{variant_name(cfg)} | inference parameters {sum(p.numel() for p in trainer.model.parameters()):,} | '
        f'training-only parameters {sum(p.numel() for m in trainer.gt_modules().values() for p in m.parameters()):,}'
        f' | {len(train_ds)} train samples | {s.world} process(es) x batch {cfg.batch_size} | device {s.device}')
    if cfg.dataroot:
        log(f'train data: {train_ds.describe()}')
    if cfg.steps > cfg.schedule_steps:
        log(f'note: steps {cfg.steps} > schedule_steps {cfg.schedule_steps}: the lr stays at its final value after that')
    attempt = int(os.environ.get('TORCHELASTIC_RESTART_COUNT', '0'))  # set by torchrun: 0, then 1, 2, ... per restart
    restarted = f' (torchrun restart {attempt})' if attempt else ''
    if ckpt is not None:
        log(f'resumed from {s.ckpt_path} at step {start}{restarted}')
    elif s.args.resume == 'auto':
        log(f'--resume=auto: no checkpoint at {s.ckpt_path}, starting fresh{restarted}')
    if s.master:  # a writer killed mid-write leaves its temp file behind (the file itself is whole: os.replace)
        for tmp in glob.glob(os.path.join(glob.escape(s.out_dir), '.tmp-*')):
            os.remove(tmp)
            log(f'removed {tmp}: a write cut off by a kill')
        keep_losses(os.path.join(s.out_dir, 'losses.jsonl'), start)


def summary_dict(s, steps, median_step, inference_params, metrics, moving):
    """summary.json: the run's figures, its command, the configuration it resolved to and the commit it ran at."""
    return {'steps': steps, 'wall_seconds': time.time() - s.t_start, 'median_step_seconds': median_step,
            'peak_rss_mb': peak_rss_mb(), 'inference_parameters': inference_params, 'nd_score': metrics['nd_score'],
            'mean_ap': metrics['mean_ap'], 'tp_errors': metrics['tp_errors'], 'label_aps': metrics['label_aps'],
            'moving_car': moving, 'command': s.command,
            'config': {'train': asdict(s.cfg), 'model': asdict(s.mcfg)}, 'commit': source_commit()}


def evaluate_only(s, ckpt, model):
    """--eval-only: the checkpoint's weights (or the ONNX graph) on the val split -> OUT/summary_eval*.json."""
    args, cfg = s.args, s.cfg
    params = sum(p.numel() for p in model.parameters())
    if args.onnx:
        model, params = export.OnnxInference(args.onnx, s.mcfg, cfg.threads, s.official), ckpt['inference_parameters']
    else:
        missing = model.load_state_dict(ckpt['model'], strict=False)
        if missing.missing_keys or missing.unexpected_keys:
            raise UsageError(f'checkpoint {args.ckpt} does not fit the {cfg.model} model (missing '
                             f'{len(missing.missing_keys)}, unexpected {len(missing.unexpected_keys)} keys)')
    s.log(f'eval-only: {args.ckpt or args.onnx} (step {ckpt["step"]}, {variant_name(cfg)}), '
          f'mask-camera {args.mask_camera}')
    if s.master:
        metrics, moving = run_eval(s, model)
        write_json(os.path.join(s.out_dir, f'summary_eval{mask_tag(args.mask_camera)}.json'),
                   summary_dict(s, ckpt['step'], None, params, metrics, moving))
    end_session(s)
    return 0


def finish(s, model, step, step_times, train_seconds):
    """Rank 0: evaluate the val split, write summary.json and the run's figures (viz.py, a process of its own)."""
    if not s.master:
        return
    args = s.args
    metrics, moving = run_eval(s, model)
    summary = summary_dict(s, step, float(np.median(step_times)) if step_times else None,
                           sum(p.numel() for p in model.parameters()), metrics, moving)
    summary['train_seconds'] = train_seconds
    write_json(os.path.join(s.out_dir, 'summary.json' if args.mask_camera == 'none'
                            else f'summary{mask_tag(args.mask_camera)}.json'), summary)
    if not args.no_viz:  # seconds: the loss curves and the figures of a few fixed val samples
        viz = subprocess.run([sys.executable, os.path.join(os.path.dirname(os.path.abspath(__file__)), 'viz.py'),
                              '--ckpt', s.ckpt_path, '--run-figures', f'--threads={torch.get_num_threads()}',
                              '--device', args.device], capture_output=True, text=True)
        lines = (viz.stdout.strip() or viz.stderr.strip() or 'no output').splitlines()
        s.log(lines[-1] if viz.returncode == 0 else
              f'viz: failed ({lines[-1][:200]}); the checkpoint and metrics are written')
    s.log(f'done in {time.time() - s.t_start:.0f} s: NDS {metrics["nd_score"]:.4f} mAP {metrics["mean_ap"]:.4f} '
          f'-> {s.out_dir}')


#### Command line ####


def nonneg_int(text):
    v = int(text)
    if v < 0:
        raise ValueError
    return v


nonneg_int.__name__ = 'non-negative integer'


def camera_arg(text):
    if text in ('none', 'random'):
        return text
    if text in scenes.CAMERA_NAMES:
        return str(scenes.CAMERA_NAMES.index(text))
    if text.isdigit() and int(text) < 6:
        return text
    raise ValueError


camera_arg.__name__ = "camera ('none', 'random', 0-5 or a camera name)"


def build_parser():
    p = Parser(prog='train.py', description='Train and evaluate CLIP-BEVFormer on synthetic nuScenes-shaped scenes.',
               epilog='Any TrainConfig or BEVFormerConfig field can be set with --key=value (type-checked).')
    # * What to run
    p.add_argument('--tiny', action='store_true', help='the CPU preset (= --preset tiny), ≈ 5 min on 2 cores')
    p.add_argument('--smoke', action='store_true', help='tiny shapes, a few steps: seconds (= --preset smoke)')
    p.add_argument('--preset', choices=sorted(TRAIN_PRESETS), help='train preset (default tiny)')
    p.add_argument('--steps', type=nonneg_int, help='train until this step (the lr schedule is the preset\'s)')
    p.add_argument('--seed', type=nonneg_int, help='seed of the initialization, data order and dropout')
    p.add_argument('--out', help='output directory (default runs/<preset>-<variant>[-s<seed>])')
    p.add_argument('--dataroot', help="a nuScenes dataroot: train on the version's train split, evaluate on val")
    p.add_argument('--version', dest='nusc_version', help='the dataroot version (default v1.0-mini; or v1.0-trainval)')
    # * GT flow (CLIP-BEVFormer, training only); default: BEVFormer + GT-BEV + GT-QI
    p.add_argument('--baseline', action='store_true',
                   help="exactly BEVFormer: its parameters and Eq. (1)'s loss on every decoder layer, no GT flow")
    p.add_argument('--no-gt-bev', action='store_true', help='switch GT-BEV off (its loss weight to 0)')
    p.add_argument('--no-gt-qi', action='store_true', help='switch GT-QI off (its loss weight to 0)')
    # * Checkpoints and evaluation
    p.add_argument('--resume', nargs='?', const=True, default=False, choices=['auto'],
                   help='continue from OUT/checkpoint.pt; --resume=auto: continue it if it exists, else start fresh '
                        '(one command for the first start and every restart, e.g. torchrun --max-restarts)')
    p.add_argument('--overwrite', action='store_true', help='start afresh even if OUT/checkpoint.pt exists')
    p.add_argument('--eval-only', action='store_true', help='only evaluate the checkpoint given by --ckpt')
    p.add_argument('--ckpt', help='checkpoint to evaluate with --eval-only')
    p.add_argument('--onnx', help='with --eval-only: evaluate a graph of export.py in onnxruntime instead')
    p.add_argument('--mask-camera', type=camera_arg, default='none',
                   help="blank one camera at inference: none, random, or 0-5 / a camera name (paper Table 3)")
    p.add_argument('--device', choices=('cpu', 'cuda'), default='cpu', help='cpu or cuda')
    p.add_argument('--no-viz', action='store_true',
                   help='do not write OUT/viz/ (loss curves and pictures of fixed val samples, viz.py)')
    return p


def parse_args(argv):
    """-> (args, cfg, explicit): explicit = the TrainConfig fields the command line set."""
    args, rest = build_parser().parse_known_args(argv)
    for token in rest:
        if not (token.startswith('--') and '=' in token):
            raise UsageError(f'unrecognized argument {token!r}')
    presets = [n for n, on in (('tiny', args.tiny), ('smoke', args.smoke)) if on] + ([args.preset] if args.preset else [])
    if len(set(presets)) > 1:
        raise UsageError(f'choose one preset, got {", ".join(sorted(set(presets)))}')
    args.preset_given = bool(presets)
    args.preset = presets[0] if presets else 'tiny'
    if args.baseline and (args.no_gt_bev or args.no_gt_qi):
        raise UsageError('--baseline already switches the GT flow off; do not combine it with --no-gt-*')
    if args.eval_only != bool(args.ckpt or args.onnx) or (args.ckpt and args.onnx):
        raise UsageError('--eval-only goes with one of --ckpt and --onnx')
    if args.resume and (args.eval_only or args.overwrite):
        raise UsageError('--resume cannot be combined with --eval-only or --overwrite')
    values = asdict(TRAIN_PRESETS[args.preset])
    overrides = values.pop('model_overrides')
    explicit = {k: v for k, v in (('steps', args.steps), ('seed', args.seed), ('dataroot', args.dataroot),
                                  ('nusc_version', args.nusc_version)) if v is not None}
    if args.baseline or args.no_gt_bev:
        explicit['gt_bev_weight'] = 0.0
    if args.baseline or args.no_gt_qi:
        explicit['gt_qi_weight'] = 0.0
    values.update(explicit)
    for token in rest:
        key, value = parse_override(token, values, overrides)
        explicit[key] = value
    try:  # steps > schedule_steps is allowed: the lr then stays flat (logged)
        cfg = TrainConfig(**values, model_overrides=overrides)
        model_config(cfg)
    except (ValueError, TypeError) as e:
        raise UsageError(str(e)) from None
    return args, cfg, explicit


def run(argv):
    t_start = time.time()
    args, cfg, explicit = parse_args(argv)
    cfg, ckpt, out_dir = resolve_run(args, cfg, explicit)
    s = start_session(args, cfg, ckpt, out_dir, argv, t_start)
    torch.manual_seed(cfg.seed)           # same seed -> same BEVFormer init for every variant
    model = build_model(cfg, s.official).to(s.device)
    if args.eval_only:
        return evaluate_only(s, ckpt, model)
    trainer, ddp, optimizer, scheduler, start = build_training(s, model, ckpt)
    train_ds = synthetic_split(cfg, 'train')
    if trainer.gt_bev is not None and isinstance(trainer.gt_bev.encoder, LMGTEncoder):
        trainer.gt_bev.encoder.backend.to(s.device)  # the frozen LM is no submodule: trainer.to() leaves it
        precompute_lm_features(trainer.gt_bev.encoder, train_ds, s.master, s.world, s.log)
    log_start(s, trainer, train_ds, ckpt, start)
    done = train_loop(s, trainer, ddp, optimizer, scheduler, start, train_ds)
    if done is None:
        return 1
    finish(s, model, *done, time.time() - t_start)
    end_session(s)
    return 0


def main(argv=None):
    try:
        return run(sys.argv[1:] if argv is None else argv)
    except UsageError as e:
        print(f'train.py: error: {e}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
