"""Ablation table (`egoflow ablation`): train each config per seed for the same number of steps on
the same data, evaluate on the held-out episodes, benchmark the forward latency, and write
OUT/ablation.md and OUT/ablation.json with the mean and spread over seeds.

`run_ablation(data_dir, out_dir, configs=("flowad", "baseline"), seeds=(0, 1), steps=N)`.

A config is a name under configs/perception/ ("flowad"), a path to a TOML file, a
`(name, PerceptionConfig)` pair, or a `"-module"` name that turns one FlowAD module off in the
default config (see `module_ablation_configs`, one row per module of the paper's table).

Runs live in OUT/runs/<name>_s<seed>/ (losses.csv/png, model.pt, metrics.json). A run whose
model.pt already holds the same config and step count is reused, not retrained (training is
deterministic given config, data, seed and steps), so an interrupted ablation resumes.
Spread: the population standard deviation over seeds (for two seeds, half their difference).
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import torch

from perception.config import PerceptionConfig, baseline_config, load_config
from perception.evaluate import evaluate
from perception.model import load_checkpoint

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs" / "perception"
METRICS = (("detection", "mAP"), ("detection", "NDS"), ("detection", "mATE"), ("detection", "mAVE"),
           ("motion", "minADE"), ("motion", "minFDE"))
# The modules of the paper's ablation table, as FlowConfig switches.
MODULES = ("start_point", "multi_level", "aggregation", "size_adjustment", "spatial", "temporal",
           "prediction_losses", "object_enhancement")


def module_ablation_configs(base: PerceptionConfig | None = None) -> list[tuple[str, PerceptionConfig]]:
    """One config per FlowAD module: the default with that module switched (off; `multi_level`,
    off in the default, is switched on)."""
    base = base or load_config(CONFIG_DIR / "flowad.toml")
    out = []
    for mod in MODULES:
        value = not getattr(base.flow, mod)
        out.append((f"{'+' if value else '-'}{mod}", base.replace(flow=dataclasses.replace(base.flow, **{mod: value}))))
    return out


def resolve_config(spec: str | Path | tuple[str, PerceptionConfig]) -> tuple[str, PerceptionConfig]:
    """(row name, config) from a name, a TOML path, a '-module'/'+module' name or a pair."""
    if isinstance(spec, tuple):
        return spec[0], spec[1]
    s = str(spec)
    if is_module_toggle(s):
        return _toggle(s)
    path = Path(s)
    if path.suffix != ".toml":
        path = CONFIG_DIR / f"{s}.toml"
    if not path.is_file():
        raise FileNotFoundError(f"ablation config not found: {spec} (looked for {path})")
    return path.stem, load_config(path)


def is_module_toggle(spec: str) -> bool:
    """'-spatial', '+multi_level': one module of the default switched (not a file or config name)."""
    return spec[:1] in "+-" and spec[1:] in MODULES


def _toggle(spec: str) -> tuple[str, PerceptionConfig]:
    base = load_config(CONFIG_DIR / "flowad.toml")
    return spec, base.replace(flow=dataclasses.replace(base.flow, **{spec[1:]: spec[0] == "+"}))


def _train_or_reuse(data_dir: Path, cfg: PerceptionConfig, run_dir: Path, seed: int, steps: int, threads: int,
                    progress: bool, extra_data: tuple[Path, ...] = ()) -> dict[str, Any]:
    from perception.config import normalised_config_dict
    from perception.train import train, training_data_identity

    summary_path = run_dir / "train_summary.json"
    model_path = run_dir / "model.pt"
    if summary_path.is_file() and model_path.is_file():
        summary = json.loads(summary_path.read_text())
        blob = torch.load(model_path, map_location="cpu", weights_only=False)
        same_data = summary.get("data_dir") is not None and training_data_identity(
            summary["data_dir"], summary.get("extra_data", [])) == training_data_identity(data_dir, extra_data)
        # A warm-started run (egoflow train --init-from) is not a row's training from scratch.
        if summary.get("steps") == steps and summary.get("seed") == seed and summary.get("init_from") is None \
                and normalised_config_dict(blob.get("config")) == cfg.to_dict() and same_data:
            summary["reused"] = True
            return summary
    extra = f" --extra-data {','.join(str(d) for d in extra_data)}" if extra_data else ""
    cmd = (f"egoflow train --data {data_dir}{extra} --config <ablation:{run_dir.name}> --out {run_dir} "
           f"--epochs 1000 --max-steps {steps} --seed {seed} --threads {threads}")
    return train(data_dir, cfg, run_dir, epochs=1000, seed=seed, threads=threads, max_steps=steps, resume=True,
                 progress=progress, command=cmd, extra_data=extra_data)



def _latencies(models: dict[str, Any], frames: int, threads: int, seed: int = 0) -> dict[str, float]:
    """Median per-frame latency [ms] of each model's FlowADPerception.step (six cameras, history
    cached), the models taking turns frame by frame on one run so machine-load drift hits every
    row alike; frames are the camera rig's renders of a highway-env scene when the models use the
    default rig (as the `full` stack sees), random images otherwise."""
    from benchmarks.perception_bench import bench_inputs, interleaved_latencies, uses_default_rig

    prev = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        rigs = {k: (v.config.model.image_height, v.config.model.image_width, v.config.model.num_cameras)
                for k, v in models.items()}
        if len(set(rigs.values())) > 1:
            raise ValueError(f"ablation rows must share one camera rig (image height, width, cameras) to be timed on the same frames; got {rigs}")
        config = next(iter(models.values())).config
        images = "rendered" if uses_default_rig(config) else "noise"
        warmup = 8
        times = interleaved_latencies(models, bench_inputs(config, warmup + frames, seed, images), warmup)
        return {k: statistics.median(v) for k, v in times.items()}
    finally:
        torch.set_num_threads(prev)


def _seed_tuple(name: str, seeds: Iterable[int]) -> tuple[int, ...]:
    """Seeds as distinct ints; a str or a bare int is a caller's mistake, not a sequence of seeds."""
    if isinstance(seeds, (str, bytes, int)):
        raise TypeError(f"{name}: expected a sequence of int seeds, got {seeds!r}")
    out = tuple(int(s) for s in seeds)
    if len(set(out)) != len(out):
        raise ValueError(f"{name}: seed given twice in {out} (one run would count as two)")
    return out


