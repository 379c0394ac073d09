"""nuScenes detection metrics, re-implemented (not the official evaluation server).

Re-implements nuscenes-devkit 1.2.0 `DetectionEval` with the `detection_cvpr_2019` config, numpy only:
mAP, per-class AP at 0.5/1/2/4 m, the TP errors ATE/ASE/AOE/AVE/AAE, TP scores and NDS, with the devkit's
rules (DESIGN.md N1-N17): score ties processed later-in-file first, greedy nearest-GT matching with
strict thresholds, the 101-point recall grid of np.linspace with no precision envelope, TP errors as the
NaN-aware running mean interpolated in confidence, the cone/barrier NaNs, and classes without GT or
matches counted as AP 0 / error 1. It also holds the constants and the frame conversions (lidar-frame boxes
<-> global-frame result/GT dicts) that scenes.py and train.py use.

    python nuscenes_metrics.py RESULTS.json --gt GT.json [--no-filter] [--out METRICS.json]
    evaluate(gt, results, filter=True) -> dict in the devkit's metrics_summary.json layout

GT JSON (this project's format; global frame):
    {sample_token: {"ego_translation": [x, y, z],          -- the sample's ego (rear-axle) position
                    "boxes": [{"translation": [x, y, z],  -- box geometric centre (m)
                               "size": [w, l, h],         -- m, all > 0
                               "rotation": [w, x, y, z],  -- quaternion of any scale and sign (0: yaw 0)
                               "velocity": [vx, vy],      -- m/s; NaN allowed (then not scored)
                               "detection_name": str,     -- one of CLASS_NAMES
                               "attribute_name": str,     -- one of CLASS_ATTRIBUTES[name], or '' (none)
                               "num_pts": int}, ...]}}    -- optional; missing = unknown (kept), 0 = dropped
Results JSON: the official format {"meta": {...}, "results": {sample_token: [box, ...]}} (DESIGN.md N17): each
box has the GT box fields, plus "sample_token" (must equal its key) and "detection_score" (finite, >= 0;
above 1 is accepted, as by the devkit; a num_pts, if present, is filtered on as the devkit does). At most
500 boxes per sample; a GT sample absent from "results" has no predictions; a "results" sample absent
from the GT is an error.

Filtering (filter=True, the default; the devkit's add_center_dist + filter_eval_boxes): GT and predictions
are kept iff their 2D distance from the sample's ego_translation is < CLASS_RANGE[name] (strict), and boxes
with num_pts == 0 are dropped. There is no bike-rack step (no map). filter=False / --no-filter keeps all.

Project decisions, where the devkit crashes or this module is stricter (DESIGN.md J, K, L):
- an empty GT or prediction set evaluates (the devkit raises in filter_eval_boxes): classes get AP 0 and
  TP error 1, so an empty submission scores mAP 0 and NDS 0;
- bad input raises ValueError naming the source, the sample, the box and the field (CLI: one line on stderr,
  exit 2): missing keys, wrong types, unknown names, an attribute that does not belong to the class (for
  predictions too, which the devkit accepts and scores as wrong), non-finite or non-positive sizes,
  non-finite translation/rotation/score, infinite velocity, a negative score, > 500 boxes in a sample,
  a results sample not in the GT and a box whose sample_token differs from its key;
- eval_time is the wall time of the whole evaluate() call (validation included).
Exact-boundary distances (a centre distance within a relative 1e-14 of a threshold, or two candidate GT
that near each other) are recomputed with np.linalg.norm as the devkit's center_distance does, unless
their computation is exact: its BLAS dot (fused multiply-add on current CPUs) then decides them exactly
as in the devkit on the same machine.

Shape legend: N boxes, P predictions, G GT boxes, K candidate (prediction, GT) pairs. Boxes in the
LIDAR_TOP frame are (N, 9) = (cx, cy, cz, w, l, h, yaw, vx, vy): cz the geometric centre, (w, l, h) in the
devkit order with l along the heading, yaw of the length axis from lidar +x, counter-clockwise, (vx, vy)
the absolute velocity in lidar axes. Quaternions are (w, x, y, z) Hamilton quaternions. Transforms are
4x4 homogeneous matrices named A2B (maps A to B).
"""
import itertools
import json
import math
import os
import sys
import time

import numpy as np

from utils import Parser, write_atomic  # write_atomic is re-exported here for code that imports it from this module


#### Constants (nuscenes-devkit 1.2.0, detection_cvpr_2019) ####

# Label index order of BEVFormer / mmdet3d (the project's class order).
CLASS_NAMES = ('car', 'truck', 'construction_vehicle', 'bus', 'trailer',
               'barrier', 'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone')
# class_range of detection_cvpr_2019, in its key order (the devkit's evaluation and output order).
CLASS_RANGE = {'car': 50.0, 'truck': 50.0, 'bus': 50.0, 'trailer': 50.0, 'construction_vehicle': 50.0,
               'pedestrian': 40.0, 'motorcycle': 40.0, 'bicycle': 40.0, 'traffic_cone': 30.0, 'barrier': 30.0}
ATTRIBUTE_NAMES = ('pedestrian.moving', 'pedestrian.sitting_lying_down', 'pedestrian.standing',
                   'cycle.with_rider', 'cycle.without_rider', 'vehicle.moving', 'vehicle.parked',
                   'vehicle.stopped')
