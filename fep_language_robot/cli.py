"""The ``fep`` command line: one entry point, one subcommand per job.

Argument definitions live here; each subcommand's work is imported lazily from its module, so
that ``fep --help`` and light commands do not pay for importing torch or PyBullet.
"""

import argparse
import json
import os
import sys


class CliError(Exception):
    """A user error: printed as ``fep: error: ...`` with exit status 2."""


# The planner's starts (``inference.STARTS``, ``DEFAULT_START``), here so that --help needs no
# torch; test/test_inference.py checks that they agree.
STARTS = ('model', 'zero', 'compose', 'compose-only')
DEFAULT_START = 'compose'


def cmd_splits(args):
    """Print a data split of Experiment I as a grid or JSON."""
    from fep_language_robot.splits import make_split
    try:
        split = make_split(args.group, args.seed)
    except ValueError as e:
        raise CliError(str(e))
    if args.json:
        print(json.dumps(split.to_json()))
    else:
        print(f'group {split.group}, seed {split.seed}')
        print(split.grid())


class Failed(Exception):
    """The command ran but found nothing usable: exit status 1 (its output says why)."""


def warn(command, text):
    """Print ``fep COMMAND: warning: text`` on stderr."""
    print(f'fep {command}: warning: {text}', file=sys.stderr)


def cmd_inspect(args):
    """Print the episodes of a bag: sentence, frames, duration, success, seed."""
    from fep_sim_bridge.bag_inspect import format_report, inspect_bag
    from fep_sim_bridge.bags import BagError
    try:
        info = inspect_bag(args.bag, image_topic=args.image_topic,
                           episode_topic=args.episode_topic, joint_topic=args.joint_topic)
    except BagError as e:
        raise CliError(str(e))
    print(json.dumps(info) if args.json else format_report(info))
    if info['damaged']:
        warn('inspect', f'{args.bag} is damaged: {info["error"]}')
        if not info['messages']:
            raise Failed(f'nothing readable in {args.bag}')


def cmd_repair(args):
    """Write the intact messages of a cut-off or damaged bag into a new, complete bag."""
    from fep_sim_bridge.bags import BagError, repair
    try:
        r = repair(args.bag, args.out)
    except BagError as e:
        raise CliError(str(e))
    print(f'{r["out"]}: {r["messages"]} messages recovered from {args.bag} '
          f'({r["chunks_read"]} chunks read); {args.bag} is unchanged')
    if r['damaged']:
        print(f'not recovered: {r["chunks_bad"]} unreadable chunk(s), at least '
              f'{r["messages_lost"]} messages lost; the damaged parts:')
        for p in r['problems']:
            print(f'  {p}')
    elif r['cut_off']:
        print('not recovered: whatever the writer had not written when it stopped')


def cmd_dataset(args):
    """Generate demos offline into a new bag and print the summary."""
    from fep_language_robot.core.language import SentenceError
    from fep_sim_bridge.bags import BagError
    from fep_sim_bridge.dataset import format_summary, generate
    try:
        summary = generate(args.out, per_cell=args.per_cell, cells=args.cells, grid=args.grid,
                           seed=args.seed, T=args.T, progress=True,
                           share=args.share)
    except (SentenceError, BagError, ValueError) as e:
        raise CliError(str(e))
    print(json.dumps(summary) if args.json else format_summary(summary))
    if summary['interrupted']:
        raise KeyboardInterrupt


def cmd_bench_dataset(args):
    """Time offline demo generation and print demos per second."""
    from fep_sim_bridge.dataset import bench
    r = bench(per_cell=args.per_cell, grid=args.grid, seed=args.seed)
    if args.json:
        print(json.dumps(r))
    else:
        print(f'{r["demos"]} demos in {r["seconds"]:.1f} s: {r["demos_per_s"]:.2f} demos/s, '
              f'{r["s_per_demo"]:.3f} s/demo, 400 demos in {r["minutes_for_400"]:.1f} min')


def _config(args):
    """Return the Config of --preset with the --set overrides, or raise CliError."""
    from fep_language_robot.model.config import ConfigError, load_config
    try:
        return load_config(args.preset, args.set or [])
    except ConfigError as e:
        raise CliError(str(e))


def cmd_model_info(args):
    """Print every layer of the model with its size and parameter count."""
    from fep_language_robot.model.info import format_table, layer_table
    cfg = _config(args)
    rows, total = layer_table(cfg)
    if args.json:
        print(json.dumps({'preset': args.preset, 'config': cfg.to_dict(), 'layers': rows,
                          'total_params': total}))
    else:
        print(format_table(cfg, rows, total))


def cmd_export(args):
    """Write a checkpoint without optimiser states (for shipping)."""
    from fep_language_robot.checkpoint import CheckpointError, export_checkpoint
    try:
        print(export_checkpoint(args.checkpoint, args.out))
    except CheckpointError as e:
        raise CliError(str(e))


