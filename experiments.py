"""The paper's tables on synthetic scenes: `python experiments.py` trains, evaluates and writes EXPERIMENTS.md.

What CLIP-BEVFormer buys, measured the way the paper measures it, on the synthetic nuScenes-shaped scenes of
scenes.py (not on nuScenes: the numbers are not comparable to the paper's, only the comparisons are).

Protocol
  1. Training. For every seed s, runs of `train.py --preset P --seed s` that differ only in the GT flow
     (tables.py: VARIANTS and the rows they fill):
       baseline      `--baseline`          plain BEVFormer (gt_bev_weight = gt_qi_weight = 0)
       clip          (default)             CLIP-BEVFormer, MLP GT encoder, GT-BEV + GT-QI, Eq. (6)
       gtbev         `--no-gt-qi`          GT-BEV only (paper Table 5, "BEV" guidance)
       clip-single   `--queue_length=1`    CLIP-BEVFormer without its history frame (the temporal ablation)
       clip-rounded  `--gt_round=True`     the MLP on the box at the sentences' precision (Table 4)
       clip-centre   `--gt_qi_reference=centre`  GT queries referenced at their GT centre (Table 5, DESIGN.md S)
     and, when named, the MiniLM rows (lm-digit, lm-semantic, lm-scene, lm-gtbev) and the longer budget's
     long-baseline, long-gtbev, long-clip, long-clip-centre (6x the steps: tables.LONG_STEPS). Same data (the scenes
     depend on data_seed only), same steps, same hyperparameters, and the seed gives the same BEVFormer
     initialization, data order and dropout stream to every variant (train.py). No variant is tuned: every
     `--key=value` given here goes to every run unchanged.
  2. Robustness (Table 3). `train.py --eval-only --mask-camera random` on the baseline, clip and lm-semantic
     checkpoints of every seed: one camera per val sample, drawn from (seed, sample index), is blanked.
  3. Efficiency. In this process, one baseline and one CLIP training model built from the same config and
     seed: parameter counts; inference ms per sample (model.eval() forward with the previous BEV + get_bboxes
     on rendered val frames) and training ms per step (history + forward + loss + backward + clipping +
     AdamW step on the rendered step-0 training batch of train.py), each the median over repeats that
     alternate the two models; peak memory = resource.getrusage maxrss of one subprocess per variant that
     builds the same model and batch and runs 3 training steps (no tracemalloc). The measurement is
     bench.measure_efficiency, beside the benchmarks' other timing helpers.
  4. The time-reversal probe (`--only probe`, minutes): does the history reach the velocity output? A fresh
     model of the set's config trains on standing-ego frames seen with their past and with their future as
     history (GT +v / -v), then reads its velocity under both (time_reversal_probe).
  5. The report (EXPERIMENTS.md, tables.py): what is not reproduced, the setup, Tables 1 to 5, the temporal
     ablation, the probe and the efficiency table, each with the command that reproduces it, and an Analysis
     section of computed facts (differences, paired per seed, against the seed spread). Text between
     `<!-- analysis:begin -->` and `<!-- analysis:end -->` is written by hand and kept when the file is
     regenerated. Runs whose recorded configuration differs from what their command resolves to now are
     refused by name (stale_runs): a table never mixes code or presets.

Resumable: a run with summary.json is skipped, a run with checkpoint.pt but no summary.json is resumed with
`--resume`, any other run starts fresh; a masked evaluation with its metrics file is skipped; efficiency.json
and time_reversal.json are kept unless `--only efficiency` / `--only probe` asks anew. Rerun the same command
after an interruption.
The set's small result files (plan.json, efficiency.json, time_reversal.json and each run's summary.json,
metrics_val*.json, losses.jsonl; no checkpoints) are committed in runs/experiments, so the report regenerates
without training and an unfinished set resumes where it stopped: delete runs/experiments to train it anew.
OUT/plan.json records the resolved config of the set; another preset or other overrides with the same --out
are refused, so tables never mix runs of different configs.

    python experiments.py                                  # the tiny set: 15 trainings, 6 masked evaluations
    python experiments.py --jobs 2                         # two trainings at a time, 1 thread each
    python experiments.py --only efficiency                # re-measure the efficiency table only
    python experiments.py --only probe                     # the time-reversal probe only (minutes)
    python experiments.py --only long-baseline long-gtbev long-clip long-clip-centre  # the longer budget (6x: hours)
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

import config
import scenes
import tables
import train
from tables import (ALL_VARIANTS, DEFAULT_VARIANTS, LM_VARIANTS, LONG_VARIANTS, MASK_VARIANTS, TEMPORAL_VARIANTS,
                    VARIANTS, run_name)
from evaluate import MOVING_SPEED
# the efficiency measurement lives beside the other timings; step0_batch is also reached through this module
# (tests/test_train.py)
from bench import (PAPER_PRESETS, build_trainer, in_subprocess, machine_info, measure_efficiency,  # noqa: F401
                   step0_batch)
from utils import Parser, read_losses, write_json

ROOT = os.path.dirname(os.path.abspath(__file__))
TRAIN_PY = os.path.join(ROOT, 'train.py')

#### The set: variants, runs and what each run directory needs ####

STAGES = ('train', 'mask', 'efficiency', 'probe')
PROBE_FILE = 'time_reversal.json'
STAGE_FILES = {'efficiency': 'efficiency.json', 'probe': PROBE_FILE}  # kept unless --only names the stage
MASK_TAG = train.mask_tag('random')        # '_maskrandom'
# Keys that the set itself sets per run: a pass-through override of them would break the comparison.
RESERVED_KEYS = {'seed': '--seeds', 'gt_bev_weight': 'the variant', 'gt_qi_weight': 'the variant',
                 'gt_encoder': 'the variant', 'gt_format': 'the variant',
                 'threads': '--threads'}
# TrainConfig fields that do not change results (left out of the plan.json fingerprint).
NOT_FINGERPRINTED = ('seed', 'threads', 'cache_mb', 'log_every', 'ckpt_every')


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
                'losses': read_losses(os.path.join(d, 'losses.jsonl'))}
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
        return tables.figure_lines(samples, pngs, report_dir, seed)
    import viz  # matplotlib is imported only here
    runs = [viz.load_run(paths[v]) for v in ('baseline', 'clip')]
    for r, v in zip(runs, ('baseline', 'clip')):
        r.name = VARIANTS[v][1]
    val = train.synthetic_split(runs[1].cfg, 'val')
    samples = viz.fixed_val_samples(val)
    pngs = viz.comparison_pngs(runs, val, samples, fig_dir, prefix + '{:04d}.png', tables.FIGURE_SCORE_THRESHOLD)
    log(f'figures              {len(pngs)} comparison figure(s) -> {fig_dir}')
    return tables.figure_lines(samples, pngs, report_dir, seed)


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
            [(v, s) for s in seeds for v in LM_VARIANTS if v in variants] + \
            [(v, s) for s in seeds for v in LONG_VARIANTS if v in variants]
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
                        'encoder rows lm-digit, lm-semantic, lm-scene, lm-gtbev and the longer budget\'s '
                        'long-baseline, long-gtbev, long-clip only when named) to run; '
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
    if names & set(LONG_VARIANTS) and {t[2:].partition('=')[0] for t in rest} & {'steps', 'schedule_steps'}:
        raise config.UsageError('--steps/--schedule_steps would replace the long-* runs\' own step count')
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
        write_json(path, plan)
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
            'lm': cmd('train', *LM_VARIANTS), 'long': cmd('train', *LONG_VARIANTS)}


def setup_lines(args, overrides, plan, runs):
    cfg = variant_config(args.preset, 'clip', args.seeds[0], overrides)
    mcfg = config.model_config(cfg)
    n_train, n_val = cfg.train_scenes * cfg.frames_per_scene, cfg.val_scenes * cfg.frames_per_scene
    epochs = cfg.steps * cfg.batch_size / n_train
    example = {}
    for (v, s), r in sorted(runs.items(), key=lambda kv: kv[0][1]):
        example.setdefault(v, r['summary'].get('command', ''))
    steps = {v: variant_config(args.preset, v, args.seeds[0], overrides).steps for v in {v for v, _ in runs}}
    wrong = sorted(run_name(v, s) for (v, s), r in runs.items() if r['summary'].get('steps') != steps[v])
    lines = {
        'Preset': f'`{args.preset}`' + (f' with {" ".join(overrides)}' if overrides else ''),
        'Seeds': f'{", ".join(map(str, args.seeds))} (initialization, data order and dropout; the data is '
                 f'fixed by data_seed {cfg.data_seed})',
        'Training': f'{cfg.steps} steps at batch {cfg.batch_size} = {epochs:.2f} epochs of the {n_train} train '
                    f'samples; AdamW lr {cfg.lr:g} (backbone x{cfg.backbone_lr_mult:g}), weight decay '
                    f'{cfg.weight_decay:g}, {cfg.warmup_steps} warm-up steps, cosine over {cfg.schedule_steps} '
                    f'steps, gradient clip {cfg.grad_clip:g}',
        'Data': f'{cfg.train_scenes} train scenes and {cfg.val_scenes} val scenes of {cfg.frames_per_scene} '
                f'frames ({n_train} train / {n_val} val samples), images 1600x900 x {cfg.image_scale:g}'
                + (f' less the top {cfg.image_crop_top} rows' if cfg.image_crop_top else '')
                + f' padded to {mcfg.img_size[1]}x{mcfg.img_size[0]}',
        'Model': f'bevformer preset `{cfg.model}`: C = {mcfg.embed_dims}, BEV {mcfg.bev_h}x{mcfg.bev_w}, '
                 f'{mcfg.num_encoder_layers} encoder / {mcfg.num_decoder_layers} decoder layers, {mcfg.num_query} '
                 f'queries, queue {mcfg.queue_length} frames, backbone {mcfg.backbone}',
        'What each arm trains': f'the baseline (`--baseline`) is exactly BEVFormer: its parameters, Eq. (1)\'s '
                  f'L_perc (cls {cfg.cls_weight:g} / bbox {cfg.bbox_weight:g}, code weights '
                  f'{", ".join(f"{w:g}" for w in mcfg.code_weights)}) on every decoder layer; CLIP-BEVFormer adds '
                  f'GT-BEV x {cfg.gt_bev_weight:g} (footprint grid {cfg.gt_pool_grid}) and GT-QI x '
                  f'{cfg.gt_qi_weight:g}, training only; GT-BEV only drops GT-QI; inference is BEVFormer in every '
                  f'arm; all else is equal',
        'Machine (set created on)': plan.get('machine', machine_info()),
    }
    for v, c in example.items():
        lines[f'train.py command ({v}, as recorded)'] = f'`{c}`'
    if wrong:
        lines['WARNING'] = f'runs with another step count than their command\'s: {", ".join(wrong)}'
    return lines


def missing_runs(runs, seeds):
    """-> (the default set's runs and masked evaluations not done, the LM runs not done)."""
    missing = [run_name(v, s) for s in seeds for v in DEFAULT_VARIANTS if (v, s) not in runs]
    missing += [f'{run_name(v, s)} masked' for s in seeds for v in MASK_VARIANTS
                if (v, s) in runs and runs[(v, s)]['mask'] is None]
    return missing, [run_name(v, s) for s in seeds for v in LM_VARIANTS if (v, s) not in runs]


def report_context(args, overrides, plan, default_out):
    cfg = variant_config(args.preset, 'clip', args.seeds[0], overrides)
    runs = collect(args.out, args.seeds)
    stale = stale_runs(runs)
    if stale:
        raise config.UsageError(f'{len(stale)} run(s) in {args.out} were made with another configuration than their '
                               f'command resolves to now: {", ".join(stale)}; delete them and rerun to train them anew')
    val = train.synthetic_split(cfg, 'val')
    missing, lm_missing = missing_runs(runs, args.seeds)
    counts = scenes.class_counts(val.frame_data(i) for i in range(len(val)))
    return {'runs': runs, 'seeds': list(args.seeds), 'setup': setup_lines(args, overrides, plan, runs),
            'commands': commands(args, overrides, default_out), 'counts': counts,
            'efficiency': read_json(os.path.join(args.out, 'efficiency.json')), 'missing': missing,
            'lm_missing': lm_missing,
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
                tables.extract_analysis(f.read())
            except ValueError as e:
                raise config.UsageError(f'{report}: {e}') from None
    stages, variants = selection(args.only)
    threads = args.threads if args.threads is not None else (1 if args.jobs == 2 else 0)
    plan = check_plan(args.out, args.preset, overrides, args.seeds[0], write=not args.dry_run)
    tasks = plan_tasks(args.out, args.seeds, stages, variants)
    again = {stage: stage in stages and (not os.path.isfile(os.path.join(args.out, STAGE_FILES[stage]))
                                         or stage in (args.only or ())) for stage in STAGE_FILES}
    if args.dry_run:
        return dry_run(args, tasks, stages, again, threads, overrides, report)
    log(f'experiments: preset {args.preset}, seeds {" ".join(map(str, args.seeds))}, {len(tasks)} task(s), '
        f'{args.jobs} at a time -> {args.out} (each run logs to its log.txt)')
    failed = run_tasks(tasks, args.preset, threads, overrides, args.jobs, log=log)
    if 'efficiency' in stages and not again['efficiency']:
        log('efficiency           skipped (efficiency.json exists; --only efficiency measures again)')
    if again['efficiency']:
        failed += efficiency_stage(args, overrides, threads or len(os.sched_getaffinity(0)), log)
    if again['probe']:
        probe_stage(args, overrides, log)
    ctx = report_context(args, overrides, plan, default_out)
    try:
        ctx['figures'] = comparison_figures(args.out, os.path.dirname(os.path.abspath(report)), args.seeds[0])
    except (config.UsageError, ValueError, OSError) as e:  # the tables do not depend on the figure
        log(f'figures FAILED: {e}')
    try:
        tables.write_report(report, ctx)
    except ValueError as e:
        raise config.UsageError(f'{report}: {e}') from None
    log(f'report -> {report}' + (f' ({failed} task(s) failed)' if failed else ''))
    return 1 if failed else 0


def log(message):
    print(message, flush=True)


def dry_run(args, tasks, stages, again, threads, overrides, report):
    """Print what `run` would do, one line per task and stage; write nothing."""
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
        print(f'efficiency           {"measure" if again["efficiency"] else "skip (efficiency.json exists)"}')
    if 'probe' in stages:
        print('probe                ' + ('measure (two trainings in this process)' if again['probe']
                                      else f'skip ({PROBE_FILE} exists)'))
    print(f'report               {report} (dry run: nothing written)')
    return 0


def efficiency_stage(args, overrides, threads, log):
    """Measure the efficiency table (bench.measure_efficiency) into OUT/efficiency.json -> failed tasks (0 or 1)."""
    t0 = time.time()
    try:
        argvs = {v: variant_args(args.preset, v, args.seeds[0], overrides) for v in ('baseline', 'clip')}
        eff = {**measure_efficiency(argvs, threads, args.repeats, log=log), 'preset': args.preset,
               'seed': args.seeds[0]}
    except (RuntimeError, config.UsageError) as e:
        log(f'efficiency FAILED: {e}')
        return 1
    if args.preset == 'tiny':
        eff['paper'] = {p: paper_efficiency_row(p, threads, log) for p in PAPER_PRESETS}
    write_json(os.path.join(args.out, STAGE_FILES['efficiency']), eff)
    b, c = eff['baseline'], eff['clip']
    log(f'efficiency           done {time.time() - t0:8.0f} s  CLIP/baseline: inference '
        f'{c["infer_ms"] / b["infer_ms"]:.3f}, training step {c["train_ms"] / b["train_ms"]:.3f}, step peak RSS '
        f'{c["memory"]["step_peak_mb"] / b["memory"]["step_peak_mb"]:.3f}; inference parameters '
        f'{"equal" if eff["equal_inference_params"] else "DIFFERENT"}')
    return 0


PAPER_TIMEOUT = 600  # s per paper preset's row: bevformer-base's CPU training step takes minutes


def paper_efficiency_row(preset, threads, log, timeout=PAPER_TIMEOUT):
    """bench.paper_efficiency of one paper preset in a subprocess (a model that does not fit this machine's
    memory ends that process, not this one) -> its dict, or {'failed': the reason} (also past timeout s)."""
    log(f'efficiency: the {preset} row (subprocess, at most {timeout:g} s)')
    try:
        return in_subprocess('paper_efficiency', preset, threads, timeout=timeout)
    except subprocess.TimeoutExpired:
        failed = f'not done in {timeout:g} s on this machine'
    except RuntimeError as e:
        failed = str(e)
    log(f'efficiency: the {preset} row FAILED: {failed}')
    return {'failed': failed}


def probe_stage(args, overrides, log):
    """The time-reversal probe of the set's CLIP-BEVFormer config, into OUT/time_reversal.json."""
    t0 = time.time()
    base = variant_args(args.preset, 'clip', args.seeds[0], overrides)
    if args.threads:
        base.append(f'--threads={args.threads}')
    probe = {'bevformer': time_reversal_probe(base, log=log)}
    write_json(os.path.join(args.out, PROBE_FILE), probe)
    for name, r in probe.items():
        log(f'probe ({name}) {format_probe(r)}')
    log(f'probe                done {time.time() - t0:8.0f} s')


if __name__ == '__main__':
    sys.exit(main())
