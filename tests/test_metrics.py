"""Tests of nuscenes_metrics.py: hand-derived metric values, each rule alone, filtering borders, bad input,
the frame conversions, the devkit's own figures on 30 random cases (committed in tests/devkit_metrics.json; run
with --regen-devkit under DEVKIT_PYTHON to remake them) and an optional live parity run against nuscenes-devkit
1.2.0 (DEVKIT_PYTHON=<python of a venv with the devkit>; METRICS_PARITY_CASES=<n> random cases, default 200).
"""
import hashlib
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


GRID_OFFSETS = ([0, 0], [0.5, 0], [0, -1.0], [2.0, 0], [0, 4.0], [0.75, 1.0], [1.5, 2.0], [0.25, 0.25],
                [1.5, 0], [3.5, 0.5], [2.25, 3.0], [0.3, 0.4], [0.6, 0.8], [1.2, 1.6], [2.4, -3.2])


def random_case(rng, exact=False):
    """A small random GT + results pair that exercises the rules: grid positions (exact distances and
    ties), range borders, score ties and zeros, yaw wrap, tilted quaternions, NaN velocities, '' attributes,
    num_pts 0/missing, duplicates, crowded scenes, absent classes, empty and missing samples.

    exact=True: every position on a 0.25 m grid and every offset a multiple of 0.25, so that all distances
    are computed without rounding (no case where a fused multiply-add could change a decision)."""
    grid = exact or rng.random() < 0.6
    offsets = GRID_OFFSETS[:11] if exact else GRID_OFFSETS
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
                off = [[r, 0.0], [0.0, -r], [r * 3 / 5, r * 4 / 5], [-r * 4 / 5, r * 3 / 5]][rng.integers(4)]
                if not exact:
                    off = [float(np.nextafter(o, o + rng.choice([-1, 0, 1]) * 1e9)) if rng.random() < 0.3
                           else o for o in off]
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
                if not exact and rng.random() < 0.15:  # about on a threshold circle: fused/plain may disagree
                    a = rng.uniform(0, 2 * math.pi)
                    d = (float(rng.choice(nm.DIST_THS)) * np.array([math.cos(a), math.sin(a)])).tolist()
                elif grid:
                    d = (np.array(offsets[rng.integers(len(offsets))], float)[::rng.choice([1, -1])]
                         * rng.choice([1, -1])).tolist()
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


#### The devkit's figures, committed: the comparison every run makes ####

DEVKIT_FIXTURE = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'devkit_metrics.json')
FIXTURE_CASES, FIXTURE_SEED = 30, 2024
REGEN = ('DEVKIT_PYTHON=<python of a venv with nuscenes-devkit==1.2.0> python -m pytest tests/test_metrics.py '
         '-k committed --regen-devkit')


def fixture_cases():
    """The fixture's cases, drawn again from its seed -> (cases, their digest: a changed generator changes it)."""
    rng = np.random.default_rng(FIXTURE_SEED)
    cases = [random_case(rng) for _ in range(FIXTURE_CASES)]
    return cases, hashlib.sha256(json.dumps(cases, sort_keys=True).encode()).hexdigest()


def test_evaluator_equals_the_committed_devkit_metrics(tmp_path, request):
    """nuscenes_metrics.evaluate on the fixture's random cases against the metrics nuscenes-devkit 1.2.0 computed
    for them (tests/devkit_metrics.json, every compared value to 12 significant digits), within 1e-9 each. With
    --regen-devkit (and DEVKIT_PYTHON) the devkit runs first and the fixture is rewritten."""
    cases, digest = fixture_cases()
    if request.config.getoption('--regen-devkit'):
        if not os.environ.get('DEVKIT_PYTHON'):
            pytest.fail(f'--regen-devkit needs DEVKIT_PYTHON: {REGEN}')
        ref = [flat_metrics(m) for m in run_devkit(cases, tmp_path)]
        keys = sorted(ref[0])
        fixture = {'devkit': 'nuscenes-devkit 1.2.0', 'seed': FIXTURE_SEED, 'cases': FIXTURE_CASES, 'digest': digest,
                   'regenerate': REGEN, 'keys': keys, 'metrics': [[float(f'{r[k]:.12g}') for k in keys] for r in ref]}
        with open(DEVKIT_FIXTURE, 'w') as f:
            json.dump(fixture, f, separators=(',', ':'))
            f.write('\n')
    with open(DEVKIT_FIXTURE) as f:
        fixture = json.load(f)
    assert fixture['digest'] == digest, f'the cases changed since the fixture was made; regenerate it: {REGEN}'
    worst = 0.0
    for i, (case, want) in enumerate(zip(cases, fixture['metrics'])):
        got = flat_metrics(nm.evaluate(case['gt'], case['results'], filter=case['filter']))
        assert sorted(got) == fixture['keys'], i
        for k, w in zip(fixture['keys'], want):
            g = got[k]
            assert (math.isnan(g) and math.isnan(w)) or abs(g - w) <= 1e-9, (i, k, g, w)
            worst = max(worst, 0.0 if math.isnan(g) else abs(g - w))
    assert len(fixture['metrics']) == FIXTURE_CASES
    print(f'{FIXTURE_CASES} cases, {len(fixture["keys"])} values each: max |Δ| {worst:.2g} against the devkit')


#### Independent slow reference (explicit loops, written from the devkit's rules, DESIGN.md N1-N11) ####


def ref_interp(x, xp, fp, right=None):
    """np.interp as DESIGN.md N6 states it: j = the largest index with xp[j] <= x, exact hits take fp[j]."""
    out = []
    for v in x:
        if v < xp[0]:
            out.append(fp[0])
        elif v > xp[-1]:
            out.append(fp[-1] if right is None else right)
        else:
            j = max(i for i in range(len(xp)) if xp[i] <= v)
            out.append(fp[j] if xp[j] == v else fp[j] + (fp[j + 1] - fp[j]) * (v - xp[j]) / (xp[j + 1] - xp[j]))
    return out


