"""deploy/k8s stays consistent with the service it deploys.

No cluster runs on the development machines, so these tests render the kustomization
themselves (it only lists files and names the image, which they check; where kubectl is
installed, its built-in kustomize must render the same objects), validate
every object against the Kubernetes schemas that kubernetes-validate ships, and check the
objects against the app: ports, probe paths and ``LOGNN_*`` variables against the settings
model and the routes, the store claim against ``LOGNN_MODEL_STORE``, selectors against pod
labels, and the pods against the Dockerfile's user and paths.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from functools import cache
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from service.api.ops import router
from service.infra.settings import Settings
from tests.conftest import REPO_ROOT

K8S = REPO_ROOT / "deploy" / "k8s"
DOCKERFILE = (REPO_ROOT / "Dockerfile").read_text()
EXAMPLE_SECRET = "secret.example.yaml"
# What this rendering understands; a kustomization that patches or adds labels would need more.
KUSTOMIZATION_KEYS = {"apiVersion", "kind", "resources", "images"}
# The oldest minor version still common on managed clusters, and the newest schema shipped.
SCHEMA_VERSIONS = ["1.29.0", kubernetes_validate.utils.latest_version()]


@cache
def kustomization() -> dict:
    return yaml.safe_load((K8S / "kustomization.yaml").read_text())


def documents(name: str) -> list[dict]:
    return [document for document in yaml.safe_load_all((K8S / name).read_text()) if document is not None]


@cache
def rendered() -> tuple[dict, ...]:
    """Every object of the kustomization, its images set as kustomize's ``images`` would."""
    images = {
        entry["name"]: f"{entry.get('newName', entry['name'])}:{entry['newTag']}" for entry in kustomization()["images"]
    }
    objects = [document for name in kustomization()["resources"] for document in documents(name)]
    for item in objects:
        for container in containers(item):
            container["image"] = images.get(container["image"], container["image"])
    return tuple(objects)


def one(kind: str, name: str | None = None) -> dict:
    found = [item for item in rendered() if item["kind"] == kind and name in (None, item["metadata"]["name"])]
    assert len(found) == 1, f"expected one {kind} {name or ''}, found {len(found)}"
    return found[0]


def pod_spec(item: dict) -> dict:
    return item.get("spec", {}).get("template", {}).get("spec", {})


def containers(item: dict, *, init: bool = True) -> list[dict]:
    spec = pod_spec(item)
    return spec.get("containers", []) + (spec.get("initContainers", []) if init else [])


def command_line(container: dict) -> list[str]:
    return container.get("command", []) + container.get("args", [])


def workload(program: str) -> dict:
    """The Deployment whose main container runs ``lognn <program>``."""
    found = [
        item
        for item in rendered()
        if item["kind"] in ("Deployment", "StatefulSet")
        and any(command_line(c)[:2] == ["lognn", program] for c in containers(item, init=False))
    ]
    assert len(found) == 1, f"expected one workload running lognn {program}, found {len(found)}"
    return found[0]


def main_container(item: dict, program: str) -> dict:
    (container,) = [c for c in containers(item, init=False) if command_line(c)[:2] == ["lognn", program]]
    return container


def effective_env(container: dict) -> dict[str, str]:
    """The container's environment as the kubelet builds it: ConfigMaps first, then ``env``;
    Secret keys resolve through the example Secret, the pod name to a sample name."""
    environment: dict[str, str] = {}
    for source in container.get("envFrom", []):
        environment.update(one("ConfigMap", source["configMapRef"]["name"])["data"])
    secrets = {item["metadata"]["name"]: item["stringData"] for item in documents(EXAMPLE_SECRET)}
    for variable in container.get("env", []):
        if "value" in variable:
            environment[variable["name"]] = variable["value"]
        elif "secretKeyRef" in (source := variable["valueFrom"]):
            environment[variable["name"]] = secrets[source["secretKeyRef"]["name"]][source["secretKeyRef"]["key"]]
        else:
            assert source["fieldRef"]["fieldPath"] == "metadata.name", source
            environment[variable["name"]] = "lognn-5d9c7b8f4-x2x7q"
    return environment


