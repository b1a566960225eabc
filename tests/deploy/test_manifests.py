"""Deployment files: schemas, cross-references, and the image's commands run for real.

* ``deploy/compose.yaml`` against the Compose Specification (``check-jsonschema``'s
  vendored ``vendor.compose-spec`` schema; no network).
* ``deploy/k8s/*.yaml`` against the Kubernetes OpenAPI JSON schemas shipped inside
  ``kubernetes-validate``, in strict mode (unknown fields are errors), for an older and
  the newest Kubernetes version the package carries.
* References between files: selectors, ports, names, the ConfigMap and Dockerfile
  settings as the real config loader sees them, grace periods against the drain.
* Prometheus scrape config and the Grafana dashboard against the server's real metrics.
* The Dockerfile's ENTRYPOINT + CMD and HEALTHCHECK, parsed out of the file and run
  here with the file's ENV (on loopback and a free port): the healthcheck passes, the
  probe paths answer, and SIGTERM drains a live session and exits 0.

Docker itself cannot run on this machine; see ``deploy/README.md``.
"""

from __future__ import annotations

import copy
import json
import re
import signal
import subprocess
import sys
import urllib.error
import urllib.request
from dataclasses import fields
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml
from deployutil import (
    DEPLOY,
    ROOT,
    WAIT,
    Server,
    base_env,
    dockerfile,
    dockerignore_excludes,
    free_port,
    image_env,
    k8s_docs,
    k8s_object,
    load_yaml,
    resolve,
    tone,
)
from prometheus_client import CollectorRegistry
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from harness import deadline, run
from lipstream import config as config_mod
from lipstream.server.metrics import Metrics
from lipstream.server.workers import KILL_MARGIN_S

COMPOSE = DEPLOY / "compose.yaml"
PROMETHEUS = DEPLOY / "prometheus" / "prometheus.yml"
GRAFANA = DEPLOY / "grafana"
DASHBOARD = GRAFANA / "dashboards" / "lipstream.json"

#: Kubernetes versions to validate against: an old one still in wide use, and the newest
#: schema set the installed kubernetes-validate ships.
K8S_VERSIONS = ("1.28", kubernetes_validate.utils.latest_version())

#: Pod labels of the lipstream server (Deployment template), used by every selector.
SERVER = "lipstream"


def compose() -> dict[str, Any]:
    data = load_yaml(COMPOSE)
    assert isinstance(data, dict)
    return data


