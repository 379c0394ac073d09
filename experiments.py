"""The paper's tables on synthetic scenes: `python experiments.py` trains, evaluates and writes EXPERIMENTS.md.

What CLIP-BEVFormer buys, measured the way the paper measures it, on the synthetic nuScenes-shaped scenes of
scenes.py (not on nuScenes: the numbers are not comparable to the paper's, only the comparisons are).

Protocol
  1. Training. For every seed s, three runs of `train.py --preset P --seed s` that differ only in the GT flow:
       baseline  `--baseline`   plain BEVFormer (gt_bev_weight = gt_qi_weight = 0)
       clip      (default)      CLIP-BEVFormer, MLP GT encoder, GT-BEV + GT-QI, Eq. (6)
       gtbev     `--no-gt-qi`   GT-BEV only (paper Table 5, "BEV" guidance)
     and the temporal ablation, clip-single `--queue_length=1` (CLIP-BEVFormer without its history frame).
     Same data (the scenes depend on data_seed only), same steps, same hyperparameters, and the seed gives
     the same BEVFormer initialization, data order and dropout stream to all three (train.py). No variant
     is tuned: every `--key=value` given here goes to every run unchanged.
  2. Robustness (Table 3). `train.py --eval-only --mask-camera random` on the baseline and clip checkpoint
     of every seed: one camera per val sample, drawn from (seed, sample index), is blanked at inference.
  3. Efficiency. In this process, one baseline and one CLIP training model built from the same config and
     seed: parameter counts; inference ms per sample (model.eval() forward with the previous BEV + get_bboxes
     on rendered val frames) and training ms per step (history + forward + loss + backward + clipping +
     AdamW step on the rendered step-0 training batch of train.py), each the median over repeats that
     alternate the two models; peak memory = resource.getrusage maxrss of one subprocess per variant that
     builds the same model and batch and runs 3 training steps (no tracemalloc). The measurement is
     bench.measure_efficiency, beside the benchmarks' other timing helpers.
  4. The time-reversal probe (`--only probe`, minutes): does the history reach the velocity output? A fresh
     model trains on standing-ego frames seen with their past and with their future as history (GT +v / -v),
     once with the set's config and once with BEVFormer's own head instead of velocity.py's (time_reversal_probe).
  5. The report (EXPERIMENTS.md): the setup, Tables 1 to 5 (Table 4 and the LM rows of Tables 1 and 5 once the
     LM variants below have run), the temporal ablation, the probe and the efficiency table, each with the command
     that reproduces it, and an Analysis section of computed facts (differences, paired per seed, against the
     seed spread). Text between `<!-- analysis:begin -->` and `<!-- analysis:end -->` is written by hand and
     kept when the file is regenerated.

Resumable: a run with summary.json is skipped, a run with checkpoint.pt but no summary.json is resumed with
`--resume`, any other run starts fresh; a masked evaluation with its metrics file is skipped; efficiency.json
and time_reversal.json are kept unless `--only efficiency` / `--only probe` asks anew. Rerun the same command after an interruption.
The set's small result files (plan.json, efficiency.json, time_reversal.json and each run's summary.json,
metrics_val*.json, losses.jsonl; no checkpoints) are committed in runs/experiments, so the report regenerates
without training and an unfinished set resumes where it stopped: delete runs/experiments to train it anew.
OUT/plan.json records the resolved config of the set; another preset or other overrides with the same --out
are refused, so tables never mix runs of different configs.

    python experiments.py                                  # the tiny set: 12 trainings, 6 masked evaluations
    python experiments.py --jobs 2                         # two trainings at a time, 1 thread each
    python experiments.py --only efficiency                # re-measure the efficiency table only
    python experiments.py --only probe                     # the time-reversal probe only (minutes)
    python experiments.py --preset smoke --seeds 0 1       # seconds per run: the pipeline end to end
    python experiments.py --dry-run                        # what would run, nothing written

Shape legend: B samples per step, T queue frames, N cameras, (H, W) padded image size (as in train.py).
"""
import json
import math
import os
import shlex
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict

import numpy as np

import nuscenes_metrics as nm
import scenes
import config
import train
from velocity import MOVING_SPEED
# the efficiency measurement lives beside the other timings; step0_batch is also reached through this module
# (tests/test_train.py)
from bench import build_trainer, machine_info, measure_efficiency, step0_batch  # noqa: F401
from utils import Parser, write_atomic

ROOT = os.path.dirname(os.path.abspath(__file__))
TRAIN_PY = os.path.join(ROOT, 'train.py')

#### The set: variants, runs and what each run directory needs ####

# variant -> (train.py flags, table label, GT encoder, GT guidance) (paper Tables 1 and 5)
VARIANTS = {
    'baseline': (['--baseline'], 'BEVFormer (baseline)', '-', '-'),
    'clip': ([], 'CLIP-BEVFormer', 'MLP', 'BEV & Dec'),
    'gtbev': (['--no-gt-qi'], 'CLIP-BEVFormer, GT-BEV only', 'MLP', 'BEV'),
}
# The language-model GT encoder rows, MiniLM (gt_bev.py) standing in for CLIP-LM: Table 4 (MLP digit is 'clip'
# above; LM digit, LM semantic, LM scene) and the LM rows of Tables 1 and 5 (LM semantic = the paper's "LM",
# and GT-BEV only). Not in the default set (they need requirements-lm.txt and as many hours again): name them,
# e.g. `python experiments.py --only lm-digit lm-semantic lm-scene lm-gtbev`.
LM_VARIANTS = {
    'lm-digit': (['--gt_encoder=minilm', '--gt_format=digit'], 'CLIP-BEVFormer, LM digit', 'LM (MiniLM)', 'BEV & Dec'),
    'lm-semantic': (['--gt_encoder=minilm', '--gt_format=semantic'], 'CLIP-BEVFormer, LM', 'LM (MiniLM)',
                    'BEV & Dec'),
    'lm-scene': (['--gt_encoder=minilm', '--gt_format=scene'], 'CLIP-BEVFormer, LM scene', 'LM (MiniLM)', 'BEV & Dec'),
    'lm-gtbev': (['--gt_encoder=minilm', '--gt_format=semantic', '--no-gt-qi'], 'CLIP-BEVFormer, LM, GT-BEV only',
                 'LM (MiniLM)', 'BEV'),
}
# The temporal ablation (BEVFormer's own paper has one): CLIP-BEVFormer without its history frame, vs 'clip';
# and Table 4's precision row: the MLP on the box rounded as the sentences carry it (0.1 m, 1°), vs 'clip'.
TEMPORAL_VARIANTS = {
    'clip-single': (['--queue_length=1'], 'CLIP-BEVFormer, no history (queue 1)', 'MLP', 'BEV & Dec'),
    'clip-rounded': (['--gt_round=True'], 'CLIP-BEVFormer, MLP on the rounded box', 'MLP', 'BEV & Dec'),
}
DEFAULT_VARIANTS = {**VARIANTS, **TEMPORAL_VARIANTS}  # the default set
ALL_VARIANTS = {**DEFAULT_VARIANTS, **LM_VARIANTS}
MASK_VARIANTS = ('baseline', 'clip', 'lm-semantic')       # Table 3 (its LM row once lm-semantic has run)
STAGES = ('train', 'mask', 'efficiency', 'probe')
PROBE_FILE = 'time_reversal.json'
MASK_TAG = train.mask_tag('random')        # '_maskrandom'
# Keys that the set itself sets per run: a pass-through override of them would break the comparison.
RESERVED_KEYS = {'seed': '--seeds', 'gt_bev_weight': 'the variant', 'gt_qi_weight': 'the variant',
                 'gt_encoder': 'the variant', 'gt_format': 'the variant',
                 'threads': '--threads'}
# TrainConfig fields that do not change results (left out of the plan.json fingerprint).
NOT_FINGERPRINTED = ('seed', 'threads', 'cache_mb', 'log_every', 'ckpt_every')
ANALYSIS_BEGIN, ANALYSIS_END = '<!-- analysis:begin -->', '<!-- analysis:end -->'
NO_INTERPRETATION = '\n_(No interpretation written yet: write it here by hand; it is kept on regeneration.)_\n'