def ref_cummean(x):
    if all(math.isnan(v) for v in x):
        return [1.0] * len(x)
    out, total, count = [], 0.0, 0
    for v in x:
        if not math.isnan(v):
            total, count = total + v, count + 1
        out.append(total / count if count else 0.0)
    return out


def ref_yaw(q):
    """Yaw of R(q)·e_x after normalising q (pyquaternion), from the full rotation matrix."""
    n = math.sqrt(sum(v * v for v in q))
    w, x, y, z = (v / n for v in q) if n > 0 else q
    return math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z)) if n > 0 else 0.0


def ref_errors(g, p, name):
    period = math.pi if name == 'barrier' else 2 * math.pi
    diff = (ref_yaw(g['rotation']) - ref_yaw(p['rotation']) + period / 2) % period - period / 2
    if diff > math.pi:
        diff -= 2 * math.pi
    inter = math.prod(min(a, b) for a, b in zip(g['size'], p['size']))
    iou = inter / (math.prod(g['size']) + math.prod(p['size']) - inter)
    acc = math.nan if g['attribute_name'] == '' else float(g['attribute_name'] == p['attribute_name'])
    return {'trans_err': math.dist(g['translation'][:2], p['translation'][:2]),
            'scale_err': 1 - iou, 'orient_err': abs(diff),
            'vel_err': math.sqrt((p['velocity'][0] - g['velocity'][0]) ** 2
                                 + (p['velocity'][1] - g['velocity'][1]) ** 2),
            'attr_err': 1 - acc}


def ref_evaluate(gt, results, filter=True):
    """nuScenes detection metrics by explicit loops over boxes (DESIGN.md N2-N11)."""
    grid = [k * 0.01 for k in range(100)] + [1.0]

    def kept(box, tok):
        ego = gt[tok]['ego_translation']
        dist = math.sqrt((box['translation'][0] - ego[0]) ** 2 + (box['translation'][1] - ego[1]) ** 2)
        return not filter or (dist < nm.CLASS_RANGE[box['detection_name']] and box.get('num_pts', -1) != 0)
    gts = {tok: [b for b in s['boxes'] if kept(b, tok)] for tok, s in gt.items()}
    preds = [b for tok, bs in results['results'].items() for b in bs if kept(b, tok)]
    label_aps, label_tp = {}, {}
    for name in nm.CLASS_RANGE:
        aps, tps = {}, {m: 1.0 for m in nm.TP_METRICS}
        npos = sum(b['detection_name'] == name for bs in gts.values() for b in bs)
        plist = [b for b in preds if b['detection_name'] == name]
        order = [i for _, i in sorted((b['detection_score'], i) for i, b in enumerate(plist))][::-1]
        for th in nm.DIST_THS:
            taken, is_tp, matches = set(), [], []
            for i in order:
                p = plist[i]
                best, best_j = math.inf, None
                for j, g in enumerate(gts[p['sample_token']]):
                    if g['detection_name'] == name and (p['sample_token'], j) not in taken:
                        dist = math.sqrt((p['translation'][0] - g['translation'][0]) ** 2
                                         + (p['translation'][1] - g['translation'][1]) ** 2)
                        if dist < best:
                            best, best_j = dist, j
                if best < th:
                    taken.add((p['sample_token'], best_j))
                    matches.append((gts[p['sample_token']][best_j], p))
                is_tp.append(best < th)
            if npos == 0 or not matches:
                aps[str(th)] = 0.0
                continue
            tp = [sum(is_tp[:k + 1]) for k in range(len(is_tp))]
            prec = [t / (k + 1) for k, t in enumerate(tp)]
            rec = [t / npos for t in tp]
            conf = [plist[i]['detection_score'] for i in order]
            prec_k = ref_interp(grid, rec, prec, right=0)
            conf_k = ref_interp(grid, rec, conf, right=0)
            aps[str(th)] = sum(max(v - 0.1, 0) for v in prec_k[11:]) / 90 / 0.9
            if th == nm.DIST_TH_TP:
                last = max([k for k in range(101) if conf_k[k] != 0], default=0)
                mconf = [p['detection_score'] for _, p in matches][::-1]
                for m in nm.TP_METRICS:
                    cm = ref_cummean([ref_errors(g, p, name)[m] for g, p in matches])[::-1]
                    curve = ref_interp(conf_k[::-1], mconf, cm)[::-1]
                    tps[m] = 1.0 if last < 11 else sum(curve[11:last + 1]) / (last - 10)
        for m in nm.NAN_ERRORS.get(name, ()):
            tps[m] = math.nan
        label_aps[name], label_tp[name] = aps, tps
    mean_dist_aps = {c: sum(a.values()) / 4 for c, a in label_aps.items()}
    mean_ap = sum(mean_dist_aps.values()) / 10
    tp_errors = {}
    for m in nm.TP_METRICS:
        vals = [label_tp[c][m] for c in nm.CLASS_RANGE if not math.isnan(label_tp[c][m])]
        tp_errors[m] = sum(vals) / len(vals)
    tp_scores = {m: max(0.0, 1 - e) for m, e in tp_errors.items()}
    return {'label_aps': label_aps, 'mean_dist_aps': mean_dist_aps, 'mean_ap': mean_ap,
            'label_tp_errors': label_tp, 'tp_errors': tp_errors, 'tp_scores': tp_scores,
            'nd_score': (5 * mean_ap + sum(tp_scores.values())) / 10}


def test_matches_slow_reference_on_random_cases():
    rng = np.random.default_rng(1)
    for i in range(120):
        case = random_case(rng, exact=True)
        got = nm.evaluate(case['gt'], case['results'], filter=case['filter'])
        want = ref_evaluate(case['gt'], case['results'], filter=case['filter'])
        assert max_abs_diff(got, want) <= 1e-12, f'case {i}'