def settings_of(container: dict, monkeypatch) -> Settings:
    """The Settings the container's process would read (nothing from this machine's LOGNN_*)."""
    for name in [name for name in os.environ if name.startswith("LOGNN_")]:
        monkeypatch.delenv(name)
    for name, value in effective_env(container).items():
        monkeypatch.setenv(name, value)
    return Settings()


def mount_path(container: dict, volume: str) -> str | None:
    paths = [mount["mountPath"] for mount in container.get("volumeMounts", []) if mount["name"] == volume]
    return paths[0] if paths else None


def claim_volume(item: dict) -> str:
    claim = one("PersistentVolumeClaim")["metadata"]["name"]
    (volume,) = [
        v["name"] for v in pod_spec(item)["volumes"] if v.get("persistentVolumeClaim", {}).get("claimName") == claim
    ]
    return volume


def resolve_port(container: dict, port: int | str) -> int:
    if isinstance(port, int):
        return port
    (number,) = [entry["containerPort"] for entry in container["ports"] if entry["name"] == port]
    return number


def selects(selector: dict, item: dict) -> bool:
    labels = item["spec"]["template"]["metadata"]["labels"]
    return all(labels.get(key) == value for key, value in selector.items())


def dockerfile_env(name: str) -> str:
    return re.search(rf"\b{name}=(\S+)", DOCKERFILE).group(1)


# -- rendering and schemas -----------------------------------------------------------------


def test_the_kustomization_lists_files_that_exist_and_parse():
    assert set(kustomization()) <= KUSTOMIZATION_KEYS and kustomization()["kind"] == "Kustomization"
    listed = kustomization()["resources"]
    assert [name for name in listed if not (K8S / name).is_file()] == []
    on_disk = sorted(path.name for path in K8S.glob("*.yaml") if path.name != "kustomization.yaml")
    assert sorted([*listed, EXAMPLE_SECRET]) == on_disk  # every manifest is applied, but the example
    kinds = sorted(item["kind"] for item in rendered())
    assert kinds == sorted(
        [
            "ConfigMap",
            "Deployment",
            "Deployment",
            "HorizontalPodAutoscaler",
            "NetworkPolicy",
            "NetworkPolicy",
            "PersistentVolumeClaim",
            "PodDisruptionBudget",
            "Service",
        ]
    )
    names = [(item["kind"], item["metadata"]["name"]) for item in rendered()]
    assert len(names) == len(set(names))


@pytest.mark.live  # runs kubectl
@pytest.mark.skipif(shutil.which("kubectl") is None, reason="kubectl (its built-in kustomize) is not installed")
def test_this_rendering_is_what_kustomize_renders():
    """kubectl's own kustomize gives the same objects as the rendering the other tests check."""
    output = subprocess.run(["kubectl", "kustomize", str(K8S)], capture_output=True, text=True, timeout=120, check=True)
    kustomized = [item for item in yaml.safe_load_all(output.stdout) if item is not None]

    def key(item: dict) -> tuple[str, str]:
        return item["kind"], item["metadata"]["name"]

    assert sorted(kustomized, key=key) == sorted(rendered(), key=key)


def test_the_manifests_are_namespace_agnostic():
    assert [item["metadata"]["name"] for item in rendered() if "namespace" in item["metadata"]] == []


@pytest.mark.parametrize("version", SCHEMA_VERSIONS)
def test_every_object_validates_against_the_kubernetes_schemas(version):
    objects = [*rendered(), *documents(EXAMPLE_SECRET)]
    for item in objects:
        # strict: an unknown or misspelt field is an error, not silently dropped by the API server
        kubernetes_validate.validate(item, version, strict=True)
    assert len(objects) == 10