def run_name(variant, seed):
    return f'{variant}-s{seed}'


def train_action(run_dir):
    """'skip' (summary.json exists), 'resume' (checkpoint.pt but no summary.json) or 'start' (neither)."""
    if os.path.isfile(os.path.join(run_dir, 'summary.json')):
        return 'skip'
    if os.path.isfile(os.path.join(run_dir, 'checkpoint.pt')):
        return 'resume'
    return 'start'


def mask_action(run_dir):
    """'wait' (the training is not complete), 'skip' (masked metrics at least as new as its summary.json, or any
    with no checkpoint to evaluate: the committed results of a set, whose file times are those of the clone) or
    'run' (none, or older ones: they belong to an earlier training of this directory)."""
    summary, masked = os.path.join(run_dir, 'summary.json'), os.path.join(run_dir, f'metrics_val{MASK_TAG}.json')
    if not os.path.isfile(summary):
        return 'wait'
    if os.path.isfile(masked) and (os.path.getmtime(masked) >= os.path.getmtime(summary)
                                   or not os.path.isfile(os.path.join(run_dir, 'checkpoint.pt'))):
        return 'skip'
    return 'run'


def shown_path(path):
    """A path relative to this directory (train.py's cwd) when it lies inside it, so commands read short."""
    rel = os.path.relpath(path, ROOT)
    return path if rel.startswith('..') else rel


def variant_args(preset, variant, seed, overrides):
    """The train.py flags that fix one run's config (no --out, no threads)."""
    return ['--preset', preset, *ALL_VARIANTS[variant][0], '--seed', str(seed), *overrides]


def variant_config(preset, variant, seed, overrides):
    """The resolved TrainConfig of one run, exactly as train.py resolves its command line."""
    return train.parse_args(variant_args(preset, variant, seed, overrides))[1]


def train_argv(preset, variant, seed, run_dir, threads, overrides, resume):
    """The train.py command of one training run (threads = 0: train.py's default, cores / processes)."""
    argv = [sys.executable, TRAIN_PY, '--preset', preset, *ALL_VARIANTS[variant][0], '--seed', str(seed),
            '--out', shown_path(run_dir), *overrides]
    if threads:
        argv.append(f'--threads={threads}')
    return argv + (['--resume'] if resume else [])


def mask_argv(run_dir, threads):
    """The masked-camera evaluation of a finished run: the checkpoint's own config, val split and seed."""
    argv = [sys.executable, TRAIN_PY, '--eval-only', '--ckpt', shown_path(os.path.join(run_dir, 'checkpoint.pt')),
            '--mask-camera', 'random']
    return argv + ([f'--threads={threads}'] if threads else [])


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


#### Collecting the results of a set ####


def read_json(path):
    """The JSON file, or None when it does not exist (a run not done yet). NaN literals are accepted."""
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def collect(out_dir, seeds):
    """{(variant, seed): dict(summary, metrics, mask (masked metrics or None), losses)} for the runs that
    have a summary.json; runs without one are left out."""
    runs = {}
    for seed in seeds:
        for variant in ALL_VARIANTS:
            d = os.path.join(out_dir, run_name(variant, seed))
            summary = read_json(os.path.join(d, 'summary.json'))
            if summary is None:
                continue
            runs[(variant, seed)] = {
                'summary': summary, 'metrics': read_json(os.path.join(d, 'metrics_val.json')),
                'mask': read_json(os.path.join(d, f'metrics_val{MASK_TAG}.json')) if mask_action(d) == 'skip' else None,
                'losses': train.read_losses(os.path.join(d, 'losses.jsonl'))}
    return runs


# TrainConfig fields that do not change a run's results (bookkeeping): left out when configurations are compared
UNCOMPARED = ('threads', 'cache_mb', 'log_every', 'ckpt_every')


def resolved_config(command):
    """What a recorded train.py command line resolves to at HEAD, as summary.json records it: {'train': every
    TrainConfig field, 'model': every BEVFormerConfig field} (JSON types, bookkeeping left out)."""
    argv = shlex.split(command)
    cfg = train.parse_args(argv[next(i for i, a in enumerate(argv) if a.endswith('train.py')) + 1:])[1]
    return comparable({'train': asdict(cfg), 'model': asdict(config.model_config(cfg))})


def comparable(config):
    config = json.loads(json.dumps(config))
    return {'train': {k: v for k, v in config['train'].items() if k not in UNCOMPARED}, 'model': config['model']}


def stale_runs(runs):
    """The runs whose recorded configuration (summary.json) differs from what their recorded command resolves to
    at HEAD, or that recorded none: their numbers belong to another code or preset."""
    bad = []
    for (v, s), r in sorted(runs.items()):
        summary = r['summary']
        try:
            same = 'config' in summary and comparable(summary['config']) == resolved_config(summary['command'])
        except (config.UsageError, KeyError, StopIteration, ValueError):
            same = False
        if not same:
            bad.append(run_name(v, s))
    return bad


def by_seed(runs, variant, key, which='metrics'):
    """{seed: value} of one variant's metric over the runs that have it."""
    return {s: metric(r[which], key) for (v, s), r in sorted(runs.items())
            if v == variant and r.get(which) is not None}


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


#### The report (EXPERIMENTS.md) ####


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


def md_table(header, rows):
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '|'.join('---' for _ in header) + '|']
    return '\n'.join(lines + ['| ' + ' | '.join(str(c) for c in r) + ' |' for r in rows])


def command_block(cmd):
    return f'```\n{cmd}\n```'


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


