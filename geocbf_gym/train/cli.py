"""Command-line interface: ``geocbf <command> --help`` (or ``python -m geocbf_gym``)."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import json
import os
import re
import sys
import textwrap
import time
import typing
from pathlib import Path

import geocbf_gym


def _progress(items, desc: str = "episodes", unit: str = "episodes"):
    """A progress bar over ``items`` (counted in ``unit``) on a terminal; where standard error is
    a log or a file (CI, a cluster job), a plain line about every 30 s instead of a bar redrawn
    into it."""
    if not sys.stderr.isatty():
        return _progress_lines(items, desc, unit=unit)
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm comes with the train extra; without it, no bar
        return items
    return tqdm(items, desc=desc, unit=unit)


def _progress_lines(items, desc: str, every: float = 30.0, unit: str = "episodes"):
    total = f"/{len(items)}" if hasattr(items, "__len__") else ""
    start = last = time.monotonic()
    done = 0
    for item in items:
        yield item
        done += 1
        now = time.monotonic()
        if now - last >= every:
            print(f"{desc}: {done}{total} {unit}, {now - start:.0f} s", file=sys.stderr, flush=True)
            last = now


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` gives every option's default, except where its help already says it and for
    on/off flags."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is None or isinstance(action.default, bool):
            return text
        return super()._get_help_string(action)


def _demo(args: argparse.Namespace) -> int:
    from geocbf_gym.train import demo

    table = demo.main(Path(args.output), seed=args.seed, progress=_progress)
    print(table)
    print(f"\nwrote {Path(args.output) / 'demo.md'} and frames in {Path(args.output) / 'frames'}")
    return 0


def _reproduce(args: argparse.Namespace, pool=None) -> int:
    """``geocbf reproduce``, in its own worker processes (``--workers``) or in the main job's ``pool``."""
    from geocbf_gym.train import evaluate, reproduce

    own = evaluate.evaluation_pool(args.workers or os.cpu_count()) if pool is None else None
    try:
        summary = reproduce.main(Path(args.output), progress=_progress, pool=pool or own)
    finally:
        if own is not None:
            own.shutdown(cancel_futures=True)
    print(summary)
    print(f"\nwrote {Path(args.output) / 'README.md'} and the figures")
    return 0


