"""The grasp-server Helm chart, rendered by the real Helm engine and checked object by object.

Helm is `helm-python-sdk`: Helm v4's Go SDK compiled into a library inside the wheel, so
nothing is downloaded at test time. Kubernetes objects are validated with
`kubernetes-validate` against `KUBE_VERSION`; the Prometheus Operator's kinds
(ServiceMonitor, PrometheusRule) are checked structurally, and by `promtool` when it is on
PATH. Every metric name the alerts and the dashboard use is checked against the names
`server/src/metrics.rs` registers, and against a live exposition when `GRASP_METRICS_FILE`
names one (the text of `/metrics`) or `GRASP_SERVER_BIN` names a `grasp-server` binary to
start (which also loads the example gripper, so a bad example fails here).
"""

from __future__ import annotations

import json
import os
import re
import selectors
import shutil
import subprocess
import time
import tomllib
import urllib.parse
import urllib.request
from pathlib import Path

import helm_python as helm
import kubernetes_validate
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
CHART = ROOT / "helm" / "grasp-server"
CONFIG_RS = ROOT / "server" / "src" / "config.rs"
METRICS_RS = ROOT / "server" / "src" / "metrics.rs"
GRIPPER_RS = ROOT / "planner" / "src" / "gripper.rs"

#: The Kubernetes version objects are validated against (and `helm lint` assumes).
KUBE_VERSION = "1.31.0"
#: Kinds whose schemas are not Kubernetes' own: checked structurally instead.
CRD_KINDS = {"ServiceMonitor", "PrometheusRule"}
RELEASE, NAMESPACE = "grasp", "robots"
FULLNAME = f"{RELEASE}-grasp-server"

EXAMPLE_GRIPPERS = yaml.safe_load((CHART / "examples" / "grippers.yaml").read_text())
#: Everything optional switched on.
FULL_VALUES = {
    **EXAMPLE_GRIPPERS,
    "autoscaling": {"enabled": True, "minReplicas": 3, "maxReplicas": 12,
                    "targetMemoryUtilizationPercentage": 80,
                    "behavior": {"scaleDown": {"stabilizationWindowSeconds": 300}}},
    "podDisruptionBudget": {"enabled": True, "maxUnavailable": None, "minAvailable": "50%"},
    "metrics": {"serviceMonitor": {"enabled": True, "labels": {"release": "prometheus"}},
                "prometheusRule": {"enabled": True, "labels": {"release": "prometheus"},
                                   "alertLabels": {"team": "robotics"}}},
    "networkPolicy": {"enabled": True,
                      "grpcFrom": [{"podSelector": {"matchLabels": {"role": "cell"}}}],
                      "adminFrom": [{"namespaceSelector": {"matchLabels": {
                          "kubernetes.io/metadata.name": "monitoring"}}}]},
    "dashboard": {"enabled": True, "annotations": {"grafana_folder": "Robotics"}},
    "preStopSleepSeconds": 3,
    "podAnnotations": {"example.com/owner": "robotics"},
    "modelsConfigMap": "grasp-models",
    "server": {"extraEnv": [{"name": "RUST_BACKTRACE", "value": "1"}],
               "tls": {"secretName": "grasp-tls", "requireClientCert": True}},
}


def render_files(values: dict | None = None) -> dict[str, str]:
    with helm.Chart.load(CHART) as chart:
        return chart.render(values, name=RELEASE, namespace=NAMESPACE, is_install=True)


def render(values: dict | None = None) -> list[dict]:
    """The rendered objects, by template file."""
    docs = []
    for path, text in sorted(render_files(values).items()):
        if path.endswith("NOTES.txt"):
            continue
        docs.extend(d for d in yaml.safe_load_all(text) if d)
    return docs


def one(docs: list[dict], kind: str, name: str | None = None) -> dict:
    found = [d for d in docs if d["kind"] == kind and (name is None or d["metadata"]["name"] == name)]
    assert len(found) == 1, f"{len(found)} {kind} {name or ''} in {[d['kind'] for d in docs]}"
    return found[0]


def container(docs: list[dict]) -> dict:
    return one(docs, "Deployment")["spec"]["template"]["spec"]["containers"][0]


def env(docs: list[dict]) -> dict[str, str]:
    return {e["name"]: e.get("value") for e in container(docs)["env"]}


VALUE_SETS = {"defaults": {}, "everything-on": FULL_VALUES}

# --- Helm itself -----------------------------------------------------------------------


@pytest.mark.parametrize("values", VALUE_SETS.values(), ids=VALUE_SETS.keys())
def test_lint_strict_is_clean(values):
    report = helm.lint(CHART, values, strict=True, kube_version=f"v{KUBE_VERSION}")
    problems = [m for m in report["messages"] if m["severity"] >= 2]
    assert not problems and not report["errors"], json.dumps(report, indent=1)


