"""experiments.py without training: statistics against hand values, the Table 2 order and counts, the report
(tables, analysis markers), resumability decisions on fake run directories, the thread-pool run of the set on
stand-in subprocesses, and the command line's bad-input handling."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

import experiments as ex
import nuscenes_metrics as nm
import tables

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def fake_metrics(nds, mean_ap, tp=0.5, aps=None):
    """A metrics_summary-shaped dict: given NDS / mAP, every TP error = tp, per-class AP from aps (default 0)."""
    aps = aps or {}
    return {'nd_score': nds, 'mean_ap': mean_ap, 'tp_errors': {m: tp for m in nm.TP_METRICS},
            'mean_dist_aps': {c: aps.get(c, 0.0) for c in nm.CLASS_NAMES}}


def fake_run(metrics, mask=None, steps=10):
    return {'summary': {'steps': steps, 'wall_seconds': 12.0, 'command': 'python train.py'}, 'metrics': metrics,
            'mask': mask, 'losses': [{'step': s, 'loss': 3.0, 'loss_cls': 1.0, 'd0.loss_cls': 2.0} for s in (5, 10)]}


def fake_ctx(runs, seeds=(0, 1, 2)):
    counts = {c: {'instances': i + 1, 'boxes': 3 * (i + 1), 'evaluated': 2 * (i + 1)}
              for i, c in enumerate(nm.CLASS_NAMES)}
    return {'runs': runs, 'seeds': list(seeds), 'setup': {'Preset': '`smoke`', 'Training': '10 steps'},
            'commands': {k: f'python experiments.py #{k}' for k in
                         ('all', 'lm', 'long', 'table1', 'table2', 'table3', 'table4', 'table5', 'temporal',
                          'probe', 'efficiency')},
            'counts': counts, 'efficiency': None, 'missing': [], 'lm_missing': ex.missing_runs(runs, seeds)[1]}


def three_seed_runs():
    """baseline NDS 0.1/0.2/0.3, clip 0.13/0.22/0.31 (Δ 0.03/0.02/0.01); gtbev = baseline + 0.01."""
    runs = {}
    for s, (b, c) in enumerate(((0.1, 0.13), (0.2, 0.22), (0.3, 0.31))):
        runs[('baseline', s)] = fake_run(fake_metrics(b, b / 2, aps={'bus': b}), mask=fake_metrics(b - 0.05, b / 4))
        runs[('clip', s)] = fake_run(fake_metrics(c, c / 2, aps={'bus': c}), mask=fake_metrics(c - 0.02, c / 4))
        runs[('gtbev', s)] = fake_run(fake_metrics(b + 0.01, b / 2))
    return runs


#### Statistics ####


def test_mean_std_against_hand_values():
    mean, std, n = tables.mean_std([0.1, 0.2, 0.3])
    assert (n, mean) == (3, pytest.approx(0.2)) and std == pytest.approx(0.1)  # sqrt(((.1)² + 0 + (.1)²) / 2)
    assert tables.mean_std([0.5]) == (0.5, None, 1) and tables.mean_std([]) == (None, None, 0)
    assert tables.fmt_mean_std([0.1, 0.2, 0.3]) == '0.200 ± 0.100'
    assert tables.fmt_mean_std([0.5]) == '0.500' and tables.fmt_mean_std([]) == '–'
    assert tables.fmt_mean_std([-0.01, -0.03], signed=True) == '-0.020 ± 0.014'


def test_paired_difference_and_t_test_against_hand_values():
    a, b = {0: 0.30, 1: 0.50, 2: 0.40, 7: 9.0}, {0: 0.29, 1: 0.48, 2: 0.37}  # seed 7 unpaired: ignored
    d = tables.paired_difference(a, b)
    assert d['seeds'] == [0, 1, 2] and d['n'] == 3 and d['better'] == 3
    assert d['mean'] == pytest.approx(0.02) and d['std'] == pytest.approx(0.01)
    t = 0.02 / (0.01 / math.sqrt(3))
    assert d['p'] == pytest.approx(1 - t / math.sqrt(t * t + 2), rel=1e-6)  # Student t, 2 dof: closed form
    assert tables.spread_verdict(d) == 'beyond the seed spread'
    assert tables.fmt_difference(d) == '+0.020 ± 0.010 (n=3, paired)'
    # lower is better (TP errors): a − b > 0 is worse
    assert tables.paired_difference(a, b, higher_is_better=False)['better'] == 0
    wide = tables.paired_difference({0: 0.1, 1: 0.3}, {0: 0.2, 1: 0.1})  # Δ = -0.1, +0.2: mean 0.05, std 0.212
    assert tables.spread_verdict(wide) == 'within the seed spread' and wide['better'] == 1
    assert tables.spread_verdict(tables.paired_difference({0: 1.0}, {0: 0.5})) == 'one seed: no spread to compare with'
    assert tables.spread_verdict(tables.paired_difference({}, {0: 0.5})) == 'no paired seeds'


def test_long_tail_map_and_class_order():
    m = fake_metrics(0.3, 0.2, aps={'construction_vehicle': 0.1, 'bus': 0.2, 'motorcycle': 0.3, 'bicycle': 0.4,
                                    'trailer': 0.5, 'car': 0.9})
    assert tables.long_tail_map(m) == pytest.approx(0.3)
    assert tables.metric(m, 'LT mAP') == pytest.approx(0.3) and tables.metric(m, 'mATE') == 0.5 and tables.metric(m, 'car') == 0.9
    counts = {'car': 50, 'truck': 9, 'construction_vehicle': 3, 'bus': 1, 'trailer': 3, 'barrier': 20,
              'motorcycle': 2, 'bicycle': 0, 'pedestrian': 30, 'traffic_cone': 9}
    # long-tail first by ascending count (ties: CLASS_NAMES order, construction_vehicle before trailer)
    assert tables.class_order(counts) == ['bicycle', 'bus', 'motorcycle', 'construction_vehicle', 'trailer',
                                      'truck', 'traffic_cone', 'barrier', 'pedestrian', 'car']


def test_report_temporal_ablation_and_probe_sections():
    """The temporal ablation table (clip vs clip-single, paired per seed) and the probe table, hand values."""
    runs = three_seed_runs()
    for s, nds in enumerate((0.11, 0.20, 0.30)):  # clip 0.13/0.22/0.31: Δ NDS 0.02/0.02/0.01
        runs[('clip-single', s)] = fake_run(fake_metrics(nds, nds / 2, tp=0.9))
    ctx = fake_ctx(runs)
    text = tables.render_report(ctx)
    assert '## Temporal ablation' in text and 'Not measured yet.' in text.split('### Time-reversal probe')[1][:1200]
    row = next(line for line in text.splitlines() if line.startswith('| Δ (history − none)'))
    assert '+0.017 ± 0.006 (n=3, paired)' in row          # NDS: mean of 0.02, 0.02, 0.01; std 0.00577
    assert '-0.400 ± 0.000 (n=3, paired)' in row          # mAVE 0.5 vs 0.9 (lower is better)
    probe = {'steps': 450, 'moving_gt': 17, 'flip': 0.912, 'cos_forward': 0.99, 'cos_reversed': 0.98,
             'mean_speed': 4.86}
    ctx['probe'] = {'bevformer': probe}
    text = tables.render_report(ctx)
    assert "| BEVFormer's | 450 | 17 | 0.912 | 0.990 | 0.980 |" in text
    assert 'flip 0.912 of the target (4.43 of 4.86 m/s over 17 moving GT)' in ex.format_probe(probe)


#### Report ####


def test_report_tables_hold_the_hand_computed_values():
    text = tables.render_report(fake_ctx(three_seed_runs()))
    t1 = text[text.index('## Table 1'):text.index('## Table 2')]
    assert '| BEVFormer (baseline) | - | 3 | 0.200 ± 0.100 | 0.100 ± 0.050 | 0.500 ± 0.000 |' in t1
    assert '| CLIP-BEVFormer | MLP | 3 | 0.220 ± 0.090 |' in t1
    t2 = text[text.index('## Table 2'):text.index('## Table 3')]
    rows = [r.split(' | ')[0].lstrip('| ') for r in t2.splitlines() if r.startswith('| ') and 'Class' not in r]
    assert rows[:5] == [c + ' *' for c in tables.class_order({c: i + 1 for i, c in enumerate(nm.CLASS_NAMES)})[:5]]
    assert '| bus * | 4 | 7.3 % | 12 | 8 | 0.200 ± 0.100 | 0.220 ± 0.090 | +0.020 ± 0.010 (n=3, paired) |' in t2
    t3 = text[text.index('## Table 3'):text.index('## Table 4')]
    assert '| BEVFormer (baseline) | drop | 3 | -0.050 ± 0.000 |' in t3
    assert '| CLIP-BEVFormer | drop | 3 | -0.020 ± 0.000 |' in t3
    t4 = text[text.index('## Table 4'):text.index('## Table 5')]  # no LM run yet: the MLP rows and what is left
    assert '| MLP | digit | 3 | 0.220 ± 0.090 | 0.110 ± 0.045 | 0.044 ± 0.018 | – | – |' in t4
    assert '| LM (MiniLM) | semantic | 0 | – | – | – | – | – |' in t4 and 'Not run yet: lm-digit-s0,' in t4
    t5 = text[text.index('## Table 5'):text.index('## Efficiency')]
    assert '| MLP | BEV | 3 | 0.210 ± 0.100 |' in t5 and 'LM (MiniLM)' not in t5
    facts = text[text.index('### Computed facts'):]
    assert '- NDS = +0.020 ± 0.010 (n=3, paired): beyond the seed spread; better in 3/3 seeds;' in facts
    assert 'NDS drop when masked, CLIP drop − baseline drop (> 0: CLIP loses less) = +0.030 ± 0.000' in facts
    assert 'L_base 3.000' in facts  # loss_cls + d0.loss_cls of the last quarter
    assert tables.ANALYSIS_BEGIN + tables.NO_INTERPRETATION + tables.ANALYSIS_END in text
    assert 'CLIP-BEVFormer, LM' not in t2 + t3  # no LM run: no LM column or row


def test_report_lm_column_of_table_2_lm_row_of_table_3_and_the_rounded_box_row():
    """The paper's LM rows of Tables 2 and 3 once lm-semantic has run, Table 4's rounded-box row paired against
    MLP digit, their facts, and the section on what is not reproduced before the setup; hand values."""
    runs = three_seed_runs()  # baseline NDS / bus AP 0.1 / 0.2 / 0.3, clip 0.13 / 0.22 / 0.31
    for s, m in enumerate((0.15, 0.22, 0.32)):
        runs[('lm-semantic', s)] = fake_run(fake_metrics(m, m / 2, aps={'bus': m + 0.01}),
                                            mask=fake_metrics(m - 0.01, m / 4))
        c = runs[('clip', s)]['metrics']['nd_score']
        runs[('clip-rounded', s)] = fake_run(fake_metrics(c - 0.01, c / 2))
    text = tables.render_report(fake_ctx(runs))
    assert text.index('## What is not reproduced, and why') < text.index('## Setup')
    assert all(w in text.split('## Setup')[0] for w in ('Base columns', 'Table 6', 'GPT-2', 'CLIP-LM', 'nuScenes'))
    t2 = text[text.index('## Table 2'):text.index('## Table 3')]
    # LM bus AP 0.16 / 0.23 / 0.33: mean 0.24, std 0.0854; Δ vs baseline 0.06 / 0.03 / 0.03: 0.04 ± 0.0173
    assert ('| bus * | 4 | 7.3 % | 12 | 8 | 0.200 ± 0.100 | 0.220 ± 0.090 | +0.020 ± 0.010 (n=3, paired) | '
            '0.240 ± 0.085 | +0.040 ± 0.017 (n=3, paired) |') in t2
    assert '| CLIP-BEVFormer, LM AP | Δ |' in t2
    t3 = text[text.index('## Table 3'):text.index('## Table 4')]
    assert '| CLIP-BEVFormer, LM | all 6 | 3 | 0.230 ± 0.085 |' in t3
    assert '| CLIP-BEVFormer, LM | drop | 3 | -0.010 ± 0.000 |' in t3
    t4 = text[text.index('## Table 4'):text.index('## Table 5')]
    assert '| MLP | digit, rounded box | 3 | 0.210 ± 0.090 | 0.110 ± 0.045 | 0.000 ± 0.000 | -0.010 ± 0.000 (n=3' in t4
    facts = text[text.index('### Computed facts'):]
    assert 'NDS drop when masked, LM drop − baseline drop (> 0: LM loses less) = +0.040 ± 0.000' in facts
    assert '- MLP rounded box − MLP exact box, NDS = -0.010 ± 0.000 (n=3, paired)' in facts
    assert '- LT mAP, LM − baseline = ' in facts


def test_report_lm_rows_of_tables_1_4_5_hold_the_hand_computed_values():
    """Once LM runs exist: Table 4's rows paired against MLP digit, the LM row of Table 1, the LM rows of Table 5
    in the paper's order, and their facts; a variant with one seed only shows without a spread."""
    runs = three_seed_runs()  # clip NDS 0.13 / 0.22 / 0.31, gtbev 0.11 / 0.21 / 0.31
    for s, (d, m, g) in enumerate(((0.12, 0.15, 0.115), (0.21, 0.22, 0.215), (0.30, 0.32, 0.315))):
        runs[('lm-digit', s)] = fake_run(fake_metrics(d, d / 2))
        runs[('lm-semantic', s)] = fake_run(fake_metrics(m, m / 2))
        runs[('lm-gtbev', s)] = fake_run(fake_metrics(g, g / 2))
    runs[('lm-scene', 0)] = fake_run(fake_metrics(0.14, 0.07))
    text = tables.render_report(fake_ctx(runs))
    t1 = text[text.index('## Table 1'):text.index('## Table 2')]
    assert '| CLIP-BEVFormer, LM | LM (MiniLM) | 3 | 0.230 ± 0.085 | 0.115 ± 0.043 |' in t1  # std of .15 .22 .32
    assert sum(line.startswith('| 1 | ') for line in t1.splitlines()) == 3  # per seed: baseline, MLP, LM
    t4 = text[text.index('## Table 4'):text.index('## Table 5')]
    assert ('| LM (MiniLM) | digit | 3 | 0.210 ± 0.090 | 0.105 ± 0.045 | 0.000 ± 0.000 | -0.010 ± 0.000 (n=3, '
            'paired) | -0.005 ± 0.000 (n=3, paired) |') in t4
    assert ('| LM (MiniLM) | semantic | 3 | 0.230 ± 0.085 | 0.115 ± 0.043 | 0.000 ± 0.000 | +0.010 ± 0.010 (n=3'
            in t4)
    assert '| LM (MiniLM) | scene | 1 | 0.140 | 0.070 | 0.000 | +0.010 (n=1' in t4
    assert 'Not run yet: lm-scene-s1, lm-scene-s2.' in t4
    t5 = text[text.index('## Table 5'):text.index('## Temporal ablation')]
    guidance = [line.split(' | ')[:2] for line in t5.splitlines() if line.startswith('| ') and 'GT Enc' not in line]
    assert guidance == [['| -', '-'], ['| MLP', 'BEV'], ['| LM (MiniLM)', 'BEV'], ['| MLP', 'BEV & Dec'],
                        ['| LM (MiniLM)', 'BEV & Dec']]
    assert '| LM (MiniLM) | BEV | 3 | 0.215 ± 0.100 |' in t5
    facts = text[text.index('### Computed facts'):]
    assert '- LM semantic − MLP digit, NDS = +0.010 ± 0.010 (n=3, paired)' in facts  # Δ 0.02, 0, 0.01
    assert '- LM scene − MLP digit, NDS = +0.010 (n=1, paired): one seed: no spread to compare with;' in facts
    assert ('- LM semantic − LM digit, NDS = +0.020 ± 0.010 (n=3, paired): beyond the seed spread; better in 3/3'
            in facts)
    assert '- LM, GT-BEV + GT-QI − LM, GT-BEV only, NDS = +0.015 ± 0.017 (n=3, paired)' in facts  # .035 .005 .005