def _mean_spread(values: list[float]) -> tuple[float, float]:
    arr = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if not len(arr):
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std())


def run_ablation(data_dir: str | Path, out_dir: str | Path,
                 configs: Iterable[str | Path | tuple[str, PerceptionConfig]] = ("flowad", "baseline"),
                 seeds: Iterable[int] = (0, 1), steps: int = 1000, *, threads: int = 2, bench_frames: int = 40,
                 bench_threads: int = 1, max_range_m: float = 50.0, max_eval_frames_per_episode: int | None = None,
                 progress: bool = True, command: str | None = None, focus_scenario: str = "highway",
                 extra_data: Iterable[str | Path] = (),
                 row_seeds: Mapping[str, Iterable[int]] | None = None) -> dict[str, Any]:
    """Train every config for every seed (same data, same steps), evaluate on the held-out episodes
    (objects within max_range_m), time the forward pass on `bench_threads` threads, and write
    OUT/ablation.json and OUT/ablation.md. Returns the JSON object. extra_data: more datasets
    used for training only (data_dir's held-out episodes stay the evaluation set). row_seeds:
    seeds for named rows instead of `seeds` (the per-module rows on fewer seeds: each costs a
    full training per seed); every row's seeds are written beside its values.
    """
    extra_data = tuple(Path(d) for d in extra_data)
    data_dir, out = Path(data_dir), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seeds = _seed_tuple("seeds", seeds)
    rows = [resolve_config(c) for c in configs]
    names = [n for n, _ in rows]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate ablation rows: {names}")
    row_seeds = {k: _seed_tuple(f"row_seeds[{k!r}]", v) for k, v in (row_seeds or {}).items()}
    if set(row_seeds) - set(names):
        raise ValueError(f"row_seeds names rows that are not in the ablation: {sorted(set(row_seeds) - set(names))}")
    seeds_of = {name: row_seeds.get(name, seeds) for name in names}
    if not all(seeds_of.values()):
        raise ValueError(f"every ablation row needs at least one seed; got {seeds_of}")
    t0 = time.perf_counter()
    runs: dict[str, dict[int, dict[str, Any]]] = {}
    for name, cfg in rows:
        for seed in seeds_of[name]:
            run_dir = out / "runs" / f"{name}_s{seed}"
            summary = _train_or_reuse(data_dir, cfg, run_dir, seed, steps, threads, progress, extra_data)
            metrics_path = run_dir / "metrics.json"
            model, _ = load_checkpoint(run_dir / "model.pt")
            cached = json.loads(metrics_path.read_text()) if metrics_path.is_file() else None
            if cached and cached.get("steps") == steps and "per_scenario" in cached \
                    and cached.get("eval", {}).get("max_range_m") == max_range_m \
                    and cached.get("eval", {}).get("max_frames_per_episode") == max_eval_frames_per_episode:
                res = cached
            else:
                torch.set_num_threads(threads)
                res = evaluate(model, data_dir, split="val", seed=seed, max_range_m=max_range_m,
                               max_frames_per_episode=max_eval_frames_per_episode, progress=progress)
                res["eval"]["max_frames_per_episode"] = max_eval_frames_per_episode
                res["steps"] = steps
                metrics_path.write_text(json.dumps(res, indent=2))
            runs.setdefault(name, {})[seed] = {"metrics": res, "train_wall_s": summary.get("wall_s"),
                                               "reused": bool(summary.get("reused"))}
    # Latency of every row (its first seed's weights; latency does not depend on the weights).
    models = {name: load_checkpoint(out / "runs" / f"{name}_s{seeds_of[name][0]}" / "model.pt")[0] for name in names}
    lat = _latencies(models, bench_frames, bench_threads)
    base_name = next((n for n, c in rows if c.flow == baseline_config(c).flow), None)

    table: dict[str, Any] = {}
    for name, cfg in rows:
        row = seeds_of[name]
        entry: dict[str, Any] = {"flow": dataclasses.asdict(cfg.flow), "seeds": list(row), "per_seed": {}}
        for sec, key in METRICS:
            vals = [runs[name][s]["metrics"][sec][key] for s in row]
            mean, spread = _mean_spread(vals)
            entry[key] = {"mean": mean, "spread": spread, "values": vals}
        # The same metrics on the held-out episodes of one scenario (the targets are on highway).
        per_sc = [runs[name][s]["metrics"].get("per_scenario", {}).get(focus_scenario) for s in row]
        if all(per_sc):
            entry[focus_scenario] = {key: dict(zip(("mean", "spread"), _mean_spread([p[sec][key] for p in per_sc])))
                                     for sec, key in METRICS}
        entry["latency_ms"] = lat[name]
        entry["latency_ratio"] = lat[name] / lat[base_name] if base_name else None
        entry["train_wall_s"] = [runs[name][s]["train_wall_s"] for s in row]
        entry["per_seed"] = {str(s): {key: runs[name][s]["metrics"][sec][key] for sec, key in METRICS} for s in row}
        table[name] = entry
    result = {
        "data_dir": str(data_dir), "extra_data": [str(d) for d in extra_data], "steps": steps,
        "seeds": sorted({s for v in seeds_of.values() for s in v}), "threads": threads,
        "bench_threads": bench_threads, "bench_frames": bench_frames, "max_range_m": max_range_m,
        "held_out_episodes": runs[names[0]][seeds_of[names[0]][0]]["metrics"]["eval"]["episodes"],
        "baseline_row": base_name, "focus_scenario": focus_scenario, "rows": table, "wall_s": round(time.perf_counter() - t0, 1),
        "command": command or " ".join(sys.argv),
        "spread": "population standard deviation over seeds (two seeds: half their difference)",
    }
    (out / "ablation.json").write_text(json.dumps(_finite(result), indent=2))
    (out / "ablation.md").write_text(format_markdown(result))
    return result