def _safety(args: argparse.Namespace) -> int:
    from geocbf_gym.train import safety_eval

    if args.disturbances:
        if args.env is not None:
            print("geocbf safety: --disturbances runs the registered ids; drop --env", file=sys.stderr)
            return 2
        output = Path(args.output or "results/shield")
        print(safety_eval.disturbance_report(output, seeds=args.random_seeds, progress=_progress))
        print(f"\nwrote {output / 'disturbances.md'}")
        return 0
    if args.env is not None:
        output = Path(args.output or "safety")
        try:
            print(safety_eval.env_report(args.env, output, episodes=args.random_seeds, progress=_progress))
        except ValueError as exc:
            print(f"geocbf safety: {exc}", file=sys.stderr)
            return 2
    else:
        output = Path(args.output or "results/shield")
        print(safety_eval.main(output, random_seeds=args.random_seeds, progress=_progress))
    print(f"\nwrote {output / 'README.md'}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from geocbf_gym.train.rl import TrainConfig, train

    config = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    summary = train(config, progress_bar=True, overwrite=args.overwrite)
    print(json.dumps(summary, indent=2))
    return 0


def _field_docs(config_class) -> dict[str, str]:
    """The docstring under each field of a dataclass (the string right after its annotation)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(config_class))).body[0].body
    docs = {}
    for field, after in itertools.pairwise(body):
        documented = isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
        if isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name) and documented:
            text = " ".join(str(after.value.value).split())
            # Plain text for a terminal: :class:`~a.b.C` reads C, ``x`` reads x.
            text = re.sub(r":\w+:`~?([\w.]+)`", lambda match: match.group(1).split(".")[-1], text)
            docs[field.target.id] = text.replace("``", "")
    return docs


def add_config_options(
    parser: argparse.ArgumentParser, config_class, aliases: dict[str, tuple[str, ...]], exclude: tuple[str, ...] = ()
) -> None:
    """One option per field of the dataclass ``config_class``, so the command line cannot drift
    from it: ``--field-name`` (and the field's ``aliases``), typed from the annotation (a bool is
    ``--x``/``--no-x``, a list takes several values, ``T | None`` takes a T), the field's default,
    and its docstring as the help; the fields in ``exclude`` are left out.  Values are checked by
    the config's own ``validate``."""
    hints = typing.get_type_hints(config_class)
    docs = _field_docs(config_class)
    for field in dataclasses.fields(config_class):
        if field.name in exclude:
            continue
        kind = hints[field.name]
        default = field.default_factory() if field.default is dataclasses.MISSING else field.default
        flags = [f"--{field.name.replace('_', '-')}", *aliases.get(field.name, ())]
        options = {"dest": field.name, "default": default}
        options["help"] = docs.get(field.name, "").replace("%", "%%") + " (default: %(default)s)"
        if kind is bool:
            parser.add_argument(*flags, action=argparse.BooleanOptionalAction, **options)
        elif typing.get_origin(kind) is list:
            (item,) = typing.get_args(kind)
            parser.add_argument(*flags, type=item, nargs="+", **options)
        else:
            types = [t for t in typing.get_args(kind) if t is not type(None)] or [kind]
            parser.add_argument(*flags, type=types[0], **options)


# The fields a sweep's grid sets per trial; the others come from the command line.
_SWEPT = ("env_id", "algorithm", "shielded", "seed", "name", "output")


def _sweep(args: argparse.Namespace) -> int:
    try:
        from geocbf_gym.train import sweep
    except ImportError as exc:  # ray is an optional extra
        raise ValueError(f"geocbf sweep needs Ray Tune: pip install -e '.[scale]' ({exc})") from None
    from geocbf_gym.train.rl import TrainConfig

    base = TrainConfig(
        **{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if f.name not in _SWEPT}
    )
    configs = sweep.grid(base, args.envs, args.algorithms, args.shield, args.seeds)
    result = sweep.run_sweep(configs, Path(args.output), address=args.address, cpus_per_trial=args.cpus_per_trial)
    print(sweep.report(result))
    print(f"wrote {Path(args.output) / 'sweep.md'}")
    if not result.ok:
        failed, unfinished = len(result.failures), len(result.unfinished)
        print(f"geocbf sweep: of {len(configs)} trials {failed} failed, {unfinished} did not finish", file=sys.stderr)
        return 1
    return 0


def _positive_int(text: str) -> int:
    """An integer >= 1 (an argparse type)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _evaluate(args: argparse.Namespace, pool=None) -> int:
    from geocbf_gym.train import evaluate

    workers = args.workers or os.cpu_count()
    evaluate.main(
        Path(args.agents), Path(args.output), episodes=args.episodes, progress=_progress, workers=workers, pool=pool
    )
    print(f"wrote {Path(args.output) / 'README.md'}")
    return 0


_REPORTS = ("paper", "agents")  # the main job's reports, results/<name>/README.md


def _report(args: argparse.Namespace) -> int:
    """The main job: the paper's scenarios, then the committed agents, into results/ (with
    ``--check``, into a temporary folder, compared with the committed reports)."""
    if not args.check:
        return _main_job(Path("results"), args)
    import tempfile

    from geocbf_gym.train.tables import table_differences

    with tempfile.TemporaryDirectory(prefix="geocbf-report-check-") as folder:
        _main_job(Path(folder), args)
        differences = [
            f"results/{name}/README.md: {difference}"
            for name in _REPORTS
            for difference in table_differences(
                (Path("results") / name / "README.md").read_text(), (Path(folder) / name / "README.md").read_text()
            )
        ]
    for difference in differences:
        print(difference, file=sys.stderr)
    if differences:
        print(f"geocbf report --check: {len(differences)} committed cells differ from the main job's", file=sys.stderr)
        return 1
    print("the committed reports' tables are what the main job writes (timing columns aside)")
    return 0


def _main_job(results: Path, args: argparse.Namespace) -> int:
    """The paper's scenarios into ``results/paper``, the committed agents evaluated into
    ``results/agents``: both in one pool of worker processes (one per core unless ``--workers``),
    so that the agents' episodes start as soon as a worker is free and the workers compile
    different systems' kernels at once."""
    from geocbf_gym.train import evaluate

    pool = evaluate.evaluation_pool(args.workers or os.cpu_count())
    try:
        _reproduce(argparse.Namespace(output=str(results / "paper"), workers=args.workers), pool)
        committed = argparse.Namespace(agents="results/agents", output=str(results / "agents"))
        return _evaluate(argparse.Namespace(**vars(committed), episodes=args.episodes, workers=args.workers), pool)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)


