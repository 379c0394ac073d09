"""The paper's tables as EXPERIMENTS.md: the runs each table compares, the statistics over seeds, one function
per section, the computed facts. Pure: every value comes from the `ctx` that experiments.py collects from the
run directories (report_context there), so the report can be rendered, and tested, without training.

    ctx = {runs: {(variant, seed): {summary, metrics, mask, losses}}, seeds, setup, commands, counts,
           efficiency, probe, missing, lm_missing, figures}  ->  render_report(ctx, analysis) -> markdown

Statistics: mean ± sample standard deviation over seeds; differences paired by seed (the same initialization
and data order in both runs of a pair), with their spread and a two-sided paired t-test.
"""
import math
import os

import numpy as np

import nuscenes_metrics as nm
from utils import write_atomic

#### The runs the tables compare ####

# variant -> (train.py flags, table label, GT encoder, GT guidance) (paper Tables 1 and 5)
VARIANTS = {
    'baseline': (['--baseline'], 'BEVFormer (baseline)', '-', '-'),
    'clip': ([], 'CLIP-BEVFormer', 'MLP', 'BEV & Dec'),
    'gtbev': (['--no-gt-qi'], 'CLIP-BEVFormer, GT-BEV only', 'MLP', 'BEV'),
}
# The language-model GT encoder rows, MiniLM (gt_bev.py) standing in for CLIP-LM: Table 4 (MLP digit is 'clip'
# above; LM digit, LM semantic, LM scene) and the LM rows of Tables 1, 2, 3 and 5 (LM semantic = the paper's
# "LM", and GT-BEV only). Not in the default set (they need requirements-lm.txt and as many hours again): name
# them, e.g. `python experiments.py --only lm-digit lm-semantic lm-scene lm-gtbev`.
LM_VARIANTS = {
    'lm-digit': (['--gt_encoder=minilm', '--gt_format=digit'], 'CLIP-BEVFormer, LM digit', 'LM (MiniLM)', 'BEV & Dec'),
    'lm-semantic': (['--gt_encoder=minilm', '--gt_format=semantic'], 'CLIP-BEVFormer, LM', 'LM (MiniLM)',
                    'BEV & Dec'),
    'lm-scene': (['--gt_encoder=minilm', '--gt_format=scene'], 'CLIP-BEVFormer, LM scene', 'LM (MiniLM)', 'BEV & Dec'),
    'lm-gtbev': (['--gt_encoder=minilm', '--gt_format=semantic', '--no-gt-qi'], 'CLIP-BEVFormer, LM, GT-BEV only',
                 'LM (MiniLM)', 'BEV'),
}
# The temporal ablation (BEVFormer's own paper has one): CLIP-BEVFormer without its history frame, vs 'clip';
# Table 4's precision row: the MLP on the box rounded as the sentences carry it (0.1 m, 1°), vs 'clip'; and
# Table 5's GT-query reading: GT queries referenced at their GT centre instead of the learned layer (DESIGN.md S).
TEMPORAL_VARIANTS = {
    'clip-single': (['--queue_length=1'], 'CLIP-BEVFormer, no history (queue 1)', 'MLP', 'BEV & Dec'),
    'clip-rounded': (['--gt_round=True'], 'CLIP-BEVFormer, MLP on the rounded box', 'MLP', 'BEV & Dec'),
    'clip-centre': (['--gt_qi_reference=centre'], 'CLIP-BEVFormer, GT queries at the GT centre', 'MLP',
                    'BEV & Dec (GT queries at the GT centre)'),
}
DEFAULT_VARIANTS = {**VARIANTS, **TEMPORAL_VARIANTS}  # the default set
# The longer budget: Table 5's arms at LONG_STEPS (6x the tiny preset's 2400, its cosine stretched to match),
# where the baseline learns: at 3x (7200) this preset's baseline reached only mAP 0.117 / NDS 0.189 (seed 0, loss
# still falling); and GT-QI's two readings (DESIGN.md S), to be weighed at both budgets. Named like the LM rows
# (hours more): `python experiments.py --only long-baseline long-gtbev long-clip long-clip-centre`.
LONG_STEPS = 14400
LONG_OF = {v: f'long-{v}' for v in ('baseline', 'gtbev', 'clip', 'clip-centre')}  # tiny-budget arm -> its long run
LONG_VARIANTS = {long: ([*DEFAULT_VARIANTS[v][0], f'--steps={LONG_STEPS}', f'--schedule_steps={LONG_STEPS}'],
                        f'{DEFAULT_VARIANTS[v][1]}, {LONG_STEPS} steps', *DEFAULT_VARIANTS[v][2:])
                 for v, long in LONG_OF.items()}
ALL_VARIANTS = {**DEFAULT_VARIANTS, **LM_VARIANTS, **LONG_VARIANTS}
OPTIONAL_ROWS = {*LM_VARIANTS, 'clip-centre'}  # Table 5 rows shown only once their runs are evaluated
MASK_VARIANTS = ('baseline', 'clip', 'lm-semantic')       # Table 3 (its LM row once lm-semantic has run)
LABEL = {v: spec[1] for v, spec in ALL_VARIANTS.items()}