VEHICLES = ('car', 'truck', 'bus', 'trailer', 'construction_vehicle')
CYCLES = ('motorcycle', 'bicycle')
# Attributes a GT box of each class may carry ('' = none).
CLASS_ATTRIBUTES = {
    **{c: ('vehicle.moving', 'vehicle.parked', 'vehicle.stopped') for c in VEHICLES},
    **{c: ('cycle.with_rider', 'cycle.without_rider') for c in CYCLES},
    'pedestrian': ('pedestrian.moving', 'pedestrian.standing', 'pedestrian.sitting_lying_down'),
    'barrier': (), 'traffic_cone': (),
}
# Long-tail classes (the rare ones of the paper's Table 2, each <= 1.7 % of the instances).
LONG_TAIL = ('construction_vehicle', 'bus', 'motorcycle', 'bicycle', 'trailer')


#### Quaternions and transforms ####


def quat_multiply(a, b):
    """Hamilton product a ⊗ b of (..., 4) quaternions (w, x, y, z)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_to_matrix(q):
    """(..., 4) quaternions (normalized first) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(R):
    """(3, 3) rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def yaw_to_quat(yaw):
    """(...,) yaw about +z -> (..., 4) quaternions (cos yaw/2, 0, 0, sin yaw/2)."""
    yaw = np.asarray(yaw, np.float64)
    zero = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zero, zero, np.sin(yaw / 2)], -1)


def quaternion_yaw(q):
    """(..., 4) quaternions -> (...,) yaw of R(q)·(1, 0, 0) from +x, CCW (devkit quaternion_yaw).

    atan2(2(wz + xy), w² + x² − y² − z²): independent of the scale and sign of q; 0 for q = 0.
    """
    q = np.asarray(q, np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * z + x * y), w * w + x * x - y * y - z * z)


def transform_matrix(translation, rotation):
    """translation (3,) + quaternion (4,) -> the 4x4 transform [R t; 0 1]."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(rotation)
    T[:3, 3] = np.asarray(translation, np.float64)
    return T


#### Lidar-frame boxes <-> global-frame boxes (DESIGN.md: Boxes and the box code; devkit Box.rotate/translate) ####


