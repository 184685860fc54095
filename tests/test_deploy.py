"""The compose files, checked statically (tests/test_compose.py builds and runs them)."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "deploy" / "compose" / "compose.yaml"
SPEC = yaml.safe_load(COMPOSE.read_text())
SERVICES = SPEC["services"]


def _default(value: str) -> str:
    """The default of a compose ``${VAR:-default}`` value (the value itself otherwise)."""
    m = re.fullmatch(r"\$\{\w+:-(.*)\}", value)
    return m.group(1) if m else value


PROJECT = {n: SERVICES[n] for n in ("router", "learner", "curriculum", "actor")}


def test_one_build_makes_the_image_every_project_service_runs() -> None:
    built = {n: s for n, s in SERVICES.items() if "build" in s}
    assert set(built) == {"router"}  # built once; the others never pull it
    image = built["router"]["image"]
    for name, svc in PROJECT.items():
        assert svc["image"] == image, name
        assert name == "router" or svc["pull_policy"] == "never", name
    context = (COMPOSE.parent / built["router"]["build"]["context"]).resolve()
    assert context == ROOT
    dockerfile = context / built["router"]["build"]["dockerfile"]
    assert dockerfile.is_file(), f"missing {dockerfile}"
    for line in dockerfile.read_text().splitlines():
        # the wheelhouse is written by deploy/images/build-wheelhouse before a build
        if line.startswith("COPY ") and "--from=" not in line:
            for src in line.split()[1:-1]:
                if src != "deploy/wheelhouse":
                    assert (context / src).exists(), f"COPY source {src} missing"
    wheelhouse = (ROOT / "deploy/images/build-wheelhouse").read_text()
    assert "out=deploy/wheelhouse" in wheelhouse
    dockerignore = (ROOT / ".dockerignore").read_text().split()
    assert "deploy/wheelhouse" not in dockerignore and ".venv" in dockerignore


def test_project_services_point_at_real_modules_and_files() -> None:
    for name, svc in PROJECT.items():
        cmd = svc["command"]
        assert cmd[:2] == ["python", "-m"], name
        assert importlib.util.find_spec(cmd[2]) is not None, f"{name}: no module {cmd[2]}"
        assert (ROOT / _default(svc["environment"]["CTS_CONFIG"])).is_file()
        assert "--config" not in cmd and "--run" not in cmd, f"{name}: the config is CTS_CONFIG"
        assert svc["environment"]["CTS_ROUTER"] == "tls/router:7447"
        assert svc["environment"]["CTS_CREDENTIALS"] == "/credentials"
        mounts = [v.rsplit(":", 2)[0] for v in svc["volumes"] if "credentials" in v]
        role = "actors" if name == "actor" else name  # the volume of the role's own files
        want = [f"credentials-{role}"]
        if name == "router":  # and the identities it grants, as the host's folder has them
            want.append("${CTS_CREDENTIALS_DIR:-../../runs/credentials}/access")
        assert mounts == want, name
        assert all(v.endswith(":ro") for v in svc["volumes"] if "credentials" in v), name
        assert "user" not in svc, f"{name}: runs as the image's unprivileged user"


def test_the_credentials_service_hands_each_role_only_its_own_files() -> None:
    svc = SERVICES["credentials"]
    assert svc["network_mode"] == "none" and svc["restart"] == "no"
    hosts = [v.rsplit(":", 2)[0].rsplit("/", 1)[-1] for v in svc["volumes"] if v.endswith(":ro")]
    roles = ("router", "learner", "curriculum")
    assert sorted(hosts) == sorted(["ca.pem", "actors", *(f"{r}.{x}" for r in roles
                                                           for x in ("pem", "key"))])  # fmt: skip
    assert "ca.key" not in json.dumps(svc)
    outs = {v.rsplit(":", 1)[0] for v in svc["volumes"] if not v.endswith(":ro")}
    assert outs == {"runs", *(f"credentials-{r}" for r in (*roles, "actors"))}
    script = svc["command"][-1]
    assert "-o 10001 -g 10001 -m 0400" in script and "chown -R 10001:10001 /out/actors" in script
    deps = SERVICES["router"]["depends_on"]["credentials"]
    assert deps == {"condition": "service_completed_successfully"}
    dockerfile = (ROOT / "deploy" / "compose" / "Dockerfile").read_text().splitlines()
    assert dockerfile[-1] == "USER 10001:10001" and "--uid 10001" in "\n".join(dockerfile)


def test_image_holds_every_package_the_project_installs() -> None:
    """A package left out of the image would only show as an ImportError in a container."""
    import tomllib

    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = {p.rstrip("*") for p in include["packages"]["find"]["include"]}
    build = SERVICES["router"]["build"]
    dockerfile = ((COMPOSE.parent / build["context"]) / build["dockerfile"]).read_text()
    copied = {line.split()[1] for line in dockerfile.splitlines() if line.startswith("COPY ")}
    runtime = packages - {"evaluation"}
    assert runtime <= copied, f"not copied into the image: {sorted(runtime - copied)}"


def test_prometheus_scrapes_the_ports_the_services_serve() -> None:
    prom = SERVICES["prometheus"]["volumes"][0].split(":")[0]
    conf = yaml.safe_load((COMPOSE.parent / prom).read_text())
    targets = {}
    for job in conf["scrape_configs"]:
        for sc in job.get("static_configs", []):
            for t in sc["targets"]:
                host, port = t.split(":")
                targets[host] = int(port)
        for sd in job.get("dns_sd_configs", []):
            for host in sd["names"]:
                targets[host] = sd["port"]
    for name in ("learner", "curriculum", "actor"):
        cmd = SERVICES[name]["command"]
        assert int(cmd[cmd.index("--metrics-port") + 1]) == targets[name], name


def test_the_dashboard_file_is_the_panel_list() -> None:
    from services.cluster.dashboard import DASHBOARD, dashboard_json

    assert DASHBOARD.read_text() == dashboard_json(), "run python -m services.cluster.dashboard"


def test_dashboard_queries_metrics_the_services_export() -> None:
    from services.cluster.dashboard import PANELS, dashboard, missing_metrics

    for panel in PANELS:
        for expr, _ in panel.queries:
            assert missing_metrics(expr) == set(), panel.title
    for variable in dashboard()["templating"]["list"]:  # the run selector's query
        assert missing_metrics(variable["definition"]) == set(), variable["name"]
    # what the check catches: a name, a name inside a pattern, a pattern that matches nothing
    assert missing_metrics("rate(learner_nope_total[1m])") == {"learner_nope_total"}
    assert missing_metrics('{__name__=~"learner_env_steps_total|actor_nope_total"}') == {
        "actor_nope_total"
    }
    assert missing_metrics('{__name__=~".*_nope_total"}') == {".*_nope_total"}
    assert missing_metrics('rate(learnr_env_steps_total{run="r"}[1m])') == {
        "learnr_env_steps_total"
    }
    assert missing_metrics('{__name__ =~ "(learner_bad_batches|learner_nope)_total"}') == {
        "learner_nope_total"
    }


def test_console_page_queries_metrics_the_services_export() -> None:
    from services.cluster.dashboard import missing_metrics

    page = (COMPOSE.parent / "prometheus" / "consoles" / "curriculum.html").read_text()
    assert "curriculum_level_mean" in page and "curriculum_episodes_total" in page
    assert missing_metrics(page, promql=False) == set()
    prom = SERVICES["prometheus"]
    consoles = next(v for v in prom["volumes"] if "consoles" in v).split(":")
    assert (COMPOSE.parent / consoles[0] / "curriculum.html").is_file()
    assert f"--web.console.templates={consoles[1]}" in prom["command"]


def test_debian_override_builds_the_same_services_on_the_local_base() -> None:
    override = yaml.safe_load((COMPOSE.parent / "compose.debian.yaml").read_text())
    services = override["services"]
    assert "cts-moe-base:bookworm" in services["router"]["build"]["args"]["BASE_IMAGE"]
    prom = services["prometheus"]["build"]
    assert (COMPOSE.parent / prom["context"] / prom["dockerfile"]).is_file()
    assert services["grafana"]["profiles"] == ["grafana"]  # no Debian package of Grafana


def test_dashboard_panels_have_units_ranges_and_the_run_variable() -> None:
    from common.tasks import NUM_LEVELS

    board = json.loads((COMPOSE.parent / "grafana" / "dashboards" / "cts-moe.json").read_text())
    assert [v["name"] for v in board["templating"]["list"]] == ["run"]
    for panel in board["panels"]:
        defaults = panel["fieldConfig"]["defaults"]
        assert defaults.get("unit"), f"{panel['title']}: no unit"
        for target in panel["targets"]:
            assert 'run=~"$run"' in target["expr"], f"{panel['title']}: not filtered by $run"
        if defaults["unit"] == "percentunit":
            assert (defaults.get("min"), defaults.get("max")) == (0, 1), panel["title"]
    level = next(p for p in board["panels"] if "curriculum_level_mean" in p["targets"][0]["expr"])
    assert level["fieldConfig"]["defaults"]["max"] == NUM_LEVELS - 1
    assert "curriculum_slots" in level["targets"][0]["expr"]  # a terrain without slots: none
    success = [p for p in board["panels"] if 'outcome="success"' in p["targets"][0]["expr"]]
    assert any("rate(curriculum_episodes_total" in p["targets"][0]["expr"] for p in success)
    drops = next(p for p in board["panels"] if "messages_dropped" in p["targets"][0]["expr"])
    assert drops["targets"][0]["expr"].endswith("or vector(0)")  # 0, not "No data"
    lag = next(p for p in board["panels"] if "policy_lag" in p["targets"][0]["expr"])
    assert "sum by (le)" in lag["targets"][0]["expr"]


def test_only_the_router_is_published_beyond_this_machine() -> None:
    for name, svc in SERVICES.items():
        for port in svc.get("ports", []):
            if name == "router":
                assert port == "${CTS_ROUTER_PORT:-7447}:7447"
                assert "tls/0.0.0.0:7447" in svc["command"]
            else:
                assert str(port).startswith("127.0.0.1:"), f"{name} publishes {port}"
    grafana = SERVICES["grafana"]["environment"]
    assert grafana["GF_SECURITY_ADMIN_PASSWORD"].startswith("${GRAFANA_ADMIN_PASSWORD:?")


def test_services_restart_wait_on_health_and_keep_their_data() -> None:
    from cts.config import RunConfig

    for name, svc in SERVICES.items():  # but the one-shot copy of the credentials
        assert svc.get("restart") == ("no" if name == "credentials" else "unless-stopped"), name
    for name, svc in PROJECT.items():
        assert svc["healthcheck"]["test"][0] == "CMD", name
        for dep, cond in (svc.get("depends_on") or {}).items():
            if dep != "credentials":
                assert cond == {"condition": "service_healthy"}, f"{name} -> {dep}"
    # the run folder is the config's trainer.log_dir under the image's working directory
    workdir = next(
        ln.split()[1]
        for ln in (ROOT / "deploy/compose/Dockerfile").read_text().splitlines()
        if ln.startswith("WORKDIR ")
    )
    runs = f"runs:{workdir}/{RunConfig().trainer.log_dir}"
    for name in ("learner", "curriculum"):
        assert runs in SERVICES[name]["volumes"], name
    assert "prometheus:/prometheus" in SERVICES["prometheus"]["volumes"]
    roles = ("router", "learner", "curriculum", "actors")
    assert set(SPEC["volumes"]) == {"runs", "prometheus", *(f"credentials-{r}" for r in roles)}


def test_the_slurm_job_names_its_run_folder_after_its_config(tmp_path: Path) -> None:
    """``deploy/slurm/steps.sh`` puts a job without ``CTS_RUN_DIR`` in ``runs/<name>``, the
    name from ``services.cluster.slurm run-name``."""
    import os
    import subprocess
    import sys

    def run_name(config: str | None) -> subprocess.CompletedProcess:
        env = {k: v for k, v in os.environ.items() if k != "CTS_CONFIG"}
        env |= {"CTS_CONFIG": config} if config else {}
        cmd = [sys.executable, "-m", "services.cluster.slurm", "run-name"]
        return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)

    cfg = tmp_path / "run.yaml"
    cfg.write_text("name: stairs-7\n")
    assert run_name(str(cfg)).stdout == "stairs-7\n"
    assert run_name(None).stdout == "cts-moe\n"
    cfg.write_text("name: [not, a, name]\n")
    bad = run_name(str(cfg))
    assert bad.returncode != 0 and "slurm:" in bad.stderr and "name" in bad.stderr
    assert "services.cluster.slurm run-name" in (ROOT / "deploy/slurm/steps.sh").read_text()


def test_the_actor_takes_its_run_name_from_the_config_it_is_given(tmp_path, monkeypatch) -> None:
    from services.actor.__main__ import run_name

    cfg = tmp_path / "run.yaml"
    cfg.write_text("name: my-run\n")
    monkeypatch.delenv("CTS_RUN", raising=False)
    monkeypatch.setenv("CTS_CONFIG", str(cfg))
    assert run_name(None) == "my-run"
    monkeypatch.setenv("CTS_RUN", "other")
    assert run_name(None) == "other"
    assert run_name("flag") == "flag"
    monkeypatch.delenv("CTS_CONFIG")
    monkeypatch.delenv("CTS_RUN")
    assert run_name(None) == "cts-moe"
