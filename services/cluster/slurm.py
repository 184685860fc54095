"""The cluster as a Slurm job: what ``deploy/slurm/train.sbatch`` and ``actors.sbatch`` run.

    python -m services.cluster.slurm prepare        # the batch step, on the job's first node
    python -m services.cluster.slurm identities N   # the batch step: N actors' identities
    python -m services.cluster.slurm step ROLE [--index I]   # inside each ``srun`` step
    python -m services.cluster.slurm complete       # exit 0 if the run has done its iterations

``prepare`` finds the router's address from the allocation (the address Slurm knows the
job's first node by, ``NodeAddr``), makes the run's credentials in the run folder once (and
has the router's certificate cover that address, which a requeued job may not share with
the last one), and writes ``<run>/slurm/cluster.json`` (the router, the run, the config),
which every step and every later ``actors.sbatch`` job reads, and ``<run>/slurm/
prometheus.yml``, a Prometheus config that finds every service through ``targets/``.

``identities N`` issues the identities of the job's actors ``<job>-0`` ... ``<job>-<N-1>``
that the run's credentials lack (all at once: a running router reloads its access control
once); a requeued job keeps its id, and so its actors' identities.

``step ROLE`` (router, learner, curriculum or actor) writes this step's metrics endpoint
(its node's address and a free port) to ``<run>/slurm/targets/<job>-<name>.json``, a
Prometheus file-based service discovery file, and then becomes the service (``exec``), so
that Slurm's signals reach it: on SIGTERM or SIGINT the learner writes a checkpoint and
the curriculum service saves its levels. Each step reads only its own role's identity. The
router and the metrics endpoints listen on every address of their node (other nodes and a
Prometheus elsewhere reach them), and are named by the node's Slurm address.

Environment (the sbatch scripts set it): ``CTS_RUN_DIR`` (the run folder, on a filesystem
every node shares; required), ``CTS_CONFIG`` (YAML overrides), ``CTS_ITERATIONS`` (train
until this iteration; default ``trainer.iterations``), ``CTS_ROUTER_PORT`` (default: a port
free on the first node), ``CTS_INSECURE=1`` (plain TCP: no credentials), and Slurm's own
variables.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

from common.atomic_file import write_atomic
from common.config import ConfigError
from common.credentials import (
    ACTORS,
    CredentialsError,
    add_router_hosts,
    ensure_actors,
    has_credentials,
    make_credentials,
)
from cts.config import RunConfig, load_config, make_config

ROLES = ("router", "learner", "curriculum", "actor")
PROMETHEUS_YML = """\
# Written by the Slurm job (python -m services.cluster.slurm prepare): every service of the
# run's jobs, found through the file-based service discovery files in targets/.
#   prometheus --config.file={path}
global:
  scrape_interval: 5s