#### Hand-derived values ####


def box(x, y, name='car', size=(1.0, 1.0, 1.0), yaw=0.0, vel=(0.0, 0.0), attr=None, **extra):
    """A GT box (global frame); attr defaults to the class's first attribute ('' for barrier/cone)."""
    attr = (nm.CLASS_ATTRIBUTES[name] + ('',))[0] if attr is None else attr
    return {'translation': [float(x), float(y), 0.0], 'size': list(size), 'rotation': nm.yaw_to_quat(yaw).tolist(),
            'velocity': list(vel), 'detection_name': name, 'attribute_name': attr, **extra}


def pred(tok, x, y, score, **kw):
    b = box(x, y, **kw)
    b.pop('num_pts', None)
    return {**b, 'sample_token': tok, 'detection_score': float(score)}


def case(gt_boxes, pred_boxes, ego=(0.0, 0.0, 0.0)):
    """{token: [GT boxes]}, {token: [pred boxes]} -> (gt, results) dicts."""
    gt = {t: {'ego_translation': list(ego), 'boxes': b} for t, b in gt_boxes.items()}
    return gt, {'meta': {'use_camera': True}, 'results': pred_boxes}


def car_ap(gt_boxes, pred_boxes, th='2.0', **kw):
    return nm.evaluate(*case(gt_boxes, pred_boxes), **kw)['label_aps']['car'][th]


def car_tp(gt_boxes, pred_boxes, metric, name='car'):
    return nm.evaluate(*case(gt_boxes, pred_boxes))['label_tp_errors'][name][metric]


def test_perfect_predictions():
    """Every class present and predicted exactly: AP = mAP = 1.0000000000000004, NDS 1.0000000000000002."""
    gt_boxes, preds = {}, {}
    for s in range(3):
        t = f's{s}'
        gt_boxes[t] = [box(5 * i - 20, 3 * s, name=c, vel=(1.0, -0.5)) for i, c in enumerate(nm.CLASS_NAMES)]
        preds[t] = [pred(t, 5 * i - 20, 3 * s, 0.1 + 0.08 * i + 0.01 * s, name=c, vel=(1.0, -0.5))
                    for i, c in enumerate(nm.CLASS_NAMES)]
    m = nm.evaluate(*case(gt_boxes, preds))
    assert all(ap == pytest.approx(1.0000000000000004, abs=1e-12) for a in m['label_aps'].values() for ap in a.values())
    assert m['mean_ap'] == pytest.approx(1.0000000000000004, abs=1e-12)
    assert m['nd_score'] == pytest.approx(1.0000000000000002, abs=1e-12)
    assert all(e == pytest.approx(0, abs=1e-12) for e in m['tp_errors'].values())
    for c, errs in m['label_tp_errors'].items():
        nan = set(nm.NAN_ERRORS.get(c, ()))
        assert {k for k, v in errs.items() if math.isnan(v)} == nan


def test_devkit_ap_cases():
    """The cases of devkit tests/test_algo.py TestAPSimple, with values derived exactly on the grid."""
    car1, car2 = (1, 1), (3, 3)
    assert car_ap({'a': [box(*car1)]}, {'a': [pred('a', *car1, 1.0)]}) == pytest.approx(1, abs=1e-12)
    # One of two detected: prec 1 up to recall 0.5 (k = 11..50), then 0.
    assert car_ap({'a': [box(*car1), box(*car2)]}, {'a': [pred('a', *car1, 1.0)]}) == pytest.approx(40 / 90, abs=1e-12)
    # A trailing FP (the devkit's test expects 1.0 to 1 %): r_100 = 1 takes the precision after it, 0.5.
    assert car_ap({'a': [box(*car1)]}, {'a': [pred('a', *car1, 1.0), pred('a', *car2, 0.7)]}) \
        == pytest.approx((89 * 0.9 + 0.4) / 81, abs=1e-12)
    # An FP with a higher score: prec_k = 0.5 r_k, AP = sum_{k=21..100} (0.005 k - 0.1) / 90 / 0.9 = 0.2.
    assert car_ap({'a': [box(*car2)]}, {'a': [pred('a', *car1, 1.0), pred('a', *car2, 0.7)]}) \
        == pytest.approx(0.2, abs=1e-12)
    # An FP of another class is not a car prediction.
    assert car_ap({'a': [box(*car1)]}, {'a': [pred('a', *car1, 1.0), pred('a', 5, 5, 1.0, name='bicycle')]}) \
        == pytest.approx(1, abs=1e-12)
    two = {'a': [box(*car1)], 'b': [box(*car2)]}
    assert car_ap(two, {'a': [pred('a', *car1, 1.0)], 'b': [pred('b', *car2, 0.7)]}) == pytest.approx(1, abs=1e-12)
    assert car_ap(two, {'a': [pred('a', *car1, 1.0)], 'b': []}) == pytest.approx(40 / 90, abs=1e-12)
    assert car_ap({'a': [box(*car1)], 'b': []}, {'a': [pred('a', *car1, 1.0)]}) == pytest.approx(1, abs=1e-12)
    assert car_ap({'a': []}, {'a': [pred('a', *car1, 1.0)]}) == 0.0
    assert car_ap({'a': [box(*car1)]}, {'a': []}) == 0.0