def render_report(ctx, analysis=None):
    """The whole EXPERIMENTS.md from the collected set (pure: ctx holds everything, see `report_context`).

    ctx keys: runs ({(variant, seed): dict(summary, metrics, mask, losses)}), seeds, setup (dict of strings),
    commands (dict: all, table1, table2, table3, table5, efficiency), counts (scenes.class_counts of the val
    split), efficiency (dict or None), missing (list of run / evaluation names not done), figures (optional:
    markdown lines of `comparison_figures`). analysis: the hand-written text kept between the markers (None: the
    default line).
    """
    runs, setup, cmds = ctx['runs'], ctx['setup'], ctx['commands']
    counts, eff = ctx['counts'], ctx['efficiency']
    lab = {v: ALL_VARIANTS[v][1] for v in ALL_VARIANTS}
    shown = evaluated(runs)
    out = ['# Experiments: CLIP-BEVFormer vs BEVFormer on synthetic scenes', '',
           'The paper\'s Tables 1 to 5 and its efficiency table, reproduced on the synthetic nuScenes-shaped '
           'scenes of `scenes.py` (not nuScenes: compare the variants with each other, not with the paper\'s '
           'numbers). Generated by `experiments.py` (protocol in its docstring); every value below is read from '
           'the run directories. Metrics are the devkit\'s (nuscenes_metrics.py), as fractions; ± is the sample '
           'standard deviation over seeds; "n" is the number of seeds.', '',
           'The whole set, resumable (rerun the same command after an interruption):', '',
           command_block(cmds['all']), '',
           'The language-model rows (Table 4, the LM rows of Tables 1 and 5) need the LM extra '
           '(requirements-lm.txt, README) and are run by name:', '', command_block(cmds['lm']), '']

    # ---- setup ----
    out += ['## Setup', '']
    out += [f'- {k}: {v}' for k, v in setup.items()]
    if ctx['missing']:
        out += [f'- Not done yet (left out of the tables): {", ".join(ctx["missing"])}']
    out.append('')

    # ---- Table 1 ----
    table1 = ('baseline', 'clip') + (('lm-semantic',) if 'lm-semantic' in shown else ())  # + the LM row once run
    out += ['## Table 1: BEVFormer vs CLIP-BEVFormer (MLP GT encoder' + (', and the LM row' if len(table1) > 2
                                                                          else '') + ')', '',
            command_block(cmds['table1']), '']
    head = ['Method', 'GT Enc', 'n'] + [f'{k} {"↑" if HIGHER_IS_BETTER[k] else "↓"}' for k in TABLE1_KEYS]
    rows = []
    for v in table1:
        vals = [by_seed(runs, v, k) for k in TABLE1_KEYS]
        rows.append([lab[v], ALL_VARIANTS[v][2], len(vals[0])] + [fmt_mean_std(x.values()) for x in vals])
    out += [md_table(head, rows), '', 'Per seed:', '']
    rows = []
    for (v, s), r in sorted(runs.items(), key=lambda kv: (kv[0][1], list(ALL_VARIANTS).index(kv[0][0]))):
        if v not in table1 or r['metrics'] is None:
            continue
        sm = r['summary']
        rows.append([s, lab[v]] + [f'{metric(r["metrics"], k):.3f}' for k in TABLE1_KEYS]
                    + [sm.get('steps', '–'), f'{sm["wall_seconds"]:.0f}' if sm.get('wall_seconds') else '–'])
    out += [md_table(['Seed', 'Method'] + list(TABLE1_KEYS) + ['Steps', 'Wall s'], rows), '']
    out += ctx.get('figures', [])  # the qualitative figure (comparison_figures), when its runs exist

    # ---- Table 2 ----
    out += ['## Table 2: per-class AP, long-tail classes first', '', command_block(cmds['table2']), '',
            'Counts of the synthetic val split: instances = distinct objects seen (num_pts > 0) in some frame; '
            'boxes = GT boxes with num_pts > 0; evaluated = those within the class range, the boxes the AP '
            'is computed on. AP = mean over the 0.5/1/2/4 m thresholds, mean ± std over seeds. '
            '* = long-tail class (the paper\'s rare classes).', '']
    total = sum(c['instances'] for c in counts.values()) or 1
    rows = []
    for c in class_order({k: v['instances'] for k, v in counts.items()}):
        a, b = by_seed(runs, 'clip', c), by_seed(runs, 'baseline', c)
        d = paired_difference(a, b)
        rows.append([c + (' *' if c in nm.LONG_TAIL else ''), counts[c]['instances'],
                     f'{100 * counts[c]["instances"] / total:.1f} %', counts[c]['boxes'], counts[c]['evaluated'],
                     fmt_mean_std(b.values()), fmt_mean_std(a.values()), fmt_difference(d)])
    a, b = by_seed(runs, 'clip', 'LT mAP'), by_seed(runs, 'baseline', 'LT mAP')
    rows.append(['long-tail mAP', '', '', '', '', fmt_mean_std(b.values()), fmt_mean_std(a.values()),
                 fmt_difference(paired_difference(a, b))])
    out += [md_table(['Class', 'Instances', 'Share', 'Boxes', 'Evaluated', f'{lab["baseline"]} AP',
                      f'{lab["clip"]} AP', 'Δ (CLIP − baseline)'], rows), '']

    # ---- Table 3 ----
    keys3 = TABLE1_KEYS + ('LT mAP',)
    out += ['## Table 3: robustness, one random camera masked at inference', '', command_block(cmds['table3']),
            '', 'Each val sample has one camera, drawn from (seed, sample index), blanked (zero after '
            'normalization) at inference; the same draws for both methods. Drop = masked − all cameras, paired '
            'per seed.', '']
    rows = []
    for v in MASK_VARIANTS:
        full = [by_seed(runs, v, k) for k in keys3]
        masked = [by_seed(runs, v, k, 'mask') for k in keys3]
        rows.append([lab[v], 'all 6', len(full[0])] + [fmt_mean_std(x.values()) for x in full])
        rows.append([lab[v], 'one masked', len(masked[0])] + [fmt_mean_std(x.values()) for x in masked])
        drops = [paired_difference(m, f) for m, f in zip(masked, full)]
        rows.append([lab[v], 'drop', drops[0]['n']] + [fmt_mean_std(
            [float(m[s]) - float(f[s]) for s in d['seeds']], signed=True) for m, f, d in zip(masked, full, drops)])
    out += [md_table(['Method', 'Cameras', 'n'] + [f'{k} {"↑" if HIGHER_IS_BETTER[k] else "↓"}' for k in keys3],
                     rows), '']

    # ---- Table 4 ----
    out += ['## Table 4: GT encoder and GT input format (MiniLM as the LM)', '', command_block(cmds['table4']), '',
            'MLP digit is CLIP-BEVFormer of Table 1. The LM rows encode each GT with all-MiniLM-L6-v2 (a 22 M-'
            'parameter sentence encoder, frozen; only its last projection to C trains), the LM that ships for '
            'offline use, standing in for the paper\'s CLIP-LM. Formats: digit = the MLP\'s numbers written as '
            'text; semantic = "This is a {class}. Its 3D bounding box is {box}."; scene = semantic + " Its scene '
            'description is {scene}." (gt_bev.py). Δ = row − MLP digit, paired by seed.', '']
    table4 = (('baseline', '-'), ('clip', 'digit'), ('lm-digit', 'digit'), ('lm-semantic', 'semantic'),
              ('lm-scene', 'scene'))
    rows = []
    for v, fmt in table4:
        nds, ap = by_seed(runs, v, 'NDS'), by_seed(runs, v, 'mAP')
        deltas = ['–', '–'] if v in ('baseline', 'clip') else [
            fmt_difference(paired_difference(x, by_seed(runs, 'clip', k))) for x, k in ((nds, 'NDS'), (ap, 'mAP'))]
        rows.append([ALL_VARIANTS[v][2], fmt, len(nds), fmt_mean_std(nds.values()), fmt_mean_std(ap.values()),
                     fmt_mean_std(by_seed(runs, v, 'LT mAP').values())] + deltas)
    out += [md_table(['GT Enc', 'GT Format', 'n', 'NDS ↑', 'mAP ↑', 'LT mAP ↑', 'Δ NDS', 'Δ mAP'], rows), '']
    lm_missing = [run_name(v, s) for s in ctx['seeds'] for v in LM_VARIANTS if (v, s) not in runs]
    if lm_missing:
        out += [f'Not run yet: {", ".join(lm_missing)}.', '']

    # ---- Table 5 ----
    out += ['## Table 5: ablation, GT-BEV only vs GT-BEV + GT-QI', '', command_block(cmds['table5']), '']
    table5 = [v for v in ('baseline', 'gtbev', 'lm-gtbev', 'clip', 'lm-semantic') if v not in LM_VARIANTS or v in shown]
    rows = [[ALL_VARIANTS[v][2], ALL_VARIANTS[v][3], len(by_seed(runs, v, 'NDS'))]
            + [fmt_mean_std(by_seed(runs, v, k).values()) for k in ('NDS', 'mAP', 'LT mAP')]
            for v in table5]
    out += [md_table(['GT Enc', 'GT guidance', 'n', 'NDS ↑', 'mAP ↑', 'LT mAP ↑'], rows), '']

    # ---- Temporal ablation and the time-reversal probe ----
    out += ['## Temporal ablation: with and without the history frame', '', command_block(cmds['temporal']), '',
            'CLIP-BEVFormer as trained by `python train.py --tiny` (one history frame, queue 2) and the same run '
            'with `--queue_length=1` (no history: TSA attends the current BEV queries only, as at a scene\'s '
            'first frame). Δ = with history − without, paired by seed.', '']
    keys_t = ('NDS', 'mAP', 'mAVE', 'mATE')
    rows = [[f'{lab[v]}', len(by_seed(runs, v, 'NDS'))] + [fmt_mean_std(by_seed(runs, v, k).values()) for k in keys_t]
            for v in ('clip', 'clip-single')]
    rows.append(['Δ (history − none)', paired_difference(by_seed(runs, 'clip', 'NDS'),
                                                         by_seed(runs, 'clip-single', 'NDS'))['n']]
                + [fmt_difference(paired_difference(by_seed(runs, 'clip', k), by_seed(runs, 'clip-single', k),
                                                    HIGHER_IS_BETTER[k])) for k in keys_t])
    out += [md_table(['Run', 'n'] + [f'{k} {"↑" if HIGHER_IS_BETTER[k] else "↓"}' for k in keys_t], rows), '']
    out += ['### Time-reversal probe', '', command_block(cmds['probe']), '',
            'A fresh model of the set\'s config trains on 6 standing-ego train frames, each seen twice: with its '
            'past frame as history (GT velocity +v) and with its future frame as history (GT −v); only the '
            'history tells the two apart. Then, for the queries matched to moving GT (>= 1 m/s): flip = '
            'Σ ((v_past − v_future)/2 · û) / Σ |u| (1: the velocity follows the history, 0: it ignores it) and the '
            'cosine of each output to its target. Beside it the same probe with BEVFormer\'s own head and loss '
            '(`--velocity_head=False`) instead of velocity.py\'s.', '']
    probe = ctx.get('probe')
    if not probe:
        out += ['Not measured yet.', '']
    else:
        out += [md_table(['Velocity head and loss', 'Steps', 'Moving GT', 'Flip', 'cos (past)', 'cos (future)'],
                         [[name, r['steps'], r['moving_gt'], f'{r["flip"]:.3f}', f'{r["cos_forward"]:.3f}',
                           f'{r["cos_reversed"]:.3f}']
                          for name, r in (('BEVFormer\'s', probe['bevformer']),
                                          ('the preset\'s (velocity.py)', probe['preset']))]), '']

    # ---- Efficiency ----
    out += ['## Efficiency: baseline vs CLIP-BEVFormer, measured in one run', '', command_block(cmds['efficiency']),
            '']
    if eff is None:
        out += ['Not measured yet.', '']
    else:
        b, c = eff['baseline'], eff['clip']

        def ratio(x, y):
            return f'{y / x:.3f}' if x else '–'
        rows = [['Inference parameters', f'{b["inference_params"]:,}', f'{c["inference_params"]:,}',
                 ratio(b['inference_params'], c['inference_params'])],
                ['Training-only parameters (GT flow)', f'{b["training_only_params"]:,}',
                 f'{c["training_only_params"]:,}', '–'],
                ['Inference ms / sample', f'{b["infer_ms"]:.1f}', f'{c["infer_ms"]:.1f}',
                 ratio(b['infer_ms'], c['infer_ms'])],
                ['Training ms / step', f'{b["train_ms"]:.1f}', f'{c["train_ms"]:.1f}',
                 ratio(b['train_ms'], c['train_ms'])],
                *[[what, f'{b["memory"][k]:.0f}', f'{c["memory"][k]:.0f}', ratio(b['memory'][k], c['memory'][k])]
                  for what, k in (('Peak RSS during the training steps, MB', 'step_peak_mb'),
                                  ('RSS growth during the training steps, MB', 'step_growth_mb'),
                                  ('Peak RSS while building the model and batch, MB', 'setup_peak_mb'))]]
        reset = b['memory']['peak_reset'] and c['memory']['peak_reset']
        out += [md_table(['', lab['baseline'], lab['clip'], 'CLIP / baseline'], rows), '',
                f'Measured {eff["when"]} on {eff["machine"]}, {eff["threads"]} torch thread(s), preset '
                f'`{eff["preset"]}`, seed {eff["seed"]}. Times: median of {eff["repeats"]} repeats after '
                f'{eff["warmup"]} warm-up, the two models alternating (ABBA). Inference: model.eval() forward of '
                f'val frame 1 with the BEV of frame 0 as history + get_bboxes, batch 1. Training: the real step '
                f'of train.py (history of {eff["history_frames"]} frames + forward + loss + backward + gradient '
                f'clipping + AdamW) on its rendered step-0 batch ({eff["gt_boxes"]} GT boxes). Memory: '
                f'one subprocess per variant builds the model and the batch (peak: resource.getrusage ru_maxrss) '
                f'and runs {eff["probe_steps"]} training steps, '
                + ('with the peak reset just before the steps (/proc/self/clear_refs) and read as VmHWM after '
                   'them; growth = step peak − RSS before the steps' if reset
                   else 'without a peak reset (not available here): the step peak '
                   'is the whole-process peak and the growth a lower bound')
                + f'; no tracemalloc. Inference parameters equal: {"yes" if eff["equal_inference_params"] else "NO"}.',
                '']

    # ---- Analysis ----
    out += ['## Analysis', '', '### Computed facts (generated)', '',
            'Δ = CLIP-BEVFormer − baseline unless stated, paired by seed (same initialization and data order), '
            'as mean ± sample std of the per-seed differences. "Beyond the seed spread" means |mean Δ| > std of '
            'the per-seed differences; the two-sided paired t-test p-value is given beside it.', '']
    out += analysis_facts(ctx)
    out += ['', '### Interpretation (hand-written, kept when this file is regenerated)', '', ANALYSIS_BEGIN
            + (NO_INTERPRETATION if analysis is None else analysis) + ANALYSIS_END, '']
    return '\n'.join(out)