scrape_configs:
"""


class SlurmError(RuntimeError):
    """What the job needs from Slurm or the run folder is not there."""


def scontrol(*args: str) -> str:
    p = subprocess.run(["scontrol", *args], capture_output=True, text=True)
    if p.returncode != 0:
        raise SlurmError(f"scontrol {' '.join(args)} failed: {p.stderr.strip()}")
    return p.stdout


def node_address(node: str) -> str:
    """The address Slurm reaches ``node`` by (its ``NodeAddr``; the node name when unset)."""
    for field in scontrol("show", "node", node, "-o").split():
        key, _, value = field.partition("=")
        if key == "NodeAddr" and value:
            return value
    return node


def first_node(nodelist: str) -> str:
    """The first host of a Slurm node list (``node[01-04],gpu7`` -> ``node01``)."""
    hosts = scontrol("show", "hostnames", nodelist).split()
    if not hosts:
        raise SlurmError(f"no hosts in node list {nodelist!r}")
    return hosts[0]


def env(name: str, default: str | None = None) -> str:
    value = os.environ.get(name, default)
    if value is None:
        raise SlurmError(f"{name} is not set (the sbatch scripts set it)")
    return value


def slurm_dir(run_dir: Path) -> Path:
    return run_dir / "slurm"


def write_text(path: Path, text: str) -> None:
    write_atomic(path, lambda f: f.write(text.encode()))


def job_config() -> RunConfig:
    """The job's run config: ``CTS_CONFIG``'s file, else the defaults."""
    config = os.environ.get("CTS_CONFIG") or None
    return load_config(config) if config else make_config()


def prepare() -> dict:
    """The batch step's work: credentials, ``cluster.json`` and ``prometheus.yml``."""
    run_dir = Path(env("CTS_RUN_DIR")).resolve()
    config = os.environ.get("CTS_CONFIG") or None
    cfg = job_config()
    # a heterogeneous job's first component holds the router and the learner
    nodelist = os.environ.get("SLURM_JOB_NODELIST_HET_GROUP_0") or env("SLURM_JOB_NODELIST")
    address = node_address(first_node(nodelist))
    insecure = os.environ.get("CTS_INSECURE", "") == "1"
    creds = run_dir / "credentials"
    if not insecure:
        if not has_credentials(creds):
            make_credentials(creds, [address])
            print(f"made the run's credentials in {creds} (an actor elsewhere needs one "
                  f"folder of {creds / ACTORS})", flush=True)  # fmt: skip
        elif add_router_hosts(creds, [address]):
            print(f"the router's certificate now covers {address} too", flush=True)
    port = router_port(slurm_dir(run_dir), address)
    info = {
        "router": f"{'tcp' if insecure else 'tls'}/{address}:{port}",
        "run": cfg.name,
        "config": str(Path(config).resolve()) if config else None,
        "iterations": int(os.environ.get("CTS_ITERATIONS") or cfg.trainer.iterations),
        "job": env("SLURM_JOB_ID"),
        "insecure": insecure,
    }
    folder = slurm_dir(run_dir)
    (folder / "targets").mkdir(parents=True, exist_ok=True)
    write_text(folder / "cluster.json", json.dumps(info, indent=1))
    write_text(folder / "prometheus.yml", prometheus_config(folder))
    return info


def actor_names(count: int) -> list[str]:
    """The ids of this job's ``count`` actors: ``<job>-<index>``."""
    job = env("SLURM_JOB_ID")
    return [f"{job}-{i}" for i in range(count)]


def identities(count: int) -> list[str]:
    """Issue the identities this job's actors lack; returns those issued now."""
    run_dir = Path(env("CTS_RUN_DIR")).resolve()
    if read_cluster(run_dir)["insecure"]:
        return []
    try:
        return ensure_actors(run_dir / "credentials", actor_names(count))
    except CredentialsError as err:
        raise SlurmError(str(err)) from None


def router_port(folder: Path, address: str) -> int:
    """``CTS_ROUTER_PORT``; else the port of the job's last router when it was on this same
    address and the port is free (so that actors of other jobs find it again after a
    requeue); else a port free on this node, the first (a fixed one could be another
    job's)."""
    if port := os.environ.get("CTS_ROUTER_PORT"):
        return int(port)
    try:
        last = json.loads((folder / "cluster.json").read_text())["router"]
    except (OSError, ValueError, KeyError):
        last = ""
    host, _, port = last.partition("/")[2].rpartition(":")
    if host == address and port.isdigit():
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("0.0.0.0", int(port)))
                return int(port)
            except OSError:
                pass
    return free_port("0.0.0.0")


def prometheus_config(folder: Path) -> str:
    """One scrape job per role (the names the compose cluster's Prometheus uses), each
    reading that role's file-based discovery files."""
    text = PROMETHEUS_YML.format(path=folder / "prometheus.yml")
    for role in ROLES[1:]:
        text += (f"  - job_name: {role}\n"
                 f"    file_sd_configs: [{{files: [\"targets/*-{role}*.json\"]}}]\n")  # fmt: skip
    return text


def read_cluster(run_dir: Path) -> dict:
    path = slurm_dir(run_dir) / "cluster.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise SlurmError(
            f"{path}: {err} (is {run_dir} the run folder of a running train.sbatch job?)"
        ) from None


def free_port(address: str) -> int:
    with socket.socket() as s:
        s.bind((address, 0))
        return s.getsockname()[1]


