"""Tests of nuscenes_metrics.py: hand-derived metric values, each rule alone, filtering borders, bad input,
the frame conversions, and an optional parity run against nuscenes-devkit 1.2.0 (DEVKIT_PYTHON=<python of a
venv with the devkit>; METRICS_PARITY_CASES=<n> random cases, default 200).
"""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

import nuscenes_metrics as nm

#### Devkit adapter (runs under DEVKIT_PYTHON, never in this process) ####
# Drives the devkit's own code on this project's formats: DetectionBox/EvalBoxes as load_gt/load_prediction
# build them, the real add_center_dist and filter_eval_boxes on a stand-in for the three NuScenes tables they
# read, and DetectionEval.evaluate itself. The one difference, as documented in nuscenes_metrics: a box set
# with no boxes at all is not filtered (filter_eval_boxes raises on it). bench.py uses it for timing.
DEVKIT_ADAPTER = r'''
import json, sys
import numpy as np
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes
from nuscenes.eval.detection.data_classes import DetectionBox


class Tables:
    """sample -> LIDAR_TOP sample_data -> ego_pose, from the GT's ego_translation; no annotations."""
    def __init__(self, gt):
        self.gt = gt

    def get(self, table, token):
        if table == 'sample':
            return {'data': {'LIDAR_TOP': token}, 'anns': []}
        if table == 'sample_data':
            return {'ego_pose_token': token}
        return {'translation': self.gt[token]['ego_translation']}


def run(gt, results, use_filter):
    cfg = config_factory('detection_cvpr_2019')
    gt_boxes = EvalBoxes()
    for tok, s in gt.items():
        gt_boxes.add_boxes(tok, [DetectionBox(
            sample_token=tok, translation=b['translation'], size=b['size'], rotation=b['rotation'],
            velocity=b['velocity'], num_pts=b.get('num_pts', -1), detection_name=b['detection_name'],
            attribute_name=b['attribute_name']) for b in s['boxes']])
    pred = EvalBoxes.deserialize(results['results'], DetectionBox)
    for tok in pred.sample_tokens:
        assert len(pred.boxes[tok]) <= cfg.max_boxes_per_sample
    for tok in gt:
        if tok not in pred.boxes:
            pred.add_boxes(tok, [])
    tables = Tables(gt)
    pred, gt_boxes = add_center_dist(tables, pred), add_center_dist(tables, gt_boxes)
    if use_filter:
        if pred.all:
            pred = filter_eval_boxes(tables, pred, cfg.class_range)
        if gt_boxes.all:
            gt_boxes = filter_eval_boxes(tables, gt_boxes, cfg.class_range)
    ev = DetectionEval.__new__(DetectionEval)
    ev.cfg, ev.gt_boxes, ev.pred_boxes, ev.verbose = cfg, gt_boxes, pred, False
    metrics, _ = ev.evaluate()
    out = metrics.serialize()
    out['meta'] = dict(results['meta'])
    return out


if sys.argv[1] == '--cases':  # cases.json out.json: [{"gt", "results", "filter"}] -> [metrics]
    cases = json.load(open(sys.argv[2]))
    json.dump([run(c['gt'], c['results'], c['filter']) for c in cases], open(sys.argv[3], 'w'))
else:  # RESULTS GT [--no-filter]: the devkit's whole process on one pair of files
    m = run(json.load(open(sys.argv[2])), json.load(open(sys.argv[1])), '--no-filter' not in sys.argv)
    print('mAP: %.4f NDS: %.4f' % (m['mean_ap'], m['nd_score']))
'''

SUMMARY_KEYS = ('label_aps', 'mean_dist_aps', 'mean_ap', 'label_tp_errors', 'tp_errors', 'tp_scores',
                'nd_score')


def flat_metrics(m):
    """Metrics dict -> {path: float} over the compared keys."""
    out = {}

    def walk(prefix, v):
        if isinstance(v, dict):
            for k, x in v.items():
                walk(f'{prefix}/{k}', x)
        else:
            out[prefix] = float(v)
    for k in SUMMARY_KEYS:
        walk(k, m[k])
    return out