def cmd_resize(args):
    """Write a checkpoint for frames of another size (the switch of a resolution curriculum)."""
    from fep_language_robot.checkpoint import (CheckpointError, atomic_save, read_checkpoint,
                                               resize_frames)
    from fep_language_robot.model.config import ConfigError
    try:
        ckpt = resize_frames(read_checkpoint(args.checkpoint), args.set)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        atomic_save(ckpt, args.out)
    except (CheckpointError, ConfigError) as e:
        raise CliError(str(e))
    cfg = ckpt['config']
    print(f'{args.out}: epoch {ckpt["epoch"]}, frames {cfg["image_size"]} x {cfg["image_size"]}, '
          f'glimpse {cfg["glimpse_size"]}' + ('' if ckpt.get('optimizer') else
                                              ' (no optimiser states: plans, cannot resume)'))


def cmd_train(args):
    """Train the model on bags (see fep_language_robot.train)."""
    from fep_language_robot.train import run_from_cli
    run_from_cli(args, CliError)


def cmd_bench_train(args):
    """Time training steps and print seconds per sequence and peak memory."""
    from fep_language_robot.training.bench import bench_train, format_bench
    r = bench_train(_config(args), args.batch, steps=args.steps)
    print(json.dumps(r) if args.json else format_bench(r))


def cmd_bench_plan(args):
    """Time plans (new and, with --compare, old settings); with --quality, the quality check."""
    from fep_language_robot.bench_plan import bench, format_quality, format_result, quality
    from fep_language_robot.checkpoint import CheckpointError
    from fep_language_robot.model.config import ConfigError
    try:
        r = bench(args.preset, device=args.device, iterations=args.iterations,
                  samples=args.samples, repeats=args.repeats, threads=args.threads,
                  overrides=args.set or [], compare=args.compare, checkpoint=args.checkpoint,
                  replan=args.replan)
        if args.quality:
            r['quality'] = quality(args.quality_checkpoint, bags=args.bags, stride=args.stride,
                                   device=args.device, iterations=args.iterations,
                                   samples=args.samples, threads=args.threads,
                                   describe=args.describe, scenes=args.scenes,
                                   log=lambda text: print(text, file=sys.stderr, flush=True))
    except (ConfigError, CheckpointError, ValueError) as e:
        raise CliError(str(e))
    if args.json:
        print(json.dumps(r))
        return
    print(format_result(r))
    if args.quality:
        print(format_quality(r['quality']))


def cmd_bench_yardstick(args):
    """Train on the four grasp sentences in shared scenes; probe whether plans carry them."""
    from fep_language_robot.bench_yardstick import format_result, yardstick
    from fep_language_robot.data import DatasetError
    from fep_language_robot.model.config import ConfigError, parse_overrides
    from fep_language_robot.training.checks import TrainError
    if args.epochs < 1:
        raise CliError(f'--epochs must be at least 1, got {args.epochs}')
    if args.scenes < 1 or args.heldout < 0:
        raise CliError(f'--scenes must be at least 1 and --heldout at least 0, got '
                       f'{args.scenes} and {args.heldout}')
    try:
        r = yardstick(args.out, preset=args.preset, overrides=parse_overrides(args.set),
                      epochs=args.epochs, seed=args.seed, scenes=args.scenes,
                      heldout=args.heldout, progress=True)
    except (ConfigError, DatasetError, TrainError) as e:
        raise CliError(str(e))
    print(json.dumps(r) if args.json else format_result(r))


def cmd_bench_time_to_quality(args):
    """Train from scratch; every few epochs plan and execute new scenes; minutes to success."""
    from fep_language_robot.bench_quality import format_result, time_to_quality
    from fep_language_robot.checkpoint import CheckpointError
    from fep_language_robot.data import DatasetError
    from fep_language_robot.model.config import ConfigError, parse_overrides
    from fep_language_robot.training.checks import TrainError
    try:
        r = time_to_quality(args.bags, args.out, preset=args.preset,
                            overrides=parse_overrides(args.set), split=args.split or None,
                            split_seed=args.split_seed, seed=args.seed, epochs=args.epochs,
                            every=args.every, cells=args.cells, per_cell=args.per_cell,
                            iterations=args.iterations, samples=args.samples,
                            target=args.target, demos_per_cell=args.demos_per_cell,
                            validation=args.validation, progress=not args.no_progress)
    except (ConfigError, DatasetError, TrainError, CheckpointError, ValueError) as e:
        raise CliError(str(e))
    print(json.dumps(r) if args.json else format_result(r))


def cmd_bench_compose(args):
    """Train on 12 of 15 compositions; plan, execute and judge the 3 held out."""
    from fep_language_robot.analyse import AnalyseError
    from fep_language_robot.bench_compose import compose_bench, format_result
    from fep_language_robot.data import DatasetError
    from fep_language_robot.model.config import ConfigError, parse_overrides
    from fep_language_robot.training.checks import TrainError
    if args.epochs < 1 or args.scenes < 1 or args.per_cell < 1:
        raise CliError('--epochs, --scenes and --per-cell must be at least 1')
    try:
        r = compose_bench(args.out, preset=args.preset, overrides=parse_overrides(args.set),
                          epochs=args.epochs, seed=args.seed, per_cell=args.per_cell,
                          scenes=args.scenes, starts=args.starts,
                          describe=not args.no_describe,
                          log=lambda text: print(text, file=sys.stderr, flush=True))
    except (ConfigError, DatasetError, TrainError, AnalyseError, ValueError) as e:
        raise CliError(str(e))
    print(json.dumps(r, default=str) if args.json else format_result(r))