@pytest.mark.parametrize(
    "bad, where",
    [
        ({"replicaCount": -1}, "/replicaCount"),
        ({"replicaCount": 1.5}, "/replicaCount"),
        ({"replicas": 3}, "replicas"),
        ({"server": {"maxPoints": "many"}}, "/server/maxPoints"),
        ({"server": {"maxPoints": 0}}, "/server/maxPoints"),
        ({"server": {"maxPlanTimeS": 0}}, "/server/maxPlanTimeS"),
        ({"server": {"drainDelayS": -1}}, "/server/drainDelayS"),
        ({"server": {"logFormat": "xml"}}, "/server/logFormat"),
        ({"server": {"grpcPort": 70000}}, "/server/grpcPort"),
        ({"server": {"tls": {"secretName": 7}}}, "/server/tls/secretName"),
        ({"server": {"listen": "0.0.0.0:1"}}, "listen"),
        ({"grippers": {"bad name": "name = 'x'"}}, "'bad name' does not match pattern"),
        ({"grippers": {"empty": ""}}, "/grippers/empty"),
        ({"autoscaling": {"maxReplicas": 0}}, "/autoscaling/maxReplicas"),
        ({"metrics": {"serviceMonitor": {"interval": "often"}}}, "/metrics/serviceMonitor/interval"),
        ({"metrics": {"prometheusRule": {"shedRatio": {"threshold": 2}}}}, "/metrics/prometheusRule/shedRatio/threshold"),
        ({"podDisruptionBudget": {"maxUnavailable": "half"}}, "/podDisruptionBudget/maxUnavailable"),
    ],
)
def test_values_schema_refuses_bad_values(bad, where):
    with pytest.raises(helm.HelmValuesError, match=re.escape(where)):
        render(bad)
    report = helm.lint(CHART, bad, strict=True)
    assert report["errors"], f"helm lint accepted {bad}"


@pytest.mark.parametrize(
    "values, needle",
    [
        ({"terminationGracePeriodSeconds": 15}, "terminationGracePeriodSeconds (15) must exceed"),
        ({"server": {"adminPort": 50051}}, "must differ"),
        ({"autoscaling": {"enabled": True, "minReplicas": 5, "maxReplicas": 2}}, "exceeds"),
        ({"autoscaling": {"enabled": True, "targetCPUUtilizationPercentage": None}}, "needs"),
        ({"podDisruptionBudget": {"minAvailable": 1}}, "exactly one"),
        ({"server": {"maxInflightBytes": 2048}}, "must be at least server.maxMessageBytes"),
        ({"server": {"tls": {"secretName": "", "requireClientCert": True}}}, "needs server.tls.secretName"),
    ],
)
def test_contradictory_values_fail_rendering(values, needle):
    with pytest.raises(helm.HelmError, match=re.escape(needle)):
        render(values)


# --- Kubernetes objects ------------------------------------------------------------------


@pytest.mark.parametrize("values", VALUE_SETS.values(), ids=VALUE_SETS.keys())
def test_every_object_validates_against_kubernetes(values):
    docs = render(values)
    for doc in docs:
        if doc["kind"] in CRD_KINDS:
            continue
        try:
            kubernetes_validate.validate(doc, KUBE_VERSION, strict=True)
        except kubernetes_validate.ValidationError as e:
            pytest.fail(f"{doc['kind']} {doc['metadata']['name']}: {e.message} at {list(e.path)}")
        for key in ("labels", "annotations"):
            for k, v in (doc["metadata"].get(key) or {}).items():
                assert isinstance(v, str), f"{doc['kind']} {key} {k}={v!r} is not a string"


def test_defaults_make_the_core_objects_only():
    kinds = sorted((d["kind"], d["metadata"]["name"]) for d in render())
    assert kinds == sorted([
        ("Deployment", FULLNAME),
        ("PodDisruptionBudget", FULLNAME),
        ("Service", FULLNAME),
        ("Service", f"{FULLNAME}-headless"),
        ("ServiceAccount", FULLNAME),
    ])


def test_everything_on_adds_the_optional_objects():
    kinds = sorted(d["kind"] for d in render(FULL_VALUES))
    assert kinds == sorted([
        "ConfigMap", "ConfigMap", "Deployment", "HorizontalPodAutoscaler", "NetworkPolicy",
        "PodDisruptionBudget", "PrometheusRule", "Service", "Service", "ServiceAccount",
        "ServiceMonitor",
    ])


def server_env_vars() -> set[str]:
    names = set(re.findall(r'env\s*=\s*"(GRASP_[A-Z_]+)"', CONFIG_RS.read_text()))
    assert names, f"no GRASP_* variables found in {CONFIG_RS}"
    return names


def test_every_server_flag_is_set_and_no_other():
    flags = server_env_vars()
    got = env(render(FULL_VALUES))
    grasp = {k for k in got if k.startswith("GRASP_")}
    assert grasp <= flags, f"not server flags: {grasp - flags}"
    assert grasp == flags, f"flags the chart does not set: {flags - grasp}"
    assert "GRASP_GRIPPERS_DIR" not in env(render()), "no grippers, no directory"


def test_env_values_are_what_the_server_parses():
    e = env(render({"server": {"maxMessageBytes": 134217728, "maxPoints": 10000000,
                               "maxConcurrentPlans": 4, "maxPlanTimeS": 2.5,
                               "drainDelayS": 0, "logFormat": "text"}}))
    assert e["GRASP_MAX_MESSAGE_BYTES"] == "134217728"  # not 1.34217728e+08: usize parsing
    assert e["GRASP_MAX_POINTS"] == "10000000"
    assert e["GRASP_MAX_CONCURRENT_PLANS"] == "4"
    assert e["GRASP_MAX_QUEUED_PLANS"] == "8"
    assert e["GRASP_MAX_PLAN_TIME_S"] == "2.5"
    assert e["GRASP_DRAIN_DELAY_S"] == "0"
    assert e["GRASP_LOG_FORMAT"] == "text"
    assert e["GRASP_LISTEN"] == "0.0.0.0:50051"
    assert e["GRASP_METRICS_LISTEN"] == "0.0.0.0:9090"
    e = env(render({"server": {"bindAddress": "::", "grpcPort": 7000, "adminPort": 7001}}))
    assert (e["GRASP_LISTEN"], e["GRASP_METRICS_LISTEN"]) == ("[::]:7000", "[::]:7001")
    assert env(render())["GRASP_LOG_FORMAT"] == "json"