def analysis_facts(ctx):
    """The generated facts: differences for Tables 1 to 5, efficiency ratios, training length, loss scale."""
    runs, counts, eff, setup = ctx['runs'], ctx['counts'], ctx['efficiency'], ctx['setup']
    lines = ['Table 1 (CLIP − baseline):']
    for k in TABLE1_KEYS:
        lines.append(fact(k, paired_difference(by_seed(runs, 'clip', k), by_seed(runs, 'baseline', k),
                                               HIGHER_IS_BETTER[k]), HIGHER_IS_BETTER[k]))
    lines += ['', 'Table 2 (CLIP − baseline AP):']
    for c in nm.LONG_TAIL + ('LT mAP',):
        d = paired_difference(by_seed(runs, 'clip', c), by_seed(runs, 'baseline', c))
        note = '' if c == 'LT mAP' else f' [{counts[c]["evaluated"]} evaluated val boxes, ' \
                                          f'{counts[c]["instances"]} instances]'
        lines.append(fact(c + note, d))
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
    lines += ['', 'Table 3 (one camera masked):']
    for k in ('NDS', 'mAP', 'LT mAP'):
        lines.append(fact(f'masked {k}, CLIP − baseline', paired_difference(
            by_seed(runs, 'clip', k, 'mask'), by_seed(runs, 'baseline', k, 'mask'))))
        drops = {}
        for v in MASK_VARIANTS:
            m, f = by_seed(runs, v, k, 'mask'), by_seed(runs, v, k)
            drops[v] = {s: m[s] - f[s] for s in set(m) & set(f)}
        lines.append(fact(f'{k} drop when masked, CLIP drop − baseline drop (> 0: CLIP loses less)',
                          paired_difference(drops['clip'], drops['baseline'])))
    shown = evaluated(runs)
    table4 = [(a, b, what) for a, b, what in (
        ('lm-digit', 'clip', 'LM digit − MLP digit'), ('lm-semantic', 'clip', 'LM semantic − MLP digit'),
        ('lm-scene', 'clip', 'LM scene − MLP digit'), ('lm-semantic', 'lm-digit', 'LM semantic − LM digit'),
        ('lm-scene', 'lm-semantic', 'LM scene − LM semantic'), ('lm-digit', 'baseline', 'LM digit − baseline'),
        ('lm-semantic', 'baseline', 'LM semantic − baseline'), ('lm-scene', 'baseline', 'LM scene − baseline'))
        if {a, b} <= shown]
    if table4:
        lines += ['', 'Table 4 (GT encoder and input format):']
        for a, b, what in table4:
            for k in ('NDS', 'mAP'):
                lines.append(fact(f'{what}, {k}', paired_difference(by_seed(runs, a, k), by_seed(runs, b, k))))
    lines += ['', 'Table 5 (ablation):']
    for a, b, what in (('gtbev', 'baseline', 'GT-BEV only − baseline'),
                       ('clip', 'gtbev', 'GT-BEV + GT-QI − GT-BEV only'),
                       ('clip', 'baseline', 'GT-BEV + GT-QI − baseline'),
                       ('lm-gtbev', 'baseline', 'LM, GT-BEV only − baseline'),
                       ('lm-semantic', 'lm-gtbev', 'LM, GT-BEV + GT-QI − LM, GT-BEV only')):
        if a in LM_VARIANTS and not {a, b} <= shown:
            continue
        for k in ('NDS', 'mAP'):
            lines.append(fact(f'{what}, {k}', paired_difference(by_seed(runs, a, k), by_seed(runs, b, k))))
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
    lines += [f'- {setup[k]}.' for k in ('Training', 'Data') if k in setup]
    lt = ', '.join(f'{c} {counts[c]["instances"]}' for c in nm.LONG_TAIL)
    lines.append(f'- Long-tail instances in the val split: {lt}.')
    for v in (*VARIANTS, *LM_VARIANTS):
        fl = [final_losses(r['losses']) for (vv, _), r in runs.items() if vv == v and r['losses']]
        if not fl:
            continue
        parts = [f'L_base {np.mean([x[0] for x in fl]):.3f}']
        if fl[0][1] is not None:
            parts.append(f'L_GT-BEV {np.mean([x[1] for x in fl]):.3f}')
        if fl[0][2] is not None:
            parts.append(f'L_GT-QI {np.mean([x[2] for x in fl]):.3f}')
        lines.append(f'- {ALL_VARIANTS[v][1]}: last-quarter mean of the logged, unweighted loss terms (sums over '
                     f'decoder layers, mean over {len(fl)} seed(s)): {", ".join(parts)}.')
    return lines