def run_name(variant, seed):
    """A run's directory name in the set: 'clip-s0'."""
    return f'{variant}-s{seed}'

ANALYSIS_BEGIN, ANALYSIS_END = '<!-- analysis:begin -->', '<!-- analysis:end -->'
NO_INTERPRETATION = '\n_(No interpretation written yet: write it here by hand; it is kept on regeneration.)_\n'
FIGURE_SCORE_THRESHOLD = 0.3  # the comparison figure draws predictions at or above it

#### Statistics ####


def mean_std(values):
    """-> (mean, sample standard deviation (ddof 1) or None when n < 2, n). Empty -> (None, None, 0)."""
    v = [float(x) for x in values]
    if not v:
        return None, None, 0
    mean = sum(v) / len(v)
    std = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else None
    return mean, std, len(v)


def fmt_mean_std(values, digits=3, signed=False):
    """'0.123 ± 0.004' (sample std), '0.123' for one value, '–' for none."""
    mean, std, n = mean_std(values)
    if n == 0:
        return '–'
    spec = f'{"+" if signed else ""}.{digits}f'
    return format(mean, spec) + ('' if std is None else f' ± {std:.{digits}f}')


def paired_difference(a, b, higher_is_better=True):
    """Differences a − b over the seeds both dicts {seed: value} hold.

    -> dict(mean, std (sample, None if n < 2), n, better (seeds where a is better than b), p (two-sided
    paired t-test, None if n < 2 or all differences are equal), seeds).
    """
    seeds = sorted(set(a) & set(b))
    d = [float(a[s]) - float(b[s]) for s in seeds]
    mean, std, n = mean_std(d)
    better = sum(1 for x in d if (x > 0 if higher_is_better else x < 0))
    p = None
    if n >= 2 and std is not None and std > 0:
        from scipy import stats
        t = mean / (std / math.sqrt(n))
        p = float(2 * stats.t.sf(abs(t), n - 1))
    elif n >= 2 and std == 0 and mean != 0:
        p = 0.0  # identical non-zero differences in every seed
    return {'mean': mean, 'std': std, 'n': n, 'better': better, 'p': p, 'seeds': seeds}


def spread_verdict(d):
    """The plain-fact wording of a paired difference: within / beyond the seed spread (|mean| vs its std)."""
    if d['n'] == 0:
        return 'no paired seeds'
    if d['n'] == 1:
        return 'one seed: no spread to compare with'
    if d['std'] == 0:
        return 'the same difference in every seed' if d['mean'] != 0 else 'no difference in any seed'
    return 'beyond the seed spread' if abs(d['mean']) > d['std'] else 'within the seed spread'


def fmt_difference(d, digits=3):
    """'+0.012 ± 0.020 (n=3, paired)'."""
    if d['n'] == 0:
        return '–'
    s = f'{d["mean"]:+.{digits}f}'
    if d['std'] is not None:
        s += f' ± {d["std"]:.{digits}f}'
    return s + f' (n={d["n"]}, paired)'


def long_tail_map(metrics):
    """Mean AP (over the 4 distance thresholds, then the classes) of the long-tail classes (paper Table 3)."""
    return float(np.mean([metrics['mean_dist_aps'][c] for c in nm.LONG_TAIL]))


def metric(metrics, key):
    """A table value of a metrics_summary dict: 'NDS', 'mAP', 'mATE' ... 'mAAE', 'LT mAP' or a class AP."""
    if key == 'NDS':
        return metrics['nd_score']
    if key == 'mAP':
        return metrics['mean_ap']
    if key == 'LT mAP':
        return long_tail_map(metrics)
    for m, short in nm.TP_SHORT.items():
        if key == short:
            return metrics['tp_errors'][m]
    return metrics['mean_dist_aps'][key]


TABLE1_KEYS = ('NDS', 'mAP') + tuple(nm.TP_SHORT[m] for m in nm.TP_METRICS)
HIGHER_IS_BETTER = {'NDS': True, 'mAP': True, 'LT mAP': True, **{nm.TP_SHORT[m]: False for m in nm.TP_METRICS}}


def class_order(instances):
    """Classes for Table 2: the long-tail classes first, then the others, each group by ascending instance
    count (the paper's order on nuScenes), ties in CLASS_NAMES order."""
    def by_count(names):
        return sorted(names, key=lambda c: (instances.get(c, 0), nm.CLASS_NAMES.index(c)))
    return by_count(nm.LONG_TAIL) + by_count([c for c in nm.CLASS_NAMES if c not in nm.LONG_TAIL])


def by_seed(runs, variant, key, which='metrics'):
    """{seed: value} of one variant's metric over the runs that have it."""
    return {s: metric(r[which], key) for (v, s), r in sorted(runs.items())
            if v == variant and r.get(which) is not None}


def diff(runs, a, b, key, which='metrics'):
    """paired_difference of variant a − variant b in one metric."""
    return paired_difference(by_seed(runs, a, key, which), by_seed(runs, b, key, which),
                             HIGHER_IS_BETTER.get(key, True))


def evaluated(runs):
    """The variants with at least one evaluated run: the report shows an LM row only then."""
    return {v for (v, _), r in runs.items() if r.get('metrics') is not None}