def test_devkit_tp_cases():
    """devkit TestTPSimple cases, values derived exactly (the devkit checks them to 1 %)."""
    gt1, gt2, gt3 = box(1, 1), box(10, 10, size=(2, 2, 2)), box(20, 20, size=(2, 4, 2))
    p1, p2 = pred('a', 1, 1, 1.0), pred('a', 11, 10, 0.9, size=(2, 2, 2))
    p3, p5 = pred('a', 100, 10, 0.8, size=(2, 2, 2)), pred('a', 21, 20, 0.7, size=(2, 4, 2))
    assert car_tp({'a': [gt2]}, {'a': [p2]}, 'trans_err') == pytest.approx(1, abs=1e-12)
    # Errors 0 then 1 at scores 1.0, 0.9: the curve is r_k - 0.5 beyond recall 0.5 -> sum_{j=1..50} j/100 / 90.
    assert car_tp({'a': [gt1, gt2]}, {'a': [p1, p2]}, 'trans_err') == pytest.approx(12.75 / 90, abs=1e-12)
    # A trailing FP changes nothing: r_100 = 1 takes conf 0.8, below every match -> the final running mean.
    assert car_tp({'a': [gt1, gt2]}, {'a': [p1, p2, p3]}, 'trans_err') == pytest.approx(12.75 / 90, abs=1e-12)
    assert car_tp({'a': [gt2, gt3]}, {'a': [p2, p5]}, 'trans_err') == pytest.approx(1, abs=1e-12)
    # No match within 2 m, or a match of another class only: error 1.
    for m in nm.TP_METRICS:
        assert car_tp({'a': [box(1, 1)]}, {'a': [pred('a', 3, 3, 1.0)]}, m) == 1.0
        assert car_tp({'a': [box(1, 1)]}, {'a': [pred('a', 1, 1, 1.0, name='bicycle')]}, m) == 1.0
        assert car_tp({'a': [box(1, 1)]}, {'a': [pred('a', 1, 1, 0.3)]}, m) == pytest.approx(0, abs=1e-12)


def test_score_ties_follow_file_order():
    """One GT, a TP and an FP at the same score: the box later in the file is processed first (DESIGN.md N3)."""
    tp, fp = pred('a', 0, 0, 0.5), pred('a', 10, 0, 0.5)
    # FP last -> FP first: prec 0.5 r_k -> 0.2.  TP last -> TP first: prec 1 until r_100 = 1 takes 0.5.
    assert car_ap({'a': [box(0, 0)]}, {'a': [tp, fp]}) == pytest.approx(0.2, abs=1e-12)
    assert car_ap({'a': [box(0, 0)]}, {'a': [fp, tp]}) == pytest.approx((89 * 0.9 + 0.4) / 81, abs=1e-12)
    # Ties across samples: results order counts, then list order.
    gt = {'a': [box(0, 0)], 'b': []}
    assert car_ap(gt, {'a': [tp], 'b': [pred('b', 0, 0, 0.5)]}) == pytest.approx(0.2, abs=1e-12)
    assert car_ap(gt, {'b': [pred('b', 0, 0, 0.5)], 'a': [tp]}) == pytest.approx((89 * 0.9 + 0.4) / 81, abs=1e-12)
    # No envelope: an FP at 0.9 and then the TP at 0.8 also give 0.2 (VOC would give 0.444).
    assert car_ap({'a': [box(0, 0)]}, {'a': [pred('a', 10, 0, 0.9), pred('a', 0, 0, 0.8)]}) \
        == pytest.approx(0.2, abs=1e-12)


def test_greedy_matching_rules():
    # Strict thresholds: exactly 0.5 m does not match at 0.5 but does at 1.0.
    gt, p = {'a': [box(0, 0)]}, {'a': [pred('a', 0.5, 0, 1.0)]}
    assert car_ap(gt, p, '0.5') == 0.0 and car_ap(gt, p, '1.0') == pytest.approx(1, abs=1e-12)
    # Equally near GT: the first-listed is taken; the trans error tells which (both at 1 m, errors equal),
    # so use the attribute: the first GT has the prediction's attribute.
    gts = {'a': [box(-1, 0, attr='vehicle.moving'), box(1, 0, attr='vehicle.parked')]}
    assert car_tp(gts, {'a': [pred('a', 0, 0, 1.0, attr='vehicle.moving')]}, 'attr_err') == 0.0
    gts = {'a': [box(1, 0, attr='vehicle.parked'), box(-1, 0, attr='vehicle.moving')]}
    assert car_tp(gts, {'a': [pred('a', 0, 0, 1.0, attr='vehicle.moving')]}, 'attr_err') == 1.0
    # Greedy, not optimal: at 1 m the higher score takes its nearest GT (0.7 m), which leaves the other
    # prediction none (2.1 m), although both could match. Recall 0.5 then a trailing FP: prec_50 = 0.5.
    gts = {'a': [box(0, 0), box(1.6, 0)]}
    preds = {'a': [pred('a', 0.7, 0, 0.9), pred('a', -0.5, 0, 0.8)]}
    assert car_ap(gts, preds, '1.0') == pytest.approx((39 * 0.9 + 0.4) / 81, abs=1e-12)
    # Matching uses the prediction's own sample only.
    assert car_ap({'a': [box(0, 0)], 'b': []}, {'b': [pred('b', 0, 0, 1.0)]}) == 0.0


def test_borderline_distances_decided_like_center_distance():
    """Distances whose last bit decides are settled by np.linalg.norm(pred_xy - gt_xy), the devkit's
    center_distance (a BLAS dot, fused multiply-add on most CPUs, so not always sqrt(dx·dx + dy·dy))."""
    dx, dy = 1.8868830429336254, 0.6630779609439167  # |(dx, dy)| = 2 in exact arithmetic
    assert math.sqrt(dx * dx + dy * dy) == 2.0       # plain evaluation: on the threshold, no match
    matched = np.linalg.norm(np.array([dx, dy]) - np.array([0.0, 0.0])) < 2.0
    assert car_ap({'a': [box(0, 0)]}, {'a': [pred('a', dx, dy, 0.9)]}) == pytest.approx(float(matched), abs=1e-12)
    # Two GT mirrored about the diagonal are equally near in exact and plain arithmetic; the nearer by
    # np.linalg.norm wins (the first-listed if equal), seen through which attribute is matched.
    a, b = 0.9084732054199987, 0.5452751939024452
    d1 = np.linalg.norm(np.array([0.0, 0.0]) - np.array([-a, -b]))
    d2 = np.linalg.norm(np.array([0.0, 0.0]) - np.array([-b, -a]))
    gts = {'a': [box(-a, -b, attr='vehicle.parked'), box(-b, -a, attr='vehicle.moving')]}
    err = car_tp(gts, {'a': [pred('a', 0, 0, 0.9, attr='vehicle.parked')]}, 'attr_err')
    assert err == (0.0 if d1 <= d2 else 1.0)