def boxes_to_global(boxes, lidar2ego, ego2global):
    """Lidar-frame boxes (N, 9) -> dict of global-frame arrays.

    translation (N, 3) = T_l2g·c; size (N, 3) = (w, l, h); rotation (N, 4) = q(R_e2g·R_l2e) ⊗ q_yaw;
    velocity (N, 2) = first two components of R_l2g·(vx, vy, 0).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 9)
    l2g = np.asarray(ego2global, np.float64) @ np.asarray(lidar2ego, np.float64)
    R = l2g[:3, :3]
    vel3 = np.concatenate([boxes[:, 7:9], np.zeros((len(boxes), 1))], 1)
    return {
        'translation': boxes[:, :3] @ R.T + l2g[:3, 3],
        'size': boxes[:, 3:6].copy(),
        'rotation': quat_multiply(matrix_to_quat(R)[None], yaw_to_quat(boxes[:, 6])),
        'velocity': (vel3 @ R.T)[:, :2],
    }


def boxes_from_global(translation, size, rotation, velocity, lidar2ego, ego2global):
    """Global-frame boxes (the inverse of boxes_to_global) -> lidar-frame boxes (N, 9).

    yaw = quaternion_yaw(q_l2g⁻¹ ⊗ q); velocity = xy of R_l2g⁻¹·(vx, vy, 0). Exact inverse for boxes
    exported by boxes_to_global, except the velocity's vertical component, which export drops.
    """
    t = np.asarray(translation, np.float64).reshape(-1, 3)
    q = np.asarray(rotation, np.float64).reshape(-1, 4)
    v = np.asarray(velocity, np.float64).reshape(-1, 2)
    l2g = np.asarray(ego2global, np.float64) @ np.asarray(lidar2ego, np.float64)
    R = l2g[:3, :3]
    q_g2l = matrix_to_quat(R) * np.array([1.0, -1.0, -1.0, -1.0])
    vel3 = np.concatenate([v, np.zeros((len(v), 1))], 1)
    out = np.zeros((len(t), 9))
    out[:, :3] = (t - l2g[:3, 3]) @ R
    out[:, 3:6] = np.asarray(size, np.float64).reshape(-1, 3)
    out[:, 6] = quaternion_yaw(quat_multiply(q_g2l[None], q))
    out[:, 7:9] = (vel3 @ R)[:, :2]
    return out


STATIC_SPEED = 0.2  # m/s: at most this fast is not moving (the attribute rule below; scenes.py's attributes)


def default_attribute(name, velocity):
    """The attribute of a prediction from its class and velocity (mmdet3d NuScenesDataset rule).

    Speed = |(vx, vy)| > 0.2 m/s (strict) means moving.
    """
    moving = math.hypot(float(velocity[0]), float(velocity[1])) > STATIC_SPEED
    if name in ('car', 'truck', 'trailer', 'construction_vehicle'):
        return 'vehicle.moving' if moving else 'vehicle.parked'
    if name == 'bus':
        return 'vehicle.moving' if moving else 'vehicle.stopped'
    if name == 'pedestrian':
        return 'pedestrian.moving' if moving else 'pedestrian.standing'
    if name in CYCLES:
        return 'cycle.with_rider' if moving else 'cycle.without_rider'
    return ''


def _box_dicts(boxes, lidar2ego, ego2global):
    g = boxes_to_global(boxes, lidar2ego, ego2global)
    return [{'translation': g['translation'][i].tolist(), 'size': g['size'][i].tolist(),
             'rotation': g['rotation'][i].tolist(), 'velocity': g['velocity'][i].tolist()}
            for i in range(len(g['size']))]


def result_boxes(sample_token, boxes, scores, labels, lidar2ego, ego2global, attributes=None):
    """One sample's predictions -> the official results list (global frame).

    boxes (N, 9) lidar frame; scores (N,) in [0, 1]; labels (N,) indices into CLASS_NAMES;
    attributes: N names, or None for the default attribute rule on the exported velocity.
    """
    out = []
    for i, d in enumerate(_box_dicts(boxes, lidar2ego, ego2global)):
        name = CLASS_NAMES[int(labels[i])]
        attr = attributes[i] if attributes is not None else default_attribute(name, d['velocity'])
        out.append({'sample_token': sample_token, **d, 'detection_name': name,
                    'detection_score': float(scores[i]), 'attribute_name': attr})
    return out


def gt_entry(boxes, labels, attributes, num_pts, lidar2ego, ego2global):
    """One sample's GT -> {"ego_translation", "boxes": [...]} of the evaluator's GT format."""
    ego_translation = np.asarray(ego2global, np.float64)[:3, 3].tolist()
    out = []
    for i, d in enumerate(_box_dicts(boxes, lidar2ego, ego2global)):
        box = {**d, 'detection_name': CLASS_NAMES[int(labels[i])], 'attribute_name': attributes[i]}
        if num_pts is not None:
            box['num_pts'] = int(num_pts[i])
        out.append(box)
    return {'ego_translation': ego_translation, 'boxes': out}


#### Evaluation config (detection_cvpr_2019) ####

DIST_THS = (0.5, 1.0, 2.0, 4.0)  # matching thresholds (m) of the APs
DIST_TH_TP = 2.0                 # the TP errors come from the 2 m matching only
MIN_RECALL = 0.1
MIN_PRECISION = 0.1
MAX_BOXES_PER_SAMPLE = 500
MEAN_AP_WEIGHT = 5
TP_METRICS = ('trans_err', 'scale_err', 'orient_err', 'vel_err', 'attr_err')
TP_SHORT = {'trans_err': 'mATE', 'scale_err': 'mASE', 'orient_err': 'mAOE', 'vel_err': 'mAVE',
            'attr_err': 'mAAE'}
# By-design NaN errors, written over calc_tp's values (devkit DetectionEval.evaluate).
NAN_ERRORS = {'traffic_cone': ('orient_err', 'vel_err', 'attr_err'), 'barrier': ('vel_err', 'attr_err')}
# np.linspace(0, 1, 101) is k·0.01 in double (one ulp above k/100 for ten k), not k/100: DESIGN.md N6.
RECALL_GRID = np.linspace(0, 1, 101)
FIRST_IND = round(100 * MIN_RECALL) + 1  # 11: the min-recall bin itself is excluded


def detection_config():
    """The serialized detection_cvpr_2019 config (devkit DetectionConfig.serialize, its JSON's numbers)."""
    return {'class_range': {c: int(r) for c, r in CLASS_RANGE.items()}, 'dist_fcn': 'center_distance',
            'dist_ths': list(DIST_THS), 'dist_th_tp': DIST_TH_TP, 'min_recall': MIN_RECALL,
            'min_precision': MIN_PRECISION, 'max_boxes_per_sample': MAX_BOXES_PER_SAMPLE,
            'mean_ap_weight': MEAN_AP_WEIGHT}


#### Input validation: JSON dicts -> box columns ####
# A fast pass checks whole fields at once; on any doubt the slow pass re-checks box by box and raises
# the precise message (file, sample, box, field). The fast pass accepts a subset of what the slow one does.

_LABEL = {c: i for i, c in enumerate(CLASS_NAMES)}
_ATTR = {a: i for i, a in enumerate(ATTRIBUTE_NAMES)}
_ATTR_PAIRS = {(c, a) for c in CLASS_NAMES for a in CLASS_ATTRIBUTES[c] + ('',)}
_VECTORS = (('translation', 3), ('size', 3), ('rotation', 4), ('velocity', 2))


class _Doubt(Exception):
    """The fast pass saw something it does not accept: the slow pass decides and explains."""


def _show(v):
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + '...'


def _is_number(v):
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _field(box, key, where):
    if key not in box:
        raise ValueError(f"{where}: missing key '{key}'")
    return box[key]


def _vector(box, key, n, where, nan_ok=False, positive=False):
    """One vector field -> n floats, or ValueError naming it."""
    v = _field(box, key, where)
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(_is_number(x) for x in v):
        raise ValueError(f'{where}: {key}: must be a list of {n} numbers, got {_show(v)}')
    v = [float(x) for x in v]
    if not all(math.isfinite(x) or (nan_ok and math.isnan(x)) for x in v):
        raise ValueError(f'{where}: {key}: must be finite{" or NaN" if nan_ok else ""}, got {_show(v)}')
    if positive and min(v) <= 0:
        raise ValueError(f'{where}: {key}: must be > 0, got {_show(v)}')
    return v


def _string(box, key, where):
    v = _field(box, key, where)
    if not isinstance(v, str):
        raise ValueError(f'{where}: {key}: must be a string, got {_show(v)}')
    return v


def _canonical_box(box, where, token):
    """Slow pass: check one box completely -> a box of plain lists/floats/str. token: the prediction's
    sample key (None for GT, which has no sample_token and no detection_score)."""
    if not isinstance(box, dict):
        raise ValueError(f'{where}: must be a JSON object, got {_show(box)}')
    out = {key: _vector(box, key, n, where, nan_ok=key == 'velocity', positive=key == 'size')
           for key, n in _VECTORS}
    name = _string(box, 'detection_name', where)
    if name not in _LABEL:
        raise ValueError(f'{where}: detection_name: unknown class {name!r} (one of {", ".join(CLASS_NAMES)})')
    attr = _string(box, 'attribute_name', where)
    if (name, attr) not in _ATTR_PAIRS:
        allowed = ', '.join(map(repr, CLASS_ATTRIBUTES[name] + ('',)))
        raise ValueError(f'{where}: attribute_name: {attr!r} is not an attribute of {name!r} ({allowed})')
    out.update(detection_name=name, attribute_name=attr)
    if 'num_pts' in box:
        n = box['num_pts']
        if not isinstance(n, (int, np.integer)) or isinstance(n, (bool, np.bool_)):
            raise ValueError(f'{where}: num_pts: must be an integer, got {_show(n)}')
        out['num_pts'] = int(n)
    if token is not None:
        tok = _string(box, 'sample_token', where)
        if tok != token:
            raise ValueError(f'{where}: sample_token: {tok!r} differs from its sample key {token!r}')
        score = _field(box, 'detection_score', where)
        if not _is_number(score) or not math.isfinite(score):
            raise ValueError(f'{where}: detection_score: must be a finite number, got {_show(score)}')
        if score < 0:
            raise ValueError(f'{where}: detection_score: must be >= 0, got {_show(score)}')
        out.update(sample_token=tok, detection_score=float(score))
    return out


def _fast_columns(boxes, tokens):
    """Fast pass over a flat box list -> columns, or _Doubt. tokens: each box's expected sample_token
    (predictions) or None (GT)."""
    if not {type(b) for b in boxes} <= {dict}:
        raise _Doubt
    try:
        cols = {}
        for key, n in _VECTORS:
            vals = [b[key] for b in boxes]
            if not (set(map(type, vals)) <= {list} and set(map(len, vals)) <= {n}):
                raise _Doubt
            flat = list(itertools.chain.from_iterable(vals))
            if not set(map(type, flat)) <= {int, float}:
                raise _Doubt
            cols[key] = np.fromiter(flat, np.float64, len(flat)).reshape(-1, n)
        names = [b['detection_name'] for b in boxes]
        attrs = [b['attribute_name'] for b in boxes]
        if not set(zip(names, attrs)) <= _ATTR_PAIRS:
            raise _Doubt
        num_pts = [b.get('num_pts', -1) for b in boxes]
        if not {type(n) for n in num_pts} <= {int}:
            raise _Doubt
        if tokens is not None:
            scores = [b['detection_score'] for b in boxes]
            if [b['sample_token'] for b in boxes] != tokens or not {type(s) for s in scores} <= {int, float}:
                raise _Doubt
            cols['score'] = np.array(scores, np.float64)
            if not (np.isfinite(cols['score']).all() and (cols['score'] >= 0).all()):
                raise _Doubt
    except (KeyError, TypeError):  # TypeError: an unhashable name, e.g. a list
        raise _Doubt from None
    if not (np.isfinite(cols['translation']).all() and np.isfinite(cols['rotation']).all()
            and np.isfinite(cols['size']).all() and (cols['size'] > 0).all()
            and not np.isinf(cols['velocity']).any()):
        raise _Doubt
    cols['label'] = np.array([_LABEL[n] for n in names], np.int64)
    cols['attr'] = np.array([_ATTR.get(a, -1) for a in attrs], np.int64)
    cols['num_pts'] = np.array(num_pts, np.int64)
    return cols


def _box_columns(samples, src, is_pred):
    """samples: [(token, boxes)] in file order -> columns of all boxes (+ 'sample': the position in samples).

    Columns: translation (N, 3), size (N, 3), rotation (N, 4), velocity (N, 2), label (N,) into CLASS_NAMES,
    attr (N,) into ATTRIBUTE_NAMES (-1 = ''), num_pts (N,) (-1 = unknown), score (N,) for predictions.
    """
    boxes = [b for _, bs in samples for b in bs]
    tokens = [t for t, bs in samples for _ in bs] if is_pred else None
    try:
        cols = _fast_columns(boxes, tokens)
    except _Doubt:
        canon = [_canonical_box(b, f'{src}: sample {t!r}: box {i}', t if is_pred else None)
                 for t, bs in samples for i, b in enumerate(bs)]
        cols = _fast_columns(canon, tokens)  # plain types now: cannot doubt
    cols['sample'] = np.repeat(np.arange(len(samples)), [len(bs) for _, bs in samples])
    cols['yaw'] = quaternion_yaw(cols['rotation'])
    return cols


def _parse_gt(gt, src):
    """GT dict -> (sample tokens, ego_translation (S, 3), box columns)."""
    if not isinstance(gt, dict):
        raise ValueError(f'{src}: must be a JSON object {{sample_token: sample}}, got {_show(gt)}')
    samples, ego = [], []
    for tok, s in gt.items():
        where = f'{src}: sample {tok!r}'
        if not isinstance(tok, str):
            raise ValueError(f'{where}: the sample token must be a string')
        if not isinstance(s, dict):
            raise ValueError(f"{where}: must be an object with 'ego_translation' and 'boxes', got {_show(s)}")
        ego.append(_vector(s, 'ego_translation', 3, where))
        boxes = _field(s, 'boxes', where)
        if not isinstance(boxes, list):
            raise ValueError(f'{where}: boxes: must be a list, got {_show(boxes)}')
        samples.append((tok, boxes))
    return [t for t, _ in samples], np.array(ego, np.float64).reshape(-1, 3), _box_columns(samples, src, False)


def _parse_results(results, src, gt_tokens=None, require_meta=True):
    """Results dict (official format; with require_meta=False also a bare {token: [box]} mapping)
    -> (meta, box columns whose 'sample' indexes gt_tokens, or the results keys when gt_tokens is None)."""
    if not isinstance(results, dict):
        raise ValueError(f'{src}: must be a JSON object with "meta" and "results", got {_show(results)}')
    meta = None
    if require_meta or 'results' in results or 'meta' in results:
        meta, results = _field(results, 'meta', src), _field(results, 'results', src)
        for key, v in (('meta', meta), ('results', results)):
            if not isinstance(v, dict):
                raise ValueError(f'{src}: {key}: must be a JSON object, got {_show(v)}')
    index = {t: i for i, t in enumerate(gt_tokens if gt_tokens is not None else results)}
    samples = []
    for tok, boxes in results.items():
        where = f'{src}: sample {tok!r}'
        if tok not in index:
            raise ValueError(f'{where}: not a GT sample (every results sample must be in the GT)')
        if not isinstance(boxes, list):
            raise ValueError(f'{where}: must be a list of boxes, got {_show(boxes)}')
        if len(boxes) > MAX_BOXES_PER_SAMPLE:
            raise ValueError(f'{where}: {len(boxes)} boxes, more than the {MAX_BOXES_PER_SAMPLE} allowed')
        samples.append((tok, boxes))
    cols = _box_columns(samples, src, True)
    cols['sample'] = np.array([index[t] for t, _ in samples], np.int64)[cols['sample']]
    return meta, cols


def _read_json(path, what):
    try:
        with open(path, encoding='utf-8') as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f'{path}: cannot read the {what}: {getattr(e, "strerror", None) or e}') from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f'{path}: invalid JSON in the {what}: {e.msg} (line {e.lineno}, column {e.colno})') \
            from None
    except RecursionError:
        raise ValueError(f'{path}: invalid JSON in the {what}: nested too deeply') from None


