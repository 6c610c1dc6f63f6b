"""Draw the GP2E dashboards as one PNG from a live Prometheus: every panel's queries, Grafana-like.

Grafana itself need not be installed: each panel's PromQL runs against Prometheus's HTTP API over the
chosen time range and is plotted with matplotlib (per-series units, right axes and confidence bands
as the panel's overrides say), stat panels as their last value, the stage-switch annotation as
dashed orange lines. Used for the README's dashboard picture of a real run.

    .venv/bin/python deploy/grafana/snapshot.py --prometheus http://127.0.0.1:9090 --minutes 10 \\
        --output docs/dashboard.png
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

DASHBOARD_DIR = Path(__file__).resolve().parent / "dashboards"
DASHBOARD_FILES = ("training.json", "evaluation.json", "actors.json")
COLUMNS = 4


def prometheus_api(base_url: str, endpoint: str, params: dict[str, str], timeout: float = 10.0) -> list[dict]:
    """``result`` of one Prometheus HTTP API call; a failed query raises with Prometheus's message."""
    url = f"{base_url.rstrip('/')}/api/v1/{endpoint}?{urllib.parse.urlencode(params)}"
    with urllib.request.urlopen(url, timeout=timeout) as response:
        body = json.load(response)
    if body.get("status") != "success":
        raise RuntimeError(f"Prometheus query {params.get('query')!r} failed: {body.get('error')}")
    return body["data"]["result"]


def query_range(base_url: str, expr: str, start: float, end: float, step: float) -> list[dict]:
    return prometheus_api(base_url, "query_range",
                          {"query": expr, "start": f"{start:.3f}", "end": f"{end:.3f}", "step": f"{step:g}"})


def legend_text(legend_format: str, labels: dict[str, str]) -> str:
    """Grafana's ``{{label}}`` legend templates filled from a series' labels."""
    return re.sub(r"\{\{\s*(\w+)\s*\}\}", lambda match: labels.get(match.group(1), ""), legend_format).strip()


def panels_of(dashboard: dict) -> list[dict]:
    return [panel for panel in dashboard["panels"] if panel.get("type") in ("timeseries", "stat")]


def annotation_times(base_url: str, dashboard: dict, start: float, end: float, step: float) -> list[float]:
    """Times where an annotation query is non-empty, one per run of consecutive points."""
    times: list[float] = []
    for annotation in dashboard.get("annotations", {}).get("list", []):
        for result in query_range(base_url, annotation["expr"], start, end, step):
            previous = None
            for timestamp, _value in result["values"]:
                if previous is None or timestamp - previous > 2 * step:
                    times.append(float(timestamp))
                previous = timestamp
    return sorted(times)


UNIT_SCALE = {"percentunit": 100.0}
UNIT_LABEL = {"percentunit": "%", "percent": "%", "s": "s", "bytes": "bytes"}


def series_overrides(panel: dict) -> dict[str, dict]:
    """Per-series field overrides by display name (unit, right axis, band fill), as Grafana applies them."""
    overrides = {}
    for override in panel.get("fieldConfig", {}).get("overrides", []):
        if override["matcher"]["id"] == "byName":
            overrides[override["matcher"]["options"]] = {prop["id"]: prop.get("value")
                                                         for prop in override["properties"]}
    return overrides


def draw_stat(axes, base_url: str, panel: dict, start: float, end: float, step: float) -> None:
    unit = panel.get("fieldConfig", {}).get("defaults", {}).get("unit", "short")
    results = [result for target in panel["targets"]
               for result in query_range(base_url, target["expr"], start, end, step)]
    values = [float(result["values"][-1][1]) * UNIT_SCALE.get(unit, 1.0) for result in results]
    suffix = f" {UNIT_LABEL[unit]}" if unit in UNIT_LABEL else ""
    text = "no data" if not values else ", ".join(f"{value:.3g}{suffix}" for value in values)
    axes.text(0.5, 0.45, text, ha="center", va="center", fontsize=16, transform=axes.transAxes)
    axes.set_xticks([])
    axes.set_yticks([])