def test_hand_written_analysis_survives_regeneration(tmp_path):
    path = str(tmp_path / 'EXPERIMENTS.md')
    ctx = fake_ctx(three_seed_runs())
    tables.write_report(path, ctx)
    text = open(path).read()
    mine = '\nCLIP wins here because ... (hand-written)\n\n| a | b |\n'
    open(path, 'w').write(text.replace(tables.NO_INTERPRETATION, mine))
    ctx['runs'][('clip', 0)]['metrics']['nd_score'] = 0.5  # new numbers, same hand-written text
    tables.write_report(path, ctx)
    new = open(path).read()
    assert tables.ANALYSIS_BEGIN + mine + tables.ANALYSIS_END in new and '0.500' in new
    assert tables.extract_analysis(new) == mine and tables.extract_analysis('no markers') is None
    for broken in (tables.ANALYSIS_BEGIN + 'x', tables.ANALYSIS_END + 'x' + tables.ANALYSIS_BEGIN,
                   tables.ANALYSIS_BEGIN * 2 + tables.ANALYSIS_END):
        open(path, 'w').write(broken)
        with pytest.raises(ValueError, match='markers'):
            tables.write_report(path, ctx)
        assert open(path).read() == broken  # untouched
    assert [p for p in os.listdir(tmp_path) if p.startswith('.tmp')] == []