def load_gt(path):
    """Read and validate a GT JSON file (format in the module docstring) -> the dict."""
    gt = _read_json(path, 'GT file')
    _parse_gt(gt, path)
    return gt


def load_results(path, gt=None):
    """Read and validate an official results JSON file -> the dict; with gt (a GT dict), also check that
    every results sample is a GT sample."""
    results = _read_json(path, 'results file')
    _parse_results(results, path, None if gt is None else list(gt))
    return results


#### Filtering (devkit add_center_dist + filter_eval_boxes, no bike racks) ####


def _keep(cols, ego, enabled):
    """(N,) mask: ego distance < class range (strict) and num_pts != 0. The distance is the devkit's
    ego_dist = sqrt(sum((translation - ego)[:2] ** 2)), the same float operations."""
    if not enabled:
        return np.ones(len(cols['label']), bool)
    d = cols['translation'][:, :2] - ego[cols['sample'], :2]
    dist = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    max_dist = np.array([CLASS_RANGE[c] for c in CLASS_NAMES])[cols['label']]
    return (dist < max_dist) & (cols['num_pts'] != 0)


def _select(cols, mask):
    return {k: v[mask] for k, v in cols.items()}


#### Matching (devkit detection/algo.py accumulate) ####
# Predictions only see the GT of their own sample and class, so the greedy scan runs on candidate pairs
# closer than 4 m; the devkit takes the nearest untaken GT and then tests it against the threshold, which
# picks the same GT as taking the nearest untaken candidate closer than the threshold.