def seconds(duration: str) -> float:
    """A compose duration ("30s", "1m30s") in seconds."""
    parts = re.findall(r"(\d+(?:\.\d+)?)(h|m|s|ms|us)", duration)
    assert parts and "".join(n + u for n, u in parts) == duration, duration
    scale = {"h": 3600.0, "m": 60.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
    return sum(float(n) * scale[u] for n, u in parts)


def check_compose(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "check_jsonschema",
            "--builtin-schema",
            "vendor.compose-spec",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=deadline(60),
    )


# --- schemas ---------------------------------------------------------------------------


def test_compose_file_matches_the_compose_spec() -> None:
    r = check_compose(COMPOSE)
    assert r.returncode == 0, r.stdout + r.stderr


def test_compose_validator_rejects_a_broken_file(tmp_path: Path) -> None:
    """The schema check is not vacuous: a misspelt key fails it."""
    data = compose()
    data["services"]["lipstream"]["stop_grace_periodd"] = "30s"
    bad = tmp_path / "compose.yaml"
    bad.write_text(yaml.safe_dump(data))
    r = check_compose(bad)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "stop_grace_periodd" in r.stdout + r.stderr


@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_k8s_manifests_match_the_kubernetes_schemas(version: str) -> None:
    docs = k8s_docs()
    assert docs, "no manifests in deploy/k8s"
    for path, doc in docs:
        try:
            kubernetes_validate.validate(doc, version, strict=True)
        except kubernetes_validate.ValidationError as e:
            where = ".".join(str(p) for p in e.path)
            pytest.fail(f"{path.name} {doc['kind']}: {where}: {e.message} (k8s {version})")


def test_k8s_validator_rejects_a_misspelt_field() -> None:
    dep = copy.deepcopy(k8s_object("Deployment", SERVER))
    probe = dep["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]
    probe["periodSecond"] = probe.pop("periodSeconds")
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(dep, K8S_VERSIONS[-1], strict=True)


def test_k8s_has_every_object_the_cluster_needs() -> None:
    got = sorted((d["apiVersion"], d["kind"], d["metadata"]["name"]) for _, d in k8s_docs())
    assert got == sorted(
        [
            ("apps/v1", "Deployment", "lipstream"),
            ("apps/v1", "Deployment", "lipstream-redis"),
            ("v1", "Service", "lipstream"),
            ("v1", "Service", "lipstream-redis"),
            ("v1", "ConfigMap", "lipstream"),
            ("autoscaling/v2", "HorizontalPodAutoscaler", "lipstream"),
            ("policy/v1", "PodDisruptionBudget", "lipstream"),
            ("networking.k8s.io/v1", "Ingress", "lipstream"),
        ]
    )


# --- references between the k8s objects ------------------------------------------------


def pod_labels(deployment: str) -> dict[str, str]:
    dep = k8s_object("Deployment", deployment)
    labels: dict[str, str] = dep["spec"]["template"]["metadata"]["labels"]
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()
    return labels


def selects(selector: dict[str, str], deployment: str) -> bool:
    return selector.items() <= pod_labels(deployment).items()


def container(deployment: str) -> dict[str, Any]:
    cs = k8s_object("Deployment", deployment)["spec"]["template"]["spec"]["containers"]
    assert len(cs) == 1
    c: dict[str, Any] = cs[0]
    return c


def container_port(deployment: str, port: int | str) -> int:
    """A probe's or Service's ``port``/``targetPort`` (number or name) → container port."""
    ports = container(deployment)["ports"]
    for p in ports:
        if port in (p["containerPort"], p.get("name")):
            return int(p["containerPort"])
    raise AssertionError(f"port {port!r} is not a port of {deployment}'s container: {ports}")


def configmap_env() -> dict[str, str]:
    cm = k8s_object("ConfigMap", "lipstream")
    (ref,) = container(SERVER)["envFrom"]
    assert ref == {"configMapRef": {"name": cm["metadata"]["name"]}}
    data: dict[str, str] = cm["data"]
    return data


def test_selectors_pick_the_right_pods() -> None:
    svc = k8s_object("Service", SERVER)
    assert selects(svc["spec"]["selector"], SERVER)
    assert not selects(svc["spec"]["selector"], "lipstream-redis")
    assert selects(k8s_object("Service", "lipstream-redis")["spec"]["selector"], "lipstream-redis")
    pdb = k8s_object("PodDisruptionBudget", SERVER)
    assert selects(pdb["spec"]["selector"]["matchLabels"], SERVER)
    assert not selects(pdb["spec"]["selector"]["matchLabels"], "lipstream-redis")
    hpa = k8s_object("HorizontalPodAutoscaler", SERVER)["spec"]
    assert hpa["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": SERVER}
    assert 2 <= hpa["minReplicas"] < hpa["maxReplicas"]
    # The HPA's CPU utilisation is relative to the request: there must be one.
    assert "cpu" in container(SERVER)["resources"]["requests"]


def test_service_ingress_and_configmap_agree_on_the_port() -> None:
    port = int(configmap_env()["LIPSTREAM_SERVER_PORT"])
    svc = k8s_object("Service", SERVER)
    (sp,) = svc["spec"]["ports"]
    assert container_port(SERVER, sp["targetPort"]) == port
    assert svc["spec"].get("sessionAffinity", "None") == "None"  # state lives in the socket
    backend = k8s_object("Ingress", SERVER)["spec"]["rules"][0]["http"]["paths"][0]["backend"]
    assert backend["service"]["name"] == svc["metadata"]["name"]
    assert backend["service"]["port"] in ({"name": sp["name"]}, {"number": sp["port"]})
    ann = k8s_object("Ingress", SERVER)["metadata"]["annotations"]
    for key in ("proxy-read-timeout", "proxy-send-timeout"):
        assert int(ann[f"nginx.ingress.kubernetes.io/{key}"]) >= 3600  # WebSockets stay open


def test_probes_point_at_the_servers_health_routes() -> None:
    c = container(SERVER)
    port = int(configmap_env()["LIPSTREAM_SERVER_PORT"])
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    for name in ("readinessProbe", "livenessProbe", "startupProbe"):
        assert container_port(SERVER, c[name]["httpGet"]["port"]) == port, name
    ann = k8s_object("Deployment", SERVER)["spec"]["template"]["metadata"]["annotations"]
    assert int(ann["prometheus.io/port"]) == port and ann["prometheus.io/path"] == "/metrics"


def test_configmap_is_a_valid_server_config_using_the_redis_service() -> None:
    cfg = config_mod.load(env=configmap_env())
    assert cfg.server.host == "0.0.0.0"
    assert cfg.server.workers == 1  # scale with pods
    m = re.fullmatch(r"redis://([^:/]+):(\d+)/\d+", cfg.broker.url)
    assert m, cfg.broker.url
    redis_svc = k8s_object("Service", "lipstream-redis")
    assert m.group(1) == redis_svc["metadata"]["name"]
    (rp,) = redis_svc["spec"]["ports"]
    assert int(m.group(2)) == rp["port"]
    assert container_port("lipstream-redis", rp["targetPort"]) == 6379


def test_grace_period_outlasts_pre_stop_and_drain() -> None:
    pod = k8s_object("Deployment", SERVER)["spec"]["template"]["spec"]
    pre_stop = container(SERVER)["lifecycle"]["preStop"]["exec"]["command"]
    assert pre_stop[0] == "sleep"
    drain = config_mod.load(env=configmap_env()).server.drain_timeout_s
    # KILL_MARGIN_S: what a --workers supervisor adds; the bound holds for it as well.
    assert pod["terminationGracePeriodSeconds"] > float(pre_stop[1]) + drain + KILL_MARGIN_S


# --- compose ---------------------------------------------------------------------------


def compose_env(service: str) -> dict[str, str]:
    env = compose()["services"][service].get("environment", {})
    if isinstance(env, list):
        env = dict(e.split("=", 1) for e in env)
    return {k: str(v) for k, v in env.items()}


def test_compose_config_and_grace_period() -> None:
    svc = compose()["services"]
    df = dockerfile()
    # What the container sees: the image's ENV, then compose's environment on top.
    cfg = config_mod.load(env={**image_env(df), **compose_env("lipstream")})
    assert cfg.broker.url == "redis://redis:6379/0" and "redis" in svc
    assert svc["lipstream"]["depends_on"]["redis"]["condition"] == "service_healthy"
    assert svc["lipstream"]["build"]["context"] == ".."
    assert (COMPOSE.parent / svc["lipstream"]["build"]["context"] / "Dockerfile").is_file()
    assert svc["lipstream"]["stop_signal"] == "SIGTERM"
    assert seconds(svc["lipstream"]["stop_grace_period"]) > cfg.server.drain_timeout_s
    (mapping,) = svc["lipstream"]["ports"]
    assert int(mapping.rsplit(":", 1)[1]) == cfg.server.port


# --- Prometheus and Grafana ------------------------------------------------------------


def exposed_metrics() -> dict[str, tuple[str, ...]]:
    """Every series name the server exposes → its label names (from metrics.py itself)."""
    m = Metrics.create(CollectorRegistry())
    out: dict[str, tuple[str, ...]] = {}
    for f in fields(m):
        metric = getattr(m, f.name)
        # _labelnames: prometheus_client keeps label names only on this attribute.
        labels = tuple(metric._labelnames)
        (family,) = metric.describe()
        suffixes = {
            "counter": ("_total",),
            "gauge": ("",),
            "histogram": ("_bucket", "_sum", "_count"),
        }[family.type]
        for s in suffixes:
            out[family.name + s] = (*labels, "le") if s == "_bucket" else labels
    return out


def test_prometheus_scrapes_the_service_port() -> None:
    prom = load_yaml(PROMETHEUS)
    (job,) = [j for j in prom["scrape_configs"] if j["job_name"] == "lipstream"]
    assert job.get("metrics_path", "/metrics") == "/metrics"
    port = config_mod.load(env={**image_env(dockerfile()), **compose_env("lipstream")}).server.port
    targets = [
        (name, sd["port"]) for sd in job.get("dns_sd_configs", []) for name in sd["names"]
    ] + [
        (t.rsplit(":", 1)[0], int(t.rsplit(":", 1)[1]))
        for sc in job.get("static_configs", [])
        for t in sc["targets"]
    ]
    assert targets and all(t == ("lipstream", port) for t in targets), targets
    assert "lipstream" in compose()["services"]
    prom_svc = compose()["services"]["prometheus"]
    mounted = {v.split(":")[0]: v.split(":")[1] for v in prom_svc["volumes"]}
    assert (COMPOSE.parent / "prometheus/prometheus.yml").resolve() == PROMETHEUS.resolve()
    assert mounted["./prometheus/prometheus.yml"] == "/etc/prometheus/prometheus.yml"


def panel_exprs(dash: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(panel title, PromQL expression, legend format) for every target of every panel."""
    out = []
    for p in dash["panels"]:
        for t in p.get("targets", []):
            out.append((p["title"], t["expr"], t.get("legendFormat", "")))
    return out


def test_dashboard_uses_only_real_metrics_and_labels() -> None:
    dash = json.loads(DASHBOARD.read_text())
    exposed = exposed_metrics()
    exprs = panel_exprs(dash)
    assert exprs
    used: set[str] = set()
    for title, expr, legend in exprs:
        names = set(re.findall(r"\blipstream_[a-z_]+\b", expr))
        assert names, f"{title}: no lipstream metric in {expr!r}"
        unknown = names - exposed.keys()
        assert not unknown, f"{title}: {sorted(unknown)} not exposed by the server"
        used |= names
        labels = {lb.strip() for g in re.findall(r"by \(([^)]*)\)", expr) for lb in g.split(",")}
        labels |= set(re.findall(r"\{\{(\w+)\}\}", legend))
        labels -= {"instance", "job", ""}  # added by Prometheus when scraping
        for lb in labels:
            assert any(lb in exposed[n] for n in names), f"{title}: no label {lb!r} on {names}"
        if "histogram_quantile" in expr:
            assert re.search(r"_bucket\[", expr) and re.search(r"by \([^)]*\ble\b", expr), expr
    # The panels an operator needs: sessions, audio seconds, chunk latency, errors, drops.
    for needed in (
        "lipstream_sessions_active",
        "lipstream_audio_seconds_total",
        "lipstream_chunk_processing_seconds_bucket",
        "lipstream_protocol_errors_total",
        "lipstream_dropped_frames_total",
    ):
        assert needed in used, needed
    assert any("histogram_quantile(0.99" in e for _, e, _ in exprs)
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))


def test_grafana_provisioning_matches_the_dashboard_and_compose() -> None:
    (ds,) = load_yaml(GRAFANA / "provisioning/datasources/prometheus.yaml")["datasources"]
    assert ds["type"] == "prometheus"
    assert ds["url"] == "http://prometheus:9090" and "prometheus" in compose()["services"]
    dash = json.loads(DASHBOARD.read_text())
    for p in dash["panels"]:
        assert p["datasource"] == {"type": "prometheus", "uid": ds["uid"]}, p["title"]
        for t in p["targets"]:
            assert t["datasource"]["uid"] == ds["uid"]
    (provider,) = load_yaml(GRAFANA / "provisioning/dashboards/lipstream.yaml")["providers"]
    mounts = {v.split(":")[0]: v.split(":")[1] for v in compose()["services"]["grafana"]["volumes"]}
    assert mounts["./grafana/dashboards"] == provider["options"]["path"]
    assert mounts["./grafana/provisioning"] == "/etc/grafana/provisioning"
    assert (COMPOSE.parent / "grafana/dashboards/lipstream.json").resolve() == DASHBOARD.resolve()


# --- the Dockerfile as data ------------------------------------------------------------


def test_dockerfile_is_multi_stage_slim_non_root_and_signal_ready() -> None:
    df = dockerfile()
    assert len(df.stages) >= 2
    assert "slim" in df.final.base
    user = df.final.last("USER").split(":")[0]
    assert user.isdigit() and int(user) != 0  # numeric, for runAsNonRoot
    run_as = k8s_object("Deployment", SERVER)["spec"]["template"]["spec"]["securityContext"]
    assert run_as["runAsNonRoot"] is True and run_as["runAsUser"] == int(user)
    assert df.final.last("STOPSIGNAL") == "SIGTERM"
    # Exec form, so the server is PID 1 and gets SIGTERM itself.
    assert df.exec_form("ENTRYPOINT") + df.exec_form("CMD") == ["lipstream", "serve"]
    # No compilers or package installs in the image that ships.
    final_runs = " ".join(df.final.all("RUN"))
    for tool in ("gcc", "build-essential", "apt-get install", "pip install", "pip3 install"):
        assert tool not in final_runs, tool
    copies = df.final.all("COPY")
    assert all(c.startswith("--from=") for c in copies), copies
    cfg = config_mod.load(env=image_env(df))
    assert cfg.server.host == "0.0.0.0"
    assert df.final.last("EXPOSE").split("/")[0] == str(cfg.server.port)
    _, health = df.healthcheck()
    assert "lipstream healthcheck" in " ".join(health)


def test_the_build_stage_checks_run_as_written() -> None:
    """The build stage's ``python -c`` checks (the server imports, the kernels compile) run
    here as the Dockerfile writes them, so that a renamed function fails here and not in a
    ``docker build`` (the kernels load from the suite's cache)."""
    df = dockerfile()
    runs = [r for st in df.stages for r in st.all("RUN")]
    checks = [c for r in runs for c in re.findall(r'python -c "([^"]+)"', r)]
    assert len(checks) >= 2, checks
    for code in checks:
        r = subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            timeout=deadline(300),
            check=False,
        )
        assert r.returncode == 0, (code, r.stderr[-2000:])


def test_the_image_installs_the_pinned_versions() -> None:
    """Every ``pip install`` of the Dockerfile is constrained by constraints.txt (as
    .ci/install is), copied into its stage before it; the image's Python is the minor
    version the pins were written for (their header)."""
    df = dockerfile()
    installs = [(st, r) for st in df.stages for r in st.all("RUN") if "pip install" in r]
    assert installs
    for stage, run_ in installs:
        assert re.search(r"(-c|--constraint)[ =]constraints\.txt\b", run_), run_
        before = stage.instructions[: stage.instructions.index(("RUN", run_))]
        copied = [v.split()[:-1] for i, v in before if i == "COPY" and not v.startswith("--")]
        assert any("constraints.txt" in srcs for srcs in copied), stage.all("COPY")
    text = (ROOT / "Dockerfile").read_text()
    (python,) = re.findall(r"^ARG PYTHON_VERSION=(\S+)$", text, re.M)
    assert all("${PYTHON_VERSION}" in st.base for st in df.stages), [s.base for s in df.stages]
    header = re.search(r"with Python (\d+\.\d+)\.", (ROOT / "constraints.txt").read_text())
    assert header and header.group(1) == python, (python, header)


def test_the_image_commands_run_here_keep_the_numba_cache_inside_the_clone() -> None:
    """The image caches the kernels in /tmp/numba-cache (its writable tmpfs); the tests
    that run its commands on this machine must not leave that directory in its /tmp."""
    df = dockerfile()
    assert df.env["NUMBA_CACHE_DIR"].startswith("/tmp/"), df.env  # the image's own
    here = Path(image_env(df)["NUMBA_CACHE_DIR"])
    assert here.is_relative_to(ROOT), here
    ignored = run(["git", "check-ignore", "-q", str(here / "x")], cwd=ROOT, timeout=deadline(30))
    assert ignored.returncode == 0, f"{here} is not ignored by git"


def test_build_context_has_what_the_dockerfile_copies() -> None:
    import tomllib

    df = dockerfile()
    sources = []
    for stage in df.stages:
        for value in stage.all("COPY"):
            if not value.startswith("--from="):
                sources += value.split()[:-1]
    assert sources
    for src in sources:
        assert (ROOT / src).exists(), f"COPY {src}: not in the repository"
        assert not dockerignore_excludes(src), f"COPY {src}: excluded by .dockerignore"
    # What the wheel build reads must be copied: pyproject's readme and package dir.
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    needed = [project["project"]["readme"], *project["tool"]["setuptools"]["package-dir"].values()]
    for path in needed:
        assert any(s.rstrip("/") == path.rstrip("/") for s in sources), f"{path} not copied"
    # The ENTRYPOINT's program is the package's console script.
    assert df.exec_form("ENTRYPOINT")[0] in project["project"]["scripts"]
    # Local state stays out of the context.
    for junk in (
        ".git",
        "tests",
        "bench",
        "training",
        ".hypothesis",
        "service/lipstream/__pycache__",
    ):
        assert dockerignore_excludes(junk), junk


# --- the Dockerfile's commands, run here -----------------------------------------------


#: The tests that start the image's server share one xdist worker: on a fresh clone the
#: first compiles the kernels into the image's cache (NUMBA_CACHE), the next loads them
#: from it (apart, each compiled them at the same time: 35–37 s each instead of one).
IMAGE_SERVER = pytest.mark.xdist_group("image-server")


def start_image_server(tmp: Path, extra: dict[str, str] | None = None) -> Server:
    """ENTRYPOINT + CMD with the Dockerfile's ENV, on loopback and a free port."""
    df = dockerfile()
    argv = resolve(df.exec_form("ENTRYPOINT") + df.exec_form("CMD"))
    # Loopback only here (the image says 0.0.0.0); port 0 = the kernel picks a free one.
    env = {
        **base_env(),
        **image_env(df),
        **(extra or {}),
        "LIPSTREAM_SERVER_HOST": "127.0.0.1",
        "LIPSTREAM_SERVER_PORT": "0",
    }
    return Server(argv, env, tmp / "server.log")


def run_healthcheck(port: int) -> subprocess.CompletedProcess[str]:
    """The HEALTHCHECK command as Docker runs it: in the container's env (the real port)."""
    df = dockerfile()
    opts, argv = df.healthcheck()
    env = {**base_env(), **image_env(df), "LIPSTREAM_SERVER_PORT": str(port)}
    timeout = float(opts.get("timeout", "30s").rstrip("s"))
    if argv[0] != "/bin/sh":
        argv = resolve(argv)
    else:  # the shell finds `lipstream` on PATH, as in the image's venv
        env["PATH"] = f"{Path(resolve(['lipstream'])[0]).parent}:{env.get('PATH', '')}"
    return run(argv, env=env, capture_output=True, text=True, timeout=timeout + WAIT)


def get(port: int, path: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=WAIT) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


@IMAGE_SERVER
def test_entrypoint_serves_and_healthcheck_passes(tmp_path: Path) -> None:
    srv = start_image_server(tmp_path)
    try:
        r = run_healthcheck(srv.port)
        assert r.returncode == 0, r.stdout + r.stderr
        # What the probes and Prometheus ask for answers on the same port.
        c = container(SERVER)
        for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
            status, _ = get(srv.port, c[probe]["httpGet"]["path"])
            assert status == 200, probe
        status, body = get(srv.port, "/metrics")
        assert status == 200 and b"lipstream_sessions_active" in body
        assert json.loads(get(srv.port, "/readyz")[1])["state"] == "serving"
    finally:
        srv.stop()
    assert "Traceback" not in srv.text(), srv.text()


def test_healthcheck_fails_when_nothing_listens() -> None:
    r = run_healthcheck(free_port())
    assert r.returncode == 1, r.stdout + r.stderr
    assert "unhealthy" in r.stderr


@IMAGE_SERVER
def test_entrypoint_drains_a_live_session_on_sigterm_and_exits_0(tmp_path: Path) -> None:
    srv = start_image_server(tmp_path)
    try:
        drain = config_mod.load(env=image_env(dockerfile())).server.drain_timeout_s
        with connect(f"ws://127.0.0.1:{srv.port}/v1/publish", open_timeout=WAIT) as ws:
            ws.send(json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "format": "json"}))
            assert json.loads(ws.recv(timeout=WAIT))["type"] == "started"
            ws.send(tone(2.0))  # no "end": the drain must flush the session
            assert json.loads(ws.recv(timeout=WAIT))["type"] == "mouth"
            srv.proc.send_signal(signal.SIGTERM)
            msgs = []
            with pytest.raises(ConnectionClosed) as closed:
                for _ in range(10_000):  # bounded: 2 s of audio is 48 frames
                    msgs.append(json.loads(ws.recv(timeout=WAIT)))
        assert msgs[-1]["type"] == "ended" and msgs[-1]["reason"] == "shutdown"
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
        # Exits by itself within the drain timeout (plus interpreter exit), with code 0.
        assert srv.proc.wait(timeout=deadline(drain + KILL_MARGIN_S)) == 0
    finally:
        srv.stop()
    assert "Traceback" not in srv.text(), srv.text()