def test_probes_hit_the_ports_the_server_listens_on():
    docs = render({"server": {"grpcPort": 7000, "adminPort": 7001}})
    c = container(docs)
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"grpc": 7000, "admin": 7001}
    assert c["readinessProbe"]["grpc"] == {"port": 7000, "service": "grasp.v1.GraspPlanner"}
    assert c["livenessProbe"]["httpGet"] == {"path": "/live", "port": "admin"}
    main = one(docs, "Service", FULLNAME)
    assert {p["name"]: p["port"] for p in main["spec"]["ports"]} == {"grpc": 7000, "admin": 7001}
    headless = one(docs, "Service", f"{FULLNAME}-headless")
    assert headless["spec"]["clusterIP"] == "None"
    assert [p["name"] for p in headless["spec"]["ports"]] == ["grpc"]
    for svc in (main, headless):
        assert svc["spec"]["selector"] == one(docs, "Deployment")["spec"]["selector"]["matchLabels"]


@pytest.mark.parametrize(
    "values",
    [
        {},
        {"preStopSleepSeconds": 5, "server": {"drainDelayS": 2.5, "shutdownGraceS": 30}},
        {"server": {"drainDelayS": 0, "shutdownGraceS": 0.2}},
        {"terminationGracePeriodSeconds": 16},
    ],
)
def test_grace_period_covers_the_shutdown_sequence(values):
    with helm.Chart.load(CHART) as chart:
        v = chart.merge_values(values)
    pod = one(render(values), "Deployment")["spec"]["template"]["spec"]
    needed = v["preStopSleepSeconds"] + v["server"]["drainDelayS"] + v["server"]["shutdownGraceS"]
    assert pod["terminationGracePeriodSeconds"] > needed
    hook = pod["containers"][0].get("lifecycle", {}).get("preStop")
    if v["preStopSleepSeconds"]:
        assert hook == {"sleep": {"seconds": v["preStopSleepSeconds"]}}
    else:
        assert hook is None


def test_pods_run_locked_down():
    spec = one(render(FULL_VALUES), "Deployment")["spec"]["template"]["spec"]
    assert spec["securityContext"]["runAsNonRoot"] is True
    assert spec["securityContext"]["runAsUser"] == 65532
    assert spec["securityContext"]["seccompProfile"] == {"type": "RuntimeDefault"}
    assert spec["automountServiceAccountToken"] is False
    sc = spec["containers"][0]["securityContext"]
    assert sc["readOnlyRootFilesystem"] is True
    assert sc["allowPrivilegeEscalation"] is False
    assert sc["capabilities"] == {"drop": ["ALL"]}
    assert sc["seccompProfile"] == {"type": "RuntimeDefault"}


def test_autoscaling_owns_the_replica_count():
    assert one(render(), "Deployment")["spec"]["replicas"] == 2
    docs = render(FULL_VALUES)
    assert "replicas" not in one(docs, "Deployment")["spec"]
    hpa = one(docs, "HorizontalPodAutoscaler")
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": FULLNAME}
    assert (hpa["spec"]["minReplicas"], hpa["spec"]["maxReplicas"]) == (3, 12)
    assert [m["resource"]["name"] for m in hpa["spec"]["metrics"]] == ["cpu", "memory"]
    pdb = one(docs, "PodDisruptionBudget")
    assert pdb["spec"]["minAvailable"] == "50%" and "maxUnavailable" not in pdb["spec"]
    assert pdb["spec"]["selector"]["matchLabels"] == one(docs, "Deployment")["spec"]["selector"]["matchLabels"]


def test_network_policy_opens_the_two_ports_to_the_given_peers():
    np_ = one(render(FULL_VALUES), "NetworkPolicy")
    rules = {r["ports"][0]["port"]: r.get("from") for r in np_["spec"]["ingress"]}
    assert rules == {"grpc": FULL_VALUES["networkPolicy"]["grpcFrom"],
                     "admin": FULL_VALUES["networkPolicy"]["adminFrom"]}
    open_ = one(render({"networkPolicy": {"enabled": True}}), "NetworkPolicy")
    assert all("from" not in r for r in open_["spec"]["ingress"]), "empty peer lists mean any"


def notes(values: dict | None = None) -> str:
    return next(text for path, text in render_files(values).items() if path.endswith("NOTES.txt"))


def test_notes_warn_about_risky_values_only():
    assert "WARNING" not in notes()
    text = notes({"replicaCount": 1, "server": {"shutdownGraceS": 2}})
    assert "server.shutdownGraceS (2) is below server.maxPlanTimeS" in text
    assert "replicaCount is 1" in text
    assert "wide_pad.toml" in notes(EXAMPLE_GRIPPERS)