def _processing_order(pred):
    """(P,) prediction indices, class by class, each class in the devkit's order sorted((score, i))[::-1]:
    descending score, at equal score the box later in the file first."""
    parts = []
    for c in range(len(CLASS_NAMES)):
        idx = np.flatnonzero(pred['label'] == c)
        parts.append(idx[np.argsort(pred['score'][idx], kind='stable')[::-1]])
    return np.concatenate(parts)


def _candidate_pairs(gt, pred, max_pairs=2_000_000):
    """All (prediction, GT) pairs of one sample and class with centre distance < max(DIST_THS).

    Returns p (K,), g (K,) indices and d (K,) distances (pred xy - GT xy, 2-norm).
    """
    gkey = gt['sample'] * len(CLASS_NAMES) + gt['label']
    pkey = pred['sample'] * len(CLASS_NAMES) + pred['label']
    gorder = np.argsort(gkey, kind='stable')  # stable: list order kept inside a sample
    start = np.searchsorted(gkey[gorder], pkey, 'left')
    count = np.searchsorted(gkey[gorder], pkey, 'right') - start
    cum = np.cumsum(count)
    ps, gs, ds = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0)]
    a = 0
    while a < len(pkey):  # chunks of at most ~max_pairs pairs bound the memory
        b = max(a + 1, int(np.searchsorted(cum, (cum[a - 1] if a else 0) + max_pairs, 'right')))
        c = count[a:b]
        p = np.repeat(np.arange(a, b), c)
        g = gorder[np.repeat(start[a:b] - (np.cumsum(c) - c), c) + np.arange(int(c.sum()))]
        diff = pred['translation'][p, :2] - gt['translation'][g, :2]
        d = np.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1])
        near = d < max(DIST_THS) * (1 + 1e-12)  # margin: distances at the 4 m border are settled below
        ps.append(p[near]), gs.append(g[near]), ds.append(d[near])
        a = b
    p, g, d = np.concatenate(ps), np.concatenate(gs), np.concatenate(ds)
    _settle_borderline(p, g, d, gt, pred)
    near = d < max(DIST_THS)
    return p[near], g[near], d[near]