#### Resumability and the scheduler ####


def make_dir(root, name, files):
    d = os.path.join(root, name)
    os.makedirs(d, exist_ok=True)
    for f in files:
        with open(os.path.join(d, f), 'w') as fh:
            fh.write(json.dumps({'nd_score': 0.25, 'mean_ap': 0.125, 'wall_seconds': 3.0, 'steps': 4}))
    return d


def test_resume_decisions_from_the_directory_state(tmp_path):
    root = str(tmp_path)
    done = make_dir(root, 'baseline-s0', ['summary.json', 'checkpoint.pt'])
    half = make_dir(root, 'clip-s0', ['checkpoint.pt', 'log.txt'])
    fresh = make_dir(root, 'gtbev-s0', ['log.txt'])  # crashed before its first checkpoint
    masked = make_dir(root, 'clip-s1', ['summary.json', 'checkpoint.pt', 'metrics_val_maskrandom.json'])
    assert [ex.train_action(d) for d in (done, half, fresh, masked)] == ['skip', 'resume', 'start', 'skip']
    assert ex.train_action(os.path.join(root, 'missing')) == 'start'
    assert [ex.mask_action(d) for d in (done, half, fresh, masked)] == ['run', 'wait', 'wait', 'skip']
    t = os.path.getmtime(os.path.join(masked, 'summary.json'))
    os.utime(os.path.join(masked, 'metrics_val_maskrandom.json'), (t - 60, t - 60))
    assert ex.mask_action(masked) == 'run'  # masked metrics of an earlier training: evaluate again
    os.remove(os.path.join(masked, 'checkpoint.pt'))
    assert ex.mask_action(masked) == 'skip'  # no checkpoint (committed results, clone times): nothing to redo
    os.utime(os.path.join(masked, 'metrics_val_maskrandom.json'), (t, t))
    assert [t.name for t in ex.plan_tasks(root, [0, 1], ['train'], list(tables.DEFAULT_VARIANTS))][4:] == [
        'train gtbev-s0', 'train clip-single-s0', 'train clip-rounded-s0', 'train clip-centre-s0', 'train gtbev-s1',
        'train clip-single-s1', 'train clip-rounded-s1', 'train clip-centre-s1']  # after Table 1's
    tasks = ex.plan_tasks(root, [0, 1], ['train', 'mask'], list(tables.VARIANTS))
    assert [t.name for t in tasks] == [
        'train baseline-s0', 'train clip-s0', 'train baseline-s1', 'train clip-s1', 'train gtbev-s0',
        'train gtbev-s1', 'mask baseline-s0', 'mask clip-s0', 'mask baseline-s1', 'mask clip-s1']
    assert ex.task_state(tasks[6]) == 'blocked'  # its training has not been looked at yet
    tasks[0].result = 'skipped'
    assert ex.task_state(tasks[6]) == 'run'
    only_mask = ex.plan_tasks(root, [0], ['mask'], ['clip'])
    assert [t.name for t in only_mask] == ['mask clip-s0'] and ex.task_state(only_mask[0]) == 'wait'
    cmd = ex.train_argv('smoke', 'gtbev', 3, fresh, 1, ['--steps=5'], resume=True)
    assert cmd[2:] == ['--preset', 'smoke', '--no-gt-qi', '--seed', '3', '--out', fresh, '--steps=5',
                       '--threads=1', '--resume']
    assert ex.selection(None) == (list(ex.STAGES), list(tables.DEFAULT_VARIANTS))
    assert ex.selection(['clip']) == (['train', 'mask'], ['clip'])
    assert ex.selection(['efficiency']) == (['efficiency'], list(tables.DEFAULT_VARIANTS))


