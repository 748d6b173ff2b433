"""`egoflow compare DIR DIR ... --out DIR`: side-by-side tables (Markdown, HTML) of evaluation
folders (`DIR+DIR` pools folders of one stack into one column) with the spread across seeded episodes, and the plots a person would rather look at:
metric bars with error bars, FCP-diamond distributions, the same seeded episode overlaid under
each stack, latency per stage."""

from __future__ import annotations

import html
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.report import _draw_road, _road_for  # noqa: E402
from pipeline.results import (  # noqa: E402
    LATENCY_STAGES,
    ResultsError,
    describe_differences,
    load_trace,
    normalised_run_config,
    torch_threads_of,
    trace_latency,
    write_json,
)

# (metric, per-episode value, "higher is better")
EPISODE_VALUES = {
    "collision_rate": (lambda e: float(e["crashed"]), False),
    "route_completion": (lambda e: e["route_completion"], True),
    "progress_m": (lambda e: e["progress_m"], True),
    "mean_speed": (lambda e: e["mean_speed"], True),
    "comfort_rate": (lambda e: float(e["comfortable"]), True),
    "offroad_rate": (lambda e: float(e["offroad"]), False),
    "driving_score": (lambda e: e["driving_score"], True),
    "fcp_diamond_q1": (lambda e: _mean_or_nan([c["response_frames"]["q1"] for c in e["commands"]]), False),
    "fcp_diamond_q3": (lambda e: _mean_or_nan([c["response_frames"]["q3"] for c in e["commands"]]), False),
}


def _mean_or_nan(values) -> float:
    return float(np.mean(values)) if values else float("nan")


def load_result_folder(folder: Path) -> tuple[dict, list[dict]]:
    """(summary, episodes) of an evaluate folder; a missing or malformed file is named."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ResultsError(f"{folder}: no such result folder")
    summary_path, episodes_path = folder / "summary.json", folder / "episodes.jsonl"
    for path in (summary_path, episodes_path):
        if not path.is_file():
            raise ResultsError(f"{path}: missing (is {folder} an egoflow evaluate folder?)")
    try:
        summary = json.loads(summary_path.read_text())
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{summary_path}: malformed JSON ({exc})") from None
    episodes = []
    for n, line in enumerate(episodes_path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            episodes.append(json.loads(line))
        except json.JSONDecodeError:
            raise ResultsError(f"{episodes_path}: line {n} is malformed JSON") from None
    for key in ("stack", "scenarios", "metrics"):
        if key not in summary:
            raise ResultsError(f"{summary_path}: lacks '{key}'")
    for n, e in enumerate(episodes, 1):
        missing = [k for k in ("scenario", "seed", "crashed", "commands", "route_completion") if k not in e]
        if missing:
            raise ResultsError(f"{episodes_path}: episode {n} lacks {', '.join(missing)}")
    return summary, episodes


def parse_group(spec) -> tuple[Path, ...]:
    """One column of a comparison: an evaluate folder, or several joined with '+' (chunks of
    seeds of one stack run apart, pooled into one column). An existing folder whose name holds
    a '+' is that folder."""
    if Path(str(spec)).exists():
        return (Path(str(spec)),)
    parts = tuple(Path(p) for p in str(spec).split("+") if p)
    if not parts:
        raise ResultsError(f"compare: '{spec}' names no result folder")
    return parts


def _as_group(column) -> tuple[Path, ...]:
    """A comparison column as a tuple of folders: one folder, or the folders pooled."""
    return (Path(column),) if isinstance(column, (str, Path)) else tuple(Path(p) for p in column)


def load_result_group(parts) -> tuple[dict, list[dict], list[Path]]:
    """(summary, episodes, the folder of each episode) of one or more evaluate folders, pooled.
    The folders must hold one stack run with one config (seed chunks of one evaluate command),
    and no episode (scenario, seed) may be in two. A pooled summary's scenarios are in
    first-seen order; its latency per stage is computed from every episode's frames
    (`pipeline.results.trace_latency`, as for one folder); its "metrics" maps each folder to its own."""
    parts = _as_group(parts)
    loaded = [load_result_folder(p) for p in parts]
    if len(loaded) == 1:
        summary, episodes = loaded[0]
        return summary, episodes, [parts[0]] * len(episodes)
    name = "+".join(map(str, parts))
    stacks = {summary["stack"] for summary, _ in loaded}
    if len(stacks) > 1:
        raise ResultsError(f"compare: {name} pools different stacks ({', '.join(sorted(stacks))})")
    # A folder written before a config key existed counts as that key's old value.
    configs = [normalised_run_config(summary.get("config"), tuple(stacks)) for summary, _ in loaded]
    for part, config in zip(parts[1:], configs[1:]):
        if config != configs[0]:
            shown = describe_differences(configs[0], config) if isinstance(config, dict) and isinstance(configs[0], dict) else "config missing"
            raise ResultsError(
                f"compare: {name} pools folders run with different configs ({parts[0]} -> {part}: {shown}; pool seed chunks of one command only)"
            )
    episodes, where, seen, scenarios = [], [], {}, []
    for folder, (summary, eps) in zip(parts, loaded):
        for sc in summary["scenarios"]:
            if sc not in scenarios:
                scenarios.append(sc)
        for e in eps:
            key = (e["scenario"], e["seed"])
            if key in seen:
                raise ResultsError(f"compare: {e['scenario']} seed {e['seed']} is in both {seen[key]} and {folder}")
            seen[key] = folder
            episodes.append(e)
            where.append(folder)
    summary = {"stack": stacks.pop(), "scenarios": scenarios, "latency_ms": trace_latency(zip(where, episodes)), "config": configs[0],
               "metrics": {str(folder): summary["metrics"] for folder, (summary, _) in zip(parts, loaded)}}
    return summary, episodes, where


def _stats(values: list[float]) -> dict:
    arr = np.asarray([v for v in values if np.isfinite(v)], dtype=float)
    if arr.size == 0:
        return {"mean": None, "std": None, "ci95": None, "n": 0}
    std = float(arr.std(ddof=1)) if arr.size > 1 else 0.0
    return {"mean": float(arr.mean()), "std": std, "ci95": 1.96 * std / np.sqrt(arr.size), "n": int(arr.size)}


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (95 % at z = 1.96) for k events in n trials, e.g. crashed episodes.

    A crash rate from a few dozen episodes is a rough number (the interval for 5 of 80 runs from
    0.03 to 0.14); printing it beside the rate keeps a ratio of two such rates from being read as
    precise. n = 0 gives (nan, nan)."""
    if n <= 0:
        return float("nan"), float("nan")
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval needs 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def _crash_counts(episodes: list[dict]) -> dict:
    k, n = sum(bool(e["crashed"]) for e in episodes), len(episodes)
    lo, hi = wilson_interval(k, n)
    return {"crashed": k, "episodes": n, "rate": k / n if n else None, "wilson95": [lo, hi] if n else None}