def _settle_borderline(p, g, d, gt, pred):
    """Recompute, in place, the distances whose rounding could change a decision with the devkit's own
    expression np.linalg.norm(pred_xy - gt_xy) (a BLAS dot, fused on current CPUs, so it may differ from
    the vectorised sqrt(dx·dx + dy·dy) in the last bit): those within 1e-14 of a threshold, and those
    within 1e-14 of another candidate of the same prediction (the nearest-GT choice)."""
    fragile = np.zeros(len(d), bool)
    for th in DIST_THS:
        fragile |= np.abs(d - th) <= 1e-14 * th
    o = np.lexsort((d, p))
    tie = (p[o][1:] == p[o][:-1]) & (d[o][1:] - d[o][:-1] <= 1e-14 * d[o][1:] + 1e-140)
    fragile[o[1:][tie]] = True
    fragile[o[:-1][tie]] = True
    idx = np.flatnonzero(fragile)
    diff = pred['translation'][p[idx], :2] - gt['translation'][g[idx], :2]  # (F, 2), contiguous rows
    redo = ~_exact_square_sum(diff[:, 0], diff[:, 1])  # e.g. offsets on a 0.25 m grid need no redo
    for k, row in zip(idx[redo].tolist(), diff[redo]):
        d[k] = np.linalg.norm(row)


def _exact_square_sum(x, y):
    """(K,) True where x·x + y·y involves no rounding at all (Dekker's product errors and Knuth's TwoSum
    error are 0, no under/overflow), so that every evaluation, fused or not, gives the same value."""
    def square_error(a):
        c = 134217729.0 * a  # 2^27 + 1: Veltkamp split a = hi + lo into 26-bit halves
        hi = c - (c - a)
        lo = a - hi
        return ((hi * hi - a * a) + 2 * hi * lo) + lo * lo
    xx, yy = x * x, y * y
    s = xx + yy
    bb = s - xx
    ax, ay = np.abs(x), np.abs(y)
    safe = ((ax == 0) | ((ax > 1e-100) & (ax < 1e100))) & ((ay == 0) | ((ay > 1e-100) & (ay < 1e100)))
    return safe & (square_error(x) == 0) & (square_error(y) == 0) & ((xx - (s - bb)) + (yy - bb) == 0)


def _greedy_match(p, g, d, th, n_pred, n_gt):
    """The devkit's greedy matching at one threshold -> (P,) index of each prediction's matched pair, -1 if
    it is a false positive. The pairs must be sorted by (processing position of p, d, g), so that within a
    prediction the first candidate is the nearest and, at equal distance, the first-listed GT."""
    sel = np.flatnonzero(d < th)  # strict: exactly th does not match
    match = np.full(n_pred, -1)
    if not len(sel):
        return match
    ps, gs = p[sel], g[sel]
    first = np.flatnonzero(np.r_[True, ps[1:] != ps[:-1]])  # each prediction's first (best) candidate
    ends = np.r_[first[1:], len(sel)]
    shared = np.logical_or.reduceat(np.bincount(gs, minlength=n_gt)[gs] > 1, first)
    # A prediction none of whose candidates any other prediction can take gets its nearest one.
    match[ps[first[~shared]]] = sel[first[~shared]]
    # The others in processing order: the nearest candidate not yet taken in this run.
    taken = bytearray(n_gt)
    gl, sl, won = gs.tolist(), sel.tolist(), []
    for a, b in zip(first[shared].tolist(), ends[shared].tolist()):
        for k in range(a, b):
            if not taken[gl[k]]:
                taken[gl[k]] = 1
                won.append((a, sl[k]))
                break
    if won:
        a, k = np.array(won).T
        match[ps[a]] = k
    return match


#### Errors, curves, AP and TP errors (devkit common/utils.py, algo.py calc_ap / calc_tp) ####