def write_report(path, ctx):
    """Render and write the report, keeping the hand-written analysis of an existing file (ValueError, and the
    file untouched, if its markers are broken)."""
    kept = None
    if os.path.isfile(path):
        with open(path) as f:
            kept = extract_analysis(f.read())
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, render_report(ctx, kept))


#### The time-reversal probe: does the history frame reach the velocity output? ####

def probe_samples(ds, cfg, n):
    """n train frames t (1 <= t <= F-2) of scenes whose ego stands still over t-1..t+1, most moving GT first:
    there only the history tells a forward (t-1 -> t) from a reversed (t+1 -> t) world."""
    F, picks = cfg.frames_per_scene, []
    for scene in range(cfg.train_scenes):
        for t in range(1, F - 1):
            i = scene * F + t
            a, b = (np.array(ds.meta(j)['can_bus'][:3].tolist()) for j in (i - 1, i + 1))  # global ego positions
            if np.linalg.norm(b - a) > 0.1:
                continue
            boxes, _ = train.training_gt(ds.meta(i), 'cpu')
            picks.append((-int((boxes[:, 7:9].norm(dim=1) >= MOVING_SPEED).sum()), i))
    if len(picks) < n:
        raise config.UsageError(f'the time-reversal probe needs {n} standing-ego frames, the train split has '
                               f'{len(picks)}')
    chosen, per_scene = [], {}
    for _, i in sorted(picks):  # at most 2 frames per scene, at least 2 frames apart
        scene = i // F
        if per_scene.get(scene, 0) < 2 and all(abs(i - j) > 2 for j in chosen):
            chosen.append(i)
            per_scene[scene] = per_scene.get(scene, 0) + 1
        if len(chosen) == n:
            break
    return sorted(chosen)


def time_reversal_probe(argv, steps=450, n_samples=6, log=print):
    """Train a fresh model (train.py's config from argv) for `steps` steps on n_samples standing-ego frames, each
    seen with its past (history t-1, GT velocity +v) and with its future as history (t+1, GT -v), then read
    the velocity of the queries matched to moving GT under both histories -> dict: flip = Σ ((v_fwd - v_rev)/2
    · û) / Σ |u| over moving GT u (1: the output follows the history fully, 0: it ignores it), cosines of
    v_fwd to u and v_rev to -u, mean |u|, the samples. Only the history differs between the two inputs."""
    _, cfg, _ = train.parse_args(list(argv))
    cfg = train.replace(cfg, steps=steps, schedule_steps=steps)
    torch = train.torch
    torch.set_num_threads(cfg.threads or len(os.sched_getaffinity(0)))
    ds = train.synthetic_split(cfg, 'train')
    idx = probe_samples(ds, cfg, n_samples)
    batches = []
    for i in idx:
        for hist, sign in ((i - 1, 1.0), (i + 1, -1.0)):
            b = train.make_batch([[ds.sample(hist, normalize=False), ds.sample(i, normalize=False)]], 'cpu')
            b['gt_boxes'][0][:, 7:9] *= sign
            batches.append(b)
    trainer, optimizer = build_trainer(cfg)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda k: train.lr_factor(k, cfg))
    trainer.train()
    t0 = time.time()
    for k in range(steps):
        losses, loss = train.train_step(trainer, optimizer, scheduler, batches[k % len(batches)], cfg)
        if (k + 1) % 50 == 0:
            log(f'probe step {k + 1}/{steps} loss {loss.item():.3f} ({time.time() - t0:.0f} s)')
    model = trainer.model.eval()
    flip, speed, cos_f, cos_r = [], [], [], []
    with torch.no_grad():
        for j in range(0, len(batches), 2):
            vel = []
            for b in batches[j:j + 2]:
                img, l2i, cb, ex = b['img'], b['lidar2img'], b['can_bus'], b['exists']
                prev = model.history_bev(img[:, :-1], l2i[:, :-1], cb[:, :-1], ex[:, :-1])
                out = model(img[:, -1], l2i[:, -1], cb[:, -1], prev, ex[:, -1])
                codes = [train.bevformer.encode_boxes(g) for g in b['gt_boxes']]
                p, g = trainer.matcher.match_batch(out['cls_logits'][-1], out['box_code'][-1], b['gt_labels'],
                                                   codes)[0]
                v = torch.full((len(b['gt_labels'][0]), 2), float('nan'))
                v[g] = out['box_code'][-1, 0, p, 8:10]
                vel.append(v)
            u = batches[j]['gt_boxes'][0][:, 7:9]
            sp = u.norm(dim=1)
            keep = (sp >= MOVING_SPEED) & torch.isfinite(vel[0]).all(1) & torch.isfinite(vel[1]).all(1)
            uh = u[keep] / sp[keep, None]
            flip += (((vel[0][keep] - vel[1][keep]) / 2) * uh).sum(1).tolist()
            speed += sp[keep].tolist()
            for v, sign, acc in ((vel[0][keep], 1.0, cos_f), (vel[1][keep], -1.0, cos_r)):
                acc += ((v * uh).sum(1) * sign / v.norm(dim=1).clamp(min=1e-9)).tolist()
    n = len(speed)
    return {'argv': list(argv), 'steps': steps, 'samples': idx, 'moving_gt': n,
            'mean_speed': sum(speed) / n if n else math.nan,
            'flip': sum(flip) / sum(speed) if n else math.nan,
            'cos_forward': sum(cos_f) / n if n else math.nan, 'cos_reversed': sum(cos_r) / n if n else math.nan,
            'seconds': time.time() - t0}


def format_probe(r):
    return (f'flip {r["flip"]:.3f} of the target ({r["flip"] * r["mean_speed"]:.2f} of {r["mean_speed"]:.2f} m/s '
            f'over {r["moving_gt"]} moving GT), cosine to the true velocity {r["cos_forward"]:.3f} (past as '
            f'history) / {r["cos_reversed"]:.3f} (future as history)')


#### The qualitative figure (the paper's "visualization results") ####

FIGURE_SCORE_THRESHOLD = 0.3  # predictions drawn at or above it