def loss_groups(entry):
    """One losses.jsonl entry -> (L_base, L_GT-BEV, L_GT-QI), unweighted sums over decoder layers (None if off)."""
    base = sum(v for k, v in entry.items() if k not in ('step', 'loss', 'loss_gt_bev') and not k.startswith('gt_qi.'))
    qi = [v for k, v in entry.items() if k.startswith('gt_qi.')]
    return base, entry.get('loss_gt_bev'), (sum(qi) if qi else None)


def final_losses(losses):
    """Means of (L_base, L_GT-BEV, L_GT-QI) over the logged steps of the last quarter of training."""
    if not losses:
        return None
    last = max(e['step'] for e in losses)
    tail = [loss_groups(e) for e in losses if e['step'] > 0.75 * last] or [loss_groups(losses[-1])]
    return tuple(None if col[0] is None else float(np.mean(col)) for col in zip(*tail))


#### Markdown ####


def md_table(header, rows):
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '|'.join('---' for _ in header) + '|']
    return '\n'.join(lines + ['| ' + ' | '.join(str(c) for c in r) + ' |' for r in rows])


def command_block(cmd):
    return f'```\n{cmd}\n```'


def arrow(key):
    return f'{key} {"↑" if HIGHER_IS_BETTER[key] else "↓"}'


def fmt_p(p):
    if p is None:
        return 'p n/a'
    return f'paired t-test p = {p:.3f}' + (' (< 0.05)' if p < 0.05 else '')


def fact(label, d, higher_is_better=True, digits=3):
    """One line of the analysis: the difference, its spread verdict, the seed wins and the t-test."""
    if d['n'] == 0:
        return f'- {label}: no paired seeds yet.'
    wins = f'better in {d["better"]}/{d["n"]} seeds' + ('' if higher_is_better else ' (lower is better)')
    return f'- {label} = {fmt_difference(d, digits)}: {spread_verdict(d)}; {wins}; {fmt_p(d["p"])}.'


#### The sections, top to bottom ####


def intro(ctx):
    cmds = ctx['commands']
    return ['# Experiments: CLIP-BEVFormer vs BEVFormer on synthetic scenes', '',
            'The paper\'s Tables 1 to 5 and its efficiency table, at the scale of one CPU, on the synthetic '
            'nuScenes-shaped scenes of `scenes.py` (not nuScenes: compare the variants with each other, not with the '
            'paper\'s numbers). Generated by `experiments.py` (protocol in its docstring); every value below is read '
            'from the run directories. Metrics are the devkit\'s (nuscenes_metrics.py), as fractions; ± is the '
            'sample standard deviation over seeds; "n" is the number of seeds.', '',
            'The whole set, resumable (rerun the same command after an interruption):', '',
            command_block(cmds['all']), '',
            'The language-model rows (Table 4, the LM rows of Tables 1, 2, 3 and 5) need the LM extra '
            '(requirements-lm.txt, README) and are run by name:', '', command_block(cmds['lm']), '']


def not_reproduced(ctx):
    return ['## What is not reproduced, and why', '',
            '- **nuScenes itself, and with it the paper\'s numbers.** Every run here trains 2400 steps of the '
            f'tiny preset (the longer budget: {LONG_STEPS}) from scratch on synthetic scenes on a CPU: there is no '
            'nuScenes data and no pretrained backbone on this machine, and nothing is downloaded. The comparisons '
            'are the method check; the magnitudes are not the paper\'s. The same train.py reads a nuScenes '
            'dataroot (`--dataroot`, nuscenes_data.py) and runs the paper\'s schedules under torchrun (`--preset '
            'bevformer-tiny`).',
            '- **The Base columns** (BEVFormer-base: ResNet-101 (the official DCN is not reproduced: DESIGN.md '
            'G), 900x1600 images, 200x200 BEV): the preset '
            'exists (`--preset bevformer-base`) but takes GPU-days; it has not run.',
            '- **Table 6** (the nuScenes test set, the GT flow on other detectors): needs the test server and '
            'other detectors; this repository is BEVFormer only.',
            '- **The GPT-2 and CLIP-LM rows.** Their weights are not on this machine. gt_bev.py has both '
            'encoders behind the same seam as MiniLM (`--gt_encoder=gpt2`, `--gt_encoder=clip` with '
            '`--gt_encoder_path`), tested on random tiny models; MiniLM (all-MiniLM-L6-v2, a pip package) is the '
            'LM of every LM row below.', '']


def setup(ctx):
    out = ['## Setup', ''] + [f'- {k}: {v}' for k, v in ctx['setup'].items()]
    if ctx['missing']:
        out += [f'- Not done yet (left out of the tables): {", ".join(ctx["missing"])}']
    return out + ['']