def cmd_evaluate(args):
    """Plan, execute and judge sentences in the simulator; describe the demonstrator's demos."""
    from fep_language_robot.evaluate import run_from_cli
    run_from_cli(args, CliError)


def cmd_probe(args):
    """Measure whether a checkpoint uses its latents and sentence (fep_language_robot.probe)."""
    from fep_language_robot.checkpoint import CheckpointError, read_checkpoint
    from fep_language_robot.data import DatasetError, load_bags
    from fep_language_robot.probe import format_report, probe
    if args.plan_scenes < 0 or args.iterations < 1 or args.samples < 1:
        raise CliError('--plan-scenes must be >= 0, --iterations and --samples >= 1')
    try:
        ckpt = read_checkpoint(args.checkpoint)
        cfg = ckpt['config']
        data = load_bags(args.bags, T=cfg['T'], image_size=cfg['image_size'],
                         joint_ranges=ckpt['joint_ranges'].numpy())
        del ckpt
        if args.limit:
            data = data.subset(list(range(min(args.limit, len(data)))))
        r = probe(args.checkpoint, data, plan_scenes=args.plan_scenes,
                  iterations=args.iterations, samples=args.samples, seed=args.seed)
    except (CheckpointError, DatasetError) as e:
        raise CliError(str(e))
    print(json.dumps(r) if args.json else format_report(r))


def cmd_analyse_pb(args):
    """Draw the PB space of a checkpoint (paper Figure 5) and print how compositional it is."""
    from fep_language_robot.analyse import AnalyseError, analyse, format_report
    from fep_language_robot.checkpoint import CheckpointError
    if args.scenes < 1:
        raise CliError(f'--scenes must be at least 1, got {args.scenes}')
    if args.gamma is not None and (args.kernel != 'rbf' or args.gamma <= 0):
        raise CliError('--gamma needs --kernel rbf and a positive value')
    if args.checkpoint is not None and not os.path.exists(args.checkpoint):
        raise CliError(f'no checkpoint at {args.checkpoint}')
    try:
        r = analyse(args.checkpoint, out=args.out or None, kernel=args.kernel, gamma=args.gamma,
                    scenes=args.scenes, seed=args.seed, grid=args.grid, device=args.device,
                    log=lambda text: print(text, file=sys.stderr, flush=True))
    except (CheckpointError, AnalyseError) as e:
        raise CliError(str(e))
    print(json.dumps(r) if args.json else format_report(r))


def cmd_analyse_pointers(args):
    """Print which cube each pointer of a checkpoint finds, per sentence; draw them."""
    from fep_language_robot.analyse import AnalyseError
    from fep_language_robot.analyse_pointers import analyse_pointers, format_report
    from fep_language_robot.checkpoint import CheckpointError
    if args.scenes < 1:
        raise CliError(f'--scenes must be at least 1, got {args.scenes}')
    if args.checkpoint is not None and not os.path.exists(args.checkpoint):
        raise CliError(f'no checkpoint at {args.checkpoint}')
    try:
        r = analyse_pointers(args.checkpoint, out=args.out or None, scenes=args.scenes,
                             seed=args.seed, grid=args.grid, device=args.device,
                             log=lambda text: print(text, file=sys.stderr, flush=True))
    except (CheckpointError, AnalyseError) as e:
        raise CliError(str(e))
    print(json.dumps(r) if args.json else format_report(r))


def cmd_demo(args):
    """Run the closed loop: simulator, planner and describer nodes, a few goals, a table."""
    from fep_language_robot.demo import DemoError, run_demo
    from fep_language_robot.checkpoint import CheckpointError
    from fep_language_robot.core.language import SentenceError
    try:
        run_demo(goals=args.goals, checkpoint=args.checkpoint, seed=args.seed, grid=args.grid,
                 iterations=args.iterations, samples=args.samples, out=args.out,
                 domain=args.domain, device=args.device)
    except (CheckpointError, SentenceError, DemoError) as e:
        raise CliError(str(e))


def add_topic_args(p):
    """Add --joint-topic, --image-topic and --episode-topic: the topics bags are read from."""
    from fep_sim_bridge.bags import EPISODE_TOPIC, IMAGE_TOPIC, JOINT_TOPIC
    p.add_argument('--joint-topic', default=JOINT_TOPIC,
                   help=f'sensor_msgs/JointState topic of the bags (default {JOINT_TOPIC})')
    p.add_argument('--image-topic', default=IMAGE_TOPIC,
                   help=f'sensor_msgs/Image camera topic (default {IMAGE_TOPIC})')
    p.add_argument('--episode-topic', default=EPISODE_TOPIC,
                   help=f'std_msgs/String episode marker topic (default {EPISODE_TOPIC})')