def draw_timeseries(axes, base_url: str, panel: dict, start: float, end: float, step: float,
                    switches: list[float]) -> None:
    default_unit = panel.get("fieldConfig", {}).get("defaults", {}).get("unit", "short")
    overrides = series_overrides(panel)
    right_axes = None
    lines: dict[str, tuple[list[float], list[float]]] = {}
    handles = []
    for target in panel["targets"]:
        for result in query_range(base_url, target["expr"], start, end, step):
            name = legend_text(target.get("legendFormat", ""), result["metric"])[:40]
            override = overrides.get(name, {})
            unit = override.get("unit", default_unit)
            scale = UNIT_SCALE.get(unit, 1.0)
            times = [(float(t) - start) / 60.0 for t, _ in result["values"]]
            values = [float(v) * scale for _, v in result["values"]]
            values = [math.nan if math.isinf(v) else v for v in values]
            target_axes = axes
            if override.get("custom.axisPlacement") == "right":
                right_axes = right_axes or axes.twinx()
                right_axes.tick_params(labelsize=6)
                target_axes = right_axes
            width = override.get("custom.lineWidth", 1.2) or 0.4
            (line,) = target_axes.plot(times, values, linewidth=width, label=name, drawstyle="steps-post")
            handles.append(line)
            lines[name] = (times, values)
    for name, override in overrides.items():
        below = override.get("custom.fillBelowTo")
        if name in lines and below in lines and len(lines[name][1]) == len(lines[below][1]):
            axes.fill_between(lines[name][0], lines[below][1], lines[name][1], step="post", alpha=0.25)
    for switch in switches:
        axes.axvline((switch - start) / 60.0, color="orange", linestyle="--", linewidth=1.0)
    axes.set_xlim(0, (end - start) / 60.0)
    axes.set_xlabel("minutes", fontsize=6)
    if default_unit in UNIT_LABEL:
        axes.set_ylabel(UNIT_LABEL[default_unit], fontsize=6)
    if handles:
        axes.legend(handles=handles, fontsize=5, loc="best")
    else:
        axes.text(0.5, 0.5, "no data", ha="center", va="center", transform=axes.transAxes)


def draw_panel(axes, base_url: str, panel: dict, start: float, end: float, step: float,
               switches: list[float]) -> None:
    axes.set_title(panel["title"], fontsize=8, loc="left")
    axes.tick_params(labelsize=6)
    if panel["type"] == "stat":
        draw_stat(axes, base_url, panel, start, end, step)
    else:
        draw_timeseries(axes, base_url, panel, start, end, step, switches)


def snapshot(base_url: str, start: float, end: float, output: Path,
             dashboard_files: tuple[str, ...] = DASHBOARD_FILES, dashboard_dir: Path = DASHBOARD_DIR) -> Path:
    """Write ``output`` (PNG): each dashboard's panels in a grid under the dashboard's title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dashboards = [json.loads((dashboard_dir / name).read_text()) for name in dashboard_files]
    step = max(1.0, (end - start) / 300.0)
    rows_per_board = [math.ceil(len(panels_of(board)) / COLUMNS) for board in dashboards]
    with plt.style.context("dark_background"):
        figure = plt.figure(figsize=(4.2 * COLUMNS, 2.6 * sum(rows_per_board) + 0.6 * len(dashboards)))
        grid = figure.add_gridspec(sum(rows_per_board), COLUMNS, hspace=0.75, wspace=0.25)
        row = 0
        for board, rows in zip(dashboards, rows_per_board, strict=True):
            switches = annotation_times(base_url, board, start, end, step)
            for index, panel in enumerate(panels_of(board)):
                axes = figure.add_subplot(grid[row + index // COLUMNS, index % COLUMNS])
                if index == 0:
                    axes.annotate(board["title"], xy=(0, 1.32), xycoords="axes fraction", fontsize=11,
                                  fontweight="bold")
                draw_panel(axes, base_url, panel, start, end, step, switches)
            row += rows
        output.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(output, dpi=90, bbox_inches="tight")
        plt.close(figure)
    return output


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--prometheus", default="http://127.0.0.1:9090")
    parser.add_argument("--minutes", type=float, default=30.0, help="time range ending now")
    parser.add_argument("--output", type=Path, default=Path("dashboard.png"))
    args = parser.parse_args(argv)
    end = time.time()
    print(snapshot(args.prometheus, end - 60.0 * args.minutes, end, args.output))
    return 0


if __name__ == "__main__":
    sys.exit(main())