def comparison(folders: list) -> dict:
    """Each entry of folders is a column: a folder, or a tuple of folders pooled (parse_group)."""
    stacks = []
    for group in folders:
        summary, episodes, _ = load_result_group(group)
        group = _as_group(group)
        folder = "+".join(str(p) for p in group)
        label = Path(group[0]).name + (f" +{len(group) - 1}" if len(group) > 1 else "")
        scenarios = summary["scenarios"]
        rows = {"all": {m: _stats([fn(e) for e in episodes]) for m, (fn, _) in EPISODE_VALUES.items()}}
        for sc in scenarios:
            sub = [e for e in episodes if e["scenario"] == sc]
            rows[sc] = {m: _stats([fn(e) for e in sub]) for m, (fn, _) in EPISODE_VALUES.items()}
        stacks.append({"folder": folder, "label": label, "stack": summary["stack"], "scenarios": scenarios, "episodes": len(episodes),
                       "rows": rows, "crashes": _crash_counts(episodes), "latency_ms": summary.get("latency_ms", {}),
                       "torch_threads": torch_threads_of(episodes), "summary_metrics": summary["metrics"]})
    names = [s["stack"] for s in stacks]
    if len(set(names)) != len(names):
        # Same stack twice (e.g. feedback on/off): tell them apart by folder name.
        for s in stacks:
            s["stack"] = f"{s['stack']} ({s['label']})"
    return {"stacks": stacks}


def _cell(st: dict) -> str:
    if st["mean"] is None:
        return "–"
    return f"{st['mean']:.3f} ± {st['std']:.3f}"


