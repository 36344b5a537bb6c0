"""docker-compose.yml: `docker compose config` where the client exists, else its structure."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess

import pytest

from tests.backend.stack import ROOT

COMPOSE = ROOT / "docker-compose.yml"


def _compose_client() -> list[str] | None:
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True)
        if probe.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def test_docker_compose_config_accepts_the_file() -> None:
    client = _compose_client()
    if client is None:
        pytest.skip("no docker compose client here; the structure test below checks the file")
    env = {**os.environ, "POSTGRES_PASSWORD": "a-real-secret"}
    out = subprocess.run(
        [*client, "-f", str(COMPOSE), "config", "-q"], env=env, capture_output=True
    )
    assert out.returncode == 0, out.stderr.decode()
    refused = subprocess.run(
        [*client, "-f", str(COMPOSE), "config", "-q"],
        env={k: v for k, v in os.environ.items() if k != "POSTGRES_PASSWORD"},
        capture_output=True,
    )
    assert refused.returncode != 0  # no default password


def test_compose_structure_health_checks_prestart_and_volumes() -> None:
    yaml = pytest.importorskip("yaml")
    text = COMPOSE.read_text()
    spec = yaml.safe_load(text)
    services = spec["services"]
    assert {"api", "worker", "viewer", "postgres", "redis", "prestart"} <= set(services)
    for name in ("api", "worker", "viewer", "postgres", "redis"):
        check = services[name]["healthcheck"]["test"]
        assert check and check[0] in ("CMD", "CMD-SHELL"), name
    # Migrations run once, before the API and the workers.
    assert services["prestart"]["command"][-1] == "backend.prestart"
    for name in ("api", "worker"):
        deps = services[name]["depends_on"]
        assert deps["prestart"]["condition"] == "service_completed_successfully"
        assert deps["redis"]["condition"] == "service_healthy"
        assert "tubewatch-data:/data" in services[name]["volumes"]
        env = services[name]["environment"]
        assert env["DATABASE_URL"].startswith("postgresql+psycopg://")
        assert env["REDIS_URL"].startswith("redis://redis:")
    assert services["prestart"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert set(spec["volumes"]) >= {"tubewatch-data", "postgres-data", "redis-data"}
    # Every image built here comes from the Dockerfile beside it; commands name real modules.
    assert (ROOT / services["api"]["build"]["dockerfile"]).is_file()
    # The viewer: beside the API (which does not start its own), reading it over HTTP, at the
    # public URL that viewer links name; the dashboard's origin may frame it.
    viewer = services["viewer"]
    assert viewer["depends_on"]["api"]["condition"] == "service_healthy"
    cmd = viewer["command"]
    assert (
        cmd[cmd.index("--api") + 1] == "http://api:8000"
        and "--no-viewer" in services["api"]["command"]
    )
    port = cmd[cmd.index("--port") + 1]
    assert any(p.endswith(f":{port}") for p in viewer["ports"])
    assert services["api"]["environment"]["TUBEWATCH_VIEWER_URL"].endswith(":8080}")
    assert (
        viewer["environment"]["TUBEWATCH_PUBLIC_URL"]
        == services["api"]["environment"]["TUBEWATCH_PUBLIC_URL"]
    )
    assert not viewer["volumes"] and "DATABASE_URL" not in viewer["environment"]
    for name in ("api", "worker", "prestart", "viewer"):
        cmd = services[name]["command"]
        module = cmd[cmd.index("-m") + 1]
        assert importlib.util.find_spec(module) is not None, module
    dockerfile = (ROOT / "Dockerfile").read_text()
    for line in dockerfile.splitlines():
        if line.startswith("COPY ") and "--from=" not in line:
            for source in line.split()[1:-1]:
                assert (ROOT / source).exists(), source
    # The image installs the pinned versions and the wheel, then runs outside the source tree.
    assert "-r /tmp/requirements.lock" in dockerfile and "/wheels/*.whl" in dockerfile
    assert "WORKDIR /srv/tubewatch" in dockerfile.split("FROM python:3.11-slim\n")[-1]
    # Interpolations are well formed, and the password has no default.
    for var in re.findall(r"\$\{([^}]*)\}", text):
        assert re.fullmatch(r"[A-Z][A-Z0-9_]*(:?[-?][^}]*)?", var), var
    assert "${POSTGRES_PASSWORD:?" in text and "POSTGRES_PASSWORD:-" not in text


def test_compose_prometheus_scrapes_the_api_and_the_api_checks_readiness() -> None:
    yaml = pytest.importorskip("yaml")
    from backend.api.app import create_app
    from backend.core.settings import Settings

    services = yaml.safe_load(COMPOSE.read_text())["services"]
    served = set(create_app(Settings()).openapi()["paths"])  # the operations the API serves
    # The API's health check is its readiness, a route the app serves.
    check = " ".join(services["api"]["healthcheck"]["test"])
    ready = re.search(r"http://127\.0\.0\.1:8000(/[^'\" ]+)", check)
    assert ready and ready.group(1) == "/api/v1/health/ready" and ready.group(1) in served
    # Prometheus reads the file mounted where its --config.file says, and that file scrapes the
    # API's /metrics at the compose service's name and port.
    prom = services["prometheus"]
    config_path = next(a.split("=", 1)[1] for a in prom["command"] if a.startswith("--config."))
    (mount,) = [v for v in prom["volumes"] if v.split(":")[1] == config_path]
    source = ROOT / mount.split(":")[0]
    assert source.is_file() and mount.endswith(":ro")
    config = yaml.safe_load(source.read_text())
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    job = jobs["tubewatch-api"]
    assert job.get("metrics_path", "/metrics") == "/metrics" and "/metrics" in served
    api_port = services["api"]["command"][services["api"]["command"].index("--port") + 1]
    assert job["static_configs"][0]["targets"] == [f"api:{api_port}"]
    # And every worker replica at the metrics port its settings give it, on all addresses of
    # its container (the API's environment otherwise, as the anchor gives it).
    worker_env = services["worker"]["environment"]
    assert worker_env["DATABASE_URL"] == services["api"]["environment"]["DATABASE_URL"]
    assert worker_env["TUBEWATCH_WORKER_METRICS_HOST"] == "0.0.0.0"
    (workers,) = jobs["tubewatch-worker"]["dns_sd_configs"]
    assert workers["names"] == ["worker"] and workers["type"] == "A"
    assert str(workers["port"]) == worker_env["TUBEWATCH_WORKER_METRICS_PORT"]
    assert jobs["tubewatch-worker"].get("metrics_path", "/metrics") == "/metrics"
    assert prom["depends_on"]["api"]["condition"] == "service_healthy"
    assert prom["healthcheck"]["test"][0] == "CMD" and any(
        p.endswith(":9090") for p in prom["ports"]
    )
    assert "prometheus-data" in yaml.safe_load(COMPOSE.read_text())["volumes"]
    # The service logs one JSON object per line for a log collector.
    assert services["api"]["environment"]["TUBEWATCH_LOG_FORMAT"] == "${TUBEWATCH_LOG_FORMAT:-json}"


def test_promtool_accepts_the_scrape_config() -> None:
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("no promtool here; the structure test above checks the scrape config")
    out = subprocess.run(
        [promtool, "check", "config", str(ROOT / "deploy" / "prometheus.yml")],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_compose_stores_in_minio_with_its_bucket_made_before_the_service_starts() -> None:
    yaml = pytest.importorskip("yaml")
    from backend.core.settings import Settings

    text = COMPOSE.read_text()
    services = yaml.safe_load(text)["services"]
    minio, init = services["minio"], services["minio-init"]
    assert minio["healthcheck"]["test"][0] == "CMD" and "minio-data:/data" in minio["volumes"]
    assert init["depends_on"]["minio"]["condition"] == "service_healthy"
    assert init["image"] == minio["image"]  # its mc makes the bucket
    bucket_var = init["environment"]["BUCKET"]
    assert "mc mb --ignore-existing" in init["command"][0] and "$$BUCKET" in init["command"][0]
    for name in ("api", "worker"):
        env = services[name]["environment"]
        assert services[name]["depends_on"]["minio-init"]["condition"] == (
            "service_completed_successfully"
        )
        assert env["TUBEWATCH_STORAGE"] == "s3" and env["TUBEWATCH_S3_BUCKET"] == bucket_var
        # The endpoint is the minio service at the port its server listens on (9000).
        assert env["TUBEWATCH_S3_ENDPOINT_URL"] == "http://minio:9000"
        assert env["AWS_ACCESS_KEY_ID"] == minio["environment"]["MINIO_ROOT_USER"]
        assert env["AWS_SECRET_ACCESS_KEY"] == minio["environment"]["MINIO_ROOT_PASSWORD"]
        # The service accepts these settings (variables at their defaults, a real password).
        resolved = {
            k: re.sub(r"\$\{[A-Z0-9_]+:[-?]([^}]*)\}", r"\1", v).replace(
                "set MINIO_ROOT_PASSWORD", "a-real-secret"
            )
            for k, v in env.items()
            if k.startswith(("TUBEWATCH_S3", "TUBEWATCH_STORAGE", "AWS_"))
        }
        settings = Settings(
            **{
                k.removeprefix("TUBEWATCH_").lower(): v
                for k, v in resolved.items()
                if k.startswith("TUBEWATCH_")
            },  # fmt: skip
            s3_access_key_id=resolved["AWS_ACCESS_KEY_ID"],
            s3_secret_access_key=resolved["AWS_SECRET_ACCESS_KEY"],
        )
        assert settings.storage == "s3" and settings.s3_bucket == "tubewatch"
    assert "${MINIO_ROOT_PASSWORD:?" in text and "MINIO_ROOT_PASSWORD:-" not in text
    assert "minio-data" in yaml.safe_load(text)["volumes"]
