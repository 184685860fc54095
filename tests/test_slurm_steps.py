"""The Slurm job's pieces that need no Slurm (``services/cluster/slurm.py``): the router's
certificate made to cover the job's first node, the Prometheus config that reads the
discovery files, and each step's command line. The job itself runs on a real Slurm in
``tests/test_slurm.py``."""

from __future__ import annotations

import fnmatch
import json
import socket
import ssl
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from cryptography import x509

from common.credentials import (
    CredentialsError,
    add_router_hosts,
    make_credentials,
    router_hosts,
)
from services.cluster import slurm

ROOT = Path(__file__).resolve().parents[1]


def test_the_router_certificate_is_made_to_cover_a_new_head_node(tmp_path: Path) -> None:
    creds = make_credentials(tmp_path / "c", ["node01"])
    learner = (creds / "learner.pem").read_bytes()
    assert "node01" in router_hosts(creds) and "127.0.0.1" in router_hosts(creds)
    assert not add_router_hosts(creds, ["node01"])  # covered already: nothing issued
    assert add_router_hosts(creds, ["10.2.3.4", "gpu7"])
    hosts = router_hosts(creds)
    assert {"node01", "10.2.3.4", "gpu7", "localhost"} <= set(hosts)
    assert (creds / "learner.pem").read_bytes() == learner  # the other identities stay
    # the new certificate is the CA's, and goes with the new key
    ca = x509.load_pem_x509_certificate((creds / "ca.pem").read_bytes())
    router = x509.load_pem_x509_certificate((creds / "router.pem").read_bytes())
    router.verify_directly_issued_by(ca)
    ssl.create_default_context().load_cert_chain(creds / "router.pem", creds / "router.key")
    (creds / "ca.key").unlink()
    with pytest.raises(CredentialsError, match=r"no ca\.key"):
        add_router_hosts(creds, ["node99"])


def test_the_prometheus_config_reads_each_roles_discovery_files() -> None:
    text = slurm.prometheus_config(Path("/runs/x/slurm"))
    jobs = {j["job_name"]: j["file_sd_configs"][0]["files"] for j in
            yaml.safe_load(text)["scrape_configs"]}  # fmt: skip
    assert set(jobs) == {"learner", "curriculum", "actor"}
    files = {"12-learner.json": "learner", "12-curriculum.json": "curriculum",
             "12-actor-0.json": "actor", "13-actor-5.json": "actor"}  # fmt: skip
    for name, role in files.items():
        path = f"targets/{name}"
        matched = [j for j, [pattern] in jobs.items() if fnmatch.fnmatch(path, pattern)]
        assert matched == [role], name


INFO = {"router": "tls/10.0.0.1:7447", "run": "r", "config": "/c.yaml", "iterations": 40,
        "job": "12", "insecure": False}  # fmt: skip


def test_each_step_runs_its_service_with_the_jobs_router_and_its_cores(monkeypatch) -> None:
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "6")
    monkeypatch.setenv("SLURM_JOB_ID", "12")
    monkeypatch.delenv("SLURM_GPUS_ON_NODE", raising=False)
    run = Path("/runs/r")
    router = slurm.step_command("router", 0, INFO, run, 0)
    assert router[1:] == ["-m", "services.router", "--listen", "tls/0.0.0.0:7447",
                          "--credentials", "/runs/r/credentials"]  # fmt: skip
    actor = slurm.step_command("actor", 3, INFO, run, 9105)
    assert actor[actor.index("--id") + 1] == "12-3" and actor[actor.index("--threads") + 1] == "6"
    assert actor[actor.index("--router") + 1] == "tls/10.0.0.1:7447"
    assert actor[actor.index("--credentials") + 1] == "/runs/r/credentials/actors/12-3"  # its own
    learner = slurm.step_command("learner", 0, INFO, run, 9100)
    assert learner[learner.index("--config") + 1] == "/c.yaml"
    assert learner[learner.index("--iterations") + 1] == "40"
    assert learner[learner.index("--threads") + 1] == "6" and "--device" not in learner
    monkeypatch.setenv("SLURM_GPUS_ON_NODE", "1")  # --gres=gpu gave the step a GPU
    learner = slurm.step_command("learner", 0, INFO, run, 9100)
    assert learner[learner.index("--device") + 1] == "cuda"
    curriculum = slurm.step_command("curriculum", 0, {**INFO, "insecure": True}, run, 9101)
    assert "--insecure" in curriculum and "--credentials" not in curriculum
    assert "--threads" not in curriculum