def max_abs_diff(a, b):
    """Max |a - b| over all metrics (NaN == NaN), or inf when the keys or NaN positions differ."""
    fa, fb = flat_metrics(a), flat_metrics(b)
    if fa.keys() != fb.keys():
        return math.inf
    worst = 0.0
    for k in fa:
        x, y = fa[k], fb[k]
        if math.isnan(x) or math.isnan(y):
            if not (math.isnan(x) and math.isnan(y)):
                return math.inf
            continue
        worst = max(worst, abs(x - y))
    return worst


#### Random cases for the parity run ####


def _quat(rng, yaw, tilted):
    if tilted:
        q = rng.normal(size=4)
        q[0] = abs(q[0]) + 0.3
        return (q * rng.uniform(0.2, 3.0)).tolist()
    s = rng.choice([1.0, -1.0, 2.5, 0.5])  # scale and sign do not matter
    return [s * math.cos(yaw / 2), 0.0, 0.0, s * math.sin(yaw / 2)]


def random_case(rng):
    """A small random GT + results pair that exercises the rules: grid positions (exact distances and
    ties), range borders, score ties and zeros, yaw wrap, tilted quaternions, NaN velocities, '' attributes,
    num_pts 0/missing, duplicates, crowded scenes, absent classes, empty and missing samples."""
    grid = rng.random() < 0.6
    classes = list(rng.choice(nm.CLASS_NAMES, size=int(rng.integers(1, 11)), replace=False))
    score_mode = rng.choice(['uniform', 'discrete', 'equal'])
    spread = rng.choice([3.0, 12.0, 45.0])
    gt, results = {}, {}
    for s in range(int(rng.integers(1, 6))):
        tok = f'sample{s}'
        ego = [float(rng.integers(-400, 400)) * 0.25, float(rng.integers(-400, 400)) * 0.25, 0.0]
        gts, preds = [], []
        for _ in range(int(rng.integers(0, 14))):
            name = str(rng.choice(classes))
            r = nm.CLASS_RANGE[name]
            u = rng.random()
            if u < 0.15:  # exactly on (or one ulp around) the class range
                off = rng.choice([[r, 0.0], [0.0, -r], [0.6 * r, 0.8 * r], [-0.8 * r, 0.6 * r]])
                off = [float(np.nextafter(o, o + rng.choice([-1, 0, 1]) * 1e9)) if rng.random() < 0.3 else o
                       for o in off]
            elif grid:
                off = (rng.integers(-int(2 * spread), int(2 * spread) + 1, 2) * 0.5).tolist()
            else:
                off = rng.uniform(-spread, spread, 2).tolist()
            yaw = float(rng.choice([rng.uniform(-math.pi, math.pi), math.pi - 1e-3, -math.pi + 1e-3]))
            attrs = nm.CLASS_ATTRIBUTES[name] + ('',)
            box = {'translation': [ego[0] + off[0], ego[1] + off[1], float(rng.normal())],
                   'size': rng.uniform(0.3, 5.0, 3).round(2 if grid else 6).tolist(),
                   'rotation': _quat(rng, yaw, rng.random() < 0.2),
                   'velocity': [float('nan'), float('nan')] if rng.random() < 0.1 else rng.normal(0, 3, 2).tolist(),
                   'detection_name': name,
                   'attribute_name': str(attrs[rng.integers(len(attrs))]) if rng.random() < 0.9 else ''}
            v = rng.random()
            if v < 0.1:
                box['num_pts'] = 0
            elif v < 0.6:
                box['num_pts'] = int(rng.choice([-1, 1, 5, 100]))
            gts.append((box, yaw))
        twins = []
        for box, yaw in gts:
            for _ in range(int(rng.choice([0, 1, 1, 1, 2, 3]))):  # misses and duplicates
                if rng.random() < 0.15:  # about on a threshold circle: fused and plain sqrt may disagree
                    a = rng.uniform(0, 2 * math.pi)
                    d = (float(rng.choice(nm.DIST_THS)) * np.array([math.cos(a), math.sin(a)])).tolist()
                elif grid:
                    d = rng.choice([[0, 0], [0.5, 0], [0, -1.0], [2.0, 0], [0, 4.0], [0.3, 0.4], [0.6, 0.8],
                                    [1.2, 1.6], [2.4, -3.2], [0.25, 0.25], [1.5, 0], [3.5, 0.5]])
                    d = (np.array(d, float) * rng.choice([1, -1])).tolist()
                else:
                    d = rng.normal(0, rng.choice([0.1, 0.7, 2.0]), 2).tolist()
                name = box['detection_name'] if rng.random() < 0.9 else str(rng.choice(nm.CLASS_NAMES))
                pyaw = yaw + float(rng.choice([0.0, rng.normal(0, 0.3), math.pi, 0.01]))
                preds.append(_pred(rng, tok, name, [box['translation'][0] + d[0], box['translation'][1] + d[1],
                                                     box['translation'][2]],
                                   box['size'] if rng.random() < 0.3 else (np.array(box['size'])
                                                                        * rng.uniform(0.7, 1.3, 3)).tolist(),
                                   _quat(rng, pyaw, rng.random() < 0.2), score_mode))
                if rng.random() < 0.1:  # a twin GT at the mirrored offset: equally near in exact arithmetic
                    twin = dict(box, translation=[preds[-1]['translation'][0] - d[1],
                                                  preds[-1]['translation'][1] - d[0], 0.0])
                    twins.append((twin, yaw))
        gts += twins
        for _ in range(int(rng.integers(0, 8))):  # false positives
            name = str(rng.choice(classes))
            off = (rng.integers(-int(2 * spread), int(2 * spread) + 1, 2) * 0.5).tolist() if grid else \
                rng.uniform(-spread, spread, 2).tolist()
            preds.append(_pred(rng, tok, name, [ego[0] + off[0], ego[1] + off[1], 0.0],
                               rng.uniform(0.3, 5.0, 3).tolist(),
                               _quat(rng, rng.uniform(-math.pi, math.pi), False), score_mode))
        rng.shuffle(preds)
        gt[tok] = {'ego_translation': ego, 'boxes': [b for b, _ in gts]}
        if rng.random() < 0.85:  # else: a GT sample absent from the results
            results[tok] = preds
    keys = list(results)
    rng.shuffle(keys)
    return {'gt': gt, 'results': {'meta': {'use_camera': True}, 'results': {k: results[k] for k in keys}},
            'filter': bool(rng.random() < 0.6)}