def comparison_figures(out_dir, report_dir, seed, log=print):
    """GT vs baseline vs CLIP-BEVFormer on the same val samples, cameras and BEV (viz.py), from the seed-`seed`
    runs of the set -> the report's markdown lines. PNGs go to REPORT_DIR/figures/compare_s<seed>_sample<i>.png.
    Without both checkpoints (the committed results of the set carry none) the PNGs already there are kept and
    shown; with neither, []. The samples are viz.fixed_val_samples: a rule fixed before any result is seen, not
    a choice by how the detections look."""
    paths = {v: os.path.join(out_dir, run_name(v, seed), 'checkpoint.pt') for v in ('baseline', 'clip')}
    fig_dir, prefix = os.path.join(report_dir, 'figures'), f'compare_s{seed}_sample'
    if not all(os.path.isfile(p) for p in paths.values()):
        kept = sorted((int(f[len(prefix):-4]), os.path.join(fig_dir, f))
                      for f in (os.listdir(fig_dir) if os.path.isdir(fig_dir) else ())
                      if f.startswith(prefix) and f.endswith('.png') and f[len(prefix):-4].isdigit())
        if not kept:
            return []
        log(f'figures              {len(kept)} comparison figure(s) kept in {fig_dir} (no checkpoints to redraw)')
        samples, pngs = zip(*kept)
        return figure_lines(samples, pngs, report_dir, seed)
    import viz  # matplotlib is imported only here
    runs = [viz.load_run(paths[v]) for v in ('baseline', 'clip')]
    for r, v in zip(runs, ('baseline', 'clip')):
        r.name = VARIANTS[v][1]
    val = train.synthetic_split(runs[1].cfg, 'val')
    samples = viz.fixed_val_samples(val)
    pngs = viz.comparison_pngs(runs, val, samples, fig_dir, prefix + '{:04d}.png', FIGURE_SCORE_THRESHOLD)
    log(f'figures              {len(pngs)} comparison figure(s) -> {fig_dir}')
    return figure_lines(samples, pngs, report_dir, seed)


def figure_lines(samples, pngs, report_dir, seed):
    """The report's markdown for the comparison figures of `samples` drawn to `pngs`."""
    lines = ['## Figure: ground truth vs BEVFormer vs CLIP-BEVFormer', '']
    lines += [f'![val sample {i}: ground truth, {VARIANTS["baseline"][1]}, {VARIANTS["clip"][1]}]'
              f'({os.path.relpath(p, report_dir)})' for i, p in zip(samples, pngs)]
    lines += ['', f'Val samples {", ".join(map(str, samples))}: the middle keyframe (frame frames_per_scene // 2, so '
              f'the BEV carries the history of the frames before it) of the first {len(samples)} val scene(s), a rule '
              f'fixed before any result was seen. Rows: ground truth, then the seed-{seed} {VARIANTS["baseline"][1]} '
              f'and {VARIANTS["clip"][1]} runs of the tables above, each the six cameras (3D boxes projected, front '
              f'face crossed) and the BEV (lidar frame, x right, y forward; heading lines, velocity arrows of 1 s); '
              f'predictions with score ≥ {FIGURE_SCORE_THRESHOLD:g}. It shows where each model puts boxes on these '
              f'frames, of which class and heading. It does not show which model is better: two frames of one seed '
              f'are anecdotes (the tables measure that), and the threshold hides the low-scored detections that the '
              f'mAP still counts.', '']
    return lines


#### Running the set: train.py subprocesses in a thread pool ####


class Task:
    """One train.py subprocess of the set: a training run or the masked evaluation of one (depends: its
    training task when that is in the same set)."""

    def __init__(self, kind, variant, seed, run_dir, depends=None):
        self.kind, self.variant, self.seed, self.run_dir, self.depends = kind, variant, seed, run_dir, depends
        self.name = f'{kind} {run_name(variant, seed)}'
        self.result = None  # 'done', 'skipped', 'failed', 'not run'


def plan_tasks(out_dir, seeds, stages, variants):
    """The tasks in launch order: baseline and clip of each seed (Table 1 first), then GT-BEV only, then the
    masked evaluations."""
    order = [(v, s) for s in seeds for v in ('baseline', 'clip') if v in variants] + \
            [(v, s) for s in seeds for v in ('gtbev', *TEMPORAL_VARIANTS) if v in variants] + \
            [(v, s) for s in seeds for v in LM_VARIANTS if v in variants]
    trains = {(v, s): Task('train', v, s, os.path.join(out_dir, run_name(v, s))) for v, s in order}
    tasks = list(trains.values()) if 'train' in stages else []
    if 'mask' in stages:
        tasks += [Task('mask', v, s, os.path.join(out_dir, run_name(v, s)), trains[(v, s)] if 'train' in stages
                       else None) for v, s in order if v in MASK_VARIANTS]
    return tasks


def task_state(task):
    """train: skip / resume / start; mask: skip / run / wait, or blocked while its training task is unfinished."""
    if task.kind == 'train':
        return train_action(task.run_dir)
    if task.depends is not None and task.depends.result is None:
        return 'blocked'
    return mask_action(task.run_dir)


def outcome(task):
    """The metrics part of a progress line."""
    m = read_json(os.path.join(task.run_dir, 'summary.json' if task.kind == 'train' else f'metrics_val{MASK_TAG}.json'))
    return '' if m is None else f'NDS {m["nd_score"]:.4f}  mAP {m["mean_ap"]:.4f}' + \
        ('' if task.kind == 'train' else '  (one camera masked)')


def last_line(path):
    try:
        with open(path, errors='replace') as f:
            lines = [x.strip() for x in f if x.strip()]
        return lines[-1] if lines else 'no output'
    except OSError:
        return 'no output'


def run_tasks(tasks, preset, threads, overrides, jobs, log=print):
    """Run the tasks, `jobs` train.py subprocesses at a time, one progress line each -> number of failed tasks.

    A thread pool of `jobs` threads, each waiting in subprocess.run; a masked evaluation first waits for its
    training (submitted before it, so already running or done). On Ctrl-C the running train.py processes get
    the same SIGINT (one process group) and stop at their last checkpoint; queued tasks are dropped."""
    n, counter, lock, futures, interrupted = len(tasks), [0], threading.Lock(), {}, threading.Event()

    def line(task, status, wall='', extra=''):
        with lock:
            if interrupted.is_set():  # the runs Ctrl-C stopped: no FAILED lines after the interrupt
                return
            counter[0] += 1
            log(f'[{counter[0]:>{len(str(n))}}/{n}] {task.name:<20} {status:<22} {wall:>8}  {extra}'.rstrip())

    def run_one(task, state, argv):
        if task.kind == 'mask':
            if task.depends is not None:
                futures[task.depends].result()
            state, argv = task_state(task), mask_argv(task.run_dir, threads)
        if state == 'skip':
            task.result = 'skipped'
            s = read_json(os.path.join(task.run_dir, 'summary.json' if task.kind == 'train'
                                       else f'summary_eval{MASK_TAG}.json')) or {}
            line(task, 'skipped (done before)', f'{s["wall_seconds"]:.0f} s' if s.get('wall_seconds') else '',
                 outcome(task))
        elif state == 'wait':
            task.result = 'not run'
            line(task, 'not run (no training)', '', 'train it first')
        else:
            os.makedirs(task.run_dir, exist_ok=True)
            out_path, t0 = os.path.join(task.run_dir, f'{task.kind}_stdout.txt'), time.time()
            with open(out_path, 'a') as f:
                f.write(f'$ {shlex.join(argv)}\n')
                f.flush()
                rc = subprocess.run(argv, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT).returncode
            wall = f'{time.time() - t0:.0f} s'
            if rc == 0:
                task.result = 'done'
                line(task, 'done' + (' (resumed)' if state == 'resume' else ''), wall, outcome(task))
            else:
                task.result = 'failed'
                line(task, f'FAILED (exit {rc})', wall, f'{last_line(out_path)}  [{out_path}]')

    pool = ThreadPoolExecutor(max_workers=jobs)
    try:
        for task in tasks:  # a training's state and command are fixed here, in launch order
            state = task_state(task) if task.kind == 'train' else None
            argv = train_argv(preset, task.variant, task.seed, task.run_dir, threads, overrides, state == 'resume') \
                if state in ('start', 'resume') else None
            futures[task] = pool.submit(run_one, task, state, argv)
        for f in futures.values():
            f.result()
    except KeyboardInterrupt:
        interrupted.set()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return sum(t.result == 'failed' for t in tasks)


