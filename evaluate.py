"""Test-time inference and its evaluation: BEVFormer run over a split as the official test path runs it.

    VideoInference(model)(img, lidar2img, can_bus, scene_tokens) -> (dets, bev)  BF forward_test, video_test_mode
    infer_video(model, ds, indices, device)  -> (i, sample, dets, bev) per sample, the history carried
    evaluate_split(model, ds, device)        -> (results, GT, metrics): the official results JSON, nuscenes_metrics

train.py evaluates every run with evaluate_split; viz.py draws infer_video's predictions; export.OnnxInference is a
VideoInference with an ONNX graph for the model.

Shape legend (bevformer.py's): B batch, N cameras, (H, W) the padded image size, Q BEV queries, C width.
"""
import collections
import time

import numpy as np
import torch
import torch.nn as nn

import nuscenes_data
import nuscenes_metrics
import scenes
from bevformer import can_bus_deltas


class VideoInference:
    """Test-time temporal inference (BF BEVFormer.forward_test, video_test_mode=True), per sample of a batch:
    each call (img (B, N, 3, H, W), lidar2img (B, N, 4, 4), can_bus (B, 18) absolute, scene_tokens) -> (list of
    B result dicts, bev (B, Q, C)). A call's history is the call cfg.history_gap back: its BEV and can_bus
    (deltas: the model's history_deltas), or none where the scene token differs. `frame` runs the model on the
    delta form (eval mode, no grad); export.OnnxInference runs a graph there."""

    def __init__(self, model, cfg=None, deltas=None):
        self.model, self.cfg = model, cfg or model.cfg
        self.deltas = deltas or (can_bus_deltas if model is None else model.history_deltas)
        self.held = collections.deque(maxlen=self.cfg.history_gap)  # (bev, can_bus, tokens) of the last k calls

    def __call__(self, img, lidar2img, can_bus, scene_tokens):
        scene_tokens = list(scene_tokens)
        B = img.shape[0]
        if len(scene_tokens) != B:
            raise ValueError(f'scene_tokens must have one token per sample ({B}), got {len(scene_tokens)}')
        can_bus = can_bus.to(img.device)
        if len(self.held) < self.held.maxlen or self.held[0][0].shape[0] != B:
            prev_bev, prev_cb, exists = None, can_bus, torch.zeros(B, dtype=torch.bool, device=img.device)
        else:
            prev_bev, prev_cb, prev_tokens = self.held[0]
            exists = torch.tensor([a == b for a, b in zip(scene_tokens, prev_tokens)], device=img.device)
        deltas = self.deltas(can_bus, prev_cb, exists)
        dets, bev = self.frame(img, lidar2img, deltas.to(img.dtype), prev_bev, exists)  # no history: its own rule
        self.held.append((bev, can_bus, scene_tokens))
        return dets, bev

    @torch.no_grad()
    def frame(self, img, lidar2img, can_bus, prev_bev, exists):
        """One frame -> (list of B result dicts, bev (B, Q, C)); prev_bev None when no call is held."""
        was_training = self.model.training
        self.model.eval()
        try:
            out = self.model(img, lidar2img, can_bus, prev_bev, exists)
        finally:
            self.model.train(was_training)
        return self.model.get_bboxes(out['cls_logits'], out['box_code']), out['bev']


META = {'use_camera': True, 'use_lidar': False, 'use_radar': False, 'use_map': False, 'use_external': False}


@torch.no_grad()
def infer_video(model, ds, indices, device, mask_camera='none', seed=0):
    """Test-time inference over samples `indices` of ds in the given order, the previous BEV carried through
    each scene (BF forward_test, video_test_mode): yields (i, sample, det dict of tensors, bev (1, Q, C)).

    model: a BEVFormer, or a VideoInference (export.OnnxInference: an exported graph). Start each scene at its
    first frame for the history to be the one evaluation sees (VideoInference resets at a scene change).
    mask_camera: 'none', 'random' (one camera per sample, drawn from (seed, index)) or a camera index 0-5: that
    camera's image is blanked (zero after normalization, the mean colour), the paper's Table 3 protocol.
    """
    infer = model if isinstance(model, VideoInference) else VideoInference(model)
    for i in indices:
        s = ds[i]
        img = torch.as_tensor(s['img'])[None].to(device)                                        # (1, N, 3, H, W)
        if mask_camera != 'none':
            k = int(np.random.default_rng([seed, i]).integers(6)) if mask_camera == 'random' else int(mask_camera)
            img[:, k] = 0
        l2i = torch.as_tensor(s['lidar2img'], dtype=torch.float32)[None].to(device)
        dets, bev = infer(img, l2i, torch.as_tensor(s['can_bus'], dtype=torch.float64)[None], [s['scene_token']])
        yield i, s, dets[0], bev


def evaluate_split(model, ds, device, mask_camera='none', seed=0, log=print):
    """Run the val split in order through infer_video (model: as there) -> (results dict in the official format,
    GT dict, metrics dict). mask_camera and seed as in infer_video."""
    if isinstance(model, nn.Module):
        model.eval()
    results, t0 = {}, time.time()
    for i, s, det, _ in infer_video(model, ds, range(len(ds)), device, mask_camera, seed):
        results[s['sample_token']] = nuscenes_metrics.result_boxes(
            s['sample_token'], det['boxes'].double().cpu().numpy(), det['scores'].cpu().numpy(),
            det['labels'].cpu().numpy(), np.asarray(s['lidar2ego']), np.asarray(s['ego2global']))
        if (i + 1) % 50 == 0 or i + 1 == len(ds):
            log(f'eval {i + 1}/{len(ds)} samples ({(i + 1) / (time.time() - t0):.1f} samples/s)')
    results = {'meta': dict(META), 'results': results}
    if isinstance(ds, nuscenes_data.NuScenesDataset):  # GT from the tables; racked cycles out of both (devkit)
        results, gt = ds.drop_racked(results), ds.gt_json()
    else:
        gt = scenes.gt_json(ds)
    return results, gt, nuscenes_metrics.evaluate(gt, results)
