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


def _require_datasets(data: Path, extra: tuple[Path, ...] = ()) -> None:
    """--data and --extra-data must be datasets written by egoflow collect."""
    for flag, path in [("--data", data)] + [("--extra-data", p) for p in extra]:
        if not (path / "manifest.json").is_file():
            raise ValueError(f"{flag} {path}: no manifest.json (make one with egoflow collect)")


def _path_list(text: str) -> tuple[Path, ...]:
    paths = tuple(Path(s.strip()) for s in text.split(",") if s.strip())
    if not paths:
        raise argparse.ArgumentTypeError("empty path list")
    return paths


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
    col.add_argument("--expert", default=None, help="who drives: mpc-gt (default), idm, or full (perception-driven: perception training data only)")
    col.add_argument("--out", required=True, type=Path)
    col.add_argument("--no-progress", action="store_true")

    tr = sub.add_parser("train", help="train the FlowAD perception model on a collected dataset")
    tr.add_argument("--data", required=True, type=Path)
    tr.add_argument("--extra-data", type=_path_list, default=(), metavar="DIR[,DIR]",
                    help="more datasets used for training only (e.g. collected with --expert full); --data's held-out split is unchanged")
    tr.add_argument("--config", required=True, type=Path, help="configs/perception/*.toml")
    tr.add_argument("--out", required=True, type=Path)
    tr.add_argument("--epochs", type=int, default=None)
    tr.add_argument("--max-steps", type=int, default=None)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=1, help="torch CPU threads (1 is fastest on a shared 2-core machine)")
    tr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    tr.add_argument("--init-from", type=Path, default=None, metavar="CHECKPOINT",
                    help="start from a trained model's weights (its config may differ in model.num_queries / model.side_anchor_columns only)")
    tr.add_argument("--no-progress", action="store_true")

    ol = sub.add_parser("open-loop", help="open-loop perception metrics of a checkpoint on held-out episodes")
    ol.add_argument("--checkpoint", required=True, type=Path)
    ol.add_argument("--data", required=True, type=Path)
    ol.add_argument("--out", required=True, type=Path)
    ol.add_argument("--split", choices=("val", "all"), default="val")
    ol.add_argument("--seed", type=int, default=0, help="the training seed (selects its held-out episodes)")
    ol.add_argument("--threads", type=int, default=2)

    ol.add_argument("--no-feedback", action="store_true", help="fixed partition (straight-ahead pose history): the feedback ablation")
    ol.add_argument("--set", action="append", default=[], metavar="tracker.KEY=VALUE",
                    help="override a key of the stack config's tracker (or perception.score_threshold) for the tracking metrics")
    ol.add_argument("--planner", type=Path, default=None, help="learned planner checkpoint (egoflow train-planner): adds the planning metrics")

    tp = sub.add_parser("train-planner", help="train the learned planner by imitation on a dataset, on a perception checkpoint's features")
    tp.add_argument("--perception", required=True, type=Path, help="perception checkpoint whose features the planner reads")
    tp.add_argument("--data", required=True, type=Path)
    tp.add_argument("--out", required=True, type=Path)
    tp.add_argument("--config", type=Path, default=Path("configs/learned/default.toml"))
    tp.add_argument("--steps", type=int, default=None, help="training steps (default: the config's train.steps)")
    tp.add_argument("--seed", type=int, default=0)
    tp.add_argument("--threads", type=int, default=2)
    tp.add_argument("--cache", type=Path, default=None, help="folder to keep the perception features in (reused by later runs)")
    tp.add_argument("--no-progress", action="store_true")

    ab = sub.add_parser("ablation", help="train + evaluate perception configs over seeds: ablation.md/json")
    ab.add_argument("--data", required=True, type=Path)
    ab.add_argument("--extra-data", type=_path_list, default=(), metavar="DIR[,DIR]",
                    help="more datasets used for training only; --data's held-out episodes are the evaluation set")
    ab.add_argument("--out", required=True, type=Path)
    ab.add_argument("--configs", default="flowad,baseline", help="names in configs/perception, TOML paths, or 'modules' for one row per module")
    ab.add_argument("--seeds", default="0,1")
    ab.add_argument("--module-seeds", default=None, metavar="SEEDS",
                    help="seeds of the per-module rows ('modules', '-spatial', ...) when fewer than --seeds: "
                         "each row costs one training per seed (default: --seeds)")
    ab.add_argument("--steps", type=int, default=1200)
    ab.add_argument("--threads", type=int, default=1)

    sh = sub.add_parser("ship", help="copy one run of an ablation folder into a checkpoint dir with its manifest")
    sh.add_argument("--ablation", required=True, type=Path, help="an egoflow ablation --out folder")
    sh.add_argument("--row", required=True, help="the row to ship (flowad, baseline, ...)")
    sh.add_argument("--seed", type=int, default=0)
    sh.add_argument("--dest", required=True, type=Path, help="e.g. checkpoints/flowad")
    sh.add_argument("--config-file", default=None, help="the row's TOML, recorded in the manifest (default: configs/perception/ROW.toml)")
    sh.add_argument("--small-set", type=Path, default=None,
                    help="the small held-out set (default: recorded into ABLATION/small_heldout)")

    cmp_ = sub.add_parser("compare", help="side-by-side tables and plots of evaluate folders (or of stacks it runs itself)")
    cmp_.add_argument("folders", nargs="*", type=Path, help="result folders of egoflow evaluate; DIR+DIR pools folders of one stack (seed chunks run apart) into one column")
    cmp_.add_argument("--out", required=True, type=Path)
    cmp_.add_argument("--stacks", default=None, help="comma-separated stacks to evaluate first, into OUT/runs/<stack> (resumable)")
    cmp_.add_argument("--scenario", type=_scenario_list, default=None, help="with --stacks: scenarios (default: the whole suite)")
    cmp_.add_argument("--episodes", type=int, default=10, help="with --stacks: seeded episodes per scenario per stack")
    cmp_.add_argument("--seed", type=int, default=0)
    cmp_.add_argument("--workers", type=int, default=1)
    cmp_.add_argument("--config", type=Path, default=None)
    cmp_.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    cmp_.add_argument("--no-progress", action="store_true")

    bench = sub.add_parser("bench", help="performance suite: bench.json and bench.md")
    bench.add_argument("--out", type=Path, default=Path("results/bench"))
    bench.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")

    sub.add_parser("scenarios", help="list the scenario suite")
    return parser