def test_tls_mounts_the_secret_and_probes_readiness_over_http():
    docs = render({"server": {"tls": {"secretName": "grasp-tls", "requireClientCert": True}}})
    c = container(docs)
    e = env(docs)
    assert (e["GRASP_TLS_CERT"], e["GRASP_TLS_KEY"], e["GRASP_TLS_CLIENT_CA"]) == (
        "/etc/grasp/tls/tls.crt", "/etc/grasp/tls/tls.key", "/etc/grasp/tls/ca.crt")
    (mount,) = c["volumeMounts"]
    (volume,) = one(docs, "Deployment")["spec"]["template"]["spec"]["volumes"]
    assert mount == {"name": "tls", "mountPath": "/etc/grasp/tls", "readOnly": True}
    assert volume == {"name": "tls", "secret": {"secretName": "grasp-tls"}}
    assert c["readinessProbe"]["httpGet"] == {"path": "/ready", "port": "admin"}
    assert "grpc" not in c["readinessProbe"]
    plain = env(render({"server": {"tls": {"secretName": "grasp-tls", "requireClientCert": False}}}))
    assert "GRASP_TLS_CLIENT_CA" not in plain and "GRASP_TLS_CERT" in plain
    assert not any(k.startswith("GRASP_TLS_") for k in env(render()))


def test_a_models_config_map_becomes_the_models_directory():
    docs = render({"modelsConfigMap": "grasp-models", "server": {"modelsPollS": 0.5}})
    pod = one(docs, "Deployment")["spec"]["template"]["spec"]
    (mount,) = pod["containers"][0]["volumeMounts"]
    (volume,) = pod["volumes"]
    assert mount == {"name": "models", "mountPath": "/etc/grasp/models", "readOnly": True}
    assert volume == {"name": "models", "configMap": {"name": "grasp-models"}}
    e = env(docs)
    assert e["GRASP_MODELS_DIR"] == "/etc/grasp/models" and e["GRASP_MODELS_POLL_S"] == "0.5"
    # Without one, the image's own models (its GRASP_MODELS_DIR) serve.
    assert "GRASP_MODELS_DIR" not in env(render())


# --- Grippers ---------------------------------------------------------------------------


def test_grippers_become_files_in_the_directory_the_server_reads():
    docs = render(EXAMPLE_GRIPPERS)
    cm = one(docs, "ConfigMap", f"{FULLNAME}-grippers")
    assert sorted(cm["data"]) == ["wide_pad.toml"]
    assert cm["data"]["wide_pad.toml"].strip() == EXAMPLE_GRIPPERS["grippers"]["wide_pad"].strip()
    pod = one(docs, "Deployment")["spec"]["template"]["spec"]
    (mount,) = pod["containers"][0]["volumeMounts"]
    (volume,) = pod["volumes"]
    assert mount["name"] == volume["name"] and volume["configMap"]["name"] == cm["metadata"]["name"]
    assert mount["mountPath"] == env(docs)["GRASP_GRIPPERS_DIR"] == "/etc/grasp/grippers"
    assert mount["readOnly"] is True


def test_a_changed_catalogue_rolls_the_pods():
    def checksum(values):
        return one(render(values), "Deployment")["spec"]["template"]["metadata"]["annotations"]["checksum/grippers"]

    changed = {"grippers": {"wide_pad": EXAMPLE_GRIPPERS["grippers"]["wide_pad"].replace("0.070", "0.068")}}
    assert checksum(EXAMPLE_GRIPPERS) != checksum(changed)


def rust_struct_fields(src: str, name: str) -> tuple[set[str], set[str]]:
    """(all fields, required fields) of a serde struct or struct-like enum variant body."""
    m = re.search(rf"(?:pub struct |^\s*){name} \{{(.*?)\n\s*\}}", src, re.S | re.M)
    assert m, f"{name} not found in {GRIPPER_RS}"
    fields, required = set(), set()
    attrs = ""
    for line in m.group(1).splitlines():
        line = line.strip()
        if line.startswith("#["):
            attrs += line
        elif f := re.match(r"(?:pub )?(\w+):\s*(.*?),?$", line):
            fields.add(f.group(1))
            if "default" not in attrs and not f.group(2).startswith("Option<"):
                required.add(f.group(1))
            attrs = ""
    return fields, required


def check_keys(table: dict, src: str, struct: str, where: str) -> None:
    fields, required = rust_struct_fields(src, struct)
    assert set(table) <= fields, f"{where}: unknown keys {set(table) - fields} ({struct})"
    assert required <= set(table), f"{where}: missing {required - set(table)} ({struct})"


def check_body(body: dict, src: str, where: str) -> None:
    variant = {"box": "Box", "hull": "Hull"}.get(body.get("kind"))
    assert variant, f"{where}.kind must be box or hull"
    enum = re.search(r"pub enum BodySpec \{(.*?)\n\}", src, re.S)
    assert enum, f"BodySpec not found in {GRIPPER_RS}"
    check_keys({k: v for k, v in body.items() if k != "kind"}, enum.group(1), variant, where)


def test_example_gripper_follows_the_gripper_spec_schema():
    """Keys only, against GripperSpec's serde structs (deny_unknown_fields); the values are
    validated by the server itself in test_example_grippers_load_in_the_server."""
    src = GRIPPER_RS.read_text()
    for name, text in EXAMPLE_GRIPPERS["grippers"].items():
        spec = tomllib.loads(text)
        check_keys(spec, src, "GripperSpec", name)
        for i, body in enumerate(spec.get("palm", [])):
            check_body(body, src, f"{name}.palm[{i}]")
        for j, finger in enumerate(spec["fingers"]):
            check_keys(finger, src, "FingerSpec", f"{name}.fingers[{j}]")
            check_keys(finger["surface"], src, "SurfaceSpec", f"{name}.fingers[{j}].surface")
            if "mesh" in finger["surface"]:
                check_keys(finger["surface"]["mesh"], src, "MeshSpec", f"{name}.fingers[{j}].surface.mesh")
            for i, body in enumerate(finger.get("collision", [])):
                check_body(body, src, f"{name}.fingers[{j}].collision[{i}]")
        assert spec["name"] not in {"default", "flat"}, "built-in names cannot be reused"


