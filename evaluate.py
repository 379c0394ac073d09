"""Test-time inference and its evaluation: BEVFormer run over a split as the official test path runs it.

    VideoInference(model)(img, lidar2img, can_bus, scene_tokens) -> (dets, bev)  BF forward_test, video_test_mode
    infer_video(model, ds, indices, device)  -> (i, sample, dets, bev) per sample, the history carried
    evaluate_split(model, ds, device)        -> (results, GT, metrics): the official results JSON, nuscenes_metrics
    velocity_by_class(metrics, gt, results)  -> beyond the devkit: how fast matched moving objects are predicted

train.py evaluates every run with evaluate_split; viz.py draws infer_video's predictions; export.OnnxInference is a
VideoInference with an ONNX graph for the model.

Shape legend (bevformer.py's): B batch, N cameras, (H, W) the padded image size, Q BEV queries, C width.
"""
import collections
import math
import time

import numpy as np
import torch
import torch.nn as nn

import nuscenes_data
import nuscenes_metrics
import scenes
from bevformer import can_bus_deltas
from nuscenes_metrics import CLASS_NAMES, NAN_ERRORS, STATIC_SPEED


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


def masked_camera(mask_camera, seed, index):
    """The camera blanked for sample `index` (paper Table 3), or None: mask_camera 'none' -> None; 'random' -> one
    of the six drawn uniformly from (seed, index) (the same seed: the same cameras, whatever the order of
    evaluation); a camera index 0-5 -> that camera."""
    if mask_camera == 'none':
        return None
    if mask_camera == 'random':
        return int(np.random.default_rng([seed, index]).integers(6))
    return int(mask_camera)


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
        k = masked_camera(mask_camera, seed, i)
        if k is not None:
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


#### Diagnostics beyond the devkit: do moving objects get their speed? ####

MOVING_SPEED = 1.0  # m/s: a GT at least this fast counts as moving; one at most STATIC_SPEED as static


def _gt_boxes(entry):
    return entry['boxes'] if isinstance(entry, dict) else entry


def centre_matches(gt_boxes, dets, dist=2.0):
    """The devkit's greedy rule at one threshold, for one sample and class: the predictions `dets` in descending
    score each take the nearest GT of `gt_boxes` not yet taken within `dist` m (centre distance in x, y) ->
    [(index in dets, index in gt_boxes)] (official box dicts)."""
    if not gt_boxes:
        return []
    g_xy = np.array([b['translation'][:2] for b in gt_boxes], np.float64)
    taken = np.zeros(len(gt_boxes), bool)
    pairs = []
    for i in sorted(range(len(dets)), key=lambda i: -dets[i]['detection_score']):
        gap = np.hypot(*(g_xy - np.asarray(dets[i]['translation'][:2])).T)
        gap[taken] = np.inf
        k = int(np.argmin(gap))
        if gap[k] < dist:
            taken[k] = True
            pairs.append((i, k))
    return pairs


def moving_speed(gt, results, name='car', moving=MOVING_SPEED, dist=2.0):
    """How fast the detector thinks matched moving objects go.

    gt: {token: {'boxes': [...]}} (or {token: [...]}), results: {token: [...]} (or {'results': ...}), both in the
    official box dicts. Per sample, predictions of class `name` take GT of that class by centre_matches (the
    devkit's greedy rule at its 2 m TP threshold). Over the matched GT with speed >= `moving` m/s -> dict(n,
    gt_speed, pred_speed: medians in m/s, ratio: median |v_pred| / |v_gt|, aligned: share with a positive cosine
    between v_pred and v_gt); NaN if n = 0;
    over the matched GT with speed <= STATIC_SPEED: static_n, static_speed (the median predicted speed), and
    static_moving (the share predicted faster than STATIC_SPEED, i.e. given a moving attribute); and of the
    moving ones, stopped (the share predicted at most STATIC_SPEED) and passed_ratio
    (the median ratio over the others).
    """
    results = results.get('results', results) if isinstance(results, dict) else results
    ratios, gts, preds, cosines, still = [], [], [], [], []
    for token, entry in gt.items():
        boxes = [b for b in _gt_boxes(entry) if b['detection_name'] == name]
        dets = [d for d in results.get(token, []) if d['detection_name'] == name]
        for i, k in centre_matches(boxes, dets, dist):
            g_v = np.asarray(boxes[k]['velocity'][:2], np.float64)
            speed = float(np.hypot(*g_v))
            v = np.asarray(dets[i]['velocity'][:2], np.float64)
            if speed <= STATIC_SPEED:
                still.append(float(np.hypot(*v)))
            if not speed >= moving:  # NaN velocity (annotated once) is neither
                continue
            gts.append(speed)
            preds.append(float(np.hypot(*v)))
            ratios.append(preds[-1] / speed)
            cosines.append(float(v @ g_v) / (speed * max(preds[-1], 1e-12)))
    out = dict(name=name, moving=moving, n=len(ratios), static_n=len(still),
               static_speed=float(np.median(still)) if still else math.nan,
               static_moving=float(np.mean(np.array(still) > STATIC_SPEED)) if still else math.nan)
    if not ratios:
        return dict(out, gt_speed=math.nan, pred_speed=math.nan, ratio=math.nan, aligned=math.nan, stopped=math.nan,
                    passed_ratio=math.nan)
    passed = [r for r, p in zip(ratios, preds) if p > STATIC_SPEED]
    return dict(out, gt_speed=float(np.median(gts)), pred_speed=float(np.median(preds)),
                ratio=float(np.median(ratios)), aligned=float(np.mean(np.array(cosines) > 0)),
                stopped=1.0 - len(passed) / len(ratios), passed_ratio=float(np.median(passed)) if passed else math.nan)


def velocity_by_class(metrics, gt, results):
    """Where mAVE comes from: {class: dict(ave=the devkit's AVE of the class, **moving_speed(gt, results, class))}
    for the classes that have a velocity error (all but barrier and traffic_cone)."""
    return {c: dict(ave=metrics['label_tp_errors'][c]['vel_err'], **moving_speed(gt, results, c))
            for c in CLASS_NAMES if 'vel_err' not in NAN_ERRORS.get(c, ())}


def format_velocity_by_class(rows):
    """velocity_by_class as a table: AVE, then the matched moving GT (n, median GT speed, median ratio, share
    predicted static) and the matched static GT (n, share predicted moving)."""
    lines = [f'{"velocity by class":21s} {"AVE":>5s} | {"moving n":>8s} {"GT m/s":>6s} {"ratio":>5s} {"static":>6s} '
             f'| {"static n":>8s} {"moving":>6s}']
    for c, r in rows.items():
        lines.append(f'{c:21s} {r["ave"]:5.2f} | {r["n"]:8d} {r["gt_speed"]:6.2f} {r["ratio"]:5.2f} '
                     f'{r["stopped"]:6.2f} | {r["static_n"]:8d} {r["static_moving"]:6.2f}')
    return '\n'.join(lines)


def format_moving_speed(r):
    return (f'moving {r["name"]} (matched, >= {r["moving"]:g} m/s): n {r["n"]}, median speed GT {r["gt_speed"]:.2f} '
            f'm/s, predicted {r["pred_speed"]:.2f} m/s, median ratio {r["ratio"]:.3f}, direction right '
            f'{r["aligned"]:.3f}, {r["stopped"]:.3f} predicted static, the rest at {r["passed_ratio"]:.3f}; static '
            f'(<= {STATIC_SPEED:g} m/s): n {r["static_n"]}, predicted {r["static_speed"]:.2f} m/s, '
            f'{r["static_moving"]:.3f} of them moving')