def test_a_job_issues_its_actors_identities_once_and_in_one_write(
    tmp_path: Path, monkeypatch
) -> None:
    from common.credentials import ACCESS, actor_identity, read_access

    make_credentials(tmp_path / "credentials")
    (tmp_path / "slurm").mkdir()
    (tmp_path / "slurm" / "cluster.json").write_text(json.dumps(INFO))
    monkeypatch.setenv("CTS_RUN_DIR", str(tmp_path))
    monkeypatch.setenv("SLURM_JOB_ID", "12")
    assert slurm.identities(3) == ["12-0", "12-1", "12-2"]
    stamp = (tmp_path / "credentials" / ACCESS).stat().st_mtime_ns
    assert slurm.identities(3) == []  # a requeued job: the same ids, nothing to issue
    assert (tmp_path / "credentials" / ACCESS).stat().st_mtime_ns == stamp  # no reload
    assert read_access(tmp_path / "credentials").valid == ["12-0", "12-1", "12-2"]
    folder = tmp_path / "credentials" / "actors" / "12-1"
    assert actor_identity(folder, "12-1").actor == "12-1"
    monkeypatch.setenv("SLURM_JOB_ID", "13")
    assert slurm.identities(1) == ["13-0"]  # an actors.sbatch job's


def test_a_step_outside_a_job_says_what_is_missing(tmp_path: Path) -> None:
    env = {"PATH": "/usr/bin:/bin", "CTS_RUN_DIR": str(tmp_path)}
    p = subprocess.run([sys.executable, "-m", "services.cluster.slurm", "step", "actor"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode != 0
    assert "cluster.json" in p.stderr and "train.sbatch" in p.stderr, p.stderr


def test_the_learner_refuses_an_unknown_device(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "services.learner", "--insecure", "--device",
                        "gpux", "--run-dir", str(tmp_path)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2 and "--device 'gpux'" in p.stderr, p.stderr


def test_the_run_is_complete_once_a_checkpoint_reaches_its_iterations(tmp_path: Path) -> None:
    """``complete``, which the job asks when the learner's step ends with status 0: exit
    status 0 once the newest checkpoint has reached the job's iterations, else 1."""
    (tmp_path / "slurm").mkdir()
    (tmp_path / "slurm" / "cluster.json").write_text(json.dumps({**INFO, "iterations": 10}))
    checkpoints = tmp_path / "checkpoints"
    checkpoints.mkdir()
    env = {"PATH": "/usr/bin:/bin", "CTS_RUN_DIR": str(tmp_path)}

    def complete() -> int:
        cmd = [sys.executable, "-m", "services.cluster.slurm", "complete"]
        return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, timeout=60).returncode

    assert complete() == 1  # no checkpoint yet
    (checkpoints / "model_000009.pt").write_bytes(b"")
    assert complete() == 1
    (checkpoints / "model_000010.pt").write_bytes(b"")
    assert complete() == 0


def test_relative_paths_are_from_where_sbatch_ran(tmp_path: Path) -> None:
    """The batch scripts' set-up (``steps.sh``): a relative run folder and config are taken
    from the submit folder, and the project's path is made absolute, before it changes into
    the project."""
    submit = tmp_path / "submit"
    submit.mkdir()
    script = (f". {ROOT}/deploy/slurm/steps.sh && slurm_cluster_init {ROOT} && "
              'echo "$CTS_PROJECT|$CTS_RUN_DIR|$CTS_CONFIG|$PWD"')  # fmt: skip
    env = {"PATH": "/usr/bin:/bin", "SLURM_SUBMIT_DIR": str(submit), "SLURM_JOB_ID": "7",
           "CTS_PYTHON": sys.executable, "CTS_RUN_DIR": "runs/x",
           "CTS_CONFIG": "my.yaml"}  # fmt: skip
    p = subprocess.run(["bash", "-c", script], cwd=submit, env=env, capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert p.returncode == 0, p.stderr
    project, run_dir, config, cwd = p.stdout.strip().split("|")
    assert project == str(ROOT) and cwd == str(ROOT)
    assert run_dir == f"{submit}/runs/x" and config == f"{submit}/my.yaml"
    assert (submit / "runs" / "x" / "logs").is_dir()


def test_a_requeued_job_keeps_its_router_port_when_it_can(tmp_path: Path, monkeypatch) -> None:
    """Without ``CTS_ROUTER_PORT`` the router's port is the last run's on the same address
    while that port is free, so actors of other jobs find it again; else a free one."""
    monkeypatch.delenv("CTS_ROUTER_PORT", raising=False)
    first = slurm.router_port(tmp_path, "10.0.0.1")  # no cluster.json yet: a free port
    (tmp_path / "cluster.json").write_text(json.dumps({"router": f"tls/10.0.0.1:{first}"}))
    assert slurm.router_port(tmp_path, "10.0.0.1") == first
    with socket.socket() as taken:
        taken.bind(("0.0.0.0", first))
        taken.listen()
        assert slurm.router_port(tmp_path, "10.0.0.1") != first  # in use: another
    monkeypatch.setenv("CTS_ROUTER_PORT", "7447")
    assert slurm.router_port(tmp_path, "10.0.0.1") == 7447