# --- Prometheus Operator objects ---------------------------------------------------------


def test_service_monitor_scrapes_the_main_service_only():
    docs = render(FULL_VALUES)
    sm = one(docs, "ServiceMonitor")
    assert sm["apiVersion"] == "monitoring.coreos.com/v1"
    assert sm["metadata"]["labels"]["release"] == "prometheus"
    selector = sm["spec"]["selector"]["matchLabels"]
    services = {d["metadata"]["name"]: d for d in docs if d["kind"] == "Service"}
    matching = [n for n, s in services.items() if selector.items() <= s["metadata"]["labels"].items()]
    assert matching == [FULLNAME], "the headless Service would scrape each pod twice"
    assert sm["spec"]["namespaceSelector"] == {"matchNames": [NAMESPACE]}
    (endpoint,) = sm["spec"]["endpoints"]
    assert endpoint["port"] in {p["name"] for p in services[FULLNAME]["spec"]["ports"]}
    assert endpoint["path"] == "/metrics"
    assert set(endpoint) <= {"port", "path", "interval", "scrapeTimeout"}


def prometheus_rule(values=FULL_VALUES) -> dict:
    return one(render(values), "PrometheusRule")


def test_prometheus_rule_is_well_formed():
    rule = prometheus_rule()
    assert rule["apiVersion"] == "monitoring.coreos.com/v1"
    assert set(rule["spec"]) == {"groups"}
    alerts = {}
    for group in rule["spec"]["groups"]:
        assert set(group) <= {"name", "interval", "rules"} and group["rules"]
        for r in group["rules"]:
            assert set(r) <= {"alert", "expr", "for", "labels", "annotations"}, r
            assert re.fullmatch(r"([0-9]+(ms|s|m|h))+", r["for"])
            assert r["labels"]["severity"] and r["labels"]["team"] == "robotics"
            assert r["annotations"]["summary"] and r["annotations"]["description"]
            # Scoped to this release: the ServiceMonitor's job label is the main Service's name.
            assert f'job="{FULLNAME}"' in r["expr"] and f'namespace="{NAMESPACE}"' in r["expr"]
            assert r["expr"].count("(") == r["expr"].count(")")
            assert r["expr"].count("{") == r["expr"].count("}")
            alerts[r["alert"]] = r
    assert set(alerts) == {"GraspServerShedding", "GraspServerPlanLatencyHigh", "GraspServerErrorRatio"}


PROMTOOL = shutil.which("promtool")
needs_promtool = pytest.mark.skipif(
    PROMTOOL is None, reason="promtool is not on PATH (Debian: apt-get install prometheus)")


