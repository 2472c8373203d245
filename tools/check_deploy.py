"""Checks the deployment manifests: the kustomize base renders (`kubectl kustomize`), its core
objects validate strictly against the Kubernetes schemas (kubernetes-validate), and the KServe
InferenceService validates against KServe's CRD schema (vendored in deploy/kserve/schema/).

    python tools/check_deploy.py            # exits non-zero naming each problem
"""

import subprocess
import sys
from pathlib import Path

import jsonschema
import kubernetes_validate
import yaml

ROOT = Path(__file__).resolve().parents[1]
K8S_VERSION = "1.32.0"
# Kinds that come from CRDs of other projects (Prometheus Operator), checked for shape only.
CRD_KINDS = {"ServiceMonitor"}


def strict(schema):
    """A CRD's OpenAPI schema with unknown fields refused (as `kubectl --validate=strict`
    does) wherever it lists the properties and does not keep unknown fields."""
    if isinstance(schema, dict):
        out = {k: strict(v) for k, v in schema.items()}
        if ("properties" in out and "additionalProperties" not in out
                and not out.get("x-kubernetes-preserve-unknown-fields")):
            out["additionalProperties"] = False
        return out
    if isinstance(schema, list):
        return [strict(s) for s in schema]
    return schema


def check_kustomize(problems):
    rendered = subprocess.run(["kubectl", "kustomize", str(ROOT / "deploy/k8s")],
                              check=True, capture_output=True, text=True).stdout
    docs = [d for d in yaml.safe_load_all(rendered) if d]
    kinds = sorted(d["kind"] for d in docs)
    want = sorted(["Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget",
                   "ServiceMonitor"])
    if kinds != want:
        problems.append(f"deploy/k8s renders {kinds}, expected {want}")
    for d in docs:
        name = f"{d['kind']}/{d['metadata']['name']}"
        if d["kind"] in CRD_KINDS:
            if not d.get("spec", {}).get("endpoints"):
                problems.append(f"{name}: no endpoints")
            continue
        try:
            kubernetes_validate.validate(d, K8S_VERSION, strict=True)
        except kubernetes_validate.ValidationError as e:
            problems.append(f"{name}: {e.message} at {'.'.join(map(str, e.path))}")
    service = next(d for d in docs if d["kind"] == "Service")
    if service["spec"].get("sessionAffinity") != "ClientIP":
        problems.append("Service: sessionAffinity must be ClientIP (sessions live in a replica)")
    deployment = next(d for d in docs if d["kind"] == "Deployment")
    pod = deployment["spec"]["template"]["spec"]
    env = {e["name"]: e["value"] for e in pod["containers"][0]["env"]}
    grace = float(env["UNIDWM_SHUTDOWN_GRACE_S"])
    pre_stop = pod["containers"][0]["lifecycle"]["preStop"]["sleep"]["seconds"]
    if pre_stop + grace >= pod["terminationGracePeriodSeconds"]:
        problems.append("terminationGracePeriodSeconds must exceed preStop + the server's grace")
    print(f"deploy/k8s: {len(docs)} objects rendered and validated (Kubernetes {K8S_VERSION})")


def check_kserve(problems):
    crd = yaml.safe_load((ROOT / "deploy/kserve/schema/serving.kserve.io_inferenceservices.yaml")
                         .read_text())
    isvc = yaml.safe_load((ROOT / "deploy/kserve/inferenceservice.yaml").read_text())
    group, version = isvc["apiVersion"].split("/")
    if group != crd["spec"]["group"] or isvc["kind"] != crd["spec"]["names"]["kind"]:
        problems.append(f"inferenceservice.yaml is a {isvc['apiVersion']} {isvc['kind']}")
        return
    served = {v["name"]: v for v in crd["spec"]["versions"]}
    schema = strict(served[version]["schema"]["openAPIV3Schema"])
    # metadata is the API server's ObjectMeta, not part of the CRD's schema.
    body = {k: v for k, v in isvc.items() if k != "metadata"}
    validator = jsonschema.Draft7Validator(schema)
    errors = sorted(validator.iter_errors(body), key=lambda e: list(e.path))
    for e in errors:
        problems.append(f"InferenceService: {e.message} at {'.'.join(map(str, e.path))}")
    container = isvc["spec"]["predictor"]["containers"][0]
    if container["name"] != "kserve-container" or len(container.get("ports", [])) != 1:
        problems.append("the predictor must be one kserve-container with one port")
    if "--single-port" not in container.get("args", []):
        problems.append("KServe exposes one port: the predictor must run --single-port")
    print(f"deploy/kserve: InferenceService validated against KServe's {version} CRD schema")


def main():
    problems = []
    check_kustomize(problems)
    check_kserve(problems)
    for p in problems:
        print("error:", p, file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