def _errors(gt, pred, p, g, d, barrier):
    """Per-match TP errors (M,) for matched pairs (p, g, d) (DESIGN.md N8)."""
    dv = pred['velocity'][p] - gt['velocity'][g]
    s_gt, s_pr = gt['size'][g], pred['size'][p]
    s_min = np.minimum(s_gt, s_pr)
    inter = s_min[:, 0] * s_min[:, 1] * s_min[:, 2]
    union = s_gt[:, 0] * s_gt[:, 1] * s_gt[:, 2] + s_pr[:, 0] * s_pr[:, 1] * s_pr[:, 2] - inter
    period = np.pi if barrier else 2 * np.pi
    # devkit angle_diff; its `if diff > pi: diff -= 2 pi` never fires (remainder <= period: diff <= pi).
    diff = np.remainder(gt['yaw'][g] - pred['yaw'][p] + period / 2, period) - period / 2
    acc = np.where(gt['attr'][g] < 0, np.nan, (gt['attr'][g] == pred['attr'][p]).astype(np.float64))
    return {'trans_err': d, 'vel_err': np.sqrt(dv[:, 0] * dv[:, 0] + dv[:, 1] * dv[:, 1]),
            'scale_err': 1 - inter / union, 'orient_err': np.abs(diff), 'attr_err': 1 - acc}


def cummean(x):
    """NaN-aware running mean (devkit cummean): positions before the first non-NaN are 0; all NaN -> ones."""
    x = np.asarray(x, np.float64)
    if np.isnan(x).all():
        return np.ones(len(x))
    count = np.cumsum(~np.isnan(x))
    return np.divide(np.nancumsum(x), count, out=np.zeros(len(x)), where=count != 0)


def _class_curves(is_tp, conf, npos, errors=None, match_conf=None):
    """One (class, threshold) run on the 101-point grid -> (precision, confidence, {metric: curve}).

    is_tp, conf (P,) in processing order; errors {metric: (M,)} and match_conf (M,) of the matches.
    No precision envelope; conf_k = 0 beyond the max recall (right=0). TP curves: the running mean of
    each error interpolated in confidence (np.interp on the ascending, i.e. reversed, match scores).
    """
    tp = np.cumsum(is_tp).astype(np.float64)
    fp = np.cumsum(~is_tp).astype(np.float64)
    prec, rec = tp / (fp + tp), tp / float(npos)
    prec = np.interp(RECALL_GRID, rec, prec, right=0)
    conf = np.interp(RECALL_GRID, rec, conf, right=0)
    curves = {}
    for m, e in (errors or {}).items():
        curves[m] = np.interp(conf[::-1], match_conf[::-1], cummean(e)[::-1])[::-1]
    return prec, conf, curves


def calc_ap(precision):
    """AP = mean_{k=11..100} max(prec_k - 0.1, 0) / 0.9 (devkit calc_ap; no precision envelope)."""
    prec = precision[FIRST_IND:] - MIN_PRECISION
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - MIN_PRECISION)


def calc_tp(curve, confidence):
    """Mean of the TP curve over k = 11..max_recall_ind (the last k with conf_k != 0), else 1.0."""
    nonzero = np.flatnonzero(confidence)
    last = nonzero[-1] if len(nonzero) else 0
    return 1.0 if last < FIRST_IND else float(np.mean(curve[FIRST_IND:last + 1]))


#### Evaluation (devkit DetectionEval.evaluate + DetectionMetrics) ####


def evaluate(gt, results, filter=True):
    """Evaluate predictions against the GT -> dict in the devkit's metrics_summary.json layout.

    gt: the GT dict (module docstring). results: the official results dict {"meta", "results"} (as
    train.py writes it), or a bare {sample_token: [box, ...]} mapping without those two keys (then the
    returned "meta" is None).
    filter: class-range + num_pts filter (module docstring). Raises ValueError on bad input.
    Returns label_aps {class: {"0.5": AP, "1.0", "2.0", "4.0"}}, mean_dist_aps, mean_ap, label_tp_errors
    {class: {metric: error or NaN}}, tp_errors, tp_scores, nd_score, eval_time, cfg, meta.
    """
    return _evaluate(gt, results, filter, 'gt', 'results', require_meta=False)