#### Command line ####


def build_parser():
    p = Parser(prog='experiments.py', allow_abbrev=False,
               description='Train and evaluate BEVFormer vs CLIP-BEVFormer over seeds on synthetic scenes and '
                           'write the paper\'s tables to EXPERIMENTS.md (resumable).',
               epilog='Any other --key=value (a TrainConfig or BEVFormerConfig field) is passed to every train.py '
                      'run unchanged; seed, gt_bev_weight, gt_qi_weight and threads are set by the set itself.')
    # * What to run
    p.add_argument('--preset', choices=sorted(config.TRAIN_PRESETS), default='tiny', help='train.py preset (tiny)')
    p.add_argument('--seeds', type=train.nonneg_int, nargs='+', default=[0, 1, 2], help='run seeds (0 1 2)')
    p.add_argument('--only', nargs='+', metavar='NAME',
                   help='stages (train, mask, efficiency, probe) and/or variants (baseline, clip, gtbev, '
                        'clip-single; the LM GT '
                        'encoder rows lm-digit, lm-semantic, lm-scene, lm-gtbev only when named) to run; '
                        'variants alone mean their train and mask stages; "--only efficiency" re-measures. '
                        'The report is always rewritten.')
    p.add_argument('--dry-run', action='store_true', help='print what would run; write nothing')
    # * Where
    p.add_argument('--out', help='directory of the runs (default runs/experiments, runs/experiments-<preset> '
                                 'for another preset)')
    p.add_argument('--report', help='report path (default EXPERIMENTS.md beside this script for the tiny preset, '
                                    'OUT/EXPERIMENTS.md otherwise)')
    # * Resources
    p.add_argument('--jobs', type=int, choices=(1, 2), default=1, help='trainings at once (2: one thread each)')
    p.add_argument('--threads', type=train.nonneg_int,
                   help='torch threads per train.py run and for the efficiency measurement (default: 1 with '
                        '--jobs 2, else train.py\'s default)')
    p.add_argument('--repeats', type=int, default=20, help='timing repeats per model for the efficiency table')
    return p


def parse_args(argv):
    """-> (args, overrides): overrides = the --key=value tokens, checked the way train.py checks them."""
    args, rest = build_parser().parse_known_args(argv)
    for token in rest:
        if not (token.startswith('--') and '=' in token):
            raise config.UsageError(f'unrecognized argument {token!r}')
        key = token[2:].partition('=')[0]
        if key not in config.TRAIN_FIELDS | config.MODEL_FIELDS:
            raise config.UsageError(f'unknown config key {key!r} (in {token})')
        if key in RESERVED_KEYS:
            raise config.UsageError(f'--{key}=... is set by {RESERVED_KEYS[key]}, not as a pass-through override')
    if args.repeats < 1:
        raise config.UsageError(f'--repeats must be >= 1, got {args.repeats}')
    if len(set(args.seeds)) != len(args.seeds):
        raise config.UsageError(f'--seeds must be distinct, got {args.seeds}')
    names = set(args.only or ())
    unknown = names - set(STAGES) - set(ALL_VARIANTS)
    if unknown:
        raise config.UsageError(f'--only: unknown name {sorted(unknown)[0]!r} (choose from '
                               f'{", ".join(STAGES + tuple(ALL_VARIANTS))})')
    for variant in VARIANTS:  # resolve every config now: a bad override fails before anything runs
        variant_config(args.preset, variant, args.seeds[0], rest)
    return args, rest


def selection(only):
    """--only names -> (stages, variants)."""
    names = set(only or ())
    stages = [s for s in STAGES if s in names]
    variants = [v for v in ALL_VARIANTS if v in names] or list(DEFAULT_VARIANTS)
    if not stages:
        stages = ['train', 'mask'] if names else list(STAGES)
    return stages, variants


def fingerprint(preset, overrides, seed):
    cfg = asdict(variant_config(preset, 'clip', seed, overrides))
    for k in NOT_FINGERPRINTED:
        cfg.pop(k)
    return json.loads(json.dumps({'preset': preset, 'config': cfg}))


def check_plan(out_dir, preset, overrides, seed, write):
    """Refuse an OUT made with another config; record the config (and machine) of a new one."""
    path = os.path.join(out_dir, 'plan.json')
    fp = fingerprint(preset, overrides, seed)
    old = read_json(path)
    if old is not None:
        # a TrainConfig field newer than the plan matches it at its default (new fields keep the old behaviour)
        default = json.loads(json.dumps(asdict(config.TrainConfig())))
        old_cfg = old.get('config', {})
        old['config'] = old_cfg = {**{k: v for k, v in fp['config'].items() if k not in old_cfg
                                      and v == default.get(k)}, **old_cfg}
        if {k: old.get(k) for k in fp} != fp:
            diff = sorted(k for k in set(fp['config']) | set(old_cfg) if fp['config'].get(k) != old_cfg.get(k))
            what = 'preset' if old.get('preset') != preset else ', '.join(diff)
            raise config.UsageError(f'{out_dir} holds runs of another config (differs in: {what}); '
                                   f'use another --out')
        return old
    plan = {**fp, 'overrides': list(overrides), 'machine': machine_info(), 'created': time.strftime('%Y-%m-%d %H:%M')}
    if write:
        os.makedirs(out_dir, exist_ok=True)
        train.write_json(path, plan)
    return plan


def commands(args, overrides, default_out):
    base = ['python', 'experiments.py', '--preset', args.preset, '--seeds', *map(str, args.seeds)]
    if os.path.normpath(args.out_shown) != os.path.normpath(default_out):
        base += ['--out', args.out_shown]
    tail = list(overrides)

    def cmd(*only):
        return shlex.join(base + (['--only', *only] if only else []) + tail)
    return {'all': cmd(), 'table1': cmd('train', 'baseline', 'clip'), 'table2': cmd('train', 'baseline', 'clip'),
            'table3': cmd('train', 'mask', 'baseline', 'clip'), 'table5': cmd('train', 'baseline', 'gtbev', 'clip'),
            'temporal': cmd('train', 'clip', 'clip-single'), 'efficiency': cmd('efficiency'), 'probe': cmd('probe'),
            'table4': cmd('train', 'baseline', 'clip', 'lm-digit', 'lm-semantic', 'lm-scene'),
            'lm': cmd('train', *LM_VARIANTS)}


def setup_lines(args, overrides, plan, runs):
    cfg = variant_config(args.preset, 'clip', args.seeds[0], overrides)
    mcfg = config.model_config(cfg)
    n_train, n_val = cfg.train_scenes * cfg.frames_per_scene, cfg.val_scenes * cfg.frames_per_scene
    epochs = cfg.steps * cfg.batch_size / n_train
    example = {}
    for (v, s), r in sorted(runs.items(), key=lambda kv: kv[0][1]):
        example.setdefault(v, r['summary'].get('command', ''))
    wrong = sorted(run_name(v, s) for (v, s), r in runs.items() if r['summary'].get('steps') != cfg.steps)
    lines = {
        'Preset': f'`{args.preset}`' + (f' with {" ".join(overrides)}' if overrides else ''),
        'Seeds': f'{", ".join(map(str, args.seeds))} (initialization, data order and dropout; the data is '
                 f'fixed by data_seed {cfg.data_seed})',
        'Training': f'{cfg.steps} steps at batch {cfg.batch_size} = {epochs:.2f} epochs of the {n_train} train '
                    f'samples; AdamW lr {cfg.lr:g} (backbone x{cfg.backbone_lr_mult:g}), weight decay '
                    f'{cfg.weight_decay:g}, {cfg.warmup_steps} warm-up steps, cosine over {cfg.schedule_steps} '
                    f'steps, gradient clip {cfg.grad_clip:g}',
        'Data': f'{cfg.train_scenes} train scenes and {cfg.val_scenes} val scenes of {cfg.frames_per_scene} '
                f'frames ({n_train} train / {n_val} val samples), images 1600x900 x {cfg.image_scale:g} padded '
                f'to {mcfg.img_size[1]}x{mcfg.img_size[0]}',
        'Model': f'bevformer preset `{cfg.model}`: C = {mcfg.embed_dims}, BEV {mcfg.bev_h}x{mcfg.bev_w}, '
                 f'{mcfg.num_encoder_layers} encoder / {mcfg.num_decoder_layers} decoder layers, {mcfg.num_query} '
                 f'queries, queue {mcfg.queue_length} frames, backbone {mcfg.backbone}',
        'Losses': f'L_perc cls {cfg.cls_weight:g} / bbox {cfg.bbox_weight:g}; CLIP-BEVFormer adds GT-BEV x '
                  f'{cfg.gt_bev_weight:g} (footprint grid {cfg.gt_pool_grid}) and GT-QI x {cfg.gt_qi_weight:g}; '
                  f'the baseline sets both weights to 0, GT-BEV only sets the GT-QI weight to 0; all else is equal',
        'Machine (set created on)': plan.get('machine', machine_info()),
    }
    for v, c in example.items():
        lines[f'train.py command ({v}, as recorded)'] = f'`{c}`'
    if wrong:
        lines['WARNING'] = f'runs with another step count than {cfg.steps}: {", ".join(wrong)}'
    return lines