@needs_promtool
def test_promtool_checks_the_rules(tmp_path):
    rules = tmp_path / "rules.yaml"
    rules.write_text(yaml.safe_dump({"groups": prometheus_rule()["spec"]["groups"]}))
    out = subprocess.run([PROMTOOL, "check", "rules", str(rules)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


@needs_promtool
def test_alerts_fire_on_trouble_and_stay_quiet_otherwise(tmp_path):
    groups = prometheus_rule()["spec"]["groups"]
    for g in groups:
        for r in g["rules"]:
            r.pop("annotations")  # checked by `promtool check rules`; here: expr, for, labels
    (tmp_path / "rules.yaml").write_text(yaml.safe_dump({"groups": groups}))
    sel = f'job="{FULLNAME}",namespace="{NAMESPACE}",pod="p0"'
    planner = f'{sel},grpc_service="grasp.v1.GraspPlanner"'

    def handled(method, code, per_min):
        return {"series": f'grpc_server_handled_total{{{planner},grpc_method="{method}",grpc_code="{code}"}}',
                "values": f"0+{per_min}x40"}

    def latency(method, slow):
        # The server's buckets are 0.5 ms * 2^k; all calls in (8.192, 16.384] s, or under 1 ms.
        le_of_all = "16.384" if slow else "0.001"
        out = []
        for le in ("0.001", "8.192", "16.384", "+Inf"):
            full = le == "+Inf" or float(le) >= float(le_of_all)
            out.append({"series": f'grpc_server_handling_seconds_bucket{{{planner},grpc_method="{method}",le="{le}"}}',
                        "values": f"0+{10 if full else 0}x40"})
        return out

    labels = {"namespace": NAMESPACE, "job": FULLNAME, "team": "robotics"}
    trouble = {
        "interval": "1m",
        "input_series": [
            handled("PlanGrasps", "OK", 10),
            handled("PlanGrasps", "RESOURCE_EXHAUSTED", 10),
            handled("PlanGrasps", "INTERNAL", 10),
            {"series": f'grasp_plans_shed_total{{{sel},reason="overloaded"}}', "values": "0+10x40"},
            *latency("PlanGrasps", slow=True),
        ],
        "alert_rule_test": [
            {"eval_time": "30m", "alertname": "GraspServerShedding",
             "exp_alerts": [{"exp_labels": {**labels, "severity": "warning"}}]},
            {"eval_time": "30m", "alertname": "GraspServerPlanLatencyHigh",
             "exp_alerts": [{"exp_labels": {**labels, "severity": "warning"}}]},
            {"eval_time": "30m", "alertname": "GraspServerErrorRatio",
             "exp_alerts": [{"exp_labels": {**labels, "severity": "critical"}}]},
        ],
    }
    calm = {
        "interval": "1m",
        "input_series": [
            handled("PlanGrasps", "OK", 10),
            handled("StreamGrasps", "OK", 10),
            handled("PlanGrasps", "INVALID_ARGUMENT", 1),
            {"series": f'grasp_plans_shed_total{{{sel},reason="draining"}}', "values": "0+10x40"},
            *latency("PlanGrasps", slow=False),
        ],
        "alert_rule_test": [
            {"eval_time": "30m", "alertname": a, "exp_alerts": []}
            for a in ("GraspServerShedding", "GraspServerPlanLatencyHigh", "GraspServerErrorRatio")
        ],
    }
    tests = tmp_path / "tests.yaml"
    tests.write_text(yaml.safe_dump({"rule_files": ["rules.yaml"], "evaluation_interval": "1m",
                                     "tests": [trouble, calm]}))
    out = subprocess.run([PROMTOOL, "test", "rules", str(tests)], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr


# --- Dashboard --------------------------------------------------------------------------

DASHBOARD = json.loads((CHART / "dashboards" / "grasp-server.json").read_text())


def test_dashboard_ships_as_a_sidecar_configmap():
    cm = one(render(FULL_VALUES), "ConfigMap", f"{FULLNAME}-dashboard")
    assert cm["metadata"]["labels"]["grafana_dashboard"] == "1"
    assert cm["metadata"]["annotations"] == {"grafana_folder": "Robotics"}
    assert json.loads(cm["data"]["grasp-server.json"]) == DASHBOARD


def test_dashboard_panels_are_laid_out_and_use_the_datasource_variable():
    taken = set()
    for p in DASHBOARD["panels"]:
        g = p["gridPos"]
        cells = {(x, y) for x in range(g["x"], g["x"] + g["w"]) for y in range(g["y"], g["y"] + g["h"])}
        assert not cells & taken, f"panel {p['title']!r} overlaps another"
        assert g["x"] + g["w"] <= 24
        taken |= cells
        if p["type"] != "row":
            assert p["datasource"]["uid"] == "${datasource}" and p["targets"], p["title"]
    assert len({p["id"] for p in DASHBOARD["panels"]}) == len(DASHBOARD["panels"])
    titles = {p["title"] for p in DASHBOARD["panels"]}
    for wanted in ("Requests by status code", "Plan call latency", "Prepare vs the rest of the call",
                   "ISF runs per plan", "Grasps per plan", "Shed plans", "Plans in flight and queued",
                   "Requests by pod"):
        assert wanted in titles


# --- Metric names -----------------------------------------------------------------------

PROMQL_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool",
                   "and", "or", "unless", "offset", "inf", "nan"}
#: Labels Prometheus (with the Operator's Kubernetes discovery) attaches to every target.
TARGET_LABELS = {"job", "instance", "namespace", "pod", "service", "endpoint", "container"}


def promql_exprs() -> list[tuple[str, str]]:
    """(where, expr) for every PromQL expression in the rules and the dashboard."""
    out = []
    for g in prometheus_rule()["spec"]["groups"]:
        for r in g["rules"]:
            out.append((f"alert {r['alert']}", r["expr"]))
    for p in DASHBOARD["panels"]:
        for t in p.get("targets", []):
            out.append((f"panel {p['title']!r}", t["expr"]))
    for v in DASHBOARD["templating"]["list"]:
        if v["type"] == "query":
            q = v["query"]["query"] if isinstance(v["query"], dict) else v["query"]
            m = re.fullmatch(r"label_values\((.*),\s*(\w+)\)", q)
            assert m, f"variable {v['name']}: {q}"
            out.append((f"variable {v['name']}", m.group(1)))
    return out


def strip_promql(expr: str) -> str:
    e = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)
    e = re.sub(r"\[[^\]]*\]", " ", e)
    return e


def metric_names(expr: str) -> set[str]:
    e = strip_promql(expr)
    e = re.sub(r"\{[^}]*\}", " ", e)
    e = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", e)
    names = set()
    for m in re.finditer(r"(?<![\w.$])([A-Za-z_:][\w:]*)(\s*\()?", e):
        if not m.group(2) and m.group(1).lower() not in PROMQL_KEYWORDS:
            names.add(m.group(1))
    return names


def label_names(expr: str) -> set[str]:
    e = strip_promql(expr)
    names = set()
    for block in re.findall(r"\{([^}]*)\}", e):
        names |= set(re.findall(r"(\w+)\s*(?:=~|!~|!=|=)", block))
    for block in re.findall(r"\b(?:by|without|on|ignoring)\s*\(([^)]*)\)", e):
        names |= {n.strip() for n in block.split(",") if n.strip()}
    return names


def registered_metrics() -> dict[str, str]:
    """Sample names the server exports (prometheus-client suffixes) → the metric's kind."""
    src = METRICS_RS.read_text()
    out = {}
    for name, var in re.findall(r'registry\.register\(\s*"(\w+)",\s*"(?:[^"\\]|\\.)*",\s*(\w+)\.clone\(\)', src):
        decl = re.search(rf"let {var}\s*=\s*(.*?);\n", src, re.S)
        assert decl, f"cannot find how {var} ({name}) is made in {METRICS_RS}"
        kind = next((k for k in ("Histogram", "Counter", "Gauge") if k in decl.group(1)), None)
        assert kind, f"unknown kind of {name}: {decl.group(1)}"
        suffixes = {"Histogram": ("_bucket", "_sum", "_count"), "Counter": ("_total",), "Gauge": ("",)}[kind]
        out.update({name + s: kind for s in suffixes})
    assert out, f"no registry.register calls found in {METRICS_RS}"
    return out


def registered_labels() -> set[str]:
    src = METRICS_RS.read_text()
    bodies = re.findall(r"#\[derive\([^)]*EncodeLabelSet[^)]*\)\]\s*pub struct \w+ \{(.*?)\n\}", src, re.S)
    assert bodies, f"no EncodeLabelSet structs in {METRICS_RS}"
    return {f for body in bodies for f in re.findall(r"pub (\w+):", body)}


def test_promql_parser_finds_names():
    assert metric_names('sum by (le) (rate(a_bucket{x="y{z}",q=~"$v"}[$__rate_interval])) / b_total > 1e3') == {"a_bucket", "b_total"}
    assert label_names('sum by (pod, le) (rate(a{x="1",y!~"2"}[5m]))') == {"pod", "le", "x", "y"}


def test_promql_uses_only_metrics_the_server_registers():
    exported = registered_metrics()
    used = {}
    for where, expr in promql_exprs():
        for name in metric_names(expr):
            used.setdefault(name, where)
    unknown = {n: w for n, w in used.items() if n not in exported}
    assert not unknown, f"not exported by server/src/metrics.rs: {unknown}"
    assert len(used) >= 6, used


def test_promql_uses_only_labels_that_exist():
    known = registered_labels() | TARGET_LABELS | {"le"}
    for where, expr in promql_exprs():
        assert label_names(expr) <= known, f"{where}: {label_names(expr) - known}"


def exposition_names(text: str) -> set[str]:
    """Sample names in a Prometheus or OpenMetrics exposition, including those of metric
    families that have no samples yet (a labelled family appears once it is first used)."""
    suffixes = {"counter": ("_total", "_created"), "histogram": ("_bucket", "_sum", "_count", "_created"),
                "summary": ("", "_sum", "_count", "_created"), "gauge": ("",), "info": ("_info",),
                "unknown": ("",), "untyped": ("",), "stateset": ("",),
                "gaugehistogram": ("_bucket", "_gsum", "_gcount")}
    names = set()
    for line in text.splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split(None, 3)
            names |= {name + s for s in suffixes.get(kind.strip(), ("",))} | {name}
        elif line and not line.startswith("#"):
            names.add(re.match(r"[A-Za-z_:][\w:]*", line).group(0))
    return names


def grpc_health_check(grpc: str) -> int:
    """One unary `grpc.health.v1.Health/Check` over HTTP/2 with prior knowledge (what a gRPC
    client sends); returns its `grpc-status`. The per-RPC series (`grpc_server_handled_total`,
    `grpc_server_handling_seconds`) exist only after a call."""
    import socket

    import h2.config
    import h2.connection
    import h2.events

    host, port = grpc.rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        conn = h2.connection.H2Connection(h2.config.H2Configuration(client_side=True))
        conn.initiate_connection()
        stream = conn.get_next_available_stream_id()
        conn.send_headers(stream, [
            (":method", "POST"), (":scheme", "http"), (":path", "/grpc.health.v1.Health/Check"),
            (":authority", grpc), ("content-type", "application/grpc"), ("te", "trailers"),
        ])
        # An empty HealthCheckRequest: the 5-byte length prefix of a zero-length message.
        conn.send_data(stream, b"\x00\x00\x00\x00\x00", end_stream=True)
        sock.sendall(conn.data_to_send())
        status = None
        while status is None:
            data = sock.recv(65536)
            if not data:
                break
            for event in conn.receive_data(data):
                if isinstance(event, (h2.events.ResponseReceived, h2.events.TrailersReceived)):
                    headers = {k.decode() if isinstance(k, bytes) else k:
                               v.decode() if isinstance(v, bytes) else v for k, v in event.headers}
                    if "grpc-status" in headers:
                        status = int(headers["grpc-status"])
                elif isinstance(event, h2.events.DataReceived):
                    conn.acknowledge_received_data(event.flow_controlled_length, event.stream_id)
            sock.sendall(conn.data_to_send())
        assert status is not None, "no grpc-status from the health check"
        return status


def start_server(binary: str, grippers_dir: Path) -> tuple[subprocess.Popen, str]:
    """Starts grasp-server on loopback ports; returns it and its admin address, after one
    gRPC call (see `grpc_health_check`)."""
    proc = subprocess.Popen(
        [binary, "--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0",
         "--grippers-dir", str(grippers_dir), "--log-format", "json", "--log", "info"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    if not sel.select(timeout=60):
        proc.kill()
        pytest.fail("grasp-server printed no `listening` line within 60 s")
    line = proc.stdout.readline()
    m = re.search(r"admin=(\S+)", line)
    g = re.search(r"grpc=(\S+)", line)
    if not (m and g):
        proc.kill()
        pytest.fail(f"grasp-server did not start: {line!r} {proc.stderr.read()}")
    assert grpc_health_check(g.group(1)) == 0
    return proc, m.group(1)


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    """A grasp-server started from GRASP_SERVER_BIN with the example grippers, and its
    /metrics text and log."""
    binary = os.environ.get("GRASP_SERVER_BIN")
    if not binary:
        pytest.skip("GRASP_SERVER_BIN is not set (a built grasp-server binary, e.g. target/debug/grasp-server)")
    cm = one(render(EXAMPLE_GRIPPERS), "ConfigMap", f"{FULLNAME}-grippers")
    d = tmp_path_factory.mktemp("grippers")
    for name, text in cm["data"].items():
        (d / name).write_text(text)
    proc, admin = start_server(binary, d)
    try:
        with urllib.request.urlopen(f"http://{admin}/metrics", timeout=10) as r:
            text = r.read().decode()
        with urllib.request.urlopen(f"http://{admin}/ready", timeout=10) as r:
            assert r.status == 200
    finally:
        proc.terminate()
        _, log = proc.communicate(timeout=60)
    return {"metrics": text, "log": log, "returncode": proc.returncode}


def test_example_grippers_load_in_the_server(live_server):
    for text in EXAMPLE_GRIPPERS["grippers"].values():
        name = tomllib.loads(text)["name"]
        assert name in live_server["log"], f"{name} not in the catalogue the server logged"
    assert live_server["returncode"] == 0, live_server["log"]


@pytest.fixture(scope="module")
def live_exposition(request) -> str:
    path = os.environ.get("GRASP_METRICS_FILE")
    if path:
        return Path(path).read_text()
    if os.environ.get("GRASP_SERVER_BIN"):
        return request.getfixturevalue("live_server")["metrics"]
    pytest.skip("neither GRASP_METRICS_FILE (a saved /metrics of a running grasp-server) "
                "nor GRASP_SERVER_BIN (a grasp-server binary to start) is set")


def test_promql_uses_only_metrics_a_live_server_exports(live_exposition):
    exported = exposition_names(live_exposition)
    assert "grasp_plans_in_flight" in exported, "this does not look like grasp-server's /metrics"
    missing = {}
    for where, expr in promql_exprs():
        for name in metric_names(expr) - exported:
            missing.setdefault(name, where)
    assert not missing, f"not in the exposition: {missing}"


def test_exposition_parser_knows_empty_families():
    text = ("# HELP grasp_plans_shed Plans refused.\n# TYPE grasp_plans_shed counter\n"
            "# TYPE grasp_prepare_seconds histogram\ngrasp_prepare_seconds_bucket{le=\"0.001\"} 0\n"
            "# TYPE up gauge\nup 1\n# EOF\n")
    names = exposition_names(text)
    assert {"grasp_plans_shed_total", "grasp_prepare_seconds_count", "up"} <= names


# --- Docs -------------------------------------------------------------------------------


def leaf_paths(d: dict, prefix: str = "") -> set[str]:
    out = set()
    for k, v in d.items():
        path = f"{prefix}{k}"
        out |= leaf_paths(v, path + ".") if isinstance(v, dict) and v else {path}
    return out


def test_readme_documents_every_value():
    readme = (CHART / "README.md").read_text().split("\n## Values\n", 1)[1].split("\n## ", 1)[0]
    documented = set(re.findall(r"^\| `([\w.]+)` \|", readme, re.M))
    with helm.Chart.load(CHART) as chart:
        leaves = leaf_paths(chart.values)
    undocumented = {p for p in leaves
                    if not any(p == d or p.startswith(d + ".") for d in documented)}
    assert not undocumented, f"values missing from the README table: {sorted(undocumented)}"
    paths = leaves | {p.rsplit(".", i)[0] for p in leaves for i in range(1, p.count(".") + 1)}
    assert documented <= paths, f"README documents values that do not exist: {documented - paths}"


PROMETHEUS = shutil.which("prometheus")


@pytest.mark.skipif(PROMETHEUS is None or not os.environ.get("GRASP_SERVER_BIN"),
                    reason="needs prometheus on PATH (Debian's prometheus package) and GRASP_SERVER_BIN")
def test_a_real_prometheus_scrapes_the_server(tmp_path):
    """Prometheus itself, scraping a live server's /metrics the way the ServiceMonitor has it
    scraped: the target is up and the server's series are stored, with no scrape errors."""
    import socket

    d = tmp_path / "grippers"
    d.mkdir()
    proc, admin = start_server(os.environ["GRASP_SERVER_BIN"], d)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        web = f"127.0.0.1:{s.getsockname()[1]}"
    (tmp_path / "prometheus.yml").write_text(
        "global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\n"
        f"scrape_configs:\n  - job_name: grasp\n    static_configs:\n      - targets: ['{admin}']\n")
    prom = subprocess.Popen(
        [PROMETHEUS, f"--config.file={tmp_path / 'prometheus.yml'}",
         f"--storage.tsdb.path={tmp_path / 'data'}", f"--web.listen-address={web}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def query(q: str) -> list:
        url = f"http://{web}/api/v1/query?" + urllib.parse.urlencode({"query": q})
        with urllib.request.urlopen(url, timeout=5) as r:
            return json.load(r)["data"]["result"]

    try:
        deadline = time.monotonic() + 60
        up, shed, health = [], [], []
        while time.monotonic() < deadline and not (up and shed and health):
            time.sleep(0.5)
            try:
                up = [r for r in query('up{job="grasp"}') if r["value"][1] == "1"]
                shed = query('grasp_plans_shed_total{job="grasp"}')
                health = query('grpc_server_handled_total{grpc_service="grpc.health.v1.Health"}')
            except OSError:
                continue
        assert up, "Prometheus never saw the target up"
        assert {r["metric"]["reason"] for r in shed} >= {"overloaded", "draining"}
        assert health, "the per-RPC series of the health check were not stored"
        with urllib.request.urlopen(f"http://{web}/api/v1/targets", timeout=5) as r:
            (target,) = json.load(r)["data"]["activeTargets"]
        assert target["lastError"] == "", target["lastError"]
    finally:
        prom.terminate()
        proc.terminate()
        prom.communicate(timeout=30)
        proc.communicate(timeout=60)