def table1(ctx):
    runs, shown = ctx['runs'], evaluated(ctx['runs'])
    rows1 = ('baseline', 'clip') + (('lm-semantic',) if 'lm-semantic' in shown else ())  # + the LM row once run
    out = ['## Table 1: BEVFormer vs CLIP-BEVFormer (MLP GT encoder' + (', and the LM row' if len(rows1) > 2
                                                                         else '') + ')', '',
           command_block(ctx['commands']['table1']), '']
    rows = []
    for v in rows1:
        vals = [by_seed(runs, v, k) for k in TABLE1_KEYS]
        rows.append([LABEL[v], ALL_VARIANTS[v][2], len(vals[0])] + [fmt_mean_std(x.values()) for x in vals])
    out += [md_table(['Method', 'GT Enc', 'n'] + [arrow(k) for k in TABLE1_KEYS], rows), '', 'Per seed:', '']
    rows = []
    for (v, s), r in sorted(runs.items(), key=lambda kv: (kv[0][1], list(ALL_VARIANTS).index(kv[0][0]))):
        if v not in rows1 or r['metrics'] is None:
            continue
        sm = r['summary']
        rows.append([s, LABEL[v]] + [f'{metric(r["metrics"], k):.3f}' for k in TABLE1_KEYS]
                    + [sm.get('steps', '–'), f'{sm["wall_seconds"]:.0f}' if sm.get('wall_seconds') else '–'])
    return out + [md_table(['Seed', 'Method'] + list(TABLE1_KEYS) + ['Steps', 'Wall s'], rows), '']


def figure(ctx):
    return ctx.get('figures', [])


def table2(ctx):
    runs, counts = ctx['runs'], ctx['counts']
    methods = ('baseline', 'clip') + (('lm-semantic',) if 'lm-semantic' in evaluated(runs) else ())
    out = ['## Table 2: per-class AP, long-tail classes first', '', command_block(ctx['commands']['table2']), '',
           'Counts of the synthetic val split: instances = distinct objects seen (num_pts > 0) in some frame; '
           'boxes = GT boxes with num_pts > 0; evaluated = those within the class range, the boxes the AP '
           'is computed on. AP = mean over the 0.5/1/2/4 m thresholds, mean ± std over seeds; Δ = method − '
           'baseline, paired by seed. * = long-tail class (the paper\'s rare classes).', '']
    total = sum(c['instances'] for c in counts.values()) or 1

    def cells(key):
        base = by_seed(runs, 'baseline', key)
        return [fmt_mean_std(base.values())] + [x for v in methods[1:] for x in (
            fmt_mean_std(by_seed(runs, v, key).values()), fmt_difference(diff(runs, v, 'baseline', key)))]
    rows = [[c + (' *' if c in nm.LONG_TAIL else ''), counts[c]['instances'],
             f'{100 * counts[c]["instances"] / total:.1f} %', counts[c]['boxes'], counts[c]['evaluated']] + cells(c)
            for c in class_order({k: v['instances'] for k, v in counts.items()})]
    rows.append(['long-tail mAP', '', '', '', ''] + cells('LT mAP'))
    head = ['Class', 'Instances', 'Share', 'Boxes', 'Evaluated', f'{LABEL["baseline"]} AP'] + \
        [x for v in methods[1:] for x in (f'{LABEL[v]} AP', 'Δ')]
    return out + [md_table(head, rows), '']


def table3(ctx):
    runs, keys = ctx['runs'], TABLE1_KEYS + ('LT mAP',)
    out = ['## Table 3: robustness, one random camera masked at inference', '',
           command_block(ctx['commands']['table3']), '',
           'Each val sample has one camera, drawn from (seed, sample index), blanked (zero after normalization) '
           'at inference; the same draws for every method. Drop = masked − all cameras, paired per seed.', '']
    rows = []
    for v in (v for v in MASK_VARIANTS if v not in LM_VARIANTS or v in evaluated(runs)):
        full = [by_seed(runs, v, k) for k in keys]
        masked = [by_seed(runs, v, k, 'mask') for k in keys]
        rows.append([LABEL[v], 'all 6', len(full[0])] + [fmt_mean_std(x.values()) for x in full])
        rows.append([LABEL[v], 'one masked', len(masked[0])] + [fmt_mean_std(x.values()) for x in masked])
        drops = [paired_difference(m, f) for m, f in zip(masked, full)]
        rows.append([LABEL[v], 'drop', drops[0]['n']] + [fmt_mean_std(
            [float(m[s]) - float(f[s]) for s in d['seeds']], signed=True) for m, f, d in zip(masked, full, drops)])
    return out + [md_table(['Method', 'Cameras', 'n'] + [arrow(k) for k in keys], rows), '']


TABLE4 = (('baseline', '-'), ('clip', 'digit'), ('clip-rounded', 'digit, rounded box'), ('lm-digit', 'digit'),
          ('lm-semantic', 'semantic'), ('lm-scene', 'scene'))