def report_context(args, overrides, plan, default_out):
    cfg = variant_config(args.preset, 'clip', args.seeds[0], overrides)
    runs = collect(args.out, args.seeds)
    stale = stale_runs(runs)
    if stale:
        raise config.UsageError(f'{len(stale)} run(s) in {args.out} were made with another configuration than their '
                               f'command resolves to now: {", ".join(stale)}; delete them and rerun to train them anew')
    val = train.synthetic_split(cfg, 'val')
    missing = [run_name(v, s) for s in args.seeds for v in DEFAULT_VARIANTS if (v, s) not in runs]
    missing += [f'{run_name(v, s)} masked' for s in args.seeds for v in MASK_VARIANTS
                if (v, s) in runs and runs[(v, s)]['mask'] is None]
    counts = scenes.class_counts(val.frame_data(i) for i in range(len(val)))
    return {'runs': runs, 'seeds': list(args.seeds), 'setup': setup_lines(args, overrides, plan, runs),
            'commands': commands(args, overrides, default_out), 'counts': counts,
            'efficiency': read_json(os.path.join(args.out, 'efficiency.json')), 'missing': missing,
            'probe': read_json(os.path.join(args.out, PROBE_FILE))}


def main(argv=None):
    try:
        return run(sys.argv[1:] if argv is None else argv)
    except config.UsageError as e:
        print(f'experiments.py: error: {e}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('experiments.py: interrupted; rerun the same command to resume', file=sys.stderr)
        return 130


def run(argv):
    args, overrides = parse_args(argv)
    default_out = os.path.join('runs', 'experiments' if args.preset == 'tiny' else f'experiments-{args.preset}')
    args.out_shown = args.out or default_out           # as typed, for the report's commands
    args.out = os.path.abspath(args.out_shown)         # train.py runs with cwd = this directory
    report = args.report or (os.path.join(ROOT, 'EXPERIMENTS.md') if args.preset == 'tiny'
                             else os.path.join(args.out, 'EXPERIMENTS.md'))
    if os.path.isfile(report):  # broken analysis markers: stop before hours of training, not after
        with open(report) as f:
            try:
                extract_analysis(f.read())
            except ValueError as e:
                raise config.UsageError(f'{report}: {e}') from None
    stages, variants = selection(args.only)
    threads = args.threads if args.threads is not None else (1 if args.jobs == 2 else 0)
    plan = check_plan(args.out, args.preset, overrides, args.seeds[0], write=not args.dry_run)
    tasks = plan_tasks(args.out, args.seeds, stages, variants)
    eff_path = os.path.join(args.out, 'efficiency.json')
    measure = 'efficiency' in stages and (not os.path.isfile(eff_path) or 'efficiency' in (args.only or ()))

    if args.dry_run:
        for t in tasks:
            state = task_state(t)
            if state == 'blocked':  # what it will do once its training task has run
                state = 'skip' if mask_action(t.run_dir) == 'skip' and train_action(t.run_dir) == 'skip' \
                    else 'run (after its training)'
            argv = (train_argv(args.preset, t.variant, t.seed, t.run_dir, threads, overrides, state == 'resume')
                    if t.kind == 'train' else mask_argv(t.run_dir, threads))
            shown = shlex.join(['python', 'train.py'] + argv[2:]) if state not in ('skip', 'wait') else ''
            print(f'{t.name:<20} {state:<24} {shown}'.rstrip())
        if 'efficiency' in stages:
            print(f'efficiency           {"measure" if measure else "skip (efficiency.json exists)"}')
        if 'probe' in stages:
            again = not os.path.isfile(os.path.join(args.out, PROBE_FILE)) or 'probe' in (args.only or ())
            print(f'probe                {"measure (two trainings in this process)" if again else "skip (" + PROBE_FILE + " exists)"}')
        print(f'report               {report} (dry run: nothing written)')
        return 0

    print(f'experiments: preset {args.preset}, seeds {" ".join(map(str, args.seeds))}, {len(tasks)} task(s), '
          f'{args.jobs} at a time -> {args.out} (each run logs to its log.txt)', flush=True)
    failed = run_tasks(tasks, args.preset, threads, overrides, args.jobs, log=lambda m: print(m, flush=True))
    if 'efficiency' in stages and not measure:
        print('efficiency           skipped (efficiency.json exists; --only efficiency measures again)', flush=True)
    if measure:
        eff_threads = threads or len(os.sched_getaffinity(0))
        t0 = time.time()
        try:
            argvs = {v: variant_args(args.preset, v, args.seeds[0], overrides) for v in ('baseline', 'clip')}
            eff = {**measure_efficiency(argvs, eff_threads, args.repeats, log=lambda m: print(m, flush=True)),
                   'preset': args.preset, 'seed': args.seeds[0]}
        except (RuntimeError, config.UsageError) as e:
            print(f'efficiency FAILED: {e}', flush=True)
            failed += 1
        else:
            train.write_json(eff_path, eff)
            b, c = eff['baseline'], eff['clip']
            print(f'efficiency           done {time.time() - t0:8.0f} s  CLIP/baseline: inference '
                  f'{c["infer_ms"] / b["infer_ms"]:.3f}, training step {c["train_ms"] / b["train_ms"]:.3f}, '
                  f'step peak RSS {c["memory"]["step_peak_mb"] / b["memory"]["step_peak_mb"]:.3f}; '
                  f'inference parameters '
                  f'{"equal" if eff["equal_inference_params"] else "DIFFERENT"}', flush=True)
    probe_path = os.path.join(args.out, PROBE_FILE)
    if 'probe' in stages and (not os.path.isfile(probe_path) or 'probe' in (args.only or ())):
        t0 = time.time()
        base = variant_args(args.preset, 'clip', args.seeds[0], overrides)
        if args.threads:
            base.append(f'--threads={args.threads}')
        probe = {'bevformer': time_reversal_probe(base + ['--velocity_head=False'], log=lambda m: print(m, flush=True)),
                 'preset': time_reversal_probe(base, log=lambda m: print(m, flush=True))}
        train.write_json(probe_path, probe)
        for name, r in probe.items():
            print(f'probe ({name}) {format_probe(r)}', flush=True)
        print(f'probe                done {time.time() - t0:8.0f} s', flush=True)
    ctx = report_context(args, overrides, plan, default_out)
    try:
        ctx['figures'] = comparison_figures(args.out, os.path.dirname(os.path.abspath(report)), args.seeds[0])
    except (config.UsageError, ValueError, OSError) as e:  # the tables do not depend on the figure
        print(f'figures FAILED: {e}', flush=True)
    try:
        write_report(report, ctx)
    except ValueError as e:
        raise config.UsageError(f'{report}: {e}') from None
    print(f'report -> {report}' + (f' ({failed} task(s) failed)' if failed else ''), flush=True)
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