def test_recall_grid_ulps():
    """r_k = k·0.01 (one ulp above k/100 for ten k): 7 of 10 found never reaches r_70 (DESIGN.md N6)."""
    assert [nm.RECALL_GRID[k] == k * 0.01 for k in range(100)] == [True] * 100 and nm.RECALL_GRID[100] == 1.0
    assert [k for k in range(101) if nm.RECALL_GRID[k] > k / 100] == [35, 41, 47, 57, 69, 70, 82, 83, 94, 95]
    gts = {'a': [box(5 * i, 0) for i in range(10)]}
    assert car_ap(gts, {'a': [pred('a', 5 * i, 0, 0.9) for i in range(7)]}) == pytest.approx(59 / 90, abs=1e-12)
    assert car_ap(gts, {'a': [pred('a', 5 * i, 0, 0.9) for i in range(6)]}) == pytest.approx(50 / 90, abs=1e-12)


def test_equal_scores_take_the_first_processed_match():
    """10 matches 0.1..1.0 m off at one score: every conf_k is that score -> the error of the last-listed."""
    gts = {'a': [box(5 * i, 0) for i in range(10)]}
    preds = {'a': [pred('a', 5 * i + 0.1 * (i + 1), 0, 0.5) for i in range(10)]}
    assert car_tp(gts, preds, 'trans_err') == pytest.approx(1.0, abs=1e-12)


def test_nan_velocities_are_skipped():
    """Three NaN predicted velocities, then one with error 2 m/s: the running mean is 0, 0, 0, 2 and the
    curve 8 (r_k - 0.75) beyond recall 0.75 -> 0.08 · sum_{j=1..25} j / 90 = 26/90 (not 2)."""
    nan = (float('nan'), 0.0)
    gts = {'a': [box(10 * i, 0) for i in range(4)]}
    preds = {'a': [pred('a', 10 * i, 0, 0.9 - 0.1 * i, vel=nan if i < 3 else (2.0, 0.0)) for i in range(4)]}
    assert car_tp(gts, preds, 'vel_err') == pytest.approx(26 / 90, abs=1e-12)
    # NaN GT velocity for every match -> all NaN -> 1.0.
    gts = {'a': [box(0, 0, vel=nan)]}
    assert car_tp(gts, {'a': [pred('a', 0, 0, 0.9)]}, 'vel_err') == 1.0


def test_each_error_alone():
    one = {'a': [box(0, 0)]}
    assert car_tp(one, {'a': [pred('a', 0.6, 0.8, 0.9)]}, 'trans_err') == pytest.approx(1.0, abs=1e-12)
    assert car_tp(one, {'a': [pred('a', 0, 0, 0.9, size=(2.0, 1.0, 1.0))]}, 'scale_err') \
        == pytest.approx(0.5, abs=1e-12)
    assert car_tp({'a': [box(0, 0, size=(1, 2, 1))]}, {'a': [pred('a', 0, 0, 0.9, size=(2, 1, 1))]}, 'scale_err') \
        == pytest.approx(1 - 1 / 3, abs=1e-12)  # w/l swapped: intersection 1, union 3
    assert car_tp(one, {'a': [pred('a', 0, 0, 0.9, yaw=0.3)]}, 'orient_err') == pytest.approx(0.3, abs=1e-12)
    wrap = {'a': [box(0, 0, yaw=math.pi - 0.1)]}
    assert car_tp(wrap, {'a': [pred('a', 0, 0, 0.9, yaw=-math.pi + 0.1)]}, 'orient_err') \
        == pytest.approx(0.2, abs=1e-12)
    assert car_tp(one, {'a': [pred('a', 0, 0, 0.9, yaw=math.pi)]}, 'orient_err') == pytest.approx(math.pi, abs=1e-12)
    bar = {'a': [box(0, 0, name='barrier')]}
    assert car_tp(bar, {'a': [pred('a', 0, 0, 0.9, name='barrier', yaw=math.pi)]}, 'orient_err', 'barrier') \
        == pytest.approx(0, abs=1e-12)  # period pi
    assert car_tp(bar, {'a': [pred('a', 0, 0, 0.9, name='barrier', yaw=2.0)]}, 'orient_err', 'barrier') \
        == pytest.approx(math.pi - 2.0, abs=1e-12)
    m = nm.evaluate(*case(one, {'a': [pred('a', 0, 0, 0.9, vel=(3.0, 4.0))]}))
    assert m['label_tp_errors']['car']['vel_err'] == pytest.approx(5.0, abs=1e-12)  # not clipped here
    assert m['tp_errors']['vel_err'] == pytest.approx((5 + 7) / 8, abs=1e-12) and m['tp_scores']['vel_err'] == 0.0
    assert car_tp(one, {'a': [pred('a', 0, 0, 0.9, attr='vehicle.stopped')]}, 'attr_err') == 1.0
    assert car_tp(one, {'a': [pred('a', 0, 0, 0.9, attr='')]}, 'attr_err') == 1.0
    assert car_tp({'a': [box(0, 0, attr='')]}, {'a': [pred('a', 0, 0, 0.9)]}, 'attr_err') == 1.0  # all NaN
    # Tilted quaternion: yaw of R·e_x, not 2·atan2(qz, qw); scale and sign are irrelevant.
    q = -2.0 * nm.quat_multiply(nm.yaw_to_quat(0.4), [math.cos(0.2), math.sin(0.2), 0, 0])
    tilted = {**pred('a', 0, 0, 0.9), 'rotation': q.tolist()}
    assert car_tp(one, {'a': [tilted]}, 'orient_err') == pytest.approx(0.4, abs=1e-12)


