"""Shipping a trained checkpoint into checkpoints/<name>/: model.pt (weights + embedded config,
no optimiser state) and manifest.json (the exact commands and seeds that produced it, its config,
its metrics on the held-out episodes and on a small regenerable held-out set).

The small set exists because data/ is not committed: `make_small_heldout(dir)` records it again
(`SMALL_SET`: the first 40 steps of highway seed 203 driven by idm; highway_seed00203 is a
held-out episode of data/percep, so the training split never sees its traffic), and tests/perception/test_shipped_checkpoints.py compares a checkpoint's metrics on
it with `manifest["metrics"]["small_set"]`.
"""

from __future__ import annotations

import json
import platform
from pathlib import Path
from typing import Any

import torch

from perception.config import ConfigError, load_config
from perception.evaluate import evaluate
from perception.model import FlowADModel, count_parameters, load_checkpoint, save_checkpoint

DATA_SCENARIOS = "highway,highway-dense,merge,roundabout,intersection-left,intersection-straight,intersection-right,exit"


def data_command(out: str | Path = "data/percep") -> str:
    """The `egoflow collect` command that records the perception dataset into `out`."""
    return f"egoflow collect --scenario {DATA_SCENARIOS} --episodes 12 --seed 200 --expert mpc-gt --workers 2 --out {out}"


DATA_COMMAND = data_command()
DATA_SEED = 200
# highway_seed00203 is a held-out episode of data/percep under train.split_seed = 0.
SMALL_SET = {"scenarios": ["highway"], "episodes": 1, "seed": 203, "max_steps": 40, "expert": "idm"}
SMALL_SET_CODE = ('perception.ship.make_small_heldout(OUT)  # = run_collect(CollectRequest(("highway",), 1, 203, OUT, '
                  'max_steps=40)) with the idm expert; perception.ship.small_set_metrics(model, OUT)')
KEYS = {"detection": ("mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE"), "motion": ("minADE", "minFDE", "MR")}


class ShipError(ValueError):
    """A run cannot be shipped: a missing run, metrics or latency, or a config file that does not rebuild it."""


def make_small_heldout(out_dir: str | Path, expert: str = "idm") -> Path:
    """Record the small held-out set (`SMALL_SET`) into out_dir with `expert` driving (idm: its
    traffic is a held-out episode's, and the set does not change when the MPC is tuned); this is
    `pipeline.collect.run_collect(CollectRequest(("highway",), 1, 203, OUT, max_steps=40))` with the
    expert pinned. Returns out_dir."""
    from pipeline import collect as pc

    out = Path(out_dir)
    config = pc.load_stack_config(None, ())
    writer = pc.DatasetWriter(out, config.camera, {"seed": SMALL_SET["seed"], "scenarios": SMALL_SET["scenarios"],
                                                   "expert": expert, "config": pc.to_dict(config)})
    for scenario in SMALL_SET["scenarios"]:
        for e in range(SMALL_SET["episodes"]):
            seed = SMALL_SET["seed"] + e
            buffer = pc.EpisodeBuffer()
            record = pc.run_episode(pc.get_scenario(scenario), pc.build_stack(expert, config), seed,
                                    sensor_fn=pc.camera_sensor_fn(pc.CameraRig(config.camera)), hooks=(buffer,),
                                    max_steps=SMALL_SET["max_steps"])
            writer.write(scenario, seed, pc.episode_arrays(buffer),
                         {"expert": expert, "end_reason": record.end_reason, "crashed": record.crashed})
    return out


def summarise(result: dict[str, Any]) -> dict[str, Any]:
    """The metrics a manifest keeps from an `evaluate` result."""
    out = {sec: {k: result[sec][k] for k in keys if k in result[sec]} for sec, keys in KEYS.items()}
    out["frames"] = result["eval"]["frames"]
    out["episodes"] = result["eval"]["episodes"]
    if "per_scenario" in result:
        out["per_scenario"] = {sc: {**{sec: {k: r[sec][k] for k in keys if k in r[sec]} for sec, keys in KEYS.items()},
                                    "frames": r["frames"], "episodes": r["episodes"]}
                               for sc, r in result["per_scenario"].items()}
    return out


def small_set_metrics(model: FlowADModel, small_dir: str | Path) -> dict[str, Any]:
    torch.manual_seed(0)
    return summarise(evaluate(model, small_dir, split="all", progress=False))