def test_scheduler_runs_skips_resumes_and_reports_failures(tmp_path, monkeypatch):
    """Stand-in train.py: a tiny Python command that writes the files a real run writes (or fails)."""
    root = str(tmp_path)
    make_dir(root, 'baseline-s0', ['summary.json', 'checkpoint.pt'])
    make_dir(root, 'clip-s0', ['checkpoint.pt'])
    calls = []

    def fake_train(preset, variant, seed, run_dir, threads, overrides, resume):
        calls.append((variant, seed, resume))
        if variant == 'gtbev':
            return [sys.executable, '-c', 'import sys; print("train.py: error: boom", file=sys.stderr); sys.exit(2)']
        body = f'open({os.path.join(run_dir, "summary.json")!r}, "w").write(\'{{"nd_score": 0.5, "mean_ap": 0.25}}\')'
        return [sys.executable, '-c', body]

    def fake_mask(run_dir, threads):
        body = f'open({os.path.join(run_dir, "metrics_val_maskrandom.json")!r}, "w").write(\'{{"nd_score": 0.4, ' \
               f'"mean_ap": 0.2}}\')'
        return [sys.executable, '-c', body]
    monkeypatch.setattr(ex, 'train_argv', fake_train)
    monkeypatch.setattr(ex, 'mask_argv', fake_mask)
    lines = []
    tasks = ex.plan_tasks(root, [0], ['train', 'mask'], list(tables.VARIANTS))
    failed = ex.run_tasks(tasks, 'smoke', 1, [], jobs=2, log=lines.append)
    assert failed == 1 and calls == [('clip', 0, True), ('gtbev', 0, False)]  # baseline-s0 skipped
    by_name = {t.name: t.result for t in tasks}
    assert by_name == {'train baseline-s0': 'skipped', 'train clip-s0': 'done', 'train gtbev-s0': 'failed',
                       'mask baseline-s0': 'done', 'mask clip-s0': 'done'}
    assert len(lines) == 5 and all(line.startswith(f'[{i + 1}/5]') for i, line in enumerate(lines))
    assert any('FAILED (exit 2)' in x and 'train.py: error: boom' in x for x in lines)
    assert any('clip-s0' in x and 'done (resumed)' in x and 'NDS 0.5000' in x for x in lines)
    # second pass: everything done is skipped; the failed run is started again
    calls.clear()
    lines.clear()
    ex.run_tasks(ex.plan_tasks(root, [0], ['train', 'mask'], list(tables.VARIANTS)), 'smoke', 1, [], jobs=1,
                 log=lines.append)
    assert calls == [('gtbev', 0, False)] and sum('skipped' in x for x in lines) == 4