DEMO_SCENARIOS = ("highway", "merge", "intersection-left", "exit")


def _demo(args) -> int:
    from pipeline.evaluate import EvaluateRequest, best_available_stack, run_evaluate
    from pipeline.report import markdown_table

    stack = best_available_stack()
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

    req = CollectRequest(args.scenario, args.episodes, args.seed, args.out, args.workers, args.config, tuple(args.set), args.max_steps, args.expert)
    manifest = run_collect(req, progress=not args.no_progress)
    frames = sum(e["frames"] for e in manifest["episodes"])
    print(f"dataset: {args.out} ({len(manifest['episodes'])} episodes, {frames} frames)")
    return 0


def _train(args) -> int:
    from perception.config import apply_overrides, load_config
    from perception.train import train

    if args.epochs is not None and args.epochs < 1:
        raise ValueError(f"--epochs must be >= 1; got {args.epochs}")
    _check_threads(args.threads)
    _require_datasets(args.data, args.extra_data)
    if args.init_from is not None and not args.init_from.is_file():
        raise ValueError(f"--init-from {args.init_from}: no such file")
    config = apply_overrides(load_config(args.config), list(args.set))
    kwargs = {} if args.epochs is None else {"epochs": args.epochs}
    summary = train(args.data, config, args.out, seed=args.seed, threads=args.threads, max_steps=args.max_steps,
                    progress=not args.no_progress, command="egoflow " + " ".join(args.argv),
                    extra_data=args.extra_data, init_from=args.init_from, **kwargs)
    print(f"trained {summary.get('steps')} steps in {summary.get('wall_s', 0):.0f} s -> {args.out / 'model.pt'}")
    return 0


def _train_planner(args) -> int:
    import dataclasses
    import json

    from pipeline.learned_training import train_planner
    from planner.learned import LearnedConfigFile

    _require_datasets(args.data)
    if not args.perception.is_file():
        raise ValueError(f"--perception {args.perception}: no such file")
    _check_threads(args.threads)
    if args.cache is not None and args.cache.exists() and not args.cache.is_dir():
        raise ValueError(f"--cache {args.cache} exists and is not a folder")
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} exists and is not a folder")
    config = LearnedConfigFile.from_toml(args.config)
    if args.steps is not None:
        if args.steps < 1:
            raise ValueError(f"--steps must be >= 1; got {args.steps}")
        config = dataclasses.replace(config, train=dataclasses.replace(config.train, steps=args.steps))
    manifest = train_planner(args.perception, args.data, args.out, config, seed=args.seed, threads=args.threads,
                             progress=not args.no_progress, command="egoflow " + " ".join(args.argv), cache_dir=args.cache)
    print(json.dumps(manifest["metrics"]["planning"], indent=2))
    print(f"planner: {args.out / 'planner.pt'}")
    return 0


def _check_threads(threads: int) -> None:
    if threads < 1:
        raise ValueError(f"--threads must be >= 1; got {threads}")