def test_score_zero_matches_keep_ap_lose_tp():
    m = nm.evaluate(*case({'a': [box(0, 0)]}, {'a': [pred('a', 0, 0, 0.0)]}))
    assert m['label_aps']['car']['2.0'] == pytest.approx(1, abs=1e-12)
    assert all(m['label_tp_errors']['car'][k] == 1.0 for k in nm.TP_METRICS)


def test_absent_classes_count_in_the_means():
    m = nm.evaluate(*case({'a': [box(0, 0)]}, {'a': [pred('a', 0, 0, 0.9)]}))
    assert m['mean_ap'] == pytest.approx(0.1, abs=1e-12)
    want = {'trans_err': 0.9, 'scale_err': 0.9, 'orient_err': 8 / 9, 'vel_err': 7 / 8, 'attr_err': 7 / 8}
    assert m['tp_errors'] == pytest.approx(want, abs=1e-12)
    assert m['nd_score'] == pytest.approx((0.5 + sum(1 - v for v in want.values())) / 10, abs=1e-12)
    assert list(m['label_aps']) == list(nm.CLASS_RANGE) and list(m['label_aps']['car']) == ['0.5', '1.0', '2.0', '4.0']


def test_empty_sets_score_zero():
    empty = nm.evaluate(*case({'a': [box(0, 0)]}, {'a': []}))
    no_gt = nm.evaluate(*case({'a': []}, {'a': [pred('a', 0, 0, 0.9)]}))
    nothing = nm.evaluate(*case({'a': []}, {}))
    for m in (empty, no_gt, nothing):
        assert m['mean_ap'] == 0.0 and m['nd_score'] == 0.0
        assert all(v == 1.0 for v in m['tp_errors'].values())


def test_results_forms_and_layout():
    gt, res = case({'a': [box(0, 0)], 'b': [box(3, 0)]}, {'a': [pred('a', 0.2, 0, 0.9)]})
    full, bare = nm.evaluate(gt, res), nm.evaluate(gt, res['results'])
    assert max_abs_diff(full, bare) == 0 and full['meta'] == {'use_camera': True} and bare['meta'] is None
    assert list(full) == ['label_aps', 'mean_dist_aps', 'mean_ap', 'label_tp_errors', 'tp_errors', 'tp_scores',
                          'nd_score', 'eval_time', 'cfg', 'meta']
    assert full['cfg'] == {'class_range': {c: int(r) for c, r in nm.CLASS_RANGE.items()},
                           'dist_fcn': 'center_distance', 'dist_ths': [0.5, 1.0, 2.0, 4.0], 'dist_th_tp': 2.0,
                           'min_recall': 0.1, 'min_precision': 0.1, 'max_boxes_per_sample': 500,
                           'mean_ap_weight': 5}
    table = nm.format_summary(full)
    marked = {line.split()[0] for line in table.splitlines() if ' * ' in line + ' '}
    assert marked == set(nm.LONG_TAIL) and 'NDS: ' in table and 'mAAE: ' in table


#### Filtering ####


def test_filter_range_borders_and_num_pts():
    """Kept iff 2D ego distance < range (strict), for GT and predictions alike; num_pts 0 dropped."""
    ego = (100.0, 200.0, 0.0)
    for name, r in nm.CLASS_RANGE.items():
        inside = float(np.nextafter(200.0 + r, 0))  # one ulp inside
        gts = [box(100 + r, 200, name=name),                          # exactly on the border: dropped
               box(100, inside, name=name, num_pts=3),                # kept
               box(100 - r + 1, 200, name=name),                      # num_pts missing: kept
               {**box(100, 200 - r + 1, name=name, num_pts=-1), 'translation': [100.0, 201 - r, 50.0]},
               box(110, 200, name=name, num_pts=0)]                   # no points: dropped
        preds = [pred('a', 100 + r, 200, 0.5, name=name), pred('a', 100, inside, 0.9, name=name),
                 pred('a', 100 - r + 1, 200, 0.8, name=name), pred('a', 100, 201 - r, 0.7, name=name),
                 pred('a', 110, 200, 0.1, name=name)]
        gt, res = case({'a': gts}, {'a': preds}, ego=ego)
        on = nm.evaluate(gt, res)['label_aps'][name]
        off = nm.evaluate(gt, res, filter=False)['label_aps'][name]
        # On: 3 GT found at 0.9/0.8/0.7, the border prediction dropped, the num_pts-0 one a trailing FP:
        # r_100 = 1 takes prec 3/4. Off: all five match.
        assert on == pytest.approx({t: (89 * 0.9 + 0.65) / 81 for t in on}, abs=1e-12), name
        assert off == pytest.approx({t: 1.0 for t in off}, abs=1e-12), name


#### Bad input ####

