"""The Kubernetes manifests in deploy/k8s/ validate against Kubernetes' own schemas (kubernetes-validate, strict:
a misspelt field fails) and agree with the server they run: its flags parse, the grace period covers the
preStop pause and the drain, probes and scrapes hit the server's endpoints. docs/DEPLOY.md shows them verbatim."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

kubernetes_validate = pytest.importorskip(
    "kubernetes_validate", reason="kubernetes-validate is not installed (it is in the [dev] extra: make install)")
yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "deploy" / "k8s"
DOC = ROOT / "docs" / "DEPLOY.md"
# The oldest Kubernetes still widely run and the newest kubernetes-validate ships schemas for.
VERSIONS = ("1.28", kubernetes_validate.latest_version())
IMAGE_ENTRYPOINT = ["--host", "0.0.0.0", "--port", "8000", "--device", "auto"]  # the Dockerfile's ENTRYPOINT


def documents() -> dict[str, dict]:
    docs = {}
    for path in sorted(K8S.glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            docs[doc["kind"]] = doc
    return docs


@pytest.fixture(scope="module")
def manifests() -> dict[str, dict]:
    return documents()


def pod(manifests: dict[str, dict]) -> tuple[dict, dict]:
    spec = manifests["Deployment"]["spec"]["template"]
    return spec, spec["spec"]["containers"][0]


@pytest.mark.parametrize("version", VERSIONS)
def test_manifests_validate_strictly(manifests, version):
    assert set(manifests) == {"Deployment", "Service", "PodDisruptionBudget"}
    for kind, doc in manifests.items():
        kubernetes_validate.validate(doc, version, strict=True)  # raises with the field and what was expected


def test_a_misspelt_field_fails_validation(manifests):
    service = {**manifests["Service"], "spec": {**manifests["Service"]["spec"], "sessionAfinity": "None"}}
    with pytest.raises(kubernetes_validate.ValidationError, match="sessionAfinity"):
        kubernetes_validate.validate(service, VERSIONS[-1], strict=True)


def test_the_deployment_runs_flags_the_server_accepts_and_drains_within_its_grace_period(manifests, monkeypatch):
    from contextflow.server.cli import parse_args

    template, container = pod(manifests)
    monkeypatch.setenv("CONTEXTFLOW_AUTH_TOKEN", "from-the-secret")  # as the Secret sets it
    config = parse_args([*IMAGE_ENTRYPOINT, *container["args"]])  # argparse exits on an unknown flag
    assert config.auth_token == "from-the-secret"
    assert str(config.ckpt) == container["volumeMounts"][0]["mountPath"]
    ports = {port["name"]: port["containerPort"] for port in container["ports"]}
    assert (config.port, config.grpc_port) == (ports["ws"], ports["grpc"])
    pause = container["lifecycle"]["preStop"]["exec"]["command"]
    assert pause[0] == "sleep"
    assert template["spec"]["terminationGracePeriodSeconds"] >= float(pause[1]) + config.drain_timeout_s


def test_probes_scrapes_gpu_and_token_point_at_the_server(manifests):
    template, container = pod(manifests)
    port = container["ports"][0]
    assert port["containerPort"] == 8000
    for probe in ("startupProbe", "livenessProbe"):
        assert container[probe]["httpGet"] == {"path": "/healthz", "port": port["name"]}, probe
    grpc_port = next(p for p in container["ports"] if p["name"] == "grpc")
    assert container["readinessProbe"]["grpc"] == {"port": grpc_port["containerPort"]}  # grpc.health.v1, service ""
    notes = template["metadata"]["annotations"]
    assert notes["prometheus.io/path"] == "/metrics" and notes["prometheus.io/port"] == str(port["containerPort"])
    assert container["resources"]["limits"]["nvidia.com/gpu"] == 1
    env = {e["name"]: e for e in container["env"]}
    assert "secretKeyRef" in env["CONTEXTFLOW_AUTH_TOKEN"]["valueFrom"]  # the variable contextflow-serve reads


def test_the_service_reaches_the_pods_without_affinity(manifests):
    template, container = pod(manifests)
    service = manifests["Service"]["spec"]
    labels = template["metadata"]["labels"]
    assert service["selector"].items() <= labels.items()
    assert manifests["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert service["sessionAffinity"] == "None"
    assert [p["targetPort"] for p in service["ports"]] == [p["name"] for p in container["ports"]]
    assert service["ports"][1]["appProtocol"] == "kubernetes.io/h2c"  # gRPC without TLS: HTTP/2 by prior knowledge


def doc_blocks() -> list[str]:
    return re.findall(r"```(?:yaml|haproxy|cfg)\n(.*?)```", DOC.read_text(), flags=re.S)


@pytest.mark.parametrize("path", [ROOT / "deploy" / "haproxy.cfg", *sorted(K8S.glob("*.yaml"))], ids=lambda p: p.name)
def test_the_deploy_doc_shows_the_shipped_files_verbatim(path):
    assert path.read_text() in doc_blocks(), f"docs/DEPLOY.md: no code block equal to {path.relative_to(ROOT)}"