def ship(run_dir: str | Path, dest: str | Path, *, config_file: str, train_command: str, eval_command: str,
         held_out: dict[str, Any], small_dir: str | Path, latency: dict[str, Any] | None = None,
         notes: str = "", dataset_command: str = DATA_COMMAND) -> dict[str, Any]:
    """Copy run_dir/model.pt (weights only) to dest/model.pt and write dest/manifest.json."""
    run_dir, dest = Path(run_dir), Path(dest)
    model, extra = load_checkpoint(run_dir / "model.pt")
    # The TOML the manifest names must rebuild the run's config, every section (the loss too:
    # load_checkpoint compares only model and flow), before anything is written.
    try:
        named = load_config(config_file)
    except ConfigError as exc:
        raise ShipError(f"config file: {exc}") from None
    if named != model.config:
        raise ShipError(f"{config_file} is not the config {run_dir / 'model.pt'} was trained with; name the right one (--config-file)")
    dest.mkdir(parents=True, exist_ok=True)
    save_checkpoint(dest / "model.pt", model, extra={k: extra[k] for k in ("steps", "seed", "wall_s", "command", "camera")
                                                     if k in extra})
    small = small_set_metrics(model, small_dir)
    cfg = model.config
    manifest = {
        "name": dest.name,
        "model_file": "model.pt",
        "size_bytes": (dest / "model.pt").stat().st_size,
        "parameters": count_parameters(model),
        "commands": {"dataset": dataset_command, "train": train_command, "evaluate": eval_command,
                     "small_set": SMALL_SET_CODE},
        "seeds": {"train": extra.get("seed"), "split": cfg.train.split_seed, "dataset": DATA_SEED,
                  "small_set": SMALL_SET["seed"]},
        "training": {k: extra.get(k) for k in ("steps", "wall_s", "threads", "train_frames", "val_frames",
                                               "train_episodes", "val_episodes")},
        "config_file": config_file,
        "config": cfg.to_dict(),
        "camera": extra.get("camera"),  # the rig of the training data: stacks check theirs against it
        "metrics": {"held_out": held_out, "small_set": small, "latency": latency or {}},
        "small_set": SMALL_SET,
        "tolerance": {"mAP": 0.02, "NDS": 0.02, "mATE": 0.05, "mAVE": 0.1, "minADE": 0.1, "minFDE": 0.15},
        "environment": {"torch": torch.__version__, "python": platform.python_version()},
        "notes": notes,
    }
    (dest / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def ship_from_ablation(ablation_dir: str | Path, name: str, dest: str | Path, *, seed: int = 0,
                       config_file: str | None = None, small_dir: str | Path | None = None) -> dict[str, Any]:
    """Ship the `name` row's seed-`seed` run of an `egoflow ablation` folder into dest: its weights,
    the ablation's held-out metrics and interleaved latency for that run, and the commands that
    made it (the ablation's own command; training = `egoflow train` with the row's config).
    small_dir: the small held-out set (recorded with `make_small_heldout` when not given)."""
    ablation_dir = Path(ablation_dir)
    path = ablation_dir / "ablation.json"
    if not path.is_file():
        raise ShipError(f"{path} not found (run egoflow ablation first)")
    abl = json.loads(path.read_text())
    rows = abl.get("rows", {})
    if name not in rows:
        raise ShipError(f"{path}: no row {name!r} (rows: {', '.join(rows)})")
    if seed not in rows[name].get("seeds", []):
        raise ShipError(f"{path}: row {name!r} has no seed {seed} (seeds: {rows[name].get('seeds')})")
    run_dir = ablation_dir / "runs" / f"{name}_s{seed}"
    metrics_path = run_dir / "metrics.json"
    if not (run_dir / "model.pt").is_file() or not metrics_path.is_file():
        raise ShipError(f"{run_dir}: model.pt or metrics.json missing")
    res = json.loads(metrics_path.read_text())
    recorded = rows[name].get("per_seed", {}).get(str(seed), {}).get("mAP")
    if res.get("steps") != abl.get("steps") or recorded != res.get("detection", {}).get("mAP"):
        raise ShipError(f"{metrics_path}: not the metrics ablation.json reports for {name!r} seed {seed} "
                        "(steps or mAP differ; re-run egoflow ablation to bring them together)")
    config_file = config_file or f"configs/perception/{name}.toml"
    base = abl.get("baseline_row")
    row = rows[name]
    rnd = lambda v, n: None if v is None else round(v, n)  # no baseline row / NaN timings give None
    latency = {"ms_median": rnd(row.get("latency_ms"), 2), "ratio": rnd(row.get("latency_ratio"), 3),
               "baseline_row": base, "baseline_median_ms": rnd(rows[base]["latency_ms"], 2) if base else None,
               "threads": abl["bench_threads"], "frames": abl["bench_frames"], "command": abl["command"],
               "note": "egoflow ablation latency: the row's first seed's weights, random images, six cameras, "
                       "T-frame history cached, rows interleaved in one run (egoflow bench has the authoritative numbers)"}
    if small_dir is None:
        small_dir = make_small_heldout(ablation_dir / "small_heldout") \
            if not (ablation_dir / "small_heldout" / "manifest.json").is_file() else ablation_dir / "small_heldout"
    # The run may have been trained beforehand with another thread count than the ablation
    # command's (the ablation reuses it): the manifest names the run's own.
    summary_path = run_dir / "train_summary.json"
    threads = json.loads(summary_path.read_text()).get("threads", abl["threads"]) if summary_path.is_file() else abl["threads"]
    notes = (f"held-out = the episodes of {abl['data_dir']} not trained on (train.split_seed; "
             f"metrics.held_out.per_scenario.highway is the issue's 'held-out highway episodes'); objects within "
             f"{abl['max_range_m']:g} m. Row {name!r}, seed {seed}, of the ablation in {ablation_dir} "
             f"({abl['steps']} steps, {threads} torch thread(s) in this run's training).")
    extra = f" --extra-data {','.join(abl['extra_data'])}" if abl.get("extra_data") else ""
    manifest = ship(run_dir, dest, config_file=config_file,
                    train_command=f"egoflow train --data {abl['data_dir']}{extra} --config {config_file} --out runs/{name}_s{seed} "
                                  f"--epochs 1000 --max-steps {abl['steps']} --seed {seed} --threads {threads}",
                    eval_command=f"egoflow open-loop --checkpoint {Path(dest) / 'model.pt'} --data {abl['data_dir']} --out OUT "
                                 f"--seed {seed} --threads 1",
                    held_out=summarise(res), small_dir=small_dir, latency=latency,
                    notes=notes, dataset_command=data_command(abl["data_dir"]))
    manifest["commands"]["ablation"] = abl["command"]
    (Path(dest) / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest
