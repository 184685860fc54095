"""The cluster as a Slurm job on a real Slurm: a one-node cluster of Debian's ``slurm-wlm``
and ``munge`` (``deploy/slurm/one_node.py``: this machine as controller and compute node,
its own munge key, loopback addresses) runs ``deploy/slurm/train.sbatch`` with the compact
preset and two actor tasks, and the test breaks it in turn: an actor step killed, a second
job of actors, a requeue, a dead learner, a cancel. It reads the services' metrics from the
endpoints the job's discovery files name (and once through a real Prometheus with the
job's config), and their logs from the run folder.
``scripts/test-slurm`` installs what is missing and runs this module (``pytest -m slurm``)
in a network namespace of its own. The steps run in order on one job: each starts from the
state the previous one left.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from waiting import wait_until

from common.credentials import router_hosts
from common.tasks import TRAIN_TASKS
from cts.config import load_config
from cts.curriculum_state import CurriculumState
from cts.storage.checkpoint import PATTERN, list_checkpoints

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy" / "slurm"))
from one_node import OneNodeSlurm

pytestmark = pytest.mark.slurm

ROOT = Path(__file__).resolve().parents[1]
SLURM_DIR = ROOT / "deploy" / "slurm"
CONFIG = ROOT / "configs" / "compact_cpu.yaml"
ACTORS = 2


def scrape(url: str) -> dict[tuple[str, str], float]:
    """(metric name, its labels as text) -> value, from one metrics endpoint ({} when down)."""
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            text = r.read().decode()
    except OSError:
        return {}
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, value = line.rpartition(" ")
            name, _, labels = key.partition("{")
            out[(name, labels.rstrip("}"))] = float(value)
    return out


class Job:
    """The test's Slurm cluster, its training job and its run folder."""

    def __init__(self, slurm: OneNodeSlurm, run_dir: Path) -> None:
        self.slurm = slurm
        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)  # the batch output goes here
        self.cfg = load_config(CONFIG)
        self.env = {
            **slurm.env,
            "CTS_PROJECT": str(ROOT),
            "CTS_PYTHON": sys.executable,
            "CTS_CONFIG": str(CONFIG),
            "CTS_RUN_DIR": str(run_dir),
        }
        self.env.pop("CTS_ROUTER_PORT", None)  # the job picks one
        self.id = ""

    def submit(self, script: str, *flags: str) -> str:
        p = subprocess.run(
            [
                "sbatch",
                "--parsable",
                f"--output={self.run_dir}/slurm-%j.out",
                *flags,
                str(SLURM_DIR / script),
            ],
            env=self.env,
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert p.returncode == 0, f"sbatch {script} failed: {p.stderr}"
        return p.stdout.strip().split(";")[0]

    def state(self, job: str) -> str:
        """The job's state (RUNNING, PENDING, ...), '' once Slurm has forgotten it."""
        p = self.slurm.run("scontrol", "show", "job", job, "-o", check=False)
        m = re.search(r"\bJobState=(\S+)", p.stdout)
        return m.group(1) if m else ""

    def out(self, job: str) -> str:
        """The batch script's own output."""
        path = self.run_dir / f"slurm-{job}.out"
        return path.read_text(errors="replace") if path.exists() else ""

    def log(self, step: str, job: str | None = None) -> str:
        path = self.run_dir / "logs" / f"slurm-{job or self.id}-{step}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def targets(self, job: str | None = None) -> dict[str, str]:
        """service name -> metrics URL, from the job's discovery files."""
        out = {}
        for f in (self.run_dir / "slurm" / "targets").glob(f"{job or self.id}-*.json"):
            try:
                [group] = json.loads(f.read_text())
            except (OSError, ValueError):
                continue
            out[group["labels"]["service"]] = f"http://{group['targets'][0]}/metrics"
        return out

    def metrics(self, service: str) -> dict[tuple[str, str], float]:
        url = self.targets().get(service)
        return scrape(url) if url else {}

    def value(self, service: str, name: str) -> float | None:
        return self.metrics(service).get((name, f'run="{self.cfg.name}"'))

    def iteration(self) -> float:
        return self.value("learner", "learner_iteration") or 0.0

    def received(self) -> dict[str, float]:
        """Rollout chunks the learner took, by actor id."""
        return {
            m.group(1): v
            for (name, labels), v in self.metrics("learner").items()
            if name == "learner_rollouts_received_total"
            and (m := re.search(r'actor="([^"]+)"', labels))
        }

    def leased(self) -> float | None:
        return self.value("curriculum", "curriculum_slots_leased")

    def pids(self, job: str | None = None) -> list[int]:
        """Every process that runs with this run folder in its environment (the steps), or
        only those of Slurm job ``job``."""
        needle = (f"SLURM_JOB_ID={job}" if job else f"CTS_RUN_DIR={self.run_dir}").encode() + b"\0"
        found = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit() and int(d.name) != os.getpid():
                try:
                    if needle in (d / "environ").read_bytes():
                        found.append(int(d.name))
                except OSError:
                    continue
        return found

    def service_pid(self, pattern: str) -> int:
        """The pid of the one step process whose command line matches ``pattern``."""
        hits = []
        for pid in self.pids():
            try:
                cmd = (Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")).decode()
            except OSError:
                continue
            if re.search(pattern, cmd):
                hits.append(pid)
        assert len(hits) == 1, f"{pattern}: processes {hits}"
        return hits[0]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def job(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Job]:
    missing = [
        t
        for t in ("slurmctld", "slurmd", "munged", "sbatch", "prometheus")
        if shutil.which(t) is None
    ]
    if missing:
        pytest.fail(f"not installed: {', '.join(missing)}: run the test with scripts/test-slurm")
    tmp = tmp_path_factory.mktemp("slurm")
    slurm = OneNodeSlurm(tmp / "slurm", cpus=8).start()  # fails, never skips
    job = Job(slurm, tmp / "run")
    try:
        yield job
    finally:
        slurm.stop()
        left = job.pids()
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        assert not left, f"processes left after the cluster stopped: {left}"


def per_actor(job: Job) -> int:
    return job.cfg.env.num_envs


def test_the_job_trains_on_two_actors(job: Job) -> None:
    """Step 1: ``sbatch train.sbatch`` with 3 tasks (the learner's and two actors'): the
    router's address comes from the allocation, iterations advance and both actors feed the
    learner."""
    t0 = time.monotonic()
    job.id = job.submit("train.sbatch", "--ntasks=3", "--cpus-per-task=1")
    wait_until(lambda: job.state(job.id) == "RUNNING", 60, "the job running")
    path = job.run_dir / "slurm" / "cluster.json"
    wait_until(path.exists, 60, "the job's cluster.json")
    cluster = json.loads(path.read_text())
    assert cluster["router"].startswith("tls/127.0.0.2:"), cluster  # the node's NodeAddr
    assert "127.0.0.2" in router_hosts(job.run_dir / "credentials")
    assert cluster["job"] == job.id and cluster["run"] == job.cfg.name
    wait_until(lambda: job.iteration() >= 3, 300, "iteration 3")
    first = time.monotonic() - t0
    ids = {f"{job.id}-{i}" for i in range(ACTORS)}
    wait_until(lambda: ids <= set(job.received()), 120, "both actors feeding the learner")
    assert set(job.targets()) == {"learner", "curriculum", "actor-0", "actor-1"}
    assert job.leased() == ACTORS * per_actor(job)
    print(f"sbatch to iteration 3: {first:.0f} s")


def test_prometheus_finds_every_service_through_the_discovery_files(job: Job, tmp_path) -> None:
    """Step 2: a real Prometheus with the config the job wrote (and the compose cluster's
    console page) finds the learner, the curriculum service and both actors through
    ``targets/``, scrapes them, and the page "curriculum per terrain" shows all six
    terrains with data."""
    port = _free_port()
    consoles = ROOT / "deploy" / "compose" / "prometheus" / "consoles"
    prom = subprocess.Popen(
        [
            "prometheus",
            f"--config.file={job.run_dir / 'slurm' / 'prometheus.yml'}",
            f"--storage.tsdb.path={tmp_path / 'tsdb'}",
            f"--web.listen-address=127.0.0.1:{port}",
            f"--web.console.templates={consoles}",
            f"--web.console.libraries={consoles}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"

    def get(path: str) -> str:
        try:
            with urllib.request.urlopen(base + path, timeout=10) as r:
                return r.read().decode()
        except OSError:
            return ""

    def up() -> dict[str, float]:
        body = get("/api/v1/query?query=up")
        result = json.loads(body)["data"]["result"] if body else []
        return {r["metric"]["service"]: float(r["value"][1]) for r in result}

    def console_rows() -> dict[str, list[str]]:
        page = get(f"/consoles/curriculum.html?run={job.cfg.name}")
        rows = re.findall(r'<tr class="terrain" data-terrain="(\w+)">(.*?)</tr>', page, re.S)
        cells = {t: re.findall(r'<td class="num">\s*([0-9.]+)\s*</td>', row) for t, row in rows}
        ok = set(cells) == set(TRAIN_TASKS) and all(len(c) == 4 for c in cells.values())
        return cells if ok else {}

    try:
        want = {"learner": 1.0, "curriculum": 1.0, "actor-0": 1.0, "actor-1": 1.0}
        wait_until(lambda: up() == want, 120, "Prometheus scraping all four services", every=2)
        [sample] = json.loads(get("/api/v1/query?query=curriculum_slots_leased"))["data"]["result"]
        assert sample["metric"]["job"] == "curriculum" and sample["metric"]["slurm_job"] == job.id
        cells = wait_until(console_rows, 120, "the console page with all six terrains", every=5)
        for terrain, (slots, level, success, _) in cells.items():
            assert float(slots) > 0 and 0 <= float(level) <= 5 and 0 <= float(success) <= 1, (
                terrain,
                cells[terrain],
            )
    finally:
        prom.terminate()
        prom.wait(30)


def test_a_killed_actor_step_is_started_again(job: Job) -> None:
    """Step 3: kill one actor's process: its slots go back to the pool, the learner goes on,
    and the job starts the actor again, which takes slots again."""
    victim = f"{job.id}-1"
    at = job.iteration()
    os.kill(job.service_pid(rf"services\.actor .*--id {victim}\b"), signal.SIGKILL)
    wait_until(
        lambda: re.search(
            rf"actor {victim} is gone: {per_actor(job)} slots back", job.log("curriculum")
        ),
        60,
        "the killed actor's slots back in the pool",
    )
    wait_until(
        lambda: "actor 1: its step exited with code" in job.out(job.id),
        60,
        "the job saying it starts the actor again",
    )
    wait_until(
        lambda: job.leased() == ACTORS * per_actor(job), 180, "the actor back, holding slots"
    )
    wait_until(lambda: job.iteration() >= at + 3, 180, "training going on")


def test_a_second_job_of_actors_joins_and_its_slots_return(job: Job) -> None:
    """Step 4: ``sbatch actors.sbatch`` with the run folder: its actor feeds the learner;
    cancelled, its slots go back to the pool and none of its processes is left."""
    extra = job.submit("actors.sbatch", "--ntasks=1", "--cpus-per-task=1")
    name = f"{extra}-0"
    wait_until(
        lambda: job.received().get(name, 0) > 0, 240, "the second job's actor feeding the learner"
    )
    assert job.leased() == (ACTORS + 1) * per_actor(job)
    job.slurm.run("scancel", extra)
    wait_until(lambda: job.state(extra) in ("", "CANCELLED"), 90, "the second job gone")
    wait_until(lambda: job.leased() == ACTORS * per_actor(job), 90, "its slots back in the pool")
    assert re.search(rf"actor {name} is gone", job.log("curriculum"))
    assert not list((job.run_dir / "slurm" / "targets").glob(f"{extra}-*.json"))
    wait_until(lambda: not job.pids(extra), 60, "no process of the second job left")
    at = job.iteration()
    wait_until(lambda: job.iteration() >= at + 2, 120, "training going on")


def _newest_iteration(job: Job) -> int:
    newest = list_checkpoints(job.run_dir / "checkpoints")[-1]
    return int(PATTERN.match(newest.name).group(1))


def _resumes_and_trains(job: Job, iteration: int, since: int, timeout_s: float, what: str) -> None:
    """The learner's log after ``since`` says it resumed at ``iteration``, and it goes on
    training."""
    wait_until(
        lambda: re.search(
            rf"resumed from \S+ at iteration {iteration}\b", job.log("learner")[since:]
        ),
        timeout_s,
        what,
    )
    wait_until(lambda: job.iteration() >= iteration + 2, 240, "training going on")


def test_a_requeued_job_resumes_at_its_checkpoint_with_the_same_levels(job: Job) -> None:
    """Step 5: requeue the running job (held, to read what it left): the learner stopped
    with a checkpoint of its last iteration and the curriculum saved its levels; released,
    the job resumes at that iteration with those levels, and trains on."""
    learner_log, curriculum_log = len(job.log("learner")), len(job.log("curriculum"))
    state_file = job.run_dir / job.cfg.cluster.curriculum_state
    held_at = time.time()
    job.slurm.run("scontrol", "requeuehold", job.id)
    wait_until(
        lambda: job.state(job.id) == "PENDING" and not job.pids(),
        120,
        "the job held, its steps gone",
    )
    stopped = re.findall(r"learner stopped at iteration (\d+)", job.log("learner")[learner_log:])
    assert stopped, job.log("learner")[-2000:]
    iteration = int(stopped[-1])
    assert _newest_iteration(job) == iteration  # the checkpoint of the last iteration
    assert state_file.stat().st_mtime >= held_at - 1  # saved on the stop, not before
    levels = CurriculumState.load(state_file, job.cfg).level_counts_text()
    learner_log, curriculum_log = len(job.log("learner")), len(job.log("curriculum"))
    job.slurm.run("scontrol", "release", job.id)
    router = json.loads((job.run_dir / "slurm" / "cluster.json").read_text())["router"]
    wait_until(lambda: job.state(job.id) == "RUNNING", 120, "the job running again")
    _resumes_and_trains(job, iteration, learner_log, 180, "the learner resumed at the checkpoint")
    wait_until(
        lambda: (
            f"restored slots per level (0/1/...): {levels}\n"
            in job.log("curriculum")[curriculum_log:]
        ),
        120,
        "the curriculum restored with the same levels",
    )
    # the router's port was free again: the same address, for actors of other jobs
    assert json.loads((job.run_dir / "slurm" / "cluster.json").read_text())["router"] == router


def test_the_time_limit_warning_stops_in_order_and_requeues(job: Job) -> None:
    """Step 6: the warning the job asks for before its time limit (``USR1`` to the batch
    shell, sent here by ``scancel --batch``): the job stops its steps itself, in order (the
    actors first; the learner writes a checkpoint of its last iteration), requeues itself
    and resumes at that iteration."""
    learner_log, curriculum_log = len(job.log("learner")), len(job.log("curriculum"))
    out = len(job.out(job.id))
    job.slurm.run("scancel", "--batch", "--signal=USR1", job.id)
    wait_until(lambda: "requeueing it" in job.out(job.id)[out:], 180, "the job requeueing itself")
    log = job.log("learner")[learner_log:]
    stopped = re.findall(r"learner stopped at iteration (\d+)", log)
    assert stopped, log[-2000:]
    iteration = int(stopped[-1])
    assert _newest_iteration(job) == iteration
    # stopped by the script (one SIGINT through srun), not by Slurm (SIGTERM) or a SIGKILL
    assert "received SIGINT" in log, log[-2000:]
    # in order: the curriculum service saw both actors go before its own stop
    curriculum = job.log("curriculum")[curriculum_log:]
    stop = curriculum.find("received SIGINT")
    assert stop > 0, curriculum[-2000:]
    for i in range(ACTORS):
        assert 0 <= curriculum.find(f"actor {job.id}-{i} is gone") < stop, curriculum[-2000:]
    _resumes_and_trains(job, iteration, learner_log, 240, "the learner resumed at that iteration")


def test_a_dead_learner_ends_the_job_and_a_requeue_resumes_it(job: Job) -> None:
    """Step 7: kill the learner's process: the job ends with a message naming the learner
    and how to resume; requeued, it resumes from the last checkpoint."""
    os.kill(job.service_pid(r"services\.learner "), signal.SIGKILL)
    wait_until(lambda: job.state(job.id) in ("FAILED", "COMPLETED", ""), 120, "the job ended")
    assert job.state(job.id) == "FAILED"
    assert re.search(r"the learner step exited with code \d+, so the job ends", job.out(job.id)), (
        job.out(job.id)[-2000:]
    )
    assert f"scontrol requeue {job.id}" in job.out(job.id)
    wait_until(lambda: not job.pids(), 60, "every step gone")
    iteration = _newest_iteration(job)
    learner_log = len(job.log("learner"))
    job.slurm.run("scontrol", "requeue", job.id)
    _resumes_and_trains(job, iteration, learner_log, 240, "the learner resumed from the newest")


def test_scancel_stops_every_process(job: Job) -> None:
    """Step 8: ``scancel``: the job ends, every process of it stops, and its discovery files
    are gone."""
    job.slurm.run("scancel", job.id)
    wait_until(lambda: job.state(job.id) in ("", "CANCELLED"), 120, "the job gone")
    wait_until(lambda: not job.pids(), 60, "every step process gone")
    assert not list((job.run_dir / "slurm" / "targets").glob(f"{job.id}-*.json"))