def _planner_options(p):
    """Add the planner's settings (``inference.Planner``; unset: the planner's defaults).

    They set the planner only: the describer keeps its defaults, and ``--replay`` plans nothing.
    """
    p.add_argument('--start', choices=STARTS,
                   help='where A and PB start: compose (default; the prior and the trained '
                        'PBs, an unlearned sentence\'s PB from the verb + noun structure of the '
                        'trained PBs, then fitted by the language LSTM), compose-only (the same, '
                        'not fitted), model (an unlearned sentence\'s PB from zero, then '
                        'fitted) or zero (A = 0, PB = 0, the earlier planner)')
    p.add_argument('--patience', type=int, metavar='N',
                   help='stop a plan after N iterations without improvement (default 3; 0: '
                        'run every iteration)')
    p.add_argument('--lr', type=float, help='Adam step size of A and PB (default 0.1)')


def add_scene_options(p):
    """Add the options of the analyses that lay out simulator scenes (grid, seed, device, json)."""
    p.add_argument('--grid', default='test', choices=('train', 'test'),
                   help='object positions of those scenes (default test, as fep evaluate)')
    p.add_argument('--seed', type=int, default=0,
                   help='first scene seed; scenes use seed, seed+1, ... (default 0)')
    p.add_argument('--device', default='cpu', help='torch device: cpu (default), cuda, auto')
    p.add_argument('--json', action='store_true',
                   help='print the report as one JSON object (progress stays on stderr)')