def _evaluate(gt, results, enabled, gt_src, results_src, require_meta):
    t0 = time.time()
    tokens, ego, gtc = _parse_gt(gt, gt_src)
    meta, prc = _parse_results(results, results_src, tokens, require_meta)
    gtc, prc = _select(gtc, _keep(gtc, ego, enabled)), _select(prc, _keep(prc, ego, enabled))
    n_gt, n_pred = len(gtc['label']), len(prc['label'])

    proc = _processing_order(prc)
    pos = np.empty(n_pred, np.int64)
    pos[proc] = np.arange(n_pred)
    p, g, d = _candidate_pairs(gtc, prc)
    o = np.lexsort((g, d, pos[p]))
    p, g, d = p[o], g[o], d[o]
    matches = {th: _greedy_match(p, g, d, th, n_pred, n_gt) for th in DIST_THS}

    npos = np.bincount(gtc['label'], minlength=len(CLASS_NAMES))
    bounds = np.r_[0, np.cumsum(np.bincount(prc['label'], minlength=len(CLASS_NAMES)))]  # proc: by label
    label_aps, label_tp = {}, {}
    for name in CLASS_RANGE:  # the devkit's evaluation order
        c = _LABEL[name]
        order = proc[bounds[c]:bounds[c + 1]]  # this class's predictions in processing order
        aps, tps = {}, {m: 1.0 for m in TP_METRICS}  # no GT or no match: AP 0, TP errors 1
        for th in DIST_THS:
            k = matches[th][order]
            is_tp = k >= 0
            if npos[c] == 0 or not is_tp.any():
                aps[str(th)] = calc_ap(np.zeros(len(RECALL_GRID)))
                continue
            errors = match_conf = None
            if th == DIST_TH_TP:
                km = k[is_tp]
                errors = _errors(gtc, prc, p[km], g[km], d[km], name == 'barrier')
                match_conf = prc['score'][p[km]]
            prec, conf, curves = _class_curves(is_tp, prc['score'][order], npos[c], errors, match_conf)
            aps[str(th)] = calc_ap(prec)
            if th == DIST_TH_TP:
                tps = {m: calc_tp(curves[m], conf) for m in TP_METRICS}
        for m in NAN_ERRORS.get(name, ()):
            tps[m] = float('nan')
        label_aps[name], label_tp[name] = aps, {m: tps[m] for m in TP_METRICS}
    return _summary(label_aps, label_tp, time.time() - t0, meta)


def _summary(label_aps, label_tp, eval_time, meta):
    """The devkit DetectionMetrics properties, same operations: mAP over all 10 classes, nanmean mTP."""
    mean_dist_aps = {c: float(np.mean(list(a.values()))) for c, a in label_aps.items()}
    mean_ap = float(np.mean(list(mean_dist_aps.values())))
    tp_errors = {m: float(np.nanmean([label_tp[c][m] for c in CLASS_RANGE])) for m in TP_METRICS}
    tp_scores = {m: max(0.0, 1.0 - tp_errors[m]) for m in TP_METRICS}
    nd_score = float(MEAN_AP_WEIGHT * mean_ap + np.sum(list(tp_scores.values())))
    nd_score = nd_score / float(MEAN_AP_WEIGHT + len(tp_scores))
    return {'label_aps': label_aps, 'mean_dist_aps': mean_dist_aps, 'mean_ap': mean_ap,
            'label_tp_errors': label_tp, 'tp_errors': tp_errors, 'tp_scores': tp_scores,
            'nd_score': nd_score, 'eval_time': eval_time, 'cfg': detection_config(),
            'meta': None if meta is None else dict(meta)}


#### Output: summary table and metrics JSON ####


def format_summary(metrics):
    """The devkit's printout of a metrics dict: mAP, the five mTP errors, NDS, then one row per class
    (long-tail classes marked with *)."""
    lines = [f'mAP: {metrics["mean_ap"]:.4f}']
    lines += [f'{TP_SHORT[m]}: {metrics["tp_errors"][m]:.4f}' for m in TP_METRICS]
    lines += [f'NDS: {metrics["nd_score"]:.4f}', f'Eval time: {metrics["eval_time"]:.1f}s', '',
              'Per-class results:',
              f'{"Object Class":<24}{"AP":<8}{"ATE":<8}{"ASE":<8}{"AOE":<8}{"AVE":<8}AAE']
    for c, ap in metrics['mean_dist_aps'].items():
        errs = ''.join(f'{metrics["label_tp_errors"][c][m]:<8.3f}' for m in TP_METRICS)
        lines.append(f'{c + (" *" if c in LONG_TAIL else ""):<24}{ap:<8.3f}{errs}'.rstrip())
    lines.append('* long-tail class')
    return '\n'.join(lines)


def write_metrics(metrics, path):
    """Write a metrics dict as JSON (indent 2, NaN as the literal NaN, as the devkit), atomically."""
    write_atomic(path, json.dumps(metrics, indent=2))


#### Command line ####


def main(argv=None):
    import gc

    parser = Parser(prog='nuscenes_metrics.py', description='nuScenes detection metrics (re-implementation '
                    'of nuscenes-devkit 1.2.0 DetectionEval, detection_cvpr_2019).')
    parser.add_argument('results', help='results JSON (official format: meta + results)')
    parser.add_argument('--gt', required=True, help='GT JSON (format in the module docstring)')
    parser.add_argument('--no-filter', action='store_true', help='no class-range / num_pts filtering')
    parser.add_argument('--out', help='metrics JSON to write (default: metrics_summary.json beside RESULTS)')
    args = parser.parse_args(argv)
    # The run allocates ~10^6 small acyclic objects (the JSON) and then exits: the cyclic GC only costs time.
    gc.disable()
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.results)), 'metrics_summary.json')
    try:
        gt = _read_json(args.gt, 'GT file')
        results = _read_json(args.results, 'results file')
        metrics = _evaluate(gt, results, not args.no_filter, args.gt, args.results, require_meta=True)
        write_metrics(metrics, out)
    except ValueError as e:
        print(f'nuscenes_metrics.py: {e}', file=sys.stderr)
        return 2
    except OSError as e:
        print(f'nuscenes_metrics.py: cannot write {out}: {e.strerror or e}', file=sys.stderr)
        return 2
    print(format_summary(metrics))
    print(f'Metrics written to {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