def test_plan_refuses_another_config_in_the_same_out(tmp_path):
    out = str(tmp_path / 'set')
    ex.check_plan(out, 'smoke', ['--steps=3'], 0, write=True)
    assert ex.check_plan(out, 'smoke', ['--steps=3', '--log_every=2'], 1, write=True)['preset'] == 'smoke'
    with pytest.raises(ex.config.UsageError, match='steps'):
        ex.check_plan(out, 'smoke', ['--steps=4'], 0, write=True)
    with pytest.raises(ex.config.UsageError, match='preset'):
        ex.check_plan(out, 'tiny', [], 0, write=True)
    # a plan written before a TrainConfig field existed: that field matches at its default only
    plan = json.load(open(os.path.join(out, 'plan.json')))
    del plan['config']['gt_pool_grid']
    ex.write_json(os.path.join(out, 'plan.json'), plan)
    assert ex.check_plan(out, 'smoke', ['--steps=3'], 0, write=True)['preset'] == 'smoke'
    with pytest.raises(ex.config.UsageError, match='gt_pool_grid'):
        ex.check_plan(out, 'smoke', ['--steps=3', '--gt_pool_grid=3'], 0, write=True)


#### Command line ####


def cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, os.path.join(ROOT, 'experiments.py'), *args], capture_output=True,
                          text=True, cwd=cwd, timeout=120)


