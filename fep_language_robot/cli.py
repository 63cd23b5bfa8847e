"""The ``fep`` command line: one entry point, one subcommand per job.

Argument definitions live here; each subcommand's work is imported lazily from its module, so
that ``fep --help`` and light commands do not pay for importing torch or PyBullet.
"""

import argparse
import json
import sys


class CliError(Exception):
    """A user error: printed as ``fep: error: ...`` with exit status 2."""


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
    return parser


def main(argv=None):
    """Entry point of ``fep``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except CliError as e:
        parser.exit(2, f'fep {args.command}: error: {e}\n')
    except KeyboardInterrupt:
        print('interrupted', file=sys.stderr)
        return 130
    return 0


if __name__ == '__main__':
    sys.exit(main())
