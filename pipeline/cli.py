"""The `egoflow` command line. Every failure is one line on stderr naming the bad argument, key or
file, and a non-zero exit status."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2
        sys.stderr.write(f"egoflow: error: {message}\n")
        sys.exit(EXIT_USAGE)


def _scenario_list(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise argparse.ArgumentTypeError("empty scenario list")
    return names


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="egoflow", description="Modular FlowAD-style driving stack and its highway-env harness")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    ev = sub.add_parser("evaluate", help="closed-loop evaluation of a stack over scenarios and seeds")
    ev.add_argument("--stack", required=True)
    ev.add_argument("--scenario", required=True, type=_scenario_list, help="comma-separated scenario names")
    ev.add_argument("--episodes", required=True, type=int)
    ev.add_argument("--seed", required=True, type=int)
    ev.add_argument("--workers", type=int, default=1)
    ev.add_argument("--ray-address", default=None)
    ev.add_argument("--config", type=Path, default=None, help="stack TOML (default configs/stack/default.toml)")
    ev.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ev.add_argument("--max-steps", type=int, default=None, help="cut episodes short (smoke runs)")
    ev.add_argument("--out", required=True, type=Path)
    ev.add_argument("--no-progress", action="store_true")

    demo = sub.add_parser("demo", help="the best existing stack on a short default set, with its report")
    demo.add_argument("--out", type=Path, default=Path("results/demo"))
    demo.add_argument("--no-progress", action="store_true")

    col = sub.add_parser("collect", help="record expert driving with the camera rig into a dataset")
    col.add_argument("--scenario", required=True, type=_scenario_list)
    col.add_argument("--episodes", required=True, type=int)
    col.add_argument("--seed", required=True, type=int)
    col.add_argument("--workers", type=int, default=1)
    col.add_argument("--config", type=Path, default=None)
    col.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    col.add_argument("--max-steps", type=int, default=None)
    col.add_argument("--out", required=True, type=Path)
    col.add_argument("--no-progress", action="store_true")

    bench = sub.add_parser("bench", help="performance suite: bench.json and bench.md")
    bench.add_argument("--out", type=Path, default=Path("results/bench"))
    bench.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")

    sub.add_parser("scenarios", help="list the scenario suite")
    return parser


DEMO_SCENARIOS = ("highway", "merge", "intersection-left", "exit")
DEMO_PREFERENCE = ("full", "mpc-gt", "idm")


def _demo(args) -> int:
    from pipeline.evaluate import EvaluateRequest, run_evaluate
    from pipeline.report import markdown_table
    from pipeline.stacks import STACK_NAMES

    stack = next(s for s in DEMO_PREFERENCE if s in STACK_NAMES)
    req = EvaluateRequest(stack=stack, scenarios=DEMO_SCENARIOS, episodes=1, seed=0, out=args.out, workers=2)
    print(f"egoflow demo: stack '{stack}' on {', '.join(DEMO_SCENARIOS)} (1 episode each) -> {args.out}")
    summary = run_evaluate(req, progress=not args.no_progress)
    print(markdown_table(summary))
    print(f"report: {args.out / 'report.html'}")
    return 0


def _evaluate(args) -> int:
    from pipeline.evaluate import EvaluateRequest, run_evaluate
    from pipeline.report import markdown_table

    req = EvaluateRequest(
        stack=args.stack,
        scenarios=args.scenario,
        episodes=args.episodes,
        seed=args.seed,
        out=args.out,
        workers=args.workers,
        config_path=args.config,
        overrides=tuple(args.set),
        ray_address=args.ray_address,
        max_steps=args.max_steps,
    )
    summary = run_evaluate(req, progress=not args.no_progress)
    print(markdown_table(summary))
    print(f"results: {args.out}")
    return 0


def _collect(args) -> int:
    from pipeline.collect import CollectRequest, run_collect

    req = CollectRequest(args.scenario, args.episodes, args.seed, args.out, args.workers, args.config, tuple(args.set), args.max_steps)
    manifest = run_collect(req, progress=not args.no_progress)
    frames = sum(e["frames"] for e in manifest["episodes"])
    print(f"dataset: {args.out} ({len(manifest['episodes'])} episodes, {frames} frames)")
    return 0


def _bench(args) -> int:
    from pipeline.bench import markdown, run_bench

    result = run_bench(args.out, quick=args.quick)
    print(markdown(result))
    print(f"bench: {args.out / 'bench.json'}")
    return 0


def _scenarios(args) -> int:
    from sims.scenarios import SCENARIOS

    for name, spec in SCENARIOS.items():
        print(f"{name:24s} {spec.duration_s:5.1f} s  {spec.description}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handlers = {"evaluate": _evaluate, "demo": _demo, "collect": _collect, "bench": _bench, "scenarios": _scenarios}
    try:
        return handlers[args.command](args)
    except (ValueError, FileNotFoundError, KeyError) as exc:
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        sys.stderr.write(f"egoflow: error: {message}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("egoflow: interrupted; finished episodes are kept, rerun the same command to resume\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
