"""evaluate.py's diagnostics beyond the devkit (moving_speed, velocity_by_class, centre_matches) against
hand-computed cases; its inference path is tested with the model's and the training's tests."""
import numpy as np
import pytest

import evaluate
import nuscenes_metrics as nm


def gbox(x, y, v=(0.0, 0.0), name='car', score=None):
    b = {'translation': [float(x), float(y), 0.0], 'size': [2, 4, 1.5], 'rotation': [1, 0, 0, 0], 'velocity': list(v),
         'detection_name': name, 'attribute_name': (nm.CLASS_ATTRIBUTES[name] + ('',))[0]}
    return b if score is None else {**b, 'sample_token': 's0', 'detection_score': score}


def test_moving_speed_hand_computed():
    """evaluate.moving_speed, train.py's 'moving car' line: greedy by score within 2 m, class-wise, moving GT only
    (hand-computed)."""
    gt = {'s0': {'boxes': [gbox(0, 0, (10, 0)), gbox(10, 0, (0, 5)), gbox(20, 0, (0.2, 0)),
                           gbox(30, 0, (3, 0), 'pedestrian'), gbox(40, 0, (float('nan'), float('nan'))),
                           gbox(50, 0, (0, 0))]},
          's1': {'boxes': []}}
    res = {'results': {'s0': [gbox(0.5, 0, (5, 0), score=0.9), gbox(10.3, 0.2, (0, -5), score=0.8),
                              gbox(20, 0, (1, 1), score=0.7),              # a static GT: not counted
                              gbox(0.2, 0, (9, 0), score=0.5),             # its GT is taken, nothing within 2 m
                              gbox(30, 0, (3, 0), 'pedestrian', 0.9),      # another class
                              gbox(41.9, 0, (1, 0), score=0.4),            # NaN velocity GT: not moving
                              gbox(50.5, 0, (0.1, 0), score=0.3)],         # a static GT, predicted static
                       's1': [gbox(0, 0, (1, 0), score=0.9)]}}
    r = evaluate.moving_speed(gt, res)
    assert r['n'] == 2 and r['gt_speed'] == 7.5 and r['pred_speed'] == 5.0
    assert r['ratio'] == pytest.approx(0.75) and r['aligned'] == 0.5
    # static (<= 0.2 m/s, the attribute's bound; NaN is not static): the GT at x = 20 (pred 1.41 m/s) and x = 50
    assert r['static_n'] == 2 and r['static_speed'] == pytest.approx((2 ** 0.5 + 0.1) / 2)
    assert r['static_moving'] == 0.5
    assert r['stopped'] == 0.0 and r['passed_ratio'] == pytest.approx(0.75)    # both moving ones predicted moving
    halted = evaluate.moving_speed({'s': {'boxes': [gbox(0, 0, (4, 0)), gbox(9, 0, (0, 8))]}},
                              {'s': [gbox(0, 0, (0.1, 0), score=0.9), gbox(9, 0, (0, 2), score=0.8)]})
    assert halted['stopped'] == 0.5 and halted['passed_ratio'] == pytest.approx(0.25)
    assert evaluate.moving_speed(gt, res, name='pedestrian')['ratio'] == pytest.approx(1.0)
    assert evaluate.moving_speed({'s1': {'boxes': []}}, res)['n'] == 0
    assert 'n 2' in evaluate.format_moving_speed(r)


def test_velocity_by_class_splits_mave():
    """Each class's AVE is the devkit's, their mean is mAVE, and the moving columns are moving_speed of that class."""
    gt = {'s0': {'ego_translation': [0.0, 0.0, 0.0],
                 'boxes': [gbox(0, 0, (6.0, 0.0)), dict(gbox(20, 0, (0.0, 4.0), 'truck'), size=[2.0, 6.0, 3.0]),
                           gbox(40, 0, name='barrier')]}}
    res = {'meta': {'use_camera': True},
           'results': {'s0': [gbox(0, 0, (6.0, 0.0), score=0.9),
                              dict(gbox(20, 0, name='truck', score=0.8), size=[2.0, 6.0, 3.0]),
                              gbox(40, 0, name='barrier', score=0.7)]}}
    m = nm.evaluate(gt, res)
    rows = evaluate.velocity_by_class(m, gt, res)
    assert list(rows) == [c for c in nm.CLASS_NAMES if c not in ('barrier', 'traffic_cone')]
    assert rows['car']['ave'] == pytest.approx(0.0, abs=1e-12) and rows['truck']['ave'] == pytest.approx(4.0)
    assert np.mean([r['ave'] for r in rows.values()]) == pytest.approx(m['tp_errors']['vel_err'], abs=1e-12)
    assert rows['car']['n'] == 1 and rows['car']['ratio'] == pytest.approx(1.0) and rows['car']['stopped'] == 0.0
    assert rows['truck']['n'] == 1 and rows['truck']['stopped'] == 1.0 and rows['bus']['n'] == 0
    table = evaluate.format_velocity_by_class(rows).splitlines()
    assert len(table) == 1 + len(rows) and table[2].startswith('truck') and ' 4.00 ' in table[2]


def test_centre_matches_greedy_by_score():
    """The devkit's rule at one threshold: by descending score, the nearest GT not yet taken, strictly within dist."""
    gts = [gbox(0, 0), gbox(3, 0)]
    dets = [gbox(1.2, 0, score=0.5), gbox(0.4, 0, score=0.9), gbox(5.5, 0, score=0.7)]
    assert evaluate.centre_matches(gts, dets) == [(1, 0), (0, 1)]     # det 2 is 2.5 m from GT 1; det 0 takes it, 1.8 m
    assert evaluate.centre_matches(gts, dets, dist=3.0) == [(1, 0), (2, 1)]  # det 2 (score 0.7) comes first now
    assert evaluate.centre_matches(gts, [gbox(2.0, 0, score=0.5)], dist=1.0) == []  # 1 m from GT 1: not strictly within
    assert evaluate.centre_matches([], dets) == [] and evaluate.centre_matches(gts, []) == []