def table4(ctx):
    runs = ctx['runs']
    out = ['## Table 4: GT encoder and GT input format (MiniLM as the LM)', '',
           command_block(ctx['commands']['table4']), '',
           'MLP digit is CLIP-BEVFormer of Table 1 (the exact box); MLP digit, rounded box is the same run with '
           'the box rounded as every text format carries it (0.1 m, 1°: gt_bev.round_box), the precision the LM '
           'rows have. The LM rows encode each GT with all-MiniLM-L6-v2 (a 22 M-parameter sentence encoder, '
           'frozen; it has no projection layer of its own, so one new Linear to C trains), standing in for the '
           'paper\'s CLIP-LM. Formats: digit = '
           'the MLP\'s numbers of the rounded box written as text, 4 decimals; semantic = "This is a {class}. Its '
           '3D bounding box is {box}."; scene = semantic + " Its scene description is {scene}." (gt_bev.py). '
           'Δ = row − MLP digit, paired by seed.', '']
    rows = []
    for v, fmt in TABLE4:
        nds, ap = by_seed(runs, v, 'NDS'), by_seed(runs, v, 'mAP')
        deltas = ['–', '–'] if v in ('baseline', 'clip') else [
            fmt_difference(diff(runs, v, 'clip', k)) for k in ('NDS', 'mAP')]
        rows.append([ALL_VARIANTS[v][2], fmt, len(nds), fmt_mean_std(nds.values()), fmt_mean_std(ap.values()),
                     fmt_mean_std(by_seed(runs, v, 'LT mAP').values())] + deltas)
    out += [md_table(['GT Enc', 'GT Format', 'n', 'NDS ↑', 'mAP ↑', 'LT mAP ↑', 'Δ NDS', 'Δ mAP'], rows), '']
    if ctx.get('lm_missing'):
        out += [f'Not run yet: {", ".join(ctx["lm_missing"])}.', '']
    return out


def table5(ctx):
    runs, shown = ctx['runs'], evaluated(ctx['runs'])
    variants = [v for v in ('baseline', 'gtbev', 'lm-gtbev', 'clip', 'clip-centre', 'lm-semantic')
                if v not in OPTIONAL_ROWS or v in shown]
    rows = [[ALL_VARIANTS[v][2], ALL_VARIANTS[v][3], len(by_seed(runs, v, 'NDS'))]
            + [fmt_mean_std(by_seed(runs, v, k).values()) for k in ('NDS', 'mAP', 'LT mAP')] for v in variants]
    return ['## Table 5: ablation, GT-BEV only vs GT-BEV + GT-QI', '', command_block(ctx['commands']['table5']), '',
            md_table(['GT Enc', 'GT guidance', 'n', 'NDS ↑', 'mAP ↑', 'LT mAP ↑'], rows), '']


def temporal(ctx):
    runs, keys = ctx['runs'], ('NDS', 'mAP', 'mAVE', 'mATE')
    rows = [[LABEL[v], len(by_seed(runs, v, 'NDS'))] + [fmt_mean_std(by_seed(runs, v, k).values()) for k in keys]
            for v in ('clip', 'clip-single')]
    rows.append(['Δ (history − none)', diff(runs, 'clip', 'clip-single', 'NDS')['n']]
                + [fmt_difference(diff(runs, 'clip', 'clip-single', k)) for k in keys])
    return ['## Temporal ablation: with and without the history frame', '', command_block(ctx['commands']['temporal']),
            '', 'CLIP-BEVFormer as trained by `python train.py --tiny` (one history frame, queue 2) and the same run '
            'with `--queue_length=1` (no history: TSA attends the current BEV queries only, as at a scene\'s '
            'first frame). Δ = with history − without, paired by seed.', '',
            md_table(['Run', 'n'] + [arrow(k) for k in keys], rows), '']


def probe(ctx):
    out = ['### Time-reversal probe', '', command_block(ctx['commands']['probe']), '',
           'A fresh model of the set\'s config trains on 6 standing-ego train frames, each seen twice: with its '
           'past frame as history (GT velocity +v) and with its future frame as history (GT −v); only the '
           'history tells the two apart. Then, for the queries matched to moving GT (>= 1 m/s): flip = '
           'Σ ((v_past − v_future)/2 · û) / Σ |u| (1: the velocity follows the history, 0: it ignores it) and '
           'the cosine of each output to its target, for BEVFormer\'s own head and loss.', '']
    r = ctx.get('probe')
    if not r:
        return out + ['Not measured yet.', '']
    p = r['bevformer']
    rows = [['BEVFormer\'s', p['steps'], p['moving_gt']] + [f'{p[k]:.3f}' for k in ('flip', 'cos_forward', 'cos_reversed')]]
    return out + [md_table(['Head and loss', 'Steps', 'Moving GT', 'Flip', 'cos (past)', 'cos (future)'],
                           rows), '']


LONG_KEYS = ('NDS', 'mAP', 'mATE', 'mAOE', 'LT mAP')


def longer(ctx):
    """The "Longer budget" section: the baseline, GT-BEV only, CLIP-BEVFormer and its GT queries at the GT centre
    at the tiny budget and at LONG_STEPS, the paired gains over the baseline and centre − learned at each budget."""
    runs, seeds = ctx['runs'], ctx['seeds']
    out = ['## Longer budget', '', command_block(ctx['commands']['long']), '',
           f'Table 5\'s arms with `--steps={LONG_STEPS} --schedule_steps={LONG_STEPS}` (6x the steps, the cosine '
           'stretched to match; all else equal): does the GT flow\'s gain survive when the baseline learns, and '
           'does either reading of the GT queries (DESIGN.md S) win at both budgets? Differences are paired by '
           'seed, at each budget.', '']
    rows = []
    for budget, arm in (('tiny', lambda v: v), (f'{LONG_STEPS} steps', LONG_OF.get)):
        for v in LONG_OF:
            rows.append([budget, LABEL[v], len(by_seed(runs, arm(v), 'NDS'))]
                        + [fmt_mean_std(by_seed(runs, arm(v), k).values()) for k in LONG_KEYS])
        for v, ref, name in (('gtbev', 'baseline', 'baseline'), ('clip', 'baseline', 'baseline'),
                             ('clip-centre', 'clip', 'learned reference')):
            d = {k: diff(runs, arm(v), arm(ref), k) for k in LONG_KEYS}
            rows.append([budget, f'Δ {LABEL[v]} − {name}', d['NDS']['n']]
                        + [fmt_difference(d[k]) for k in LONG_KEYS])
    out += [md_table(['Budget', 'Run', 'n'] + [arrow(k) for k in LONG_KEYS], rows), '']
    todo = [run_name(long, s) for s in seeds for long in LONG_VARIANTS if (long, s) not in runs]
    return out + ([f'Not run yet: {", ".join(todo)}.', ''] if todo else [])