def markdown(comp: dict) -> str:
    stacks = comp["stacks"]
    scenarios = ["all"] + sorted({sc for s in stacks for sc in s["scenarios"]}, key=lambda x: (x != "all", x))
    lines = []
    for sc in scenarios:
        lines.append(f"\n**{sc}** (mean ± std over episodes)\n")
        lines.append("| metric | " + " | ".join(s["stack"] for s in stacks) + " |")
        lines.append("|---|" + "---|" * len(stacks))
        for m in EPISODE_VALUES:
            lines.append(f"| {m} | " + " | ".join(_cell(s["rows"][sc][m]) if sc in s["rows"] else "–" for s in stacks) + " |")
    lines.append("\n**crashed episodes, all scenarios (95 % Wilson interval of the rate)**\n")
    lines.append("| stack | crashed / episodes | rate | 95 % interval |")
    lines.append("|---|---|---|---|")
    for s in stacks:
        c = s["crashes"]
        rate = "–" if c["rate"] is None else f"{c['rate']:.3f}"
        ci = "–" if c["wilson95"] is None else f"{c['wilson95'][0]:.3f}-{c['wilson95'][1]:.3f}"
        lines.append(f"| {s['stack']} | {c['crashed']} / {c['episodes']} | {rate} | {ci} |")
    lines.append("\n**latency per frame [ms] (median / p95)**\n")
    lines.append("| stage | " + " | ".join(s["stack"] for s in stacks) + " |")
    lines.append("|---|" + "---|" * len(stacks))
    for stage in LATENCY_STAGES:
        cells = []
        for s in stacks:
            v = s["latency_ms"].get(stage) or {}
            cells.append("–" if v.get("median") is None else f"{v['median']:.1f} / {v['p95']:.1f}")
        lines.append(f"| {stage} | " + " | ".join(cells) + " |")
    # The perception's thread count: auto resolves per machine and --workers, so say what ran.
    lines.append("| torch threads | " + " | ".join(", ".join(map(str, s["torch_threads"])) or "–" for s in stacks) + " |")
    return "\n".join(lines) + "\n"


# Metrics whose per-episode value is 0 or 1: their interval is a binomial one.
RATE_METRICS = ("collision_rate", "comfort_rate", "offroad_rate")


def bar_error(row: dict, metric: str) -> tuple[float, float]:
    """Error bar (below, above the mean) of one aggregated row: the Wilson interval for a rate
    (the normal one runs below 0 at a few crashes in 80 episodes), else mean +- ci95."""
    if row["mean"] is None:
        return 0.0, 0.0
    if metric in RATE_METRICS:
        lo, hi = wilson_interval(int(round(row["mean"] * row["n"])), row["n"])
        return max(row["mean"] - lo, 0.0), max(hi - row["mean"], 0.0)
    return row["ci95"] or 0.0, row["ci95"] or 0.0


