"""Checks the deployment files of deploy/ without a cluster or a container engine.

- deploy/kubernetes/*.yaml against the Kubernetes API schemas (kubernetes-validate, strict: an
  unknown or misspelt field fails), for the oldest Kubernetes version the files claim to support;
- every OPE_* variable set in the Kubernetes ConfigMap, deploy/compose.yaml and
  deploy/bridge-ope.env is one the service reads (a string literal in crates/*/src);
- the StatefulSet mounts the paths its ConfigMap points at and probes its gRPC port;
- compose publishes only on the host's loopback, and Prometheus scrapes the service's metrics port;
- the scale-out set (deploy/kubernetes/scale-out/, deploy/compose-scale-out.yaml): the server runs
  without an in-process worker, one replica replaced with Recreate, probed on its gRPC port; the
  workers run `worker`, are named after their pod and probed on their metrics port; both take the
  database from the Secret (a postgres:// URL); the Service selects only the server; compose's
  workers and server share one Postgres URL and Prometheus scrapes every worker replica.

Prints one line per check and exits non-zero with the reasons if any fails.
"""

import pathlib
import re
import sys

import kubernetes_validate
import yaml

ROOT = pathlib.Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
KUBERNETES_VERSION = "1.30.0"  # gRPC probes are stable from 1.27

failures = []


def check(ok: bool, what: str) -> None:
    print(("ok   " if ok else "FAIL ") + what)
    if not ok:
        failures.append(what)


known = set()
for source in ROOT.glob("crates/*/src/**/*.rs"):
    known.update(re.findall(r'"(OPE_[A-Z_]+)"', source.read_text()))
check(len(known) > 10, f"the service's variables found in crates/*/src ({len(known)})")

def manifests(folder: pathlib.Path) -> dict:
    """Every document of the folder's *.yaml, schema-checked, by (kind, name)."""
    found = {}
    for path in sorted(folder.glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            try:
                kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)
                check(True, f"{path.name}: {doc['kind']}/{doc['metadata']['name']} is valid Kubernetes {KUBERNETES_VERSION}")
            except kubernetes_validate.ValidationError as e:
                check(False, f"{path.name}: {e}")
            found[(doc["kind"], doc["metadata"]["name"])] = doc
    return found


resources = {kind: doc for (kind, _), doc in manifests(DEPLOY / "kubernetes").items()}

config = resources["ConfigMap"]["data"]
for name in config:
    check(name in known, f"ConfigMap sets {name}, which the service reads")
pod = resources["StatefulSet"]["spec"]["template"]["spec"]
container = pod["containers"][0]
mounts = [m["mountPath"] for m in container["volumeMounts"]]
for name in ["OPE_DATABASE", "OPE_AUTH_TOKENS", "OPE_TLS_CERT", "OPE_TLS_KEY"]:
    if name in config:
        check(any(config[name].startswith(m + "/") for m in mounts), f"{name} ({config[name]}) lies in a mounted volume")
grpc_port = next(p["containerPort"] for p in container["ports"] if p["name"] == "grpc")
check(config["OPE_LISTEN"].endswith(f":{grpc_port}"), "the service listens on the container's grpc port")
for probe in ["readinessProbe", "livenessProbe"]:
    check(container[probe]["grpc"]["port"] == grpc_port, f"{probe} asks the gRPC health service on that port")
metrics_port = next(p["containerPort"] for p in container["ports"] if p["name"] == "metrics")
check(config["OPE_METRICS_ADDR"].endswith(f":{metrics_port}"), "metrics are served on the container's metrics port")

compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
service = compose["services"]["bridge-ope"]
for name in service["environment"]:
    check(name in known, f"compose sets {name}, which the service reads")
for name, spec in compose["services"].items():
    for port in spec.get("ports", []):
        check(str(port).startswith("127.0.0.1:"), f"compose {name} publishes {port} on loopback only")
prometheus = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
targets = [t for job in prometheus["scrape_configs"] for c in job["static_configs"] for t in c["targets"]]
metrics = "bridge-ope:" + service["environment"]["OPE_METRICS_ADDR"].rsplit(":", 1)[1]
check(metrics in targets, f"Prometheus scrapes {metrics}")

scale_out = manifests(DEPLOY / "kubernetes" / "scale-out")
shared = scale_out[("ConfigMap", "bridge-ope-scale-out")]["data"]
for name in shared:
    check(name in known, f"scale-out ConfigMap sets {name}, which the service reads")