@pytest.mark.parametrize('args, message', [
    (['--jobs', '3'], '--jobs'),
    (['--seed=1'], '--seeds'),
    (['--gt_qi_weight=0.5'], 'variant'),
    (['--lr=fast'], '--lr'),
    (['--no_such_key=1'], 'no_such_key'),
    (['--only', 'table9'], 'table9'),
    (['--seeds', '1', '1'], 'distinct'),
])
def test_bad_flags_exit_2_with_one_line(args, message, tmp_path, call_main):
    rc, out, err = call_main(ex.main, '--preset', 'smoke', '--out', str(tmp_path / 'o'), '--dry-run', *args)
    assert rc == 2 and out == '' and len(err.strip().splitlines()) == 1 and message in err
    assert err.startswith('experiments.py: error: ') and not os.path.exists(tmp_path / 'o')


def test_command_line_exit_status_and_broken_report_markers(tmp_path, call_main):
    proc = cli('--preset', 'smoke', '--jobs', '3')  # the real command line, once
    assert proc.returncode == 2 and proc.stderr.count('\n') == 1 and '--jobs' in proc.stderr
    report = tmp_path / 'r.md'
    report.write_text(tables.ANALYSIS_BEGIN + ' unfinished')
    rc, _, err = call_main(ex.main, '--preset', 'smoke', '--out', str(tmp_path / 'o'), '--report', str(report),
                           '--only', 'mask')
    assert rc == 2 and err.count('\n') == 1 and 'markers' in err
    assert report.read_text() == tables.ANALYSIS_BEGIN + ' unfinished' and not os.path.exists(tmp_path / 'o')


def test_dry_run_shows_the_plan_and_writes_nothing(tmp_path, call_main):
    out = str(tmp_path / 'o')
    make_dir(out, 'baseline-s0', ['summary.json', 'checkpoint.pt'])
    make_dir(out, 'clip-s0', ['checkpoint.pt'])
    before = sorted(os.walk(out))
    rc, stdout, err = call_main(ex.main, '--preset', 'smoke', '--seeds', '0', '--out', out, '--threads', '1',
                                '--dry-run')
    assert rc == 0, err
    lines = {' '.join(line.split()[:2]): line for line in stdout.splitlines()
             if line.startswith(('train', 'mask'))}
    assert lines['train baseline-s0'].split()[2] == 'skip' and '--resume' in lines['train clip-s0']
    gtbev = lines['train gtbev-s0']
    assert gtbev.split()[2] == 'start' and '--no-gt-qi' in gtbev and '--threads=1' in gtbev
    assert lines['mask baseline-s0'].split()[2] == 'run' and 'mask gtbev-s0' not in lines
    assert sorted(os.walk(out)) == before  # no plan.json, no report


