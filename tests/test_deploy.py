"""The compose file (no Docker engine here: validated, not run)."""

import importlib.util
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "deploy" / "compose" / "compose.yaml"


def test_compose_services_point_at_real_modules_and_files() -> None:
    spec = yaml.safe_load(COMPOSE.read_text())
    assert spec["services"], "no services"
    for name, svc in spec["services"].items():
        build = svc["build"]
        context = (COMPOSE.parent / build["context"]).resolve()
        assert context == ROOT, name
        dockerfile = context / build["dockerfile"]
        assert dockerfile.is_file(), f"{name}: missing {dockerfile}"
        for line in dockerfile.read_text().splitlines():
            if line.startswith("COPY "):
                for src in line.split()[1:-1]:
                    assert (context / src).exists(), f"{name}: COPY source {src} missing"
        cmd = svc["command"]
        assert cmd[:2] == ["python", "-m"], name
        assert importlib.util.find_spec(cmd[2]) is not None, f"{name}: no module {cmd[2]}"
