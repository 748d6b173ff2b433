"""report.html for an evaluate/demo folder: tables, bird's-eye trajectory plots, latency plot,
and an animated GIF of one episode (lanes, vehicles, the ego's plan)."""

from __future__ import annotations

import html
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from pipeline.results import LATENCY_STAGES, load_trace  # noqa: E402
from sims.scenarios import ScenarioEpisode, get_scenario  # noqa: E402


def lane_polylines(network, step_m: float = 2.0, max_len_m: float = 1200.0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(centre, left border, right border) polylines of every lane, for drawing."""
    out = []
    for _from, to_dict in network.graph.items():
        for _to, lanes in to_dict.items():
            for lane in lanes:
                length = min(lane.length, max_len_m)
                s = np.arange(0.0, length + step_m, step_m)
                centre = np.array([lane.position(x, 0.0) for x in s])
                w = lane.width_at(0.0) / 2
                left = np.array([lane.position(x, -w) for x in s])
                right = np.array([lane.position(x, w) for x in s])
                out.append((centre, left, right))
    return out


def _box(x, y, heading, length, width) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    local = np.array([[length / 2, -width / 2], [length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2]])
    return local @ np.array([[c, -s], [s, c]]).T + np.array([x, y])


def _draw_road(ax, lanes) -> None:
    for centre, left, right in lanes:
        poly = np.vstack([left, right[::-1]])
        ax.add_patch(Polygon(poly, closed=True, facecolor="#d9d9d9", edgecolor="none", zorder=0))
        ax.plot(left[:, 0], left[:, 1], color="white", lw=0.6, zorder=1)
        ax.plot(right[:, 0], right[:, 1], color="white", lw=0.6, zorder=1)


def _road_for(scenario: str, seed: int):
    ep = ScenarioEpisode(get_scenario(scenario), seed)
    try:
        return lane_polylines(ep.env.unwrapped.road.network)
    finally:
        ep.close()


def _bounds(trace) -> tuple[float, float, float, float]:
    ego = trace["ego"]
    xmin, xmax = ego[:, 0].min() - 25, ego[:, 0].max() + 25
    ymin, ymax = ego[:, 1].min() - 25, ego[:, 1].max() + 25
    return xmin, xmax, ymin, ymax


def plot_trajectories(out_dir: Path, scenario: str, episodes: list[dict]) -> Path | None:
    """Bird's-eye view of every episode's ego path in one scenario (crashes marked)."""
    traces = [(e, load_trace(out_dir, e)) for e in episodes]
    traces = [(e, t) for e, t in traces if t is not None and len(t["ego"])]
    if not traces:
        return None
    lanes = _road_for(scenario, traces[0][0]["seed"])
    fig, ax = plt.subplots(figsize=(9, 4.5))
    _draw_road(ax, lanes)
    bounds = np.array([_bounds(t) for _, t in traces])
    first_e, first_t = traces[0]
    others = first_t["others"]
    for j in range(others.shape[1]):
        xy = others[:, j, 1:3]
        ok = np.isfinite(xy[:, 0])
        if ok.sum() > 1:
            ax.plot(xy[ok, 0], xy[ok, 1], color="#7f7f7f", lw=0.6, alpha=0.7, zorder=2)
    for e, t in traces:
        ego = t["ego"]
        line, = ax.plot(ego[:, 0], ego[:, 1], lw=1.6, zorder=3, label=f"seed {e['seed']}")
        if e["crashed"]:
            k = min(e["crash_step"] or len(ego) - 1, len(ego) - 1)
            ax.plot(ego[k, 0], ego[k, 1], "x", color="red", ms=9, mew=2, zorder=4)
    ax.set_xlim(bounds[:, 0].min(), bounds[:, 1].max())
    ax.set_ylim(bounds[:, 3].max(), bounds[:, 2].min())  # highway-env's y grows downward on screen
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(f"{scenario}: ego paths (grey: other vehicles of seed {first_e['seed']}; x: crash)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m] (right is down)")
    ax.legend(fontsize=7, loc="upper right", ncol=2)
    fig.tight_layout()
    path = out_dir / f"bev_{scenario}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_latency(out_dir: Path, summary: dict) -> Path:
    stages = [s for s in LATENCY_STAGES if summary["latency_ms"].get(s, {}).get("median") is not None]
    med = [summary["latency_ms"][s]["median"] for s in stages]
    p95 = [summary["latency_ms"][s]["p95"] for s in stages]
    fig, ax = plt.subplots(figsize=(6, 3))
    x = np.arange(len(stages))
    ax.bar(x - 0.2, med, 0.4, label="median")
    ax.bar(x + 0.2, p95, 0.4, label="p95")
    ax.set_xticks(x, stages)
    ax.set_ylabel("ms per frame")
    ax.set_title(f"stack '{summary['stack']}': latency per stage")
    ax.legend()
    fig.tight_layout()
    path = out_dir / "latency.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _camera_mosaic(rig, trace, i: int) -> np.ndarray:
    """The six camera views re-rendered from the recorded ground truth of frame i, as a
    (2H, 3W, 3) mosaic: FL F FR on top, BL B BR below."""
    from sims.types import VehicleState

    def state(vid, x, y, h, length, width):
        return VehicleState(int(vid), float(x), float(y), float(h), 0.0, 0.0, 0.0, float(length), float(width), None, True, False)

    e = trace["ego"][i]
    ego = state(0, e[0], e[1], e[2], 5.0, 2.0)
    others = tuple(state(*row) for row in trace["others"][i] if np.isfinite(row[1]))
    img = rig.render(ego, others).images  # (6, H, W, 3) ring order F, FR, BR, B, BL, FL
    top = np.concatenate([img[5], img[0], img[1]], axis=1)
    bottom = np.concatenate([img[4], img[3], img[2]], axis=1)
    return np.concatenate([top, bottom], axis=0)


def episode_gif(out_dir: Path, episode: dict, every: int = 2, max_frames: int = 150,
                camera: dict | None = None) -> Path | None:
    """Animated episode: the six camera views (re-rendered from the recorded world with the run's
    rig `camera`, a CameraRigConfig as a dict; the default rig without it) above a bird's-eye view
    following the ego with lanes, true boxes (blue), the boxes the planner saw (red outlines:
    tracks for the full stack) and the 3 s plan (red line)."""
    import imageio.v2 as imageio

    from sims.camera import CameraRig, CameraRigConfig

    trace = load_trace(out_dir, episode)
    if trace is None or len(trace["ego"]) == 0:
        return None
    ep = ScenarioEpisode(get_scenario(episode["scenario"]), episode["seed"])
    try:
        network = ep.env.unwrapped.road.network
        lanes = lane_polylines(network)
        rig = CameraRig(CameraRigConfig(**camera) if camera else None)
        rig.prepare(network)
        ego, others, plans, commands = trace["ego"], trace["others"], trace["plans"], trace["commands"]
        perceived = trace.get("perceived", np.zeros((len(ego), 0, 5)))
        fig = plt.figure(figsize=(6.4, 5.6), dpi=80)
        ax_cam = fig.add_axes([0.0, 0.52, 1.0, 0.42])
        ax = fig.add_axes([0.02, 0.02, 0.96, 0.48])
        images = []
        idx = list(range(0, len(ego), every))[:max_frames]
        for i in idx:
            ax.clear()
            ax_cam.clear()
            ax_cam.imshow(_camera_mosaic(rig, trace, i))
            ax_cam.set_axis_off()
            _draw_road(ax, lanes)
            for j in range(others.shape[1]):
                vid, x, y, h, L, W = others[i, j]
                if np.isfinite(x):
                    ax.add_patch(Polygon(_box(x, y, h, L, W), closed=True, facecolor="#4c72b0", edgecolor="black", lw=0.5, zorder=3))
            for x, y, h, L, W in perceived[i]:
                if np.isfinite(x):
                    ax.add_patch(Polygon(_box(x, y, h, L, W), closed=True, fill=False, edgecolor="#c44e52", lw=1.0, ls="--", zorder=4))
            ax.add_patch(Polygon(_box(ego[i, 0], ego[i, 1], ego[i, 2], 5.0, 2.0), closed=True, facecolor="#dd8452", edgecolor="black", lw=0.8, zorder=4))
            plan = plans[i]
            ok = np.isfinite(plan[:, 0])
            ax.plot(plan[ok, 0], plan[ok, 1], color="#c44e52", lw=1.5, zorder=5)
            span = max(30.0, 2.5 * ego[i, 3] + 20)
            ax.set_xlim(ego[i, 0] - span * 0.6, ego[i, 0] + span * 1.4)
            ax.set_ylim(ego[i, 1] + span * 0.5, ego[i, 1] - span * 0.5)
            ax.set_aspect("equal", adjustable="box")
            ax.set_xticks([])
            ax.set_yticks([])
            crashed = bool(trace["crashed"][i])
            fig.suptitle(f"{episode['stack']} | {episode['scenario']} seed {episode['seed']} | t={i / 10:.1f}s | {commands[i]} | v={ego[i, 3]:.1f} m/s" + (" | CRASH" if crashed else ""), fontsize=8, y=0.99)
            fig.canvas.draw()
            images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
        plt.close(fig)
    finally:
        ep.close()
    path = out_dir / f"episode_{episode['scenario']}_{episode['seed']}.gif"
    imageio.mimsave(path, images, duration=0.1 * every, loop=0)
    return path


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items())
    return html.escape(str(v))


def _commands_text(episode: dict) -> str:
    parts = []
    for c in episode["commands"]:
        frames = "/".join(str(c["response_frames"][q]) for q in ("q1", "q2", "q3"))
        parts.append(f"{c['command']}@{c['step']}: {frames}")
    return ", ".join(parts)


HEADLINE = ("collision_rate", "fcp_diamond", "route_completion", "progress_m", "mean_speed", "comfort_rate", "min_ttc_s", "offroad_rate", "driving_score")


def metrics_table_rows(summary: dict) -> list[tuple[str, dict]]:
    rows = [("all", summary["metrics"])]
    rows += [(name, m) for name, m in summary["per_scenario"].items()]
    return rows


def markdown_table(summary: dict) -> str:
    cols = ["scenario", "episodes", *HEADLINE]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for name, m in metrics_table_rows(summary):
        n = summary["episodes"] if name == "all" else m.get("episodes")
        fcp = m.get("fcp_diamond") or {}
        cells = [name, str(n)]
        for c in HEADLINE:
            v = m.get(c)
            if c == "fcp_diamond":
                cells.append("/".join(_fmt(fcp.get(q)) for q in ("q1", "q2", "q3")) + f" (avg {_fmt(fcp.get('avg'))})")
            else:
                cells.append(_fmt(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_report(out_dir: Path, summary: dict, episodes: list[dict]) -> Path:
    out_dir = Path(out_dir)
    images = []
    for name in summary["scenarios"]:
        p = plot_trajectories(out_dir, name, [e for e in episodes if e["scenario"] == name])
        if p is not None:
            images.append((f"Bird's-eye view: {name}", p.name))
    lat = plot_latency(out_dir, summary)
    images.append(("Latency per stage", lat.name))
    gif = None
    if episodes:
        chosen = sorted(episodes, key=lambda e: (summary["scenarios"].index(e["scenario"]) if e["scenario"] in summary["scenarios"] else 99, e["seed"]))[0]
        gif = episode_gif(out_dir, chosen, camera=(summary.get("config") or {}).get("camera"))
    rows = []
    for name, m in metrics_table_rows(summary):
        fcp = m.get("fcp_diamond") or {}
        cells = "".join(
            f"<td>{_fmt(m.get(c)) if c != 'fcp_diamond' else '/'.join(_fmt(fcp.get(q)) for q in ('q1', 'q2', 'q3'))}</td>" for c in HEADLINE
        )
        rows.append(f"<tr><th>{html.escape(name)}</th>{cells}</tr>")
    header = "".join(f"<th>{c}</th>" for c in HEADLINE)
    lat_rows = "".join(
        f"<tr><th>{s}</th><td>{_fmt(v['median'])}</td><td>{_fmt(v['p95'])}</td></tr>" for s, v in summary["latency_ms"].items()
    )
    ep_rows = "".join(
        f"<tr><td>{html.escape(e['scenario'])}</td><td>{e['seed']}</td><td>{e['steps']}</td><td>{html.escape(e['end_reason'])}</td>"
        f"<td>{_fmt(e['crashed'])}</td><td>{_fmt(e['route_completion'])}</td><td>{_fmt(e['mean_speed'])}</td>"
        f"<td>{_fmt(e['comfortable'])}</td><td>{html.escape(_commands_text(e))}</td></tr>"
        for e in episodes
    )
    never = "".join(
        f"<li>{html.escape(n['scenario'])} seed {n['seed']}: {html.escape(n['command'])} at step {n['step']}: {html.escape(n['reason'])}</li>"
        for n in summary.get("never_complied_commands", [])
    ) or "<li>none</li>"
    figs = "".join(f"<figure><img src='{html.escape(p)}'><figcaption>{html.escape(t)}</figcaption></figure>" for t, p in images)
    gif_html = f"<h2>Episode animation</h2><img src='{html.escape(gif.name)}'>" if gif else ""
    doc = f"""<!doctype html><html><head><meta charset='utf-8'><title>egoflow report: {html.escape(summary['stack'])}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}} table{{border-collapse:collapse;margin:1em 0}}