def build_parser():
    """Build the argument parser of ``fep`` and all its subcommands."""
    parser = argparse.ArgumentParser(
        prog='fep', description='Language-grounded robot planning by active inference.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True

    p = sub.add_parser('splits', help='show a training/test split of Experiment I',
                       description='Show the training and held-out cells of a group of '
                                   'Experiment I (paper Table 1).')
    p.add_argument('--group', required=True,
                   help='group and ratio: A1..A3, B1..B3, C1..C3, D1..D3')
    p.add_argument('--seed', type=int, default=0, help='split seed (default 0)')
    p.add_argument('--json', action='store_true', help='print JSON instead of a grid')
    p.set_defaults(func=cmd_splits)

    p = sub.add_parser('inspect', help='list the episodes in a bag',
                       description='List the episodes in a rosbag2 bag (from its /task/episode '
                                   'markers): sentence, frames, duration, success, seed. Reads '
                                   'bags cut off by a crash too.')
    p.add_argument('bag', help='bag directory (or .mcap file)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    add_topic_args(p)
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser('repair', help='recover a cut-off or damaged bag into a new one',
                       description='Write every intact message of a bag whose recorder died '
                                   '(no metadata.yaml, truncated MCAP) or whose file is damaged '
                                   'into a new, complete bag (MCAP summary, metadata.yaml, the '
                                   'recorded QoS), so that tools like ros2 bag play accept it, '
                                   'and report what could not be recovered. The original bag '
                                   'is never changed.')
    p.add_argument('bag', help='bag directory (or .mcap file)')
    p.add_argument('--out', help='new bag directory (default: BAG_repaired beside it)')
    p.set_defaults(func=cmd_repair)

    p = sub.add_parser('dataset', help='generate demos offline into a bag',
                       description='Generate successful demos with the PyBullet simulator '
                                   'stepped directly (no ROS graph) into a new rosbag2 bag with '
                                   'the topics of a live recording. Each scene is demonstrated '
                                   'with up to --share sentences. Failed demos are counted and '
                                   'tried again in another scene. Ctrl-C keeps a readable bag.')
    p.add_argument('--out', required=True, help='new bag directory, e.g. bags/train400')
    p.add_argument('--per-cell', type=int, default=10, help='demos per cell (default 10)')
    p.add_argument('--cells', nargs='+', metavar='SENTENCE',
                   help='cells as sentences, e.g. "grasp red" "put red on green" '
                        '(default: all 40)')
    p.add_argument('--grid', default='train', choices=('train', 'test'),
                   help='object positions: 10x10 train or 8x8 test grid (default train)')
    p.add_argument('--seed', type=int, default=0,
                   help='first scene seed; scenes use seed, seed+1, ... (default 0)')
    p.add_argument('--share', type=int, default=4, metavar='N',
                   help='sentences demonstrated in each scene, at most (default 4; 1: one '
                        'sentence per scene)')
    p.add_argument('--T', type=int, default=50, help='frames per demo at 10 Hz (default 50)')
    p.add_argument('--json', action='store_true',
                   help='print the summary as JSON (the bar stays on stderr)')
    p.set_defaults(func=cmd_dataset)

    p = sub.add_parser('bench', help='benchmarks',
                       description='Benchmarks of this machine.')
    bench = p.add_subparsers(dest='bench', metavar='BENCH')
    bench.required = True
    p = bench.add_parser('dataset', help='offline demos per second',
                         description='Generate demos offline (rendered, written to a '
                                     'temporary bag) and report demos per second.')
    p.add_argument('--per-cell', type=int, default=1, help='demos per cell (default 1: 40)')
    p.add_argument('--grid', default='train', choices=('train', 'test'), help='grid')
    p.add_argument('--seed', type=int, default=0, help='first scene seed')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=cmd_bench_dataset)

    p = bench.add_parser('train', help='seconds per training sequence',
                         description='Time training steps (forward, backward, optimiser) of a '
                                     'preset on random data and report seconds per sequence '
                                     'and peak memory.')
    p.add_argument('--preset', default='cpu', help='paper or cpu (default cpu)')
    p.add_argument('--batch', type=int, default=8, help='batch size (default 8)')
    p.add_argument('--steps', type=int, default=3, help='timed steps after one warm-up')
    p.add_argument('--set', action='append', metavar='KEY=VALUE', help='override a preset key')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=cmd_bench_train)

    p = bench.add_parser('plan', help='seconds per plan, old and new settings, quality check',
                         description='Plan one goal with a randomly initialised model of a '
                                     'preset (5 samples per iteration, one batch, at most 50 '
                                     'iterations) and report seconds per plan and peak '
                                     'memory; optionally the old settings alongside and a '
                                     'quality check on fixed scenes.')
    p.add_argument('--preset', default='cpu', help='paper or cpu (default cpu)')
    p.add_argument('--device', default='auto', help='auto (CUDA when present), cpu, cuda')
    p.add_argument('--repeats', type=int, default=1, help='timed plans (median; default 1)')
    p.add_argument('--threads', type=int, help='torch CPU threads (default 1, see README)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE', help='override a preset key')
    p.add_argument('--iterations', type=int, help='most iterations per plan (default 50)')
    p.add_argument('--samples', type=int, help='samples per iteration (default 5)')
    p.add_argument('--checkpoint', help='time this checkpoint\'s model instead of a random one')
    p.add_argument('--compare', action='store_true',
                   help='also time the old settings (A = 0, PB = 0, every iteration), '
                        'interleaved with the new')
    p.add_argument('--replan', action='store_true',
                   help='also time replanning cycles from the plan\'s first quarter as the '
                        'observed past (the default iterations and one)')
    p.add_argument('--quality', action='store_true',
                   help='also plan fixed scenes of --bags with old and new settings and '
                        'report L^g and proprioceptive error side by side')
    p.add_argument('--scenes', type=int, nargs='+', metavar='N',
                   help='quality check: these episode indices of --bags (default: --stride)')
    p.add_argument('--describe', action='store_true',
                   help='quality check: also describe the demos of its scenes, old and new')
    p.add_argument('--quality-checkpoint', help='checkpoint of the quality check (default: '
                                                'the shipped one)')
    p.add_argument('--bags', default='bags/sample', help='bags of the quality check')
    p.add_argument('--stride', type=int, default=5,
                   help='quality check: every N-th demo of the bags (default 5: 8 scenes)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=cmd_bench_plan)

    p = bench.add_parser('yardstick', help='does a recipe learn plans that carry the sentence?',
                         description='The small problem of the path from sentence to arm: '
                                     'the four grasp sentences x 80 scenes shared by all four, '
                                     'trained in the planning regime for 40 epochs, then '
                                     'planned, executed and judged in '
                                     '5 new scenes; passes when 80% of those plans succeed and '
                                     'the plans of two sentences from one scene differ by >= '
                                     '0.05. Resumes OUT/run if it exists.')
    p.add_argument('--out', default='runs/yardstick', help='folder of data, run and report')
    p.add_argument('--preset', default='cpu', help='paper or cpu (default cpu)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE', help='override a preset key')
    p.add_argument('--epochs', type=int, default=40, help='epochs (default 40)')
    p.add_argument('--seed', type=int, default=0, help='data and run seed (default 0)')
    p.add_argument('--scenes', type=int, default=80,
                   help='training scenes, each demonstrated with all four sentences (default 80; '
                        'read when OUT/data is generated)')
    p.add_argument('--heldout', type=int, default=5,
                   help='new scenes in which the four sentences are planned, executed and '
                        'judged after training (default 5; 0: none)')
    p.add_argument('--json', action='store_true',
                   help='print one JSON object (the bars stay on stderr)')
    p.set_defaults(func=cmd_bench_yardstick)

    p = bench.add_parser('time-to-quality', help='training minutes until plans succeed',
                         description='Train a recipe from scratch on bags and, every --every '
                                     'epochs, plan, execute and judge a fixed set of new scenes '
                                     'of learned sentences (U-P on the test grid, T on the '
                                     'training grid); report training minutes (evaluations not '
                                     'counted) against task success, a table, OUT/quality.jsonl '
                                     'and OUT/time_to_quality.png. Resumes OUT/run if it '
                                     'exists.')
    p.add_argument('--bags', nargs='+', required=True, help='training bags (as fep train)')
    p.add_argument('--out', default='runs/time_to_quality', help='folder of run and report')
    p.add_argument('--preset', default='cpu', help='paper or cpu (default cpu)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE',
                   help='override a preset key; resuming, only the step sizes and their '
                        'schedule may change (RESUME_KEYS in model/config.py), and '
                        'image_size / glimpse_size, which resize the checkpoint (fep resize)')
    p.add_argument('--split', default='A1',
                   help='training cells of this group (default A1; "" for all cells)')
    p.add_argument('--split-seed', type=int, default=0, help='split seed (default 0)')
    p.add_argument('--seed', type=int, default=0, help='training seed (default 0)')
    p.add_argument('--epochs', type=int, help='epochs (default: the preset\'s)')
    p.add_argument('--every', type=int, default=4, help='evaluate every N epochs (default 4)')
    p.add_argument('--cells', type=int, default=8,
                   help='learned sentences evaluated, each action in proportion to its share '
                        'of the trained ones (default 8; a resumed run keeps its cells)')
    p.add_argument('--per-cell', type=int, default=1,
                   help='new scenes per sentence and grid (default 1)')
    p.add_argument('--iterations', type=int, help='planning iterations (default 50)')
    p.add_argument('--samples', type=int, help='samples per iteration (default 5)')
    p.add_argument('--target', type=float, default=0.8,
                   help='success that U-P and T must both reach (default 0.8)')
    p.add_argument('--demos-per-cell', type=int, metavar='N',
                   help='train on the first N demos of each cell only (default: all)')
    p.add_argument('--validation', type=int, default=0, metavar='N',
                   help='set N of the split\'s training cells aside and evaluate them as '
                        'unlearned compositions (U-C) too (default 0)')
    p.add_argument('--no-progress', action='store_true', help='no training progress bar')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=cmd_bench_time_to_quality)

    p = bench.add_parser('compose', help='do unlearned compositions work? (a small problem)',
                         description='Group C1 (5 nouns x grasp, move left, put on green): '
                                     'train on its 12 training cells in shared scenes, then '
                                     'plan, execute and judge its 3 held-out compositions in '
                                     'new scenes of both grids, once per planner start, beside '
                                     'the learned ones; describe them; the PB space. Resumes '
                                     'OUT/run if it exists.')
    p.add_argument('--out', default='runs/compose', help='folder of data, run and report')
    p.add_argument('--preset', default='cpu', help='paper or cpu (default cpu)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE', help='override a preset key')
    p.add_argument('--epochs', type=int, default=80,
                   help='epochs (default 80; measured too few: docs/experiments.md)')
    p.add_argument('--seed', type=int, default=0, help='data and run seed (default 0)')
    p.add_argument('--per-cell', type=int, default=20,
                   help='demos per training cell (default 20; read when OUT/data is made)')
    p.add_argument('--scenes', type=int, default=3,
                   help='new scenes per held-out cell and grid (default 3)')
    p.add_argument('--starts', nargs='+', default=['model', 'compose', 'compose-only'],
                   choices=STARTS, help='planner starts to compare on the held-out cells')
    p.add_argument('--no-describe', action='store_true', help='plans only, no descriptions')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=cmd_bench_compose)

    p = sub.add_parser('evaluate', help='plan, execute and judge sentences in the simulator',
                       description='Lay out scenes, plan each sentence from the first '
                                   'observation, execute the plan in the simulator, apply the '
                                   'demonstrator\'s success test and report per cell: success, '
                                   'visual and proprioceptive error against the demonstrator '
                                   '(and their sum, paper Table S1) and description accuracy.')
    p.add_argument('--checkpoint', help='checkpoint (default: the one shipped in the package)')
    p.add_argument('--grid', default='test', choices=('train', 'test'),
                   help='object positions (default test: positions never trained on)')
    p.add_argument('--cells', nargs='+', metavar='SENTENCE',
                   help='cells as sentences, or "learned" / "unlearned": the cells the '
                        'checkpoint was trained on / the others (default: all 40)')
    p.add_argument('--actions', nargs='+', metavar='ACTION',
                   help='only the cells of these actions (grasp, move, put), e.g. --cells '
                        'learned --actions put: the learned puts (default: all)')
    p.add_argument('--per-cell', type=int, default=1, help='scenes per cell (default 1)')
    p.add_argument('--seed', type=int, default=0, help='first scene seed and planner seed')
    p.add_argument('--iterations', type=int, help='inference iterations (default 50)')
    p.add_argument('--samples', type=int, help='samples per iteration (default 5)')
    p.add_argument('--batch', type=int, default=8, help='goals planned together (default 8)')
    _planner_options(p)
    p.add_argument('--device', default='auto', help='auto (CUDA when present), cpu, cuda')
    p.add_argument('--no-describe', action='store_true',
                   help='plan and execute only (no descriptions of the demos)')
    p.add_argument('--describe-method', default='compare', choices=('compare', 'pb'),
                   help='compare (default): the sentence whose plan explains the demo best; '
                        'pb: the paper\'s PB fit (eq. 30)')
    p.add_argument('--replay', action='store_true',
                   help='execute each scene\'s own recorded demo as the plan instead of a '
                        'model\'s: the ceiling of any model trained on the data (no '
                        'checkpoint needed; one gives T, joint ranges and tags)')
    p.add_argument('--bags', nargs='+', metavar='BAG',
                   help='evaluate on the scenes of these recorded demos instead of new ones '
                        '(with --replay: replay these demos)')
    p.add_argument('--describe-start', default=DEFAULT_START, choices=STARTS,
                   help='where the describer\'s candidate plans start (as --start; default '
                        f'{DEFAULT_START})')
    p.add_argument('--fit-noun', action='store_true',
                   help='fit the noun\'s block of PB too, in plans and descriptions (default: '
                        'held at the noun\'s part of the table for checkpoints with PB in '
                        'blocks, pb_noun_dims > 0)')
    p.add_argument('--perturb', default='none', choices=('none', 'cube', 'arm'),
                   help='0.8 s into each execution, before the grasp: move the sentence\'s cube '
                        '3-5 cm (cube) or push the arm joints 0.15 rad (arm); default none')
    p.add_argument('--replan-every', type=int, default=0, metavar='K',
                   help='also execute each plan replanning every K instants of 0.1 s from the '
                        'observed past (5: 2 Hz), beside the open-loop execution (default 0: '
                        'open loop only)')
    p.add_argument('--montage', metavar='DIR',
                   help='write a PNG per scene here: the imagined frames above the '
                        'demonstrator\'s, every 5th instant')
    p.add_argument('--replan-past', default='errors', choices=('errors', 'inputs'),
                   help='how the observed past enters a replan: errors (default; only through '
                        'its prediction errors) or inputs (also fed to the rollout)')
    p.add_argument('--markdown', metavar='FILE', help='also write the Markdown table here')
    p.add_argument('--json', action='store_true', help='print the report as one JSON object')
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser('model-info', help='layers and parameter counts of a preset',
                       description='Print every layer of the model of a preset with its size '
                                   'and parameter count.')
    p.add_argument('--preset', default='paper', help='paper or cpu (default paper)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE', help='override a preset key')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=cmd_model_info)

    p = sub.add_parser('train', help='train the model on bags of demos',
                       description='Train the free-energy model on the episodes of rosbag2 '
                                   'bags; writes checkpoints (last.pt), metrics.jsonl and '
                                   'loss_curves.png to --out. Under torchrun it trains with '
                                   'DistributedDataParallel.')
    p.add_argument('--preset', default='cpu', help='paper or cpu (default cpu)')
    p.add_argument('--bags', nargs='+', required=True, metavar='BAG', help='bags or folders')
    p.add_argument('--split', metavar='GROUP', help='train on the training cells of a group '
                   '(A1..D3); default: all sequences')
    p.add_argument('--seed', type=int, default=0, help='seed of the split and the run')
    p.add_argument('--demos-per-cell', type=int, metavar='N',
                   help='train on the first N demos of each cell only (default: all)')
    p.add_argument('--validation', type=int, default=0, metavar='N',
                   help='with --split: set N of its training cells aside as validation '
                        'compositions, never trained (default 0)')
    p.add_argument('--epochs', type=int, help='epochs (default: the preset\'s)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE',
                   help='override a preset key; resuming, only the step sizes and their '
                        'schedule may change (RESUME_KEYS in model/config.py), and '
                        'image_size / glimpse_size, which resize the checkpoint (fep resize)')
    p.add_argument('--out', required=True, help='run folder, e.g. runs/cpu')
    p.add_argument('--resume', action='store_true', help='continue from --out/last.pt')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    add_topic_args(p)
    p.add_argument('--skip-unreadable', action='store_true',
                   help='skip bags with nothing readable (with a warning) instead of stopping')
    p.set_defaults(func=cmd_train)

    p = sub.add_parser('probe', help='does a checkpoint use its latents and its sentence?',
                       description='For a checkpoint and demos: joint and visual error in the '
                                   'training regime and generating from frame 0, sensitivity '
                                   'of the generated joints to A and PB, spread across scenes '
                                   'and sentences against the demos\', PB decoding, KL per '
                                   'sequence, and the contrast of plans of different sentences '
                                   'from one scene.')
    p.add_argument('--checkpoint', required=True, help='checkpoint file or run folder')
    p.add_argument('--bags', nargs='+', required=True, metavar='BAG', help='bags or folders')
    p.add_argument('--limit', type=int, default=0, help='use the first N demos (0: all)')
    p.add_argument('--plan-scenes', type=int, default=2,
                   help='shared scenes whose sentences are all planned (default 2; 0: none)')
    p.add_argument('--iterations', type=int, default=50, help='planner iterations (50)')
    p.add_argument('--samples', type=int, default=5, help='planner samples (5)')
    p.add_argument('--seed', type=int, default=0, help='planner seed (0)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=cmd_probe)

    p = sub.add_parser('export', help='write a checkpoint without optimiser states',
                       description='Write CHECKPOINT (a file or run folder) without its '
                                   'optimiser states to OUT: enough to plan and describe, a '
                                   'third of the size; --resume needs the run\'s last.pt.')
    p.add_argument('checkpoint', help='checkpoint file or run folder')
    p.add_argument('out', help='output file, e.g. fep_language_robot/pretrained/checkpoint.pt')
    p.set_defaults(func=cmd_export)

    p = sub.add_parser('resize', help='a checkpoint for frames of another size',
                       description='Write CHECKPOINT (a file or run folder) for frames of '
                                   'another size to OUT: the switch of a resolution curriculum '
                                   '(train on small frames, resize, go on with --resume on '
                                   'the larger ones). The weights sized by the frames and their '
                                   'Adam moments are resampled over the same field of view; '
                                   'the rest is kept.')
    p.add_argument('checkpoint', help='checkpoint file or run folder')
    p.add_argument('out', help='output file, e.g. runs/b/run/last.pt (may be the input)')
    p.add_argument('--set', action='append', required=True, metavar='KEY=VALUE',
                   help='image_size=N and/or glimpse_size=N (e.g. --set image_size=64 '
                        '--set glimpse_size=40)')
    p.set_defaults(func=cmd_resize)

    p = sub.add_parser('analyse', help='analyses of a trained checkpoint',
                       description='Analyses of a trained checkpoint.')
    analyse = p.add_subparsers(dest='analyse', metavar='ANALYSIS')
    analyse.required = True
    p = analyse.add_parser('pb', help='the PB space as the paper\'s Figure 5, and how '
                                      'compositional it is',
                           description='Draw the parametric-bias space of a checkpoint as the '
                                       'paper\'s Figure 5 (kernel PCA; colour = noun, marker = '
                                       'verb): the trained PB of each learned sentence and the '
                                       'PB the planner infers for each held-out composition '
                                       '(U-C) of its split. Print how well PB = V[verb] + '
                                       'N[noun] fits the learned PBs (R^2, leave-one-out) and '
                                       'predicts the held-out ones (compositionality: the share '
                                       'of held-out PBs nearest their own additive prediction).')
    p.add_argument('--checkpoint', help='checkpoint file or run folder, trained with --split '
                                        '(default: the one shipped in the package)')
    p.add_argument('--out', default='pb_space.png', metavar='PNG',
                   help='the figure (default pb_space.png; "" for none)')
    p.add_argument('--kernel', default='linear', choices=('linear', 'rbf'),
                   help='kernel of the PCA (default linear, as the paper)')
    p.add_argument('--gamma', type=float,
                   help='RBF kernel width (default 1 / the median squared distance between '
                        'learned PBs)')
    p.add_argument('--scenes', type=int, default=3, metavar='N',
                   help='simulator scenes whose first observation the planner infers each '
                        'held-out PB from; the point is their mean (default 3)')
    add_scene_options(p)
    p.set_defaults(func=cmd_analyse_pb)
    p = analyse.add_parser('pointers', help='which cube each pointer of a checkpoint finds',
                           description='For a checkpoint trained with pointers (--set '
                                       'pointers=P): in new simulator scenes of each learned and '
                                       'held-out sentence of its split, which cube each pointer '
                                       'lands on from the PB the planner starts from (pointer '
                                       '0: the object, pointer 1: a put\'s base); per sentence '
                                       'and per group, with a picture of the pointers.')
    p.add_argument('--checkpoint', help='checkpoint file or run folder, trained with --split '
                                        'and pointers (default: the one shipped)')
    p.add_argument('--out', default='pointers.png', metavar='PNG',
                   help='the picture (default pointers.png; "" for none)')
    p.add_argument('--scenes', type=int, default=3, metavar='N',
                   help='scenes per sentence (default 3)')
    add_scene_options(p)
    p.set_defaults(func=cmd_analyse_pointers)

    p = sub.add_parser('demo', help='plan, execute and describe a few goals in the simulator',
                       description='Start sim_node, planner_node and describer_node, send goal '
                                   'sentences, execute each plan on the simulated arm, judge it '
                                   'with the demonstrator\'s success test and describe what the '
                                   'arm did. Prints a table and writes a PNG per goal.')
    p.add_argument('--goals', nargs='+', metavar='SENTENCE',
                   help='goal sentences (default: training and held-out cells of the '
                        'checkpoint\'s split)')
    p.add_argument('--checkpoint', help='checkpoint (default: the one shipped in the package)')
    p.add_argument('--seed', type=int, default=0, help='scene seed of the first goal; goal i '
                   'gets seed + i (default 0)')
    p.add_argument('--grid', default='test', choices=('train', 'test'),
                   help='object positions (default test: positions never trained on)')
    p.add_argument('--iterations', type=int, default=20,
                   help='iterations of each plan and description (default 20, not the '
                        'library\'s 50, so that the demo ends in a few minutes on a CPU)')
    p.add_argument('--samples', type=int, default=5, help='samples per iteration (5)')
    p.add_argument('--device', default='auto', help='torch device of the nodes (auto)')
    p.add_argument('--out', default='runs/demo', help='folder of the PNGs, results and logs')
    p.add_argument('--domain', type=int, help='ROS domain id (default: $ROS_DOMAIN_ID or 0)')
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv=None):
    """Entry point of ``fep``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
        sys.stdout.flush()
    except CliError as e:
        parser.exit(2, f'fep {args.command}: error: {e}\n')
    except Failed as e:
        print(f'fep {args.command}: error: {e}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader (| head) went away: not an error; keep Python from reporting it at exit.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return 0


if __name__ == '__main__':
    sys.exit(main())