def step_command(role: str, index: int, info: dict, run_dir: Path, port: int) -> list[str]:
    """The service's command line in a step of ``role`` (actor: the ``index``-th of its job)."""
    creds = run_dir / "credentials"
    if role == "actor":  # its own identity only
        creds = creds / ACTORS / actor_names(index + 1)[index]
    security = ["--insecure"] if info["insecure"] else ["--credentials", str(creds)]
    cpus = os.environ.get("SLURM_CPUS_PER_TASK", "1")
    py = [sys.executable, "-m", f"services.{role}"]
    if role == "router":
        scheme, _, address = info["router"].partition("/")
        return [*py, "--listen", f"{scheme}/0.0.0.0:{address.rpartition(':')[2]}", *security]
    client = ["--router", info["router"], "--metrics-port", str(port), *security]
    if role == "actor":
        name = actor_names(index + 1)[index]
        return [*py, "--run", info["run"], "--id", name, "--threads", cpus, *client]
    config = ["--config", info["config"]] if info["config"] else []
    extra = []
    if role == "learner":
        extra = ["--threads", cpus, "--iterations", str(info["iterations"])]
        if int(os.environ.get("SLURM_GPUS_ON_NODE") or 0) > 0:  # --gres gave it a GPU
            extra += ["--device", "cuda"]
    return [*py, *config, "--run-dir", str(run_dir), *client, *extra]


def step(role: str, index: int) -> None:
    """Write this step's discovery file and become the service."""
    run_dir = Path(env("CTS_RUN_DIR")).resolve()
    info = read_cluster(run_dir)
    address = node_address(env("SLURMD_NODENAME"))
    port = 0 if role == "router" else free_port("0.0.0.0")
    job = env("SLURM_JOB_ID")
    name = f"{role}-{index}" if role == "actor" else role
    if port:
        target = [{"targets": [f"{address}:{port}"],
                   "labels": {"slurm_job": job, "service": name}}]  # fmt: skip
        write_text(slurm_dir(run_dir) / "targets" / f"{job}-{name}.json", json.dumps(target))
    os.environ.update(CTS_METRICS_ADDR="0.0.0.0", PYTHONUNBUFFERED="1")
    cmd = step_command(role, index, info, run_dir, port)
    print(f"slurm job {job} step {os.environ.get('SLURM_STEP_ID', '?')} on "
          f"{os.environ.get('SLURMD_NODENAME')}: {' '.join(cmd)}", flush=True)  # fmt: skip
    os.execv(cmd[0], cmd)


def complete() -> bool:
    """Whether the run's newest checkpoint has reached the job's iterations
    (``cluster.json``: ``CTS_ITERATIONS``, else ``trainer.iterations``)."""
    from cts.storage.checkpoint import PATTERN, list_checkpoints  # torch: only here

    run_dir = Path(env("CTS_RUN_DIR")).resolve()
    info = read_cluster(run_dir)
    checkpoints = list_checkpoints(run_dir / "checkpoints")
    if not checkpoints:
        return False
    return int(PATTERN.match(checkpoints[-1].name).group(1)) >= info["iterations"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("prepare", help="credentials, cluster.json, prometheus.yml (batch step)")
    sub.add_parser("complete", help="exit status 0 if the run has done its iterations, else 1")
    sub.add_parser("run-name", help="the run's name, from CTS_CONFIG (the default run folder)")
    p = sub.add_parser("identities", help="the identities of this job's actors (batch step)")
    p.add_argument("count", type=int, help="the job's actors")
    p = sub.add_parser("step", help="one role's service, inside an srun step")
    p.add_argument("role", choices=ROLES)
    p.add_argument("--index", type=int, default=0, help="the actor's number in its job")
    args = parser.parse_args(argv)
    try:
        if args.command == "prepare":
            info = prepare()
            print(f"cluster {info['run']} of job {info['job']}: router {info['router']}",
                  flush=True)  # fmt: skip
        elif args.command == "identities":
            if added := identities(args.count):
                print(f"issued actor identities {', '.join(added)}", flush=True)
        elif args.command == "complete":
            sys.exit(0 if complete() else 1)
        elif args.command == "run-name":
            print(job_config().name)
        else:
            step(args.role, args.index)
    except (SlurmError, ConfigError) as err:
        sys.exit(f"slurm: {err}")


if __name__ == "__main__":
    main()