BAD = [  # (what to change, substring of the message)
    (lambda g, r: g.__setitem__('s1', []), "gt: sample 's1': must be an object"),
    (lambda g, r: g['s1'].pop('ego_translation'), "gt: sample 's1': missing key 'ego_translation'"),
    (lambda g, r: g['s1'].__setitem__('boxes', {}), "gt: sample 's1': boxes: must be a list"),
    (lambda g, r: g['s1']['boxes'][1].pop('size'), "gt: sample 's1': box 1: missing key 'size'"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('translation', [1, '2', 3]),
     "box 0: translation: must be a list of 3"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('size', [1, True, 1]), "box 0: size: must be a list of 3 numbers"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('size', [1, 0, 1]), "box 0: size: must be > 0"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('size', [1, -2, 1]), "box 0: size: must be > 0"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('size', [1, math.inf, 1]), "box 0: size: must be finite"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('translation', [math.nan, 0, 0]), "translation: must be finite"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('rotation', [1, 0, 0]), "box 0: rotation: must be a list of 4"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('rotation', [1, 0, 0, math.nan]), "rotation: must be finite"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('velocity', [math.inf, 0]), "velocity: must be finite or NaN"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('detection_name', 'van'), "detection_name: unknown class 'van'"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('detection_name', 3), "detection_name: must be a string"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('attribute_name', 'pedestrian.moving'),
     "box 0: attribute_name: 'pedestrian.moving' is not an attribute of 'car'"),
    (lambda g, r: g['s1']['boxes'][0].__setitem__('num_pts', 2.0), "box 0: num_pts: must be an integer"),
    (lambda g, r: r.pop('results'), "results: missing key 'results'"),
    (lambda g, r: r.__setitem__('results', []), "results: results: must be a JSON object"),
    (lambda g, r: r['results'].__setitem__('s9', []), "results: sample 's9': not a GT sample"),
    (lambda g, r: r['results'].__setitem__('s1', {}), "results: sample 's1': must be a list of boxes"),
    (lambda g, r: r['results'].__setitem__('s1', r['results']['s1'][:1] * 501),
     "sample 's1': 501 boxes, more than the 500"),
    (lambda g, r: r['results']['s1'][0].__setitem__('sample_token', 's2'),
     "results: sample 's1': box 0: sample_token: 's2' differs from its sample key 's1'"),
    (lambda g, r: r['results']['s1'][0].pop('detection_score'), "box 0: missing key 'detection_score'"),
    (lambda g, r: r['results']['s1'][0].__setitem__('detection_score', -0.1), "detection_score: must be >= 0"),
    (lambda g, r: r['results']['s1'][0].__setitem__('detection_score', math.nan), "detection_score: must be a finite"),
    (lambda g, r: r['results']['s1'][0].__setitem__('detection_score', '0.5'), "detection_score: must be a finite"),
    (lambda g, r: r['results']['s1'][0].__setitem__('attribute_name', 'vehicle.moving'),
     "results: sample 's1': box 0: attribute_name: 'vehicle.moving' is not an attribute of 'pedestrian'"),
    (lambda g, r: r['results']['s1'][0].pop('attribute_name'), "box 0: missing key 'attribute_name'"),
    (lambda g, r: r['results']['s1'][0].__setitem__('size', [1, 1]), "box 0: size: must be a list of 3"),
]


def valid_case():
    return case({'s1': [box(0, 0), box(5, 0, name='pedestrian', attr='')], 's2': []},
                {'s1': [pred('s1', 5, 0, 0.9, name='pedestrian'), pred('s1', 0, 0, 0.8)]})


@pytest.mark.parametrize('change,message', BAD, ids=[m for _, m in BAD])
def test_bad_input_raises_value_error(change, message):
    gt, res = valid_case()
    nm.evaluate(gt, res)
    change(gt, res)
    with pytest.raises(ValueError) as e:
        nm.evaluate(gt, res)
    assert message in str(e.value)
    assert '\n' not in str(e.value)


def test_bad_top_level_objects():
    gt, res = valid_case()
    for bad_gt, bad_res, message in (([], res, 'gt: must be a JSON object'), (gt, [], 'results: must be a JSON object'),
                                     (gt, {'results': res['results']}, "results: missing key 'meta'")):
        with pytest.raises(ValueError, match=message):
            nm.evaluate(bad_gt, bad_res)


def test_500_boxes_are_allowed():
    gt, res = valid_case()
    res['results']['s1'] = [pred('s1', i, 0, 0.5) for i in range(500)]
    nm.evaluate(gt, res)


#### Command line and files ####


def run_cli(*args):
    return subprocess.run([sys.executable, nm.__file__, *map(str, args)], capture_output=True, text=True)


def test_cli_writes_metrics_with_nan(tmp_path):
    gt, res = valid_case()
    (tmp_path / 'gt.json').write_text(json.dumps(gt))
    (tmp_path / 'res.json').write_text(json.dumps(res))
    out = run_cli(tmp_path / 'res.json', '--gt', tmp_path / 'gt.json', '--out', tmp_path / 'm.json')
    assert out.returncode == 0, out.stderr
    assert 'mAP: ' in out.stdout and 'NDS: ' in out.stdout and 'bus *' in out.stdout
    text = (tmp_path / 'm.json').read_text()
    assert '"attr_err": NaN' in text
    written = json.loads(text)
    assert max_abs_diff(written, nm.evaluate(gt, res)) == 0
    assert sorted(os.listdir(tmp_path)) == ['gt.json', 'm.json', 'res.json']  # no temp file left
    default = run_cli(tmp_path / 'res.json', '--gt', tmp_path / 'gt.json', '--no-filter')
    assert default.returncode == 0 and (tmp_path / 'metrics_summary.json').exists()


