"""Training loop for the FlowAD perception model (`egoflow train`).

`train(data_dir, config, out_dir, epochs, seed, threads)` trains on the training episodes of a
recorded dataset (whole episodes held out for validation, see `dataset.split_episodes`), shows a
tqdm progress bar, appends losses to OUT/losses.csv and plots them to OUT/losses.png, writes
OUT/last.pt (full training state, for resume) every `train.checkpoint_every` steps and at the end,
and OUT/model.pt (weights + embedded config + provenance) at the end. Rerunning with the same
OUT resumes from last.pt (the config must match).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import random
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from perception.config import PerceptionConfig, load_config, normalised_config_dict
from perception.dataset import open_dataset
from perception.model import CheckpointError, FlowADModel, count_parameters, save_checkpoint, warm_start


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _lr_factor(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _step_of(row: list[str]) -> int | None:
    """The step of a losses.csv row, None when unreadable (a line cut off by a kill)."""
    try:
        value = float(row[0])
    except (ValueError, IndexError):
        return None
    return int(value) if math.isfinite(value) else None


def plot_losses(csv_path: Path, png_path: Path) -> None:
    """Plot every loss column of losses.csv against the step (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = [int(r["step"]) for r in rows]
    keys = [k for k in rows[0] if k not in ("step", "epoch", "lr", "elapsed_s")]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for k in keys:
        vals = [float(r[k]) if r[k] not in ("", None) else np.nan for r in rows]
        ax.plot(steps, vals, label=k, lw=2.0 if k == "total" else 1.0)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def train(data_dir: str | Path, config: PerceptionConfig, out_dir: str | Path, epochs: int = 3, seed: int = 0,
          threads: int = 2, *, max_steps: int | None = None, resume: bool = True, progress: bool = True,
          command: str | None = None, extra_data: tuple[str | Path, ...] = (),
          init_from: str | Path | None = None) -> dict[str, Any]:
    """Train and return a summary {steps, epochs, wall_s, final_losses, train_frames, val_frames, ...}.

    data_dir: a dataset written by `egoflow collect`; out_dir: where losses.csv/png, last.pt and
    model.pt go; epochs: passes over the training episodes (max_steps caps the total); seed: all
    random choices; threads: torch CPU threads; extra_data: more datasets whose every episode is
    training data (data_dir's held-out split is unchanged); init_from: a trained checkpoint whose
    weights the run starts from (`perception.model.warm_start`: the config may add queries).
    """
    # Denormal floats late in training slow CPU kernels many-fold; flushing them is process-wide
    # processor state, so it is switched back off when training ends.
    torch.set_flush_denormal(True)
    try:
        return _train(data_dir, config, out_dir, epochs, seed, threads, max_steps=max_steps, resume=resume,
                      progress=progress, command=command, extra_data=tuple(extra_data), init_from=init_from)
    finally:
        torch.set_flush_denormal(False)


def training_data_identity(data_dir: str | Path, extra_data=()) -> dict[str, Any]:
    """What a run trains on (resolved paths): resuming or reusing a run on other data would mix
    two runs under one summary."""
    return {"data_dir": str(Path(data_dir).resolve()), "extra_data": [str(Path(d).resolve()) for d in extra_data]}


def _train(data_dir, config, out_dir, epochs, seed, threads, *, max_steps, resume, progress, command,
           extra_data=(), init_from=None) -> dict[str, Any]:
    torch.set_num_threads(threads)
    seed_everything(seed)
    tc = config.train
    train_ds, val_ds, manifest = open_dataset(data_dir, config.model.num_frames, val_fraction=tc.val_fraction,
                                               seed=tc.split_seed, extra_dirs=extra_data)
    if len(train_ds) == 0:
        raise ValueError(f"{data_dir}: no training frames after the episode split")
    out = Path(out_dir)
    gen = torch.Generator().manual_seed(seed)
    loader = DataLoader(train_ds, batch_size=tc.batch_size, shuffle=True, generator=gen, drop_last=False,
                        num_workers=0)
    steps_per_epoch = len(loader)
    total = epochs * steps_per_epoch if max_steps is None else min(max_steps, epochs * steps_per_epoch)

    data_identity = training_data_identity(data_dir, extra_data)
    model = FlowADModel(config)
    # Before the optimizer exists (it holds the parameters, not copies) and before a resume,
    # which overwrites the weights with the run's own and checks the warm start was the same.
    warm = warm_start(model, init_from, camera=manifest.get("camera"),
                      camera_source=f"{Path(data_dir) / 'manifest.json'}") if init_from is not None else None
    if warm is not None:
        data_identity = {**data_identity, "init_from": warm["sha256"]}
    out.mkdir(parents=True, exist_ok=True)  # only once the data (and the warm start) are known good
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, total, tc.warmup_steps))
    step, start_epoch = 0, 0
    state_path = out / "last.pt"
    if resume and state_path.is_file():
        blob = torch.load(state_path, map_location="cpu", weights_only=False)
        if normalised_config_dict(blob.get("config")) != config.to_dict():
            raise CheckpointError(f"{state_path} was written with a different config; use a new --out or the same config")
        if blob.get("data") is not None and blob["data"] != data_identity:
            differ = sorted(k for k in blob["data"].keys() | data_identity.keys() if blob["data"].get(k) != data_identity.get(k))
            raise CheckpointError(f"{state_path} was trained with another {', '.join(differ)} (other data or another "
                                  "--init-from); use a new --out or the same data and --init-from")
        model.load_state_dict(blob["model"])
        opt.load_state_dict(blob["optimizer"])
        sched.load_state_dict(blob["scheduler"])
        step, start_epoch = int(blob["step"]), int(blob["epoch"])
        gen.set_state(blob["loader_rng"])
        torch.set_rng_state(blob["torch_rng"])

    csv_path = out / "losses.csv"
    fieldnames: list[str] | None = None
    if csv_path.is_file() and step > 0:
        with open(csv_path, newline="") as f:
            reader = csv.reader(f)
            fieldnames = next(reader, None)
            logged = list(reader)
        # A run killed after its last checkpoint logged steps it will now train again: drop those
        # rows so the resumed log has every step once. A row cut off by the kill (wrong length or
        # no readable step) goes too.
        width = len(fieldnames or ())
        kept = [r for r in logged if len(r) == width and (k := _step_of(r)) is not None and k <= step]
        if fieldnames is not None and len(kept) != len(logged):
            tmp = csv_path.with_suffix(".tmp")
            with open(tmp, "w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(fieldnames)
                writer.writerows(kept)
            tmp.replace(csv_path)

    def save_state(epoch: int) -> None:
        tmp = state_path.with_suffix(".tmp")
        torch.save({"config": config.to_dict(), "data": data_identity, "model": model.state_dict(), "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(), "step": step, "epoch": epoch, "loader_rng": epoch_loader_rng,
                    "torch_rng": torch.get_rng_state()}, tmp)
        tmp.replace(state_path)

    t0 = time.perf_counter()
    bar = tqdm(total=total, initial=step, desc="train", disable=not progress, dynamic_ncols=True)
    last_losses: dict[str, float] = {}
    model.train()
    epoch = start_epoch
    done = step >= total
    epoch_loader_rng = gen.get_state()
    while not done and epoch < epochs:
        # Skip batches already seen in this epoch when resuming mid-epoch. The loader draws the
        # epoch's order from `gen` when it starts iterating, so a checkpoint keeps the state from
        # before that draw: a resumed run replays the same order and trains the same batches.
        skip = step - epoch * steps_per_epoch
        epoch_loader_rng = gen.get_state()
        for bi, batch in enumerate(loader):
            if bi < skip:
                continue
            out_m = model(batch)
            losses = model.loss(out_m, batch)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            opt.step()
            sched.step()
            step += 1
            last_losses = {k: float(v.detach()) for k, v in losses.items()}
            bar.update(1)
            bar.set_postfix(loss=f"{last_losses['total']:.3f}", ep=epoch)
            if step % tc.log_every == 0 or step == total:
                row = {"step": step, "epoch": epoch, "lr": sched.get_last_lr()[0],
                       "elapsed_s": round(time.perf_counter() - t0, 2), **last_losses}
                if fieldnames is None:
                    fieldnames = list(row)
                    with open(csv_path, "w", newline="") as f:
                        csv.DictWriter(f, fieldnames=fieldnames).writeheader()
                with open(csv_path, "a", newline="") as f:
                    csv.DictWriter(f, fieldnames=fieldnames, extrasaction="ignore").writerow(row)
            if step % tc.checkpoint_every == 0:
                save_state(epoch)
            if step >= total:
                done = True
                break
        else:
            epoch += 1
            continue
        break
    bar.close()
    wall = time.perf_counter() - t0
    save_state(epoch)
    if csv_path.is_file():
        plot_losses(csv_path, out / "losses.png")
    summary = {
        "steps": step, "epochs": epochs, "seed": seed, "threads": threads, "wall_s": round(wall, 1),
        "final_losses": last_losses, "train_frames": len(train_ds), "val_frames": len(val_ds),
        "train_episodes": [e.name for e in train_ds.episodes], "val_episodes": [e.name for e in val_ds.episodes],
        "parameters": count_parameters(model), "data_dir": str(data_dir),
        "extra_data": [str(d) for d in extra_data], "split_seed": tc.split_seed, "init_from": warm,
        # The rig the images were rendered with: a stack must render the same views to use the model.
        "camera": manifest.get("camera"),
        "command": command or " ".join(sys.argv),
    }
    save_checkpoint(out / "model.pt", model, extra=summary)
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Train the FlowAD perception model")
    ap.add_argument("--data", required=True)
    ap.add_argument("--config", default="configs/perception/flowad.toml")
    ap.add_argument("--out", required=True)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=None)
    args = ap.parse_args(argv)
    summary = train(args.data, load_config(args.config), args.out, args.epochs, args.seed, args.threads,
                    max_steps=args.max_steps)
    print(json.dumps({k: summary[k] for k in ("steps", "wall_s", "final_losses")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