def efficiency(ctx):
    out = ['## Efficiency: baseline vs CLIP-BEVFormer, measured in one run', '',
           command_block(ctx['commands']['efficiency']), '']
    eff = ctx['efficiency']
    if eff is None:
        return out + ['Not measured yet.', '']
    b, c = eff['baseline'], eff['clip']

    def ratio(x, y):
        return f'{y / x:.3f}' if x else '–'
    rows = [['Inference parameters', f'{b["inference_params"]:,}', f'{c["inference_params"]:,}',
             ratio(b['inference_params'], c['inference_params'])],
            ['Training-only parameters (GT flow)', f'{b["training_only_params"]:,}', f'{c["training_only_params"]:,}',
             '–'],
            ['Inference ms / sample', f'{b["infer_ms"]:.1f}', f'{c["infer_ms"]:.1f}',
             ratio(b['infer_ms'], c['infer_ms'])],
            ['Training ms / step', f'{b["train_ms"]:.1f}', f'{c["train_ms"]:.1f}', ratio(b['train_ms'], c['train_ms'])],
            *[[what, f'{b["memory"][k]:.0f}', f'{c["memory"][k]:.0f}', ratio(b['memory'][k], c['memory'][k])]
              for what, k in (('Peak RSS during the training steps, MB', 'step_peak_mb'),
                              ('RSS growth during the training steps, MB', 'step_growth_mb'),
                              ('Peak RSS while building the model and batch, MB', 'setup_peak_mb'))]]
    reset = b['memory']['peak_reset'] and c['memory']['peak_reset']
    return out + [
        md_table(['', LABEL['baseline'], LABEL['clip'], 'CLIP / baseline'], rows), '',
        f'Measured {eff["when"]} on {eff["machine"]}, {eff["threads"]} torch thread(s), preset `{eff["preset"]}`, '
        f'seed {eff["seed"]}. Times: median of {eff["repeats"]} repeats after {eff["warmup"]} warm-up, the two '
        f'models alternating (ABBA). Inference: model.eval() forward of val frame 1 with the BEV of frame 0 as '
        f'history + get_bboxes, batch 1. Training: the real step of train.py (history of {eff["history_frames"]} '
        f'frames + forward + loss + backward + gradient clipping + AdamW) on its rendered step-0 batch '
        f'({eff["gt_boxes"]} GT boxes). Memory: one subprocess per variant builds the model and the batch (peak: '
        f'resource.getrusage ru_maxrss) and runs {eff["probe_steps"]} training steps, '
        + ('with the peak reset just before the steps (/proc/self/clear_refs) and read as VmHWM after them; growth '
           '= step peak − RSS before the steps' if reset else 'without a peak reset (not available here): the step '
           'peak is the whole-process peak and the growth a lower bound')
        + f'; no tracemalloc. Inference parameters equal: {"yes" if eff["equal_inference_params"] else "NO"}.', '',
        *paper_efficiency(eff.get('paper'))]


def paper_efficiency(paper):
    """The paper's models in the same measurement (paper Table 7's rows), or nothing before it ran."""
    if not paper:
        return []
    rows = []
    for preset, r in paper.items():
        if 'failed' in r:
            rows.append([f'`{preset}`', f'not measured: {r["failed"]}', '', '', '', ''])
            continue
        b, c = r['baseline'], r['clip']
        rows.append([f'`{preset}`', f'{b["inference_params"]:,}', f'{b["infer_ms"]:,.0f}', f'{b["train_ms"]:,.0f}',
                     f'{c["train_ms"]:,.0f}', f'{c["train_ms"] / b["train_ms"]:.3f}'])
    some = next((r for r in paper.values() if 'failed' not in r), None)
    how = (f'Median of {some["repeats"]} repeats after {some["warmup"]} warm-up, {some["threads"]} thread(s), '
           f'{some["machine"]}, {some["when"]}; ' if some else '')
    return ['The paper\'s models, the same measurement without the memory probes, at batch 1 on this CPU '
            '(its own image size, BEV and history; synthetic frames):', '',
            md_table(['preset', 'inference parameters', 'inference ms / frame', 'training ms / step, BEVFormer',
                      'training ms / step, CLIP-BEVFormer', 'GT-flow overhead (CLIP / baseline)'], rows), '',
            how + 'a failed row names what stopped it (e.g. memory).', '']


def analysis(ctx, kept):
    return ['## Analysis', '', '### Computed facts (generated)', '',
            'Δ = CLIP-BEVFormer − baseline unless stated, paired by seed (same initialization and data order), '
            'as mean ± sample std of the per-seed differences. "Beyond the seed spread" means |mean Δ| > std of '
            'the per-seed differences; the two-sided paired t-test p-value is given beside it.', '',
            *facts_tables_1_2(ctx), *facts_table_3(ctx), *facts_tables_4_5(ctx), *facts_run(ctx), '',
            '### Interpretation (hand-written, kept when this file is regenerated)', '',
            ANALYSIS_BEGIN + (NO_INTERPRETATION if kept is None else kept) + ANALYSIS_END, '']


SECTIONS = (intro, not_reproduced, setup, table1, figure, table2, table3, table4, table5, temporal, probe, longer,
            efficiency)


def render_report(ctx, kept=None):
    """The whole EXPERIMENTS.md from the collected set (ctx: see the module docstring; figures: the markdown
    lines of experiments.comparison_figures, optional). kept: the hand-written analysis kept between the markers
    (None: the default line)."""
    return '\n'.join([line for section in SECTIONS for line in section(ctx)] + analysis(ctx, kept))


#### The computed facts ####


def facts_tables_1_2(ctx):
    runs, counts = ctx['runs'], ctx['counts']
    lines = ['Table 1 (CLIP − baseline):']
    lines += [fact(k, diff(runs, 'clip', 'baseline', k), HIGHER_IS_BETTER[k]) for k in TABLE1_KEYS]
    lines += ['', 'Table 2 (CLIP − baseline AP):']
    for c in nm.LONG_TAIL + ('LT mAP',):
        note = '' if c == 'LT mAP' else f' [{counts[c]["evaluated"]} evaluated val boxes, {counts[c]["instances"]} ' \
                                        f'instances]'
        lines.append(fact(c + note, diff(runs, 'clip', 'baseline', c)))
    if 'lm-semantic' in evaluated(runs):
        lines.append(fact('LT mAP, LM − baseline', diff(runs, 'lm-semantic', 'baseline', 'LT mAP')))
    zero = [c for c in nm.CLASS_NAMES if counts[c]['evaluated'] == 0]
    if zero:
        lines.append(f'- Classes without any evaluated val box (AP 0 by definition, also in the mAP): '
                     f'{", ".join(zero)}.')
    both0 = []
    for c in nm.CLASS_NAMES:
        aps = list(by_seed(runs, 'clip', c).values()) + list(by_seed(runs, 'baseline', c).values())
        if aps and counts[c]['evaluated'] > 0 and all(ap == 0 for ap in aps):
            both0.append(c)
    if both0:
        lines.append(f'- Classes with AP 0 in every run of both methods: {", ".join(both0)}.')
    return lines


def facts_table_3(ctx):
    runs, lines = ctx['runs'], ['', 'Table 3 (one camera masked):']
    masked = [v for v in MASK_VARIANTS if v not in LM_VARIANTS or v in evaluated(runs)]
    for k in ('NDS', 'mAP', 'LT mAP'):
        lines.append(fact(f'masked {k}, CLIP − baseline', diff(runs, 'clip', 'baseline', k, 'mask')))
        drops = {}
        for v in masked:
            m, f = by_seed(runs, v, k, 'mask'), by_seed(runs, v, k)
            drops[v] = {s: m[s] - f[s] for s in set(m) & set(f)}
        for v, short in zip(masked[1:], ('CLIP', 'LM')):
            lines.append(fact(f'{k} drop when masked, {short} drop − baseline drop (> 0: {short} loses less)',
                              paired_difference(drops[v], drops['baseline'])))
    return lines


def facts_tables_4_5(ctx):
    runs, shown, lines = ctx['runs'], evaluated(ctx['runs']), []
    pairs4 = [(a, b, what) for a, b, what in (
        ('clip-rounded', 'clip', 'MLP rounded box − MLP exact box'),
        ('lm-digit', 'clip-rounded', 'LM digit − MLP rounded box (the same numbers, as text)'),
        ('lm-digit', 'clip', 'LM digit − MLP digit'), ('lm-semantic', 'clip', 'LM semantic − MLP digit'),
        ('lm-scene', 'clip', 'LM scene − MLP digit'), ('lm-semantic', 'lm-digit', 'LM semantic − LM digit'),
        ('lm-scene', 'lm-semantic', 'LM scene − LM semantic'), ('lm-digit', 'baseline', 'LM digit − baseline'),
        ('lm-semantic', 'baseline', 'LM semantic − baseline'), ('lm-scene', 'baseline', 'LM scene − baseline'))
        if {a, b} <= shown]
    if pairs4:
        lines += ['', 'Table 4 (GT encoder and input format):']
        lines += [fact(f'{what}, {k}', diff(runs, a, b, k)) for a, b, what in pairs4 for k in ('NDS', 'mAP')]
    lines += ['', 'Table 5 (ablation):']
    for a, b, what in (('gtbev', 'baseline', 'GT-BEV only − baseline'),
                       ('clip', 'gtbev', 'GT-BEV + GT-QI − GT-BEV only'),
                       ('clip', 'baseline', 'GT-BEV + GT-QI − baseline'),
                       ('clip-centre', 'clip', 'GT queries at the GT centre − at the learned reference'),
                       ('lm-gtbev', 'baseline', 'LM, GT-BEV only − baseline'),
                       ('lm-semantic', 'lm-gtbev', 'LM, GT-BEV + GT-QI − LM, GT-BEV only')):
        if a not in OPTIONAL_ROWS or {a, b} <= shown:
            lines += [fact(f'{what}, {k}', diff(runs, a, b, k)) for k in ('NDS', 'mAP')]
    return lines


def facts_run(ctx):
    """Efficiency ratios, training length and data, the loss scale of every variant."""
    runs, counts, eff, setup_ = ctx['runs'], ctx['counts'], ctx['efficiency'], ctx['setup']
    lines = []
    if eff is not None:
        b, c = eff['baseline'], eff['clip']
        lines += ['', 'Efficiency:',
                  f'- Inference parameters: {b["inference_params"]:,} vs {c["inference_params"]:,} '
                  f'({"equal" if eff["equal_inference_params"] else "DIFFERENT"}); the GT flow adds '
                  f'{c["training_only_params"]:,} training-only parameters.',
                  f'- CLIP / baseline: inference time {c["infer_ms"] / b["infer_ms"]:.3f}, training step time '
                  f'{c["train_ms"] / b["train_ms"]:.3f}, peak RSS during the training steps '
                  f'{c["memory"]["step_peak_mb"] / b["memory"]["step_peak_mb"]:.3f}.']
    lines += ['', 'Training length, data and loss scale:']
    lines += [f'- {setup_[k]}.' for k in ('Training', 'Data') if k in setup_]
    long_tail = ', '.join(f'{c} {counts[c]["instances"]}' for c in nm.LONG_TAIL)
    lines.append(f'- Long-tail instances in the val split: {long_tail}.')
    for v in ALL_VARIANTS:
        fl = [final_losses(r['losses']) for (vv, _), r in runs.items() if vv == v and r['losses']]
        if not fl:
            continue
        parts = [f'L_base {np.mean([x[0] for x in fl]):.3f}']
        if fl[0][1] is not None:
            parts.append(f'L_GT-BEV {np.mean([x[1] for x in fl]):.3f}')
        if fl[0][2] is not None:
            parts.append(f'L_GT-QI {np.mean([x[2] for x in fl]):.3f}')
        lines.append(f'- {LABEL[v]}: last-quarter mean of the logged, unweighted loss terms (sums over '
                     f'decoder layers, mean over {len(fl)} seed(s)): {", ".join(parts)}.')
    return lines


#### The file ####


def extract_analysis(text):
    """The hand-written text between the analysis markers of an existing report, or None if it has none.
    Raises ValueError if the markers are not exactly one begin followed by one end (nothing is overwritten)."""
    nb, ne = text.count(ANALYSIS_BEGIN), text.count(ANALYSIS_END)
    if nb == 0 and ne == 0:
        return None
    if nb != 1 or ne != 1 or text.index(ANALYSIS_BEGIN) > text.index(ANALYSIS_END):
        raise ValueError(f'the report has {nb} {ANALYSIS_BEGIN} and {ne} {ANALYSIS_END} markers (need one pair, '
                         f'begin first); fix them by hand so the hand-written analysis is not lost')
    return text[text.index(ANALYSIS_BEGIN) + len(ANALYSIS_BEGIN):text.index(ANALYSIS_END)]


def write_report(path, ctx):
    """Render and write the report, keeping the hand-written analysis of an existing file (ValueError, and the
    file untouched, if its markers are broken)."""
    kept = None
    if os.path.isfile(path):
        with open(path) as f:
            kept = extract_analysis(f.read())
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, render_report(ctx, kept))


def figure_lines(samples, pngs, report_dir, seed):
    """The report's markdown for the comparison figures of `samples` drawn to `pngs`."""
    base, clip = LABEL['baseline'], LABEL['clip']
    lines = ['## Figure: ground truth vs BEVFormer vs CLIP-BEVFormer', '']
    lines += [f'![val sample {i}: ground truth, {base}, {clip}]({os.path.relpath(p, report_dir)})'
              for i, p in zip(samples, pngs)]
    lines += ['', f'Val samples {", ".join(map(str, samples))}: the middle keyframe (frame frames_per_scene // 2, so '
              f'the BEV carries the history of the frames before it) of the first {len(samples)} val scene(s), a rule '
              f'fixed before any result was seen. Rows: ground truth, then the seed-{seed} {base} and {clip} runs of '
              f'the tables above, each the six cameras (3D boxes projected, front face crossed) and the BEV (lidar '
              f'frame, x right, y forward; heading lines, velocity arrows of 1 s); predictions with score ≥ '
              f'{FIGURE_SCORE_THRESHOLD:g}. It shows where each model puts boxes on these frames, of which class and '
              f'heading. It does not show which model is better: two frames of one seed are anecdotes (the tables '
              f'measure that), and the threshold hides the low-scored detections that the mAP still counts.', '']
    return lines