def test_time_reversal_probe_end_to_end_on_smoke_frames():
    """The probe picks standing-ego frames (at most 2 per scene, 2 frames apart), trains on both histories and
    reads finite flip / cosines over the moving GT (a smoke model, one step: the values themselves mean nothing)."""
    import config
    import train
    argv = ['--smoke', '--train_scenes=30', '--frames_per_scene=3']  # scenes 22 and 29: a standing ego
    _, cfg, _ = train.parse_args(argv)
    ds = train.synthetic_split(cfg, 'train')
    picks = ex.probe_samples(ds, cfg, 2)
    for i in picks:
        ego = [np.array(ds.meta(j)['can_bus'][:3].tolist()) for j in (i - 1, i + 1)]
        assert i % 3 == 1 and np.linalg.norm(ego[1] - ego[0]) <= 0.1
    assert len({i // 3 for i in picks}) == 2 and picks[1] - picks[0] > 2
    with pytest.raises(config.UsageError, match='standing-ego frames'):
        ex.probe_samples(ds, cfg, 1000)
    r = ex.time_reversal_probe(argv, steps=1, n_samples=1)
    assert len(r['samples']) == 1 and r['samples'][0] in picks and r['steps'] == 1 and r['moving_gt'] > 0
    assert math.isfinite(r['flip']) and -1 <= r['cos_forward'] <= 1 and -1 <= r['cos_reversed'] <= 1


def test_efficiency_rows_of_the_paper_presets_hold_the_hand_computed_overhead():
    """The paper's models under the CPU table: parameters, ms with thousands separators, CLIP / baseline of the
    training step (1,500 / 1,200 = 1.250), a failed preset named with its reason."""
    row = {'baseline': {'inference_params': 33521147, 'infer_ms': 2345.6, 'train_ms': 1200.0},
           'clip': {'inference_params': 33521147, 'infer_ms': 2350.0, 'train_ms': 1500.0},
           'repeats': 2, 'warmup': 1, 'threads': 2, 'machine': '2 CPU(s)', 'when': '2026-12-25 12:00'}
    lines = tables.paper_efficiency({'bevformer-tiny': row, 'bevformer-base': {'failed': 'MemoryError'}})
    table = [ln for block in lines for ln in block.split('\n') if ln.startswith('| `')]
    assert table[0].split(' | ') == ['| `bevformer-tiny`', '33,521,147', '2,346', '1,200', '1,500', '1.250 |']
    assert 'not measured: MemoryError' in table[1]
    assert tables.paper_efficiency(None) == []


def test_paper_efficiency_measures_a_preset_and_reports_a_failure_in_its_subprocess():
    """bench.paper_efficiency on the smoke preset (standing in for a paper preset): equal inference parameters,
    the GT flow's own parameters on the CLIP side only, positive times; a preset train.py refuses comes back as
    {'failed': its one-line reason}, the caller alive."""
    import bench
    r = bench.paper_efficiency('smoke', 1, repeats=1, warmup=0, log=lambda *a: None)
    b, c = r['baseline'], r['clip']
    assert r['preset'] == 'smoke' and r['equal_inference_params'] and 'memory' not in b
    assert b['training_only_params'] == 0 < c['training_only_params']
    assert min(b['infer_ms'], c['infer_ms'], b['train_ms'], c['train_ms']) > 0
    failed = ex.paper_efficiency_row('no-such-preset', 1, log=lambda *a: None)
    assert list(failed) == ['failed'] and 'no-such-preset' in failed['failed']
    slow = ex.paper_efficiency_row('smoke', 1, log=lambda *a: None, timeout=0.01)
    assert slow == {'failed': 'not done in 0.01 s on this machine'}


def test_longer_budget_section_pairs_the_gains_at_each_budget():
    """The "Longer budget" rows: each arm at both budgets, the paired gains over the baseline and GT-QI's centre −
    learned at each, hand values (long baseline NDS 0.3/0.4/0.5, long clip 0.32/0.43/0.51: Δ 0.02/0.03/0.01; long
    centre 0.35 at seed 0: +0.03 over clip; tiny centre 0.12/0.24 at seeds 0/1: -0.01/+0.02); missing runs named."""
    runs = three_seed_runs()
    for s, (b, c) in enumerate(((0.3, 0.32), (0.4, 0.43), (0.5, 0.51))):
        runs[('long-baseline', s)] = fake_run(fake_metrics(b, b / 2), steps=tables.LONG_STEPS)
        runs[('long-clip', s)] = fake_run(fake_metrics(c, c / 2), steps=tables.LONG_STEPS)
        if s < 2:
            runs[('long-gtbev', s)] = fake_run(fake_metrics(b + 0.01, b / 2), steps=tables.LONG_STEPS)
            runs[('clip-centre', s)] = fake_run(fake_metrics((0.12, 0.24)[s], 0.1))
    runs[('long-clip-centre', 0)] = fake_run(fake_metrics(0.35, 0.2), steps=tables.LONG_STEPS)
    text = tables.render_report(fake_ctx(runs))
    sec = text[text.index('## Longer budget'):text.index('## Efficiency')]
    rows = [ln for ln in sec.splitlines() if ln.startswith('| ') and 'Budget' not in ln]
    assert len(rows) == 14
    assert rows[0].startswith('| tiny | BEVFormer (baseline) | 3 | 0.200 ± 0.100 | 0.100 ± 0.050 | 0.500 ± 0.000 |')
    assert rows[3].startswith('| tiny | CLIP-BEVFormer, GT queries at the GT centre | 2 | 0.180 ± 0.085 |')
    assert rows[5].startswith('| tiny | Δ CLIP-BEVFormer − baseline | 3 | +0.020 ± 0.010 (n=3, paired) |')
    assert rows[6].startswith('| tiny | Δ CLIP-BEVFormer, GT queries at the GT centre − learned reference | 2 | '
                              '+0.005 ± 0.021 (n=2, paired) |')
    assert rows[7].startswith(f'| {tables.LONG_STEPS} steps | BEVFormer (baseline) | 3 | 0.400 ± 0.100 |')
    assert rows[11].startswith(f'| {tables.LONG_STEPS} steps | Δ CLIP-BEVFormer, GT-BEV only − baseline | 2 | '
                               '+0.010 ± 0.000 (n=2, paired) |')
    assert rows[12].startswith(f'| {tables.LONG_STEPS} steps | Δ CLIP-BEVFormer − baseline | 3 | '
                               '+0.020 ± 0.010 (n=3, paired) | +0.010 ± 0.005 (n=3, paired) |')
    assert rows[13].startswith(f'| {tables.LONG_STEPS} steps | Δ CLIP-BEVFormer, GT queries at the GT centre − '
                               'learned reference | 1 | +0.030 (n=1, paired) |')
    assert 'Not run yet: long-clip-centre-s1, long-gtbev-s2, long-clip-centre-s2.' in sec


def test_longer_budget_runs_only_when_named_at_their_own_step_count():
    """long-* train at LONG_STEPS with the cosine stretched to match, after the default set and only when named;
    a pass-through --steps, which would replace their step count, is refused."""
    cfg = ex.variant_config('smoke', 'long-clip', 0, [])
    assert cfg.steps == cfg.schedule_steps == tables.LONG_STEPS and cfg.gt_qi_weight > 0
    assert ex.variant_config('smoke', 'long-gtbev', 0, []).gt_qi_weight == 0
    assert ex.variant_config('smoke', 'long-baseline', 0, []).gt_bev_weight == 0
    centre = ex.variant_config('smoke', 'long-clip-centre', 0, [])
    assert centre.gt_qi_reference == 'centre' and centre.steps == tables.LONG_STEPS
    default = [t.variant for t in ex.plan_tasks('/tmp/x', [0], ['train'], ex.selection(None)[1])]
    assert not any(v.startswith('long-') for v in default)
    named = ex.plan_tasks('/tmp/x', [0, 1], ['train'], ex.selection(['long-baseline', 'long-clip', 'clip'])[1])
    assert [(t.variant, t.seed) for t in named] == [('clip', 0), ('clip', 1), ('long-baseline', 0), ('long-clip', 0),
                                                    ('long-baseline', 1), ('long-clip', 1)]
    with pytest.raises(ex.config.UsageError, match='steps'):
        ex.parse_args(['--preset', 'smoke', '--only', 'long-clip', '--steps=5'])
    assert ex.parse_args(['--preset', 'smoke', '--steps=5'])[1] == ['--steps=5']


def test_measure_efficiency_runs_one_memory_probe_process_per_variant():
    """The memory probes go through bench.in_subprocess: each variant's own probe, a positive peak; a failing
    call comes back as RuntimeError with its exit status and the last line of its stderr."""
    import bench
    r = bench.measure_efficiency({'baseline': ['--smoke', '--baseline'], 'clip': ['--smoke']}, 1, 1, 0,
                                 log=lambda *a: None)
    assert [r[v]['memory']['variant'] for v in ('baseline', 'clip')] == ['baseline', 'clip']
    assert min(r[v]['memory']['step_peak_mb'] for v in ('baseline', 'clip')) > 0
    with pytest.raises(RuntimeError, match=r"^exit 2: .*'nope'"):
        bench.in_subprocess('memory_probe', 'clip', ['--preset', 'nope'])