check("OPE_DATABASE" not in shared, "scale-out ConfigMap leaves the database URL (a password) to the Secret")
database_url = scale_out[("Secret", "bridge-ope-database")]["stringData"]["OPE_DATABASE"]
check(database_url.startswith("postgres://"), "the scale-out Secret's OPE_DATABASE is a postgres:// URL")
server = scale_out[("Deployment", "bridge-ope-server")]
workers = scale_out[("Deployment", "bridge-ope-worker")]
for deployment in [server, workers]:
    name = deployment["metadata"]["name"]
    container = deployment["spec"]["template"]["spec"]["containers"][0]
    sources = [next(iter(v.values()))["name"] for v in container["envFrom"]]
    check(sources == ["bridge-ope-scale-out", "bridge-ope-database"], f"{name} reads the shared flags and the database Secret")
    for variable in container.get("env", []):
        check(variable["name"] in known, f"{name} sets {variable['name']}, which the service reads")
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    check(deployment["spec"]["selector"]["matchLabels"] == labels, f"{name} selects its own pods")
server_container = server["spec"]["template"]["spec"]["containers"][0]
check(server_container["args"] == ["serve"], "the scale-out server runs `serve`")
check({"name": "OPE_NO_WORKER", "value": "true"} in server_container["env"], "the scale-out server trains nothing itself")
check(server["spec"]["replicas"] == 1 and server["spec"]["strategy"]["type"] == "Recreate",
      "one server at a time (a starting server fails the evaluations stored as running)")
server_grpc = next(p["containerPort"] for p in server_container["ports"] if p["name"] == "grpc")
check(shared["OPE_LISTEN"].endswith(f":{server_grpc}"), "the scale-out server listens on its grpc port")
for probe in ["readinessProbe", "livenessProbe"]:
    check(server_container[probe]["grpc"]["port"] == server_grpc, f"scale-out server {probe} asks the gRPC health service")
worker_container = workers["spec"]["template"]["spec"]["containers"][0]
check(worker_container["args"] == ["worker"], "the workers run `worker`")
worker_id = next(v for v in worker_container["env"] if v["name"] == "OPE_WORKER_ID")
check(worker_id["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name", "each worker is named after its pod")
worker_metrics = next(p["containerPort"] for p in worker_container["ports"] if p["name"] == "metrics")
check(shared["OPE_METRICS_ADDR"].endswith(f":{worker_metrics}"), "the workers serve metrics on their metrics port")
for probe in ["readinessProbe", "livenessProbe"]:
    check(worker_container[probe]["httpGet"]["port"] == "metrics", f"worker {probe} asks the metrics endpoint")
service_selector = scale_out[("Service", "bridge-ope")]["spec"]["selector"]
check(service_selector.get("app.kubernetes.io/component") == "server", "the scale-out Service reaches the server only")

compose_scale_out = yaml.safe_load((DEPLOY / "compose-scale-out.yaml").read_text())
services = compose_scale_out["services"]
for name in ["bridge-ope", "worker"]:
    for variable in services[name]["environment"]:
        check(variable in known, f"compose-scale-out {name} sets {variable}, which the service reads")
    check(services[name]["environment"]["OPE_DATABASE"].startswith("postgres://"), f"compose-scale-out {name} uses Postgres")
check(services["bridge-ope"]["environment"]["OPE_DATABASE"] == services["worker"]["environment"]["OPE_DATABASE"],
      "compose-scale-out's server and workers share one database")
check(services["bridge-ope"]["environment"]["OPE_NO_WORKER"] == "true", "compose-scale-out's server trains nothing itself")
check(services["worker"]["command"] == ["worker"], "compose-scale-out's workers run `worker`")
for name, spec in services.items():
    for port in spec.get("ports", []):
        check(str(port).startswith("127.0.0.1:"), f"compose-scale-out {name} publishes {port} on loopback only")
scrape = yaml.safe_load((DEPLOY / "prometheus-scale-out.yml").read_text())
dns_names = [n for job in scrape["scrape_configs"] for c in job.get("dns_sd_configs", []) for n in c["names"]]
check("worker" in dns_names, "Prometheus finds every worker replica by DNS")

for line in (DEPLOY / "bridge-ope.env").read_text().splitlines():
    match = re.match(r"#?(OPE_[A-Z_]+)=", line)
    if match:
        check(match.group(1) in known, f"bridge-ope.env names {match.group(1)}, which the service reads")

if failures:
    sys.exit(f"{len(failures)} deployment checks failed:\n" + "\n".join(failures))
print("all deployment checks passed")