def test_the_schema_check_catches_a_misspelt_field():
    broken = yaml.safe_load((K8S / "serve-deployment.yaml").read_text())
    broken["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["httpGett"] = {"path": "/readyz"}
    with pytest.raises(kubernetes_validate.ValidationError, match="httpGett"):
        kubernetes_validate.validate(broken, SCHEMA_VERSIONS[-1], strict=True)


def test_the_image_is_the_one_the_kustomization_names():
    (image,) = kustomization()["images"]
    expected = f"{image['newName']}:{image['newTag']}"
    assert {c["image"] for item in rendered() for c in containers(item)} == {expected}


# -- the settings model --------------------------------------------------------------------


def test_every_lognn_variable_is_a_setting():
    variables = {name for item in rendered() for c in containers(item) for name in effective_env(c)}
    variables |= {name for item in rendered() if item["kind"] == "ConfigMap" for name in item["data"]}
    lognn = {name for name in variables if name.startswith("LOGNN_")}
    assert len(lognn) >= 10
    assert sorted(name for name in lognn if name.removeprefix("LOGNN_").lower() not in Settings.model_fields) == []
    assert all(name == name.upper() for name in lognn)  # the settings read upper-case names


@pytest.mark.parametrize("program", ["serve", "trainer"])
def test_the_settings_parse_from_each_pods_environment(program, monkeypatch):
    container = main_container(workload(program), program)
    settings = settings_of(container, monkeypatch)
    assert settings.model_store == Path(mount_path(container, claim_volume(workload(program))))
    assert settings.torch_threads == 1


def test_the_serving_pods_are_replicas_listening_on_every_interface_with_tokens(monkeypatch):
    container = main_container(workload("serve"), "serve")
    settings = settings_of(container, monkeypatch)
    assert settings.role == "replica"
    assert settings.host == "0.0.0.0" and settings.workers == 1
    assert settings.replica_id == "lognn-5d9c7b8f4-x2x7q"  # from the pod name
    assert settings.api_token is not None and settings.admin_token is not None
    assert settings.api_token.get_secret_value() != settings.admin_token.get_secret_value()
    references = [v["valueFrom"]["secretKeyRef"] for v in container["env"] if "secretKeyRef" in v.get("valueFrom", {})]
    assert {ref["name"] for ref in references} == {"lognn-tokens"}
    assert all(not ref.get("optional", False) for ref in references)  # no Secret: the pod does not start


def test_the_example_secret_is_marked_and_holds_no_usable_token():
    text = (K8S / EXAMPLE_SECRET).read_text()
    assert "EXAMPLE ONLY" in text
    (secret,) = documents(EXAMPLE_SECRET)
    assert all(value.startswith("EXAMPLE-ONLY-") for value in secret["stringData"].values())


# -- ports and probes ----------------------------------------------------------------------


def get_routes() -> set[str]:
    return {route.path for route in router.routes if "GET" in getattr(route, "methods", set())}


def test_ports_agree_from_the_service_to_the_settings(monkeypatch):
    container = main_container(workload("serve"), "serve")
    settings = settings_of(container, monkeypatch)
    (declared,) = container["ports"]
    assert declared["containerPort"] == settings.port == int(dockerfile_env("LOGNN_PORT"))
    assert f"EXPOSE {settings.port}" in DOCKERFILE
    service = one("Service")
    assert service["spec"]["type"] == "ClusterIP"
    (port,) = service["spec"]["ports"]
    assert port["port"] == 80 and resolve_port(container, port["targetPort"]) == settings.port


def test_the_probes_ask_the_apps_routes_on_its_port(monkeypatch):
    container = main_container(workload("serve"), "serve")
    port = settings_of(container, monkeypatch).port
    probes = {kind: container[f"{kind}Probe"]["httpGet"] for kind in ("startup", "readiness", "liveness")}
    assert probes["readiness"]["path"] == "/readyz" and probes["liveness"]["path"] == "/healthz"
    assert {probe["path"] for probe in probes.values()} <= get_routes()
    assert {resolve_port(container, probe["port"]) for probe in probes.values()} == {port}


def test_readiness_outlasts_a_burst_of_slow_answers():
    """Under load a pod answers probes late; it should shed load by admission (429), not leave
    the Service after a couple of slow probes and move its load onto the others."""
    readiness = main_container(workload("serve"), "serve")["readinessProbe"]
    assert readiness["timeoutSeconds"] >= 5
    assert readiness["failureThreshold"] >= 3
    assert readiness["periodSeconds"] * readiness["failureThreshold"] >= 30
    assert readiness.get("successThreshold", 1) == 1  # a warm pod still gets traffic at once


def test_the_scrape_annotations_name_the_metrics_route_on_the_apps_port(monkeypatch):
    serve = workload("serve")
    annotations = serve["spec"]["template"]["metadata"]["annotations"]
    port = settings_of(main_container(serve, "serve"), monkeypatch).port
    assert annotations["prometheus.io/scrape"] == "true"
    assert int(annotations["prometheus.io/port"]) == port
    assert annotations["prometheus.io/path"] == "/metrics" in get_routes()


def test_the_startup_allowance_covers_a_slow_model_load():
    container = main_container(workload("serve"), "serve")
    startup = container["startupProbe"]
    # /healthz answered 6-11 s after start on the busy 2-core VM (docs/DEPLOY.md); a minute at least.
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 60


# -- the store claim -----------------------------------------------------------------------


def test_the_store_claim_is_read_write_many():
    assert one("PersistentVolumeClaim")["spec"]["accessModes"] == ["ReadWriteMany"]


@pytest.mark.parametrize("program", ["serve", "trainer"])
def test_every_container_mounts_the_claim_at_the_store_setting(program):
    item = workload(program)
    volume = claim_volume(item)
    store = effective_env(main_container(item, program))["LOGNN_MODEL_STORE"]
    assert {mount_path(c, volume) for c in containers(item)} == {store}


@pytest.mark.parametrize("program", ["serve", "trainer"])
def test_an_init_container_seeds_the_claim_from_the_images_store(program):
    item = workload(program)
    (seed,) = [c for c in pod_spec(item)["initContainers"] if "model_store.seed" in command_line(c)]
    assert command_line(seed)[:3] == ["python", "-m", "model_store.seed"]
    source, target = command_line(seed)[3:]
    assert source == dockerfile_env("LOGNN_MODEL_STORE")  # where the image keeps its shipped store
    assert target == mount_path(seed, claim_volume(item))


# -- workloads, selectors and scaling -------------------------------------------------------


def test_the_trainer_is_one_pod_that_never_overlaps_with_another():
    trainer = workload("trainer")
    assert trainer["spec"]["replicas"] == 1
    if trainer["kind"] == "Deployment":
        assert trainer["spec"]["strategy"]["type"] == "Recreate"
    assert not [item for item in rendered() if item["kind"] == "HorizontalPodAutoscaler" and target_of(item) is trainer]
    container = main_container(trainer, "trainer")
    assert container["livenessProbe"]["exec"]["command"] == ["lognn", "trainer", "--probe"]
    assert "ports" not in container  # no Service reaches it: replicas hand it work through the store


def test_rolling_updates_keep_every_serving_pod_until_its_successor_is_ready():
    serve = workload("serve")
    assert serve["spec"]["strategy"]["rollingUpdate"]["maxUnavailable"] == 0
    assert "replicas" not in serve["spec"]  # the HPA owns it


def test_each_workload_selects_its_own_pods_only():
    serve, trainer = workload("serve"), workload("trainer")
    for item in (serve, trainer):
        assert selects(item["spec"]["selector"]["matchLabels"], item)
    assert not selects(serve["spec"]["selector"]["matchLabels"], trainer)
    assert not selects(trainer["spec"]["selector"]["matchLabels"], serve)


def test_the_service_and_the_budget_select_the_serving_pods_only():
    serve, trainer = workload("serve"), workload("trainer")
    for selector in (one("Service")["spec"]["selector"], one("PodDisruptionBudget")["spec"]["selector"]["matchLabels"]):
        assert selects(selector, serve) and not selects(selector, trainer)


def target_of(autoscaler: dict) -> dict:
    ref = autoscaler["spec"]["scaleTargetRef"]
    (item,) = [i for i in rendered() if i["kind"] == ref["kind"] and i["metadata"]["name"] == ref["name"]]
    assert ref["apiVersion"] == item["apiVersion"]
    return item


def test_the_autoscaler_scales_the_serving_deployment_on_cpu():
    autoscaler = one("HorizontalPodAutoscaler")
    assert autoscaler["apiVersion"] == "autoscaling/v2"
    assert target_of(autoscaler) is workload("serve")
    (metric,) = autoscaler["spec"]["metrics"]
    assert metric["resource"]["name"] == "cpu" and metric["resource"]["target"]["type"] == "Utilization"
    # utilisation is measured against the request, so the serving container must make one
    assert main_container(workload("serve"), "serve")["resources"]["requests"]["cpu"]


def test_serving_pods_spread_over_nodes_so_the_budget_protects_something():
    """Two pods on one node leave together when it is drained, whatever the budget says."""
    serve, trainer = workload("serve"), workload("trainer")
    constraints = {c["topologyKey"]: c for c in pod_spec(serve)["topologySpreadConstraints"]}
    by_node = constraints["kubernetes.io/hostname"]
    assert by_node["whenUnsatisfiable"] == "DoNotSchedule" and by_node["maxSkew"] == 1
    for constraint in constraints.values():
        selector = constraint["labelSelector"]["matchLabels"]
        assert selects(selector, serve) and not selects(selector, trainer)


def test_the_disruption_budget_leaves_pods_serving():
    budget = one("PodDisruptionBudget")["spec"]
    minimum = one("HorizontalPodAutoscaler")["spec"]["minReplicas"]
    assert minimum >= 2
    assert budget.get("maxUnavailable", minimum) < minimum or budget.get("minAvailable", 0) >= 1


# -- the pods' security --------------------------------------------------------------------


@pytest.mark.parametrize("program", ["serve", "trainer"])
def test_pods_run_as_the_images_user_on_a_read_only_root(program):
    item = workload(program)
    spec = pod_spec(item)
    uid = int(re.search(r"useradd\b.*--uid (\d+)", DOCKERFILE).group(1))
    assert spec["securityContext"]["runAsNonRoot"] and spec["securityContext"]["runAsUser"] == uid
    scratch = {v["name"] for v in spec["volumes"] if "emptyDir" in v}
    for container in containers(item):
        context = container["securityContext"]
        assert context["readOnlyRootFilesystem"] and not context["allowPrivilegeEscalation"]
        assert context["capabilities"]["drop"] == ["ALL"]
        assert {mount_path(container, volume) for volume in scratch} == {"/tmp"}
        assert container["resources"]["requests"] and container["resources"]["limits"]


@pytest.mark.parametrize("program", ["serve", "trainer"])
def test_pods_get_no_service_account_token(program):
    assert pod_spec(workload(program))["automountServiceAccountToken"] is False


def policies_of(item: dict) -> list[dict]:
    return [
        policy
        for policy in rendered()
        if policy["kind"] == "NetworkPolicy" and selects(policy["spec"]["podSelector"]["matchLabels"], item)
    ]


def test_the_serving_pods_take_http_on_their_port_only_and_open_no_connection(monkeypatch):
    serve = workload("serve")
    container = main_container(serve, "serve")
    (policy,) = policies_of(serve)
    assert sorted(policy["spec"]["policyTypes"]) == ["Egress", "Ingress"]
    assert policy["spec"]["egress"] == []
    (rule,) = policy["spec"]["ingress"]
    ports = {resolve_port(container, entry["port"]) for entry in rule["ports"]}
    assert ports == {settings_of(container, monkeypatch).port}


def test_the_trainer_takes_and_opens_no_connection():
    (policy,) = policies_of(workload("trainer"))
    assert sorted(policy["spec"]["policyTypes"]) == ["Egress", "Ingress"]
    assert policy["spec"]["ingress"] == [] and policy["spec"]["egress"] == []


@pytest.mark.parametrize("program", ["serve", "trainer"])
def test_numba_caches_on_a_writable_path(program):
    """numba's ``cache=True`` raises at import when no cache directory is writable, which a
    read-only root filesystem causes unless NUMBA_CACHE_DIR points at the emptyDir."""
    container = main_container(workload(program), program)
    assert effective_env(container)["NUMBA_CACHE_DIR"].startswith("/tmp/")


@pytest.mark.parametrize("program", ["serve", "trainer"])
def test_no_service_links_leak_into_the_settings(program):
    """With service links on, Kubernetes sets LOGNN_PORT=tcp://<ip>:80 (and LOGNN_SERVICE_*)
    in every pod of the namespace for the Service named lognn: the trainer, which sets no
    LOGNN_PORT itself, would fail to read its settings."""
    assert pod_spec(workload(program))["enableServiceLinks"] is False


def test_every_skipped_scanner_check_carries_its_reason():
    """checkov reads ``checkov.io/skipN: CHECK=reason``; a skip without a reason hides a finding."""
    skips = [
        (item["metadata"]["name"], value)
        for item in [*rendered(), *documents(EXAMPLE_SECRET)]
        for key, value in item["metadata"].get("annotations", {}).items()
        if key.startswith("checkov.io/skip")
    ]
    assert skips
    assert [(name, value) for name, value in skips if not re.fullmatch(r"CKV_K8S_\d+=[^=]{20,}", value)] == []
