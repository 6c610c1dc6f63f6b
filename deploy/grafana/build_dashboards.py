"""Build the service's Grafana dashboards as code (Grafana's grafana-foundation-sdk) into dashboards/.

Three dashboards: training (losses, throughput, stage, loader and hand-off waits), evaluation (the
success curve with its confidence band, the peak, the stage and its switch, controller decisions)
and actors (episodes/s, episode wall time, restarts, Ray's view of the env actors and nodes). Metric
names come from ``common.metrics`` itself, so a renamed metric breaks the build instead of leaving a
silent empty panel; Ray's own dashboards are linked (Ray generates them per session), not copied.

    .venv/bin/python deploy/grafana/build_dashboards.py          # rewrite dashboards/*.json
    .venv/bin/python deploy/grafana/build_dashboards.py --check  # exit 1 if they are out of date
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from grafana_foundation_sdk.builders import common, dashboard, prometheus, stat, timeseries
from grafana_foundation_sdk.cog.encoder import JSONEncoder
from grafana_foundation_sdk.models.common import (
    LegendDisplayMode,
    LegendPlacement,
    LineInterpolation,
    VisibilityMode,
)
from grafana_foundation_sdk.models.dashboard import DashboardLinkType, DataSourceRef, DynamicConfigValue

from common import metrics

OUT_DIR = Path(__file__).resolve().parent / "dashboards"
DATASOURCE = DataSourceRef(type_val="prometheus", uid="gp2e-prometheus")
RAY_DEFAULT_DASHBOARD_UID = "rayDefaultDashboard"
RATE_WINDOW = "2m"
TAG = "gp2e"


def series(metric, suffix: str = "") -> str:
    """Exported name of a prometheus_client metric; counters add ``_total``, histograms ``_bucket``..."""
    return metric.describe()[0].name + suffix


def ray_series(name: str, suffix: str = "") -> str:
    """An env actor's ray.util.metrics name as Ray's endpoint serves it (Ray prefixes ``ray_``)."""
    return f"ray_{name}{suffix}"


def quantile(q: float, bucket_series: str, by: str = "") -> str:
    labels = ", ".join(["le", by] if by else ["le"])
    return f"histogram_quantile({q}, sum by ({labels}) (rate({bucket_series}[{RATE_WINDOW}])))"


@dataclass
class Query:
    expr: str
    legend: str


@dataclass
class PanelSpec:
    title: str
    description: str
    queries: list[Query]
    unit: str = "short"
    kind: str = "timeseries"
    width: int = 12
    height: int = 8
    steps: bool = False
    minimum: float | None = None
    maximum: float | None = None
    overrides: dict[str, list[DynamicConfigValue]] = field(default_factory=dict)


def build_panel(spec: PanelSpec):
    panel = timeseries.Panel() if spec.kind == "timeseries" else stat.Panel()
    panel = panel.title(spec.title).description(spec.description).datasource(DATASOURCE).unit(spec.unit)
    panel = panel.height(spec.height).span(spec.width)
    if spec.minimum is not None:
        panel = panel.min(spec.minimum)
    if spec.maximum is not None:
        panel = panel.max(spec.maximum)
    if spec.kind == "timeseries":
        legend = (common.VizLegendOptions().show_legend(True).display_mode(LegendDisplayMode.LIST)
                  .placement(LegendPlacement.BOTTOM))
        panel = panel.line_width(2).show_points(VisibilityMode.AUTO).legend(legend)
        if spec.steps:
            panel = panel.line_interpolation(LineInterpolation.STEP_AFTER)
    else:
        panel = panel.reduce_options(common.ReduceDataOptions().calcs(["lastNotNull"]).values(False))
    for name, properties in spec.overrides.items():
        panel = panel.override_by_name(name, properties)
    for ref, query in zip("ABCDEFGH", spec.queries, strict=False):
        target = prometheus.Dataquery().expr(query.expr).legend_format(query.legend).ref_id(ref)
        panel = panel.with_target(target)
    return panel


def build_dashboard(uid: str, title: str, description: str, rows: list[tuple[str, list[PanelSpec]]],
                    annotations: list[dashboard.AnnotationQuery] = ()) -> dict:
    board = (dashboard.Dashboard(title).uid(uid).description(description).tags([TAG]).refresh("10s")
             .time("now-1h", "now").timezone("browser")
             .link(dashboard.DashboardLink("GP2E dashboards").type(DashboardLinkType.DASHBOARDS).tags([TAG])
                   .as_dropdown(True).keep_time(True))
             .link(dashboard.DashboardLink("Ray: default dashboard").type(DashboardLinkType.LINK)
                   .url(f"/d/{RAY_DEFAULT_DASHBOARD_UID}").keep_time(True)
                   .tooltip("Ray's own dashboard (provisioned from Ray's session folder)")))
    for annotation in annotations:
        board = board.annotation(annotation)
    for row_title, panels in rows:
        board = board.with_row(dashboard.Row(row_title))
        for spec in panels:
            board = board.with_panel(build_panel(spec))
    data = json.loads(json.dumps(board.build(), cls=JSONEncoder))
    for panel_id, panel in enumerate(data["panels"], start=1):
        panel["id"] = panel_id
    return data


def stage_switch_annotation() -> dashboard.AnnotationQuery:
    """A region from the two-stage switch on, one minute long: stage two now and not a minute ago."""
    stage = series(metrics.STAGE)
    return (dashboard.AnnotationQuery().name("stage switch").datasource(DATASOURCE).enable(True)
            .icon_color("orange").expr(f"({stage} > 1) unless ({stage} offset 1m > 1)"))


def training_dashboard() -> dict:
    loss = PanelSpec("BC loss", "Mean training loss of each round and the held-out validation loss.",
                     [Query(series(metrics.TRAIN_LOSS), "train"),
                      Query(series(metrics.VALIDATION_LOSS), "validation")])
    steps = PanelSpec("Gradient steps", "Gradient steps taken by the learner.",
                      [Query(series(metrics.GRADIENT_STEPS), "{{instance}}")])
    throughput = PanelSpec("Training samples per second", "Samples per second over the last round.",
                           [Query(series(metrics.SAMPLES_PER_SECOND), "{{instance}}")])
    stage = PanelSpec("Stage, batch size, updates per round",
                      "The two-stage switch lowers batch size (x0.8) and updates per round (x0.9).",
                      [Query(series(metrics.STAGE), "stage"), Query(series(metrics.BATCH_SIZE), "batch size"),
                       Query(series(metrics.UPDATES_PER_ROUND), "updates per round")], steps=True,
                      overrides={"stage": [DynamicConfigValue("custom.axisPlacement", "right")]})
    waits = PanelSpec("Learner waiting (fraction of wall time)",
                      "Share of each second the learner spent waiting for batches or handing weights to "
                      "the evaluator; a rising loader share means the data path is the bottleneck.",
                      [Query(f"rate({series(metrics.LOADER_WAIT_SECONDS, '_total')}[{RATE_WINDOW}])",
                             "data loader"),
                       Query(f"rate({series(metrics.EVAL_WAIT_SECONDS, '_total')}[{RATE_WINDOW}])",
                             "evaluation hand-off")], unit="percentunit", minimum=0)
    versions = PanelSpec("Weights versions",
                         "Newest version handed to the evaluator, newest evaluated, and how many wait.",
                         [Query(series(metrics.WEIGHTS_VERSION), "handed out"),
                          Query(series(metrics.EVAL_VERSION), "evaluated"),
                          Query(series(metrics.PENDING_EVALUATIONS), "pending")], steps=True)
    return build_dashboard("gp2e-training", "GP2E: training",
                           "Learner: BC losses, throughput, stage and where the learner waits.",
                           [("Learning", [loss, steps]), ("Throughput", [throughput, waits]),
                            ("Schedule", [stage, versions])], [stage_switch_annotation()])


def evaluation_dashboard() -> dict:
    band_fill = [DynamicConfigValue("custom.fillBelowTo", "95% CI low"),
                 DynamicConfigValue("custom.lineWidth", 0)]
    success = PanelSpec(
        "Success rate with 95% Wilson interval, peak and stage",
        "Success of the latest evaluated version, its confidence band, the best rate so far (the "
        "controller's peak) and the stage (right axis): the overfitting picture of the paper's Fig. 5.",
        [Query(series(metrics.EVAL_SUCCESS_RATE), "success rate"),
         Query(series(metrics.EVAL_SUCCESS_CI_LOW), "95% CI low"),
         Query(series(metrics.EVAL_SUCCESS_CI_HIGH), "95% CI high"),
         Query(series(metrics.EVAL_SUCCESS_PEAK), "peak"),
         Query(series(metrics.STAGE), "stage")],
        unit="percentunit", width=24, height=10, steps=True,
        overrides={"95% CI high": band_fill,
                   "95% CI low": [DynamicConfigValue("custom.lineWidth", 0)],
                   "peak": [DynamicConfigValue("custom.lineStyle", {"fill": "dash", "dash": [10, 10]})],
                   "stage": [DynamicConfigValue("custom.axisPlacement", "right"),
                             DynamicConfigValue("unit", "none"), DynamicConfigValue("min", 0),
                             DynamicConfigValue("max", 3)]})
    peak = PanelSpec("Peak success", "Best success rate seen over both stages.",
                     [Query(series(metrics.EVAL_SUCCESS_PEAK), "peak")], unit="percentunit", kind="stat",
                     width=6, height=5)
    stage = PanelSpec("Stage", "1, or 2 after the two-stage switch.", [Query(series(metrics.STAGE), "stage")],
                      kind="stat", width=6, height=5)
    version = PanelSpec("Evaluated version", "Weights version of the latest finished evaluation.",
                        [Query(series(metrics.EVAL_VERSION), "version")], kind="stat", width=6, height=5)
    lag = PanelSpec("Evaluation lag (versions)", "Versions handed out but not yet evaluated.",
                    [Query(f"{series(metrics.WEIGHTS_VERSION)} - {series(metrics.EVAL_VERSION)}", "lag")],
                    kind="stat", width=6, height=5)
    decisions_total = series(metrics.CONTROLLER_DECISIONS, "_total")
    confirmations = Query(series(metrics.EVAL_CONFIRMATIONS, "_total"), "confirmations asked (top-ups)")
    decisions = PanelSpec("Controller decisions",
                          "Decisions of the stage controller by action and trigger, and the top-ups asked "
                          "for to confirm a plateau or drop (controller.confirm_episodes).",
                          [Query(f"sum by (action, reason) ({decisions_total})", "{{action}} ({{reason}})"),
                           confirmations], steps=True)
    throughput = PanelSpec("Evaluation episodes per second",
                           "Throughput of the latest evaluation, and the finished-episode rate.",
                           [Query(series(metrics.EVAL_EPISODES_PER_SECOND), "latest evaluation"),
                            Query(f"rate({series(metrics.EVAL_EPISODES, '_total')}[{RATE_WINDOW}])",
                                  "episodes finished")])
    return build_dashboard("gp2e-evaluation", "GP2E: evaluation and overfitting",
                           "Success rate per evaluated version with confidence bands, the peak and the "
                           "two-stage switch; what the stage controller decided.",
                           [("Success", [success, peak, stage, version, lag]),
                            ("Controller", [decisions, throughput])], [stage_switch_annotation()])


def actors_dashboard() -> dict:
    actor_episodes = ray_series(metrics.ACTOR_EPISODES_NAME, "_total")
    actor_bucket = ray_series(metrics.ACTOR_EPISODE_SECONDS_NAME, "_bucket")
    actor_sum = ray_series(metrics.ACTOR_EPISODE_SECONDS_NAME, "_sum")
    actor_count = ray_series(metrics.ACTOR_EPISODE_SECONDS_NAME, "_count")
    wall_bucket = series(metrics.EPISODE_WALL_SECONDS, "_bucket")
    per_actor = PanelSpec("Episodes per second, per env actor (Ray)",
                          "Each env actor's own counter through Ray's metrics agent, by node and worker.",
                          [Query(f"sum by (NodeAddress, WorkerId) (rate({actor_episodes}[{RATE_WINDOW}]))",
                                 "{{NodeAddress}} {{WorkerId}}")])
    total = PanelSpec("Episodes per second, all actors",
                      "Seen by the actors (Ray) and by the evaluator (finished and recorded).",
                      [Query(f"sum by (task) (rate({actor_episodes}[{RATE_WINDOW}]))", "actors: {{task}}"),
                       Query(f"rate({series(metrics.EVAL_EPISODES, '_total')}[{RATE_WINDOW}])", "evaluator")])
    wall = PanelSpec("Episode wall time",
                     "Median and 90th percentile from the evaluator's histogram, mean from the actors'.",
                     [Query(quantile(0.5, wall_bucket), "p50"), Query(quantile(0.9, wall_bucket), "p90"),
                      Query(f"sum by (task) (rate({actor_sum}[{RATE_WINDOW}])) / "
                            f"sum by (task) (rate({actor_count}[{RATE_WINDOW}]))", "actors mean: {{task}}"),
                      Query(quantile(0.9, actor_bucket, "task"), "actors p90: {{task}}")], unit="s")
    restarts = PanelSpec("Env actor restarts", "Actor deaths, each followed by a restart and a rerun of its "
                         "episode with the same seed.",
                         [Query(series(metrics.ACTOR_RESTARTS, "_total"), "total"),
                          Query(f"increase({series(metrics.ACTOR_RESTARTS, '_total')}[10m])", "last 10 min")],
                         steps=True)
    actors_alive = PanelSpec("Env actors by state (Ray)", "Ray's actor table for the EvalWorker class.",
                             [Query('sum by (State) (ray_actors{Name=~".*EvalWorker.*", Source="gcs"})',
                                    "{{State}}")], steps=True)
    cpus = PanelSpec("Cluster CPUs and GPUs (Ray logical resources)",
                     "Logical CPUs and GPUs Ray can place env actors on, and how many are used; GPUs are "
                     "0 on a CPU-only cluster.",
                     [Query('sum(ray_resources{Name="CPU"})', "CPUs"),
                      Query('sum(ray_resources{Name="CPU", State="USED"})', "CPUs used"),
                      Query('sum(ray_resources{Name="GPU"}) or vector(0)', "GPUs"),
                      Query('sum(ray_resources{Name="GPU", State="USED"}) or vector(0)', "GPUs used")],
                     steps=True)
    node_cpu = PanelSpec("Node CPU utilisation (Ray)", "Per node, from Ray's metrics agent.",
                         [Query("ray_node_cpu_utilization", "{{instance}}")], unit="percent")
    node_memory = PanelSpec("Node memory used (Ray)", "Per node, from Ray's metrics agent.",
                            [Query("ray_node_mem_used_host", "{{instance}}")], unit="bytes")
    return build_dashboard("gp2e-actors", "GP2E: env actors and cluster",
                           "Evaluation throughput, episode wall time and restarts of the env actors, and "
                           "Ray's view of them; Ray's own dashboards are linked above.",
                           [("Throughput", [per_actor, total]), ("Episodes and faults", [wall, restarts]),
                            ("Cluster", [actors_alive, cpus, node_cpu, node_memory])])


DASHBOARDS = {"training.json": training_dashboard, "evaluation.json": evaluation_dashboard,
              "actors.json": actors_dashboard}


def render_all() -> dict[str, str]:
    return {name: json.dumps(build(), indent=2) + "\n" for name, build in DASHBOARDS.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only compare with the committed files")
    parser.add_argument("--out-dir", type=Path, default=OUT_DIR)
    args = parser.parse_args(argv)
    stale = []
    for name, text in render_all().items():
        path = args.out_dir / name
        if args.check:
            if not path.is_file() or path.read_text() != text:
                stale.append(name)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    if stale:
        print(f"out of date: {', '.join(stale)}; run deploy/grafana/build_dashboards.py", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