td,th{{border:1px solid #ccc;padding:4px 8px;font-size:13px;text-align:right}} img{{max-width:100%}} figure{{margin:1em 0}}</style></head><body>
<h1>egoflow evaluation: stack <code>{html.escape(summary['stack'])}</code></h1>
<p>{summary['episodes']} episodes, scenarios {html.escape(', '.join(summary['scenarios']))}, seeds from {summary['seed']}.
FCP-diamond is in frames (q = 1/2/3 consecutive complying frames); see notes/metrics.md for every definition.</p>
<h2>Metrics</h2><table><tr><th>scenario</th>{header}</tr>{''.join(rows)}</table>
<h2>Commands never complied with (q = 1)</h2><ul>{never}</ul>
<h2>Latency (ms per frame)</h2><table><tr><th>stage</th><th>median</th><th>p95</th></tr>{lat_rows}</table>
{gif_html}
<h2>Pictures</h2>{figs}
<h2>Episodes</h2><table><tr><th>scenario</th><th>seed</th><th>steps</th><th>end</th><th>crashed</th><th>route</th><th>mean speed</th><th>comfortable</th><th>commands: FCP-diamond q1/q2/q3</th></tr>{ep_rows}</table>
</body></html>"""
    path = out_dir / "report.html"
    path.write_text(doc)
    return path