def test_cli_bad_input_one_line_exit_2(tmp_path):
    gt, res = valid_case()
    (tmp_path / 'gt.json').write_text(json.dumps(gt))
    (tmp_path / 'res.json').write_text(json.dumps(res))
    (tmp_path / 'broken.json').write_text('{"meta": {}, "results": {')
    res['results']['s1'][1]['size'] = [1, 0, 1]
    (tmp_path / 'bad.json').write_text(json.dumps(res))
    cases = [((tmp_path / 'res.json', '--gt', tmp_path / 'nope.json'), 'nope.json: cannot read the GT file'),
             ((tmp_path / 'broken.json', '--gt', tmp_path / 'gt.json'), 'broken.json: invalid JSON'),
             ((tmp_path / 'bad.json', '--gt', tmp_path / 'gt.json'), "bad.json: sample 's1': box 1: size: must be > 0"),
             ((tmp_path / 'res.json', '--gt', tmp_path), 'cannot read the GT file'),  # a folder: unreadable
             ((tmp_path / 'gt.json', '--gt', tmp_path / 'gt.json'), "gt.json: missing key 'meta'"),
             ((tmp_path / 'res.json',), 'the following arguments are required: --gt')]
    for args, message in cases:
        out = run_cli(*args)
        assert out.returncode == 2 and out.stdout == ''
        assert len(out.stderr.strip().splitlines()) == 1 and message in out.stderr, out.stderr


def test_load_gt_and_results(tmp_path):
    gt, res = valid_case()
    (tmp_path / 'gt.json').write_text(json.dumps(gt))
    (tmp_path / 'res.json').write_text(json.dumps(res))
    assert nm.load_gt(tmp_path / 'gt.json') == gt and nm.load_results(tmp_path / 'res.json', gt) == res
    res['results']['s3'] = []
    (tmp_path / 'res.json').write_text(json.dumps(res))
    nm.load_results(tmp_path / 'res.json')
    with pytest.raises(ValueError, match="sample 's3': not a GT sample"):
        nm.load_results(tmp_path / 'res.json', gt)
    with pytest.raises(ValueError, match='cannot read the GT file'):
        nm.load_gt(tmp_path / 'missing.json')


#### Frame conversions ####

N015_LIDAR2EGO = nm.transform_matrix([0.943713, 0.0, 1.84023],
                                     [0.7077955119163518, -0.006492242056004365, 0.010646214713995808,
                                      -0.7063073142877817])
EGO2GLOBAL = nm.transform_matrix([600.0, 1600.0, 0.0], nm.yaw_to_quat(math.radians(30)))


def test_export_fixture():
    """Export fixture (DESIGN.md: Boxes and the box code; values derived with the devkit Box class)."""
    lidar_box = [[0.0, 20.0, -0.94, 1.95, 4.62, 1.73, math.pi / 2, 0.0, 5.0]]
    g = nm.boxes_to_global(lidar_box, N015_LIDAR2EGO, EGO2GLOBAL)
    assert g['translation'][0] == pytest.approx([618.088422, 1610.499948, 0.415935], abs=1e-6)
    assert g['rotation'][0] == pytest.approx([0.965577833, -0.000299339, 0.012466013, 0.259815237], abs=1e-9)
    assert math.degrees(nm.quaternion_yaw(g['rotation'][0])) == pytest.approx(30.1247, abs=1e-4)
    assert g['velocity'][0] == pytest.approx([4.323406, 2.508681], abs=1e-6)
    assert math.dist(g['translation'][0][:2], EGO2GLOBAL[:2, 3]) == pytest.approx(20.915, abs=1e-3)
    back = nm.boxes_from_global(g['translation'], g['size'], g['rotation'], g['velocity'],
                                N015_LIDAR2EGO, EGO2GLOBAL)
    assert back[0, :7] == pytest.approx(lidar_box[0][:7], abs=1e-9)
    assert back[0, 7:] == pytest.approx([0.0, 5.0], abs=0.01)  # the dropped vertical component (tilt)


def test_round_trip_and_perfect_export():
    rng = np.random.default_rng(3)
    boxes = np.concatenate([rng.uniform(-40, 40, (20, 2)), rng.uniform(-2, 0, (20, 1)), rng.uniform(0.5, 4, (20, 3)),
                            rng.uniform(-np.pi, np.pi, (20, 1)), rng.normal(0, 3, (20, 2))], 1)
    flat = nm.transform_matrix([0.9, 0, 1.8], nm.yaw_to_quat(-math.pi / 2))  # no tilt: velocity exact too
    g = nm.boxes_to_global(boxes, flat, EGO2GLOBAL)
    back = nm.boxes_from_global(g['translation'], g['size'], g['rotation'], g['velocity'], flat, EGO2GLOBAL)
    yaw_err = np.abs(np.remainder(back[:, 6] - boxes[:, 6] + np.pi, 2 * np.pi) - np.pi)
    assert np.abs(np.delete(back - boxes, 6, 1)).max() < 1e-9 and yaw_err.max() < 1e-9
    labels = np.arange(20) % 10
    entry = nm.gt_entry(boxes, labels, [nm.default_attribute(nm.CLASS_NAMES[c], v)
                                        for c, v in zip(labels, g['velocity'])],
                        [5] * 20, N015_LIDAR2EGO, EGO2GLOBAL)
    res = nm.result_boxes('t', boxes, np.linspace(0.2, 0.9, 20), labels, N015_LIDAR2EGO, EGO2GLOBAL)
    m = nm.evaluate({'t': entry}, {'meta': {}, 'results': {'t': res}}, filter=False)
    assert m['mean_ap'] == pytest.approx(1, abs=1e-12) and m['tp_errors']['attr_err'] == pytest.approx(0, abs=1e-12)


def test_default_attribute_threshold_is_strict():
    assert nm.default_attribute('car', (0.2, 0.0)) == 'vehicle.parked'
    assert nm.default_attribute('car', (0.2001, 0.0)) == 'vehicle.moving'
    assert nm.default_attribute('bus', (0.0, 0.0)) == 'vehicle.stopped'
    assert nm.default_attribute('pedestrian', (0.1, 0.1)) == 'pedestrian.standing'
    assert nm.default_attribute('bicycle', (1.0, 0.0)) == 'cycle.with_rider'
    assert nm.default_attribute('barrier', (5.0, 0.0)) == ''
