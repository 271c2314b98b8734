"""Checks the deployment files of deploy/ without a cluster or a container engine.

- deploy/kubernetes/*.yaml against the Kubernetes API schemas (kubernetes-validate, strict: an
  unknown or misspelt field fails), for the oldest Kubernetes version the files claim to support;
- every OPE_* variable set in the Kubernetes ConfigMap, deploy/compose.yaml and
  deploy/bridge-ope.env is one the service reads (a string literal in crates/*/src);
- the StatefulSet mounts the paths its ConfigMap points at and probes its gRPC port;
- compose publishes only on the host's loopback, and Prometheus scrapes the service's metrics port.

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

resources = {}
for path in sorted((DEPLOY / "kubernetes").glob("*.yaml")):
    for doc in yaml.safe_load_all(path.read_text()):
        try:
            kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)
            check(True, f"{path.name}: {doc['kind']}/{doc['metadata']['name']} is valid Kubernetes {KUBERNETES_VERSION}")
        except kubernetes_validate.ValidationError as e:
            check(False, f"{path.name}: {e}")
        resources[doc["kind"]] = doc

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

for line in (DEPLOY / "bridge-ope.env").read_text().splitlines():
    match = re.match(r"#?(OPE_[A-Z_]+)=", line)
    if match:
        check(match.group(1) in known, f"bridge-ope.env names {match.group(1)}, which the service reads")

if failures:
    sys.exit(f"{len(failures)} deployment checks failed:\n" + "\n".join(failures))
print("all deployment checks passed")