def _open_loop(args) -> int:
    import json

    _check_threads(args.threads)
    from perception.evaluate import evaluate_checkpoint

    if not args.checkpoint.is_file():
        raise ValueError(f"--checkpoint {args.checkpoint}: no such file")
    if args.planner is not None:
        from planner.learned import load_planner

        load_planner(args.planner, perception_checkpoint=args.checkpoint)  # a missing, corrupt or mismatched file, before any work
    from pipeline.evaluate import load_stack_config
    from pipeline.open_loop import tracking_metrics
    from pipeline.results import write_json

    for text in args.set:
        if not text.startswith(("tracker.", "perception.score_threshold=")):
            raise ValueError(f"--set {text}: open-loop takes tracker.* keys and perception.score_threshold only")
    stack = load_stack_config(None, tuple(args.set))  # an unknown key or bad value, before any work
    result = evaluate_checkpoint(args.checkpoint, args.data, args.out, threads=args.threads, split=args.split, seed=args.seed,
                                 feedback=not args.no_feedback)
    result["tracking"] = tracking_metrics(args.checkpoint, args.data, split=args.split, threads=args.threads, feedback=not args.no_feedback,
                                          tracker_config=stack.tracker, score_threshold=stack.perception.score_threshold)
    path = args.out / "metrics.json"
    merged = json.loads(path.read_text()) if path.is_file() else {}
    merged["tracking"] = result["tracking"]
    if args.planner is not None:
        from pipeline.learned_training import open_loop_planning

        result["planning"] = merged["planning"] = open_loop_planning(args.checkpoint, args.planner, args.data, split=args.split, threads=args.threads,
                                                                      feedback=not args.no_feedback)
    write_json(path, merged)
    print(json.dumps({k: result[k] for k in ("detection", "motion", "tracking", "planning") if k in result}, indent=2))
    print(f"metrics: {args.out / 'metrics.json'}")
    return 0


def _seed_list(option: str, text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"{option}: expected comma-separated integers, got '{text}'") from None
    if not seeds:
        raise ValueError(f"{option}: no seed given")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{option}: seed given twice in '{text}' (one run would count as two)")
    return seeds


def _ablation(args) -> int:
    from perception.ablation import is_module_toggle, module_ablation_configs, resolve_config, run_ablation

    _require_datasets(args.data, args.extra_data)
    _check_threads(args.threads)
    seeds = _seed_list("--seeds", args.seeds)
    module_seeds = seeds if args.module_seeds is None else _seed_list("--module-seeds", args.module_seeds)
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1; got {args.steps}")
    configs: list = []
    row_seeds: dict[str, tuple[int, ...]] = {}
    for c in (c.strip() for c in args.configs.split(",") if c.strip()):
        # 'modules' expands to one row per module, each switched in the default model.
        rows = module_ablation_configs() if c == "modules" else [resolve_config(c)]
        configs.extend(rows)
        if c == "modules" or is_module_toggle(c):
            row_seeds.update({name: module_seeds for name, _ in rows})
    if args.module_seeds is not None and not row_seeds:
        raise ValueError("--module-seeds given, but --configs has no module rows ('modules', '-spatial', ...)")
    run_ablation(args.data, args.out, configs=configs, seeds=seeds, steps=args.steps, threads=args.threads,
                 command="egoflow " + " ".join(args.argv), extra_data=args.extra_data, row_seeds=row_seeds)
    print((args.out / "ablation.md").read_text())
    return 0


def _ship(args) -> int:
    from perception.ship import ship_from_ablation

    man = ship_from_ablation(args.ablation, args.row, args.dest, seed=args.seed, config_file=args.config_file,
                             small_dir=args.small_set)
    det = man["metrics"]["held_out"]["detection"]
    print(f"{args.dest}: {man['size_bytes'] / 1e6:.1f} MB, held-out mAP {det['mAP']:.3f}, NDS {det['NDS']:.3f}; "
          f"manifest {args.dest / 'manifest.json'}")
    return 0


def _compare(args) -> int:
    from pipeline.compare import markdown, parse_group, run_compare

    folders = [parse_group(f) for f in args.folders]
    if args.stacks:
        from pipeline.evaluate import EvaluateRequest, run_evaluate, validate
        from pipeline.stacks import validate_stack_name
        from sims.scenarios import SCENARIOS

        stacks = [s.strip() for s in args.stacks.split(",") if s.strip()]
        scenarios = args.scenario or tuple(SCENARIOS)
        requests = [EvaluateRequest(stack, scenarios, args.episodes, args.seed, args.out / "runs" / stack, args.workers,
                                    args.config, tuple(args.set)) for stack in stacks]
        for req in requests:  # every argument checked before the first episode runs
            validate_stack_name(req.stack)
            validate(req)
        for req in requests:
            run_evaluate(req, progress=not args.no_progress)
            folders.append((req.out,))
    if not folders:
        raise ValueError("compare needs result folders or --stacks")
    comp = run_compare(folders, args.out)
    print(markdown(comp))
    print(f"comparison: {args.out / 'comparison.html'}")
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
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv  # the command line as given, for the records that name their command
    handlers = {"evaluate": _evaluate, "demo": _demo, "collect": _collect, "bench": _bench, "compare": _compare, "ablation": _ablation, "ship": _ship, "train": _train, "open-loop": _open_loop, "train-planner": _train_planner, "scenarios": _scenarios}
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
