"""Every dashboard panel against a real Prometheus scraping a real run and a real Ray cluster.

A Ray head (token auth on, its dashboard on 127.0.0.1 so that it writes the service-discovery file) is
started in a temp dir; Debian's Prometheus scrapes the learner's endpoint and Ray's targets through
the config that deploy/prometheus/render.py writes (bearer token included); a short learner run with
a forced stage switch trains and evaluates on the cluster until every PromQL expression of every panel
and annotation has returned a series (then SIGTERM stops it cleanly); every metric the panels name
must be among those actually scraped. Set GP2E_DASHBOARD_PNG=PATH to keep the snapshot picture.
"""

import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import pytest
from private_ray import free_port, head_command, stop_group, token_auth_env

from common.run_files import RunFiles

REPO = Path(__file__).resolve().parents[1]
DASHBOARD_DIR = REPO / "deploy" / "grafana" / "dashboards"
PROMETHEUS = shutil.which("prometheus")
RUN_TIMEOUT_S = 420

NO_PROMETHEUS = "needs Prometheus (bash deploy/setup.sh installs it)"
pytestmark = [pytest.mark.slow, pytest.mark.skipif(PROMETHEUS is None, reason=NO_PROMETHEUS)]


def load_file_module(path: Path):
    spec = importlib.util.spec_from_file_location(f"deploy_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def dashboard_queries() -> list[tuple[str, str, str]]:
    """(dashboard file, panel or annotation title, expression) for everything a dashboard asks."""
    queries = []
    for path in sorted(DASHBOARD_DIR.glob("*.json")):
        board = json.loads(path.read_text())
        for panel in board["panels"]:
            queries.extend((path.name, panel["title"], target["expr"]) for target in panel.get("targets", []))
        queries.extend((path.name, f"annotation {annotation['name']}", annotation["expr"])
                       for annotation in board.get("annotations", {}).get("list", []))
    return queries


def http_json(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as response:
        return json.load(response)


def wait_for(condition, timeout: float, what: str, interval: float = 0.5) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(interval)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")


GCS_EXPORTER_READY = "Exporter initialized."
GCS_EXPORTER_GAVE_UP = "Failed to establish connection to the event+metrics exporter agent"
HEAD_ATTEMPTS = 5
SD_FILE_NAME = "prom_metrics_service_discovery.json"  # Ray's service-discovery file for Prometheus


def gcs_exporter_state(temp_dir: Path) -> str | None:
    """"ready", "gave up" or None (undecided) for the GCS's connection to the head's metrics agent."""
    try:
        text = (temp_dir / "session_latest" / "logs" / "gcs_server.out").read_text(errors="replace")
    except OSError:
        return None
    if GCS_EXPORTER_READY in text:
        return "ready"
    return "gave up" if GCS_EXPORTER_GAVE_UP in text else None


def start_head(env: dict[str, str], temp_dir: Path, log_path: Path) -> tuple[subprocess.Popen, int]:
    """Start a head and wait until its node is in the service-discovery file; (process, GCS port)."""
    gcs_port = free_port()
    with open(log_path, "w") as log:
        process = subprocess.Popen(head_command(temp_dir, 2, gcs_port, free_port()), env=env, stdout=log,
                                   stderr=subprocess.STDOUT, start_new_session=True)
    sd_file = temp_dir / SD_FILE_NAME

    def node_listed() -> bool:
        assert process.poll() is None, log_path.read_text()[-3000:]
        try:
            return bool(json.loads(sd_file.read_text())[0]["targets"])
        except (OSError, ValueError, IndexError, KeyError):
            return False

    try:
        wait_for(node_listed, 300, "Ray's service-discovery file")
        wait_for(lambda: gcs_exporter_state(temp_dir) is not None, 300, "the GCS's metrics exporter")
    except BaseException:
        stop_group(process)
        raise
    return process, gcs_port


@pytest.fixture
def ray_head():
    """A one-node Ray cluster with token auth, in its own temp dir and on free ports, whose GCS exports.

    Ray's GCS waits a fixed 30 s (not configurable) for the head's metrics agent and then never exports
    its own series (``ray_actors`` with ``Source="gcs"``: the actor-state panel). On a busy machine the
    agent can start later than that, so a head whose GCS gave up is replaced, at most HEAD_ATTEMPTS times.
    """
    root = Path(tempfile.mkdtemp(prefix="gp2e-ray-"))
    env = token_auth_env(root)
    process = None
    try:
        for attempt in range(1, HEAD_ATTEMPTS + 1):
            temp_dir = root / f"ray{attempt}"
            process, gcs_port = start_head(env, temp_dir, root / f"head{attempt}.log")
            if gcs_exporter_state(temp_dir) == "ready":
                break
            print(f"head {attempt}: its GCS gave up on the metrics agent (busy machine); starting another")
            stop_group(process)
        else:
            pytest.fail(f"{HEAD_ATTEMPTS} Ray heads in a row started the metrics agent too late for the GCS")
        yield SimpleNamespace(address=f"127.0.0.1:{gcs_port}", sd_file=temp_dir / SD_FILE_NAME,
                              token=Path(env["RAY_AUTH_TOKEN_PATH"]), env=env)
    finally:
        if process is not None:
            stop_group(process)
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def prometheus_for(tmp_path):
    """Start Prometheus (127.0.0.1, 1 s scrapes) on a config rendered by deploy/prometheus/render.py."""
    render = load_file_module(REPO / "deploy" / "prometheus" / "render.py")
    started = []

    def start(learner_port: int, sd_file: Path, token: Path) -> str:
        config = tmp_path / "prometheus.yml"
        config.write_text(render.render([f"127.0.0.1:{learner_port}"], str(sd_file), str(token), 1.0))
        port = free_port()
        log = open(tmp_path / "prometheus.log", "w")
        command = [PROMETHEUS, f"--config.file={config}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
                   f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"]
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        started.append((process, log))
        url = f"http://127.0.0.1:{port}"

        def ready() -> bool:
            assert process.poll() is None, (tmp_path / "prometheus.log").read_text()[-3000:]
            try:
                return urllib.request.urlopen(f"{url}/-/ready", timeout=2).status == 200
            except (urllib.error.URLError, ConnectionError):
                return False

        wait_for(ready, 60, "Prometheus to be ready")
        return url

    yield start
    for process, log in started:
        stop_group(process, grace=20)
        log.close()


def instant_query(url: str, expr: str) -> list:
    body = http_json(f"{url}/api/v1/query?{urllib.parse.urlencode({'query': expr})}")
    assert body["status"] == "success", f"{expr}: {body}"
    return body["data"]["result"]


def metric_names(expr: str) -> set[str]:
    return set(re.findall(r"\b(?:ray_)?gp2e_[a-z0-9_]+|\bray_[a-z0-9_]+", expr))


def test_every_dashboard_query_returns_series_from_a_real_run(ray_head, prometheus_for, canary_shards,
                                                              tmp_path):
    learner_port = free_port()
    url = prometheus_for(learner_port, ray_head.sd_file, ray_head.token)
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "learner.main", "--address", ray_head.address, "--run-dir", str(run_dir),
               "--set", f"data.shards={canary_shards}", "--set", f"metrics.port={learner_port}",
               "--set", "run.torch_threads=1", "--set", "trainer.updates_per_round=10",
               "--set", "trainer.batch_size=16", "--set", "eval.episodes=3",
               "--set", "eval.max_episode_steps=8",
               "--set", "eval.eval_every=1", "--set", "eval.num_actors=2", "--set", "env.sim_device=cpu",
               "--set", "controller.force_switch_at_eval=2", "--set", "controller.patience=100",
               "--set", "controller.min_evals=100", "--set", "run.max_steps=100000",
               "--set", "controller.stage_one_max_steps=100000",
               "--set", "controller.stage_two_max_steps=100000"]
    log = open(tmp_path / "learner.log", "w")
    started = time.time()
    learner = subprocess.Popen(command, cwd=REPO, env=ray_head.env, stdout=log, stderr=subprocess.STDOUT,
                               start_new_session=True)
    queries = dashboard_queries()
    pending = {expr for _, _, expr in queries}
    health: dict[tuple[str, str], str] = {}
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while pending and learner.poll() is None and time.monotonic() < deadline:
            targets = http_json(f"{url}/api/v1/targets")["data"]["activeTargets"]
            health = {(target["labels"]["job"], target["scrapeUrl"]): target["health"] for target in targets}
            for expr in sorted(pending):
                if instant_query(url, expr):
                    pending.discard(expr)
            time.sleep(2)
        scraped = set(http_json(f"{url}/api/v1/label/__name__/values")["data"])
        ended = time.time()
        if learner.poll() is None:
            os.kill(learner.pid, signal.SIGTERM)  # the run would go on: stop it the way a user does
        learner.wait(timeout=120)
    finally:
        stop_group(learner, grace=30)
        log.close()
    learner_log = (tmp_path / "learner.log").read_text()
    assert learner.returncode == 0, learner_log[-3000:]
    summary = json.loads((RunFiles(run_dir).summary).read_text())
    assert summary["stopped_by_signal"] == "SIGTERM", f"the run ended before the test stopped it: {summary}"
    assert any(job == "ray" for job, _ in health), f"no Ray targets from the service-discovery file: {health}"
    assert all(state == "up" for (job, _), state in health.items() if job == "gp2e-learner"), health
    ray_node_up = [state for (job, _), state in health.items() if job == "ray"]
    assert "up" in ray_node_up, f"Ray targets not scraped (bearer token?): {health}"

    unknown = {name for _, _, expr in queries for name in metric_names(expr)} - scraped
    assert not unknown, f"dashboards name metrics that nothing exports: {sorted(unknown)}"
    empty = [(board, title, expr) for board, title, expr in queries if expr in pending]
    assert not empty, "queries that returned no series during the run:\n" + "\n".join(map(str, empty))

    snapshot = load_file_module(REPO / "deploy" / "grafana" / "snapshot.py")
    picture = snapshot.snapshot(url, started, ended, tmp_path / "dashboard.png")
    assert picture.stat().st_size > 50_000
    if os.environ.get("GP2E_DASHBOARD_PNG"):
        shutil.copyfile(picture, os.environ["GP2E_DASHBOARD_PNG"])