def _pred(rng, tok, name, translation, size, rotation, score_mode):
    attrs = nm.CLASS_ATTRIBUTES[name] + ('',)
    if score_mode == 'uniform':
        score = float(rng.random()) if rng.random() < 0.95 else float(rng.choice([0.0, 1.0]))
    elif score_mode == 'discrete':
        score = float(rng.choice([0.0, 0.25, 0.5, 0.75, 1.0]))
    else:
        score = 0.5
    vel = [float('nan'), 0.0] if rng.random() < 0.08 else rng.normal(0, 3, 2).tolist()
    return {'sample_token': tok, 'translation': translation, 'size': size, 'rotation': rotation,
            'velocity': vel, 'detection_name': name, 'attribute_name': str(attrs[rng.integers(len(attrs))]),
            'detection_score': score}


def run_devkit(cases, tmp_path):
    """The devkit's metrics of each case, through DEVKIT_ADAPTER under $DEVKIT_PYTHON."""
    src, out = tmp_path / 'cases.json', tmp_path / 'devkit.json'
    src.write_text(json.dumps(cases))
    subprocess.run([os.environ['DEVKIT_PYTHON'], '-c', DEVKIT_ADAPTER, '--cases', str(src), str(out)],
                   check=True)
    return json.loads(out.read_text())


@pytest.mark.skipif(not os.environ.get('DEVKIT_PYTHON'), reason='DEVKIT_PYTHON (a nuscenes-devkit venv) not set')
def test_parity_with_devkit(tmp_path):
    n = int(os.environ.get('METRICS_PARITY_CASES', '200'))
    rng = np.random.default_rng(int(os.environ.get('METRICS_PARITY_SEED', '0')))
    cases = [random_case(rng) for _ in range(n)]
    ref = run_devkit(cases, tmp_path)
    diffs = [max_abs_diff(nm.evaluate(c['gt'], c['results'], filter=c['filter']), r) for c, r in zip(cases, ref)]
    worst = int(np.argmax(diffs))
    print(f'parity: {n} cases, max abs diff {max(diffs):.3g} (case {worst})')
    assert max(diffs) <= 1e-9, f'case {worst}: max abs diff {diffs[worst]}'