def _finite(obj: Any) -> Any:
    """NaN/inf -> None so ablation.json is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _row_seeds(entry: dict[str, Any], default: list[int]) -> list[int]:
    """A row's seeds (files written before rows had their own seeds: the ablation's)."""
    return entry.get("seeds", default)


def _cell(stat: dict[str, float], n_seeds: int) -> str:
    """'mean ± spread'; a one-seed row has no spread to show, so only its value."""
    if n_seeds == 1:
        return f"{stat['mean']:.3f}"
    return f"{stat['mean']:.3f} ± {stat['spread']:.3f}"


def format_markdown(result: dict[str, Any]) -> str:
    """The ablation table as Markdown: mean ± spread over seeds per metric, latency and ratio."""
    seeds = result["seeds"]
    lines = [f"# FlowAD ablation: {result['steps']} training steps, seeds {', '.join(map(str, seeds))}", "",
             f"Data `{result['data_dir']}`"
             + (f" (training also on {', '.join(f'`{d}`' for d in result['extra_data'])})" if result.get("extra_data") else "")
             + f"; held-out episodes {', '.join(result['held_out_episodes'])}; objects "
             f"within {result['max_range_m']:g} m. Values: mean ± {result['spread']}. Latency: median per-frame "
             f"forward (six cameras, T-frame history cached) on {result['bench_threads']} thread(s), all rows "
             f"interleaved in one run; " + (f"ratio against `{result['baseline_row']}`." if result["baseline_row"]
                                          else "no baseline row, so no ratio."), "",
             "| config | seeds | mAP ↑ | NDS ↑ | mATE [m] ↓ | mAVE [m/s] ↓ | minADE [m] ↓ | minFDE [m] ↓ | latency [ms] | ratio |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, e in result["rows"].items():
        row = _row_seeds(e, seeds)
        cells = [_cell(e[k], len(row)) for _, k in METRICS]
        ratio = f"{e['latency_ratio']:.2f}" if e["latency_ratio"] is not None else "-"
        lines.append(f"| {name} | {', '.join(map(str, row))} | " + " | ".join(cells) + f" | {e['latency_ms']:.1f} | {ratio} |")
    focus = result.get("focus_scenario")
    if focus and all(focus in e for e in result["rows"].values()):
        lines += ["", f"Held-out `{focus}` episodes only:", "",
                  "| config | " + " | ".join(k for _, k in METRICS) + " |", "|---|" + "---|" * len(METRICS)]
        for name, e in result["rows"].items():
            n = len(_row_seeds(e, seeds))
            lines.append(f"| {name} | " + " | ".join(_cell(e[focus][k], n) for _, k in METRICS) + " |")
    lines += ["", "Per seed:", "", "| config | seed | " + " | ".join(k for _, k in METRICS) + " |",
              "|---|---|" + "---|" * len(METRICS)]
    for name, e in result["rows"].items():
        for s, vals in e["per_seed"].items():
            lines.append(f"| {name} | {s} | " + " | ".join(f"{vals[k]:.3f}" for _, k in METRICS) + " |")
    lines += ["", f"Command: `{result['command']}`", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """`python -m perception.ablation ...` is `egoflow ablation ...`: one parser, one set of options
    (and its defaults: --steps 1200, --threads 1; before they were the module's own, 1000 and 2)."""
    from pipeline.cli import main as cli_main

    return cli_main(["ablation", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