def _benchmark(args: argparse.Namespace) -> int:
    from geocbf_gym.train import benchmark

    sizes = benchmark.Sizes.quick() if args.quick else benchmark.Sizes()
    report = benchmark.run(sizes, progress=lambda message: print(message, file=sys.stderr, flush=True))
    print(report)
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(report)
    print(f"wrote {output}")
    return 0


def _compile(args: argparse.Namespace) -> int:
    from geocbf_gym.train import precompile

    precompile.compile_envs(args.env or geocbf_gym.ENV_IDS, workers=args.workers)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``geocbf`` argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="geocbf", description="Safe RL on manifolds: envs, shield, training, reports."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser("demo", help="one episode per env x scenario; a table and rendered frames")
    demo.add_argument(
        "--output", default="demo", help="folder for demo.md and frames/ (default: demo, in the working directory)"
    )
    demo.add_argument("--seed", type=int, default=0, help="seed of the random policy and random scenarios")
    demo.set_defaults(run=_demo)
    reproduce = commands.add_parser(
        "reproduce", help="the paper's six scenarios with the three controllers: figures and a table"
    )
    reproduce.add_argument("--output", default="results/paper", help="folder for README.md and the figures")
    reproduce.add_argument(
        "--workers", type=_positive_int, default=None, help="processes for the scenarios (default: one per core)"
    )
    reproduce.set_defaults(run=_reproduce)
    safety = commands.add_parser(
        "safety", help="the shield against random and adversarial policies; min g against the control period"
    )
    safety.add_argument(
        "--output", default=None, help="folder for README.md (default: results/shield; with --env, safety)"
    )
    safety.add_argument(
        "--random-seeds",
        type=_positive_int,
        default=50,
        help="random scenarios per env and policy (with --env: episodes per policy, seeds 0, 1, ...)",
    )
    safety.add_argument(
        "--env",
        metavar="MODULE:ATTRIBUTE",
        default=None,
        help="an env of your own instead of the registered ids: an env class, or a function returning an "
        "unshielded geocbf env, importable from the current folder (e.g. my_envs:make_env)",
    )
    safety.add_argument(
        "--disturbances",
        action="store_true",
        help="instead: a plant that differs from the model (an input disturbance, a mass and inertia scale), "
        "unshielded, with the nominal and with the robust shield, into disturbances.md (--random-seeds: "
        "episodes per case)",
    )
    safety.set_defaults(run=_safety)

    train = commands.add_parser(
        "train", help="train a PPO or SAC agent, shielded or not (TensorBoard logs, checkpoints)"
    )
    from geocbf_gym.train.rl import TrainConfig

    # The options are TrainConfig's fields; the short names of earlier versions stay as aliases.
    add_config_options(
        train, TrainConfig, {"env_id": ("--env",), "total_timesteps": ("--steps",), "shielded": ("--shield",)}
    )
    train.add_argument(
        "--overwrite", action="store_true", help="replace the run folder of the same --name (refused by default)"
    )
    train.set_defaults(run=_train)

    sweep = commands.add_parser(
        "sweep", help="a grid of env x algorithm x shield x seed on Ray Tune, each trial a training run (resumable)"
    )
    sweep.add_argument("--envs", nargs="+", default=list(geocbf_gym.ENV_IDS), help="env ids (default: all)")
    sweep.add_argument("--algorithms", nargs="+", default=["ppo"], help="ppo, sac and/or ppo-lagrangian (default: ppo)")
    sweep.add_argument("--shield", default="both", help="on, off or both (default: %(default)s)")
    sweep.add_argument("--seeds", nargs="+", type=int, default=[0], help="training seeds (default: 0)")
    sweep.add_argument(
        "--output", default="sweeps/sweep", help="the sweep's folder; run again on it to resume (default: %(default)s)"
    )
    sweep.add_argument(
        "--address", default=None, help="an existing Ray cluster ('auto', 'ray://host:port'); default: local"
    )
    sweep.add_argument("--cpus-per-trial", type=float, default=1.0, help="CPUs each trial reserves (default: 1)")
    add_config_options(sweep, TrainConfig, {"total_timesteps": ("--steps",)}, exclude=_SWEPT)
    sweep.set_defaults(run=_sweep)

    evaluate = commands.add_parser("evaluate", help="evaluate committed agents against the baselines; a report")
    evaluate.add_argument(
        "--agents", default="results/agents", help="folder with run folders <System>-<variant>-s<seed>/ (any depth)"
    )
    evaluate.add_argument(
        "--output",
        default="evaluation",
        help="folder for README.md and figures (not the committed results/agents, which `geocbf report` rewrites)",
    )
    evaluate.add_argument(
        "--episodes", type=_positive_int, default=30, help="held-out random scenarios per agent seed and baseline"
    )
    evaluate.add_argument(
        "--workers", type=_positive_int, default=None, help="processes for the episodes (default: one per core)"
    )
    evaluate.set_defaults(run=_evaluate)

    bench = commands.add_parser(
        "benchmark",
        help="the performance budget measured in one run: QP vs cvxpy and quadprog, batched QPs, env, "
        "shield and vector-env steps vs Pendulum-v1, PPO throughput, drift (a few minutes)",
    )
    bench.add_argument("--output", default="results/benchmarks.md", help="Markdown report (default: %(default)s)")
    bench.add_argument("--quick", action="store_true", help="small sizes: a smoke run, not the budget's numbers")
    bench.set_defaults(run=_benchmark)

    compile_ = commands.add_parser(
        "compile",
        help="compile every kernel the envs, shields and baselines use into the on-disk cache, ahead of time "
        "(for CI images, clusters and Ray workers)",
    )
    compile_.add_argument(
        "--env", action="append", choices=geocbf_gym.ENV_IDS, help="an env id (repeatable; default: all four)"
    )
    compile_.add_argument(
        "--workers", type=_positive_int, default=None, help="processes compiling envs at once (default: one per core)"
    )
    compile_.set_defaults(run=_compile)

    report = commands.add_parser("report", help="the main job: reproduce the paper, evaluate the committed agents")
    report.add_argument(
        "--episodes", type=_positive_int, default=30, help="held-out random scenarios per agent seed and baseline"
    )
    report.add_argument(
        "--workers", type=_positive_int, default=None, help="processes for the episodes (default: one per core)"
    )
    report.add_argument(
        "--check",
        action="store_true",
        help="write nothing: run the main job into a temporary folder and compare its tables with the committed "
        "results/paper and results/agents reports (timing columns aside); exit 1 naming every cell that differs",
    )
    report.set_defaults(run=_report)
    for command in commands.choices.values():
        command.formatter_class = _HelpFormatter
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command.  A bad argument or input file ends it with a one-line message on stderr
    and exit status 2; every command validates its arguments before it writes anything."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError) as exc:
        print(f"geocbf {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