def plot_bars(comp: dict, out: Path) -> Path:
    stacks = comp["stacks"]
    metrics = list(EPISODE_VALUES)
    # Labels are "stack (run folder)": with many runs they need room and a slant to stay legible.
    fig, axes = plt.subplots(3, 3, figsize=(12, 9 + 0.25 * max(len(stacks) - 4, 0)))
    for ax, m in zip(axes.flat, metrics):
        means = [s["rows"]["all"][m]["mean"] or 0.0 for s in stacks]
        errs = np.array([bar_error(s["rows"]["all"][m], m) for s in stacks]).T  # (2, stacks): below, above
        ax.bar(range(len(stacks)), means, yerr=errs, capsize=4, color=[f"C{i}" for i in range(len(stacks))])
        ax.set_xticks(range(len(stacks)), [s["stack"] for s in stacks], rotation=35, ha="right", rotation_mode="anchor", fontsize=7)
        better = "higher" if EPISODE_VALUES[m][1] else "lower"
        ax.set_title(f"{m} ({better} is better)", fontsize=9)
    fig.suptitle("All scenarios: mean with 95% confidence interval over episodes (Wilson for the rates)")
    fig.tight_layout()
    path = out / "metrics_bars.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_fcp(comp: dict, folders: list[Path], out: Path) -> Path:
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5), sharey=True)
    for i, folder in enumerate(folders):
        _, episodes, _ = load_result_group(folder)
        for ax, q in zip(axes, ("q1", "q2", "q3")):
            vals = [c["response_frames"][q] for e in episodes for c in e["commands"]]
            ax.hist(vals, bins=np.arange(0, 52, 2), alpha=0.5, label=comp["stacks"][i]["stack"], color=f"C{i}")
            ax.set_title(f"FCP-diamond {q} [frames]")
    axes[0].set_ylabel("commands")
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    path = out / "fcp_diamond.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_overlay(comp: dict, folders: list[Path], out: Path) -> list[Path]:
    """Per scenario, the lowest common seed's ego path under every stack."""
    paths = []
    loaded = [load_result_group(f) for f in folders]
    scenarios = sorted({e["scenario"] for _, eps, _ in loaded for e in eps})
    for sc in scenarios:
        seeds = [set(e["seed"] for e in eps if e["scenario"] == sc) for _, eps, _ in loaded]
        common = set.intersection(*seeds) if seeds else set()
        if not common:
            continue
        seed = min(common)
        fig, ax = plt.subplots(figsize=(9, 4))
        _draw_road(ax, _road_for(sc, seed))
        lo, hi = np.array([np.inf, np.inf]), np.array([-np.inf, -np.inf])
        for i, (_, eps, where) in enumerate(loaded):
            j = next(j for j, e in enumerate(eps) if e["scenario"] == sc and e["seed"] == seed)
            e = eps[j]
            trace = load_trace(where[j], e)
            if trace is None:
                continue
            ego = trace["ego"]
            ax.plot(ego[:, 0], ego[:, 1], lw=1.8, color=f"C{i}", label=comp["stacks"][i]["stack"] + (" (crash)" if e["crashed"] else ""))
            if e["crashed"]:
                ax.plot(ego[-1, 0], ego[-1, 1], "x", color="red", ms=9, mew=2)
            lo, hi = np.minimum(lo, ego[:, :2].min(0)), np.maximum(hi, ego[:, :2].max(0))
        if not np.all(np.isfinite(lo)):
            plt.close(fig)
            continue
        ax.set_xlim(lo[0] - 20, hi[0] + 20)
        ax.set_ylim(hi[1] + 20, lo[1] - 20)
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(f"{sc}, seed {seed}: the same episode under each stack")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"overlay_{sc}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_latency(comp: dict, out: Path) -> Path:
    stacks = comp["stacks"]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    width = 0.8 / max(len(stacks), 1)
    x = np.arange(len(LATENCY_STAGES))
    for i, s in enumerate(stacks):
        med = [(s["latency_ms"].get(st) or {}).get("median") or 0.0 for st in LATENCY_STAGES]
        ax.bar(x + i * width, med, width, label=s["stack"], color=f"C{i}")
    ax.set_xticks(x + width * (len(stacks) - 1) / 2, LATENCY_STAGES)
    ax.set_ylabel("median ms per frame")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "latency_stages.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run_compare(folders: list[Path], out: Path) -> dict:
    if len(folders) < 1:
        raise ValueError("compare: give at least one result folder")
    comp = comparison(folders)  # validates every folder before anything is written
    out.mkdir(parents=True, exist_ok=True)
    md = markdown(comp)
    (out / "comparison.md").write_text(md)
    write_json(out / "comparison.json", comp)
    images = [plot_bars(comp, out), plot_fcp(comp, folders, out), plot_latency(comp, out)] + plot_overlay(comp, folders, out)
    table_html = _md_tables_to_html(md)
    figs = "".join(f"<figure><img src='{html.escape(p.name)}'></figure>" for p in images)
    (out / "comparison.html").write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>egoflow comparison</title><style>body{font-family:sans-serif;margin:2em;max-width:1300px}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}img{max-width:100%}</style></head><body>"
        f"<h1>egoflow comparison</h1><p>{html.escape(', '.join(s['stack'] + ' (' + str(s['episodes']) + ' episodes)' for s in comp['stacks']))}</p>"
        f"{table_html}{figs}</body></html>"
    )
    return comp


def _md_tables_to_html(md: str) -> str:
    out, in_table = [], False
    for line in md.splitlines():
        if line.startswith("|") and not line.startswith("|---"):
            cells = [html.escape(c.strip()) for c in line.strip("|").split("|")]
            if not in_table:
                out.append("<table>")
                in_table = True
                out.append("<tr>" + "".join(f"<th>{c}</th>" for c in cells) + "</tr>")
            else:
                out.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        elif line.startswith("|---"):
            continue
        else:
            if in_table:
                out.append("</table>")
                in_table = False
            if line.strip().startswith("**"):
                out.append(f"<h3>{html.escape(line.strip().strip('*'))}</h3>".replace("** (", " ("))
    if in_table:
        out.append("</table>")
    return "\n".join(out)
