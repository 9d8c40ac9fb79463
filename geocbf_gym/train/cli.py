"""Command-line interface: ``geocbf <command> --help`` (or ``python -m geocbf_gym``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _progress(items):
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm comes with the train extra; without it, no bar
        return items
    return tqdm(items, desc="episodes", unit="ep")


def _demo(args: argparse.Namespace) -> int:
    from geocbf_gym.train import demo

    table = demo.main(Path(args.output), seed=args.seed, progress=_progress)
    print(table)
    print(f"\nwrote {Path(args.output) / 'demo.md'} and frames in {Path(args.output) / 'frames'}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from geocbf_gym.train import reproduce

    summary = reproduce.main(Path(args.output), progress=_progress)
    print(summary)
    print(f"\nwrote {Path(args.output) / 'README.md'} and the figures")
    return 0


def _safety(args: argparse.Namespace) -> int:
    from geocbf_gym.train import safety_eval

    print(safety_eval.main(Path(args.output), random_seeds=args.random_seeds, progress=_progress))
    print(f"\nwrote {Path(args.output) / 'README.md'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="geocbf", description="Safe RL on manifolds: envs, shield, training, reports."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser("demo", help="one episode per env x scenario; a table and rendered frames")
    demo.add_argument("--output", default="results", help="folder for demo.md and frames/ (default: results)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the random policy and random scenarios")
    demo.set_defaults(run=_demo)
    reproduce = commands.add_parser(
        "reproduce", help="the paper's six scenarios with the three controllers: figures and a table"
    )
    reproduce.add_argument("--output", default="results/paper", help="folder for README.md and the figures")
    reproduce.set_defaults(run=_reproduce)
    safety = commands.add_parser(
        "safety", help="the shield against random and adversarial policies; min g against the control period"
    )
    safety.add_argument("--output", default="results/shield", help="folder for README.md")
    safety.add_argument("--random-seeds", type=int, default=50, help="random scenarios per env and policy")
    safety.set_defaults(run=_safety)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
