"""The compose cluster for real: the images are built here (the Debian base image from
debootstrap, the wheelhouse from the lock), ``docker compose up`` starts the router, the
learner, the curriculum service, two actors and Debian's Prometheus, and the cluster is
watched, broken and restarted. The test talks to the containers only through Prometheus's
port on 127.0.0.1 (and Docker itself); the services talk to each other on compose's own
network, over mutual TLS with credentials made for the test.

Needs a Docker engine, Docker Compose v2, debootstrap and Chromium: ``scripts/test-compose``
installs what is missing, starts ``dockerd`` and runs this module (``pytest -m compose``).
The steps run in order on one cluster: each starts from the state the previous one left.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from waiting import wait_until

from common.credentials import make_credentials
from common.tasks import NUM_LEVELS, TRAIN_TASKS
from cts.config import load_config
from services.cluster.cores import compose_override, core_plan, cpuset

pytestmark = pytest.mark.compose

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_DIR = ROOT / "deploy" / "compose"
DASHBOARD = COMPOSE_DIR / "grafana" / "dashboards" / "cts-moe.json"
CONFIG = "configs/compact_cpu.yaml"
SERVICES = ["router", "learner", "curriculum", "actor", "prometheus"]  # Grafana: not offline
ACTORS = 2
BASE_IMAGE = "cts-moe-base:bookworm"
# the launcher's core plan on this machine for the test's config
PLAN = core_plan(
    sorted(os.sched_getaffinity(0)), ACTORS, load_config(ROOT / CONFIG).cluster.max_policy_lag == 0
)
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """One compose project of the test: compose commands, Prometheus queries, logs."""

    def __init__(
        self, env: dict[str, str], prometheus_port: int, artifacts: Path, cores: Path
    ) -> None:
        self.env = env
        self.cores = cores  # the core plan's override (services/cluster/cores.py)
        self.prometheus = f"http://127.0.0.1:{prometheus_port}"
        self.artifacts = artifacts
        self.cfg = load_config(ROOT / CONFIG)

    def compose(self, *args: str, timeout: float = 600) -> str:
        cmd = [
            "docker",
            "compose",
            "-f",
            "compose.yaml",
            "-f",
            "compose.debian.yaml",
            "-f",
            str(self.cores),
            *args,
        ]
        p = subprocess.run(
            cmd, cwd=COMPOSE_DIR, env=self.env, capture_output=True, text=True, timeout=timeout
        )
        assert p.returncode == 0, f"{' '.join(cmd)} failed:\n{p.stdout}\n{p.stderr}"
        return p.stdout

    def logs(self, service: str) -> str:
        return self.compose("logs", "--no-color", "--no-log-prefix", service)

    def container(self, service: str, index: int = 1) -> str:
        """The id of the service's ``index``-th container (running or not)."""
        labels = {
            "com.docker.compose.project": self.env["COMPOSE_PROJECT_NAME"],
            "com.docker.compose.service": service,
            "com.docker.compose.container-number": str(index),
        }
        filters = [f"--filter=label={k}={v}" for k, v in labels.items()]
        p = subprocess.run(
            ["docker", "ps", "-aq", *filters], capture_output=True, text=True, check=True
        )
        ids = p.stdout.split()
        assert len(ids) == 1, f"{service} {index}: containers {ids}"
        return ids[0]

    def inspect(self, container: str, field: str) -> str:
        p = subprocess.run(
            ["docker", "inspect", "-f", "{{" + field + "}}", container],
            capture_output=True,
            text=True,
            check=True,
        )
        return p.stdout.strip()

    def query(self, expr: str) -> list[dict[str, Any]]:
        """An instant PromQL query: its result vector ([] while Prometheus is not up)."""
        url = f"{self.prometheus}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
        try:
            with urllib.request.urlopen(url, timeout=10) as r:
                body = json.load(r)
        except OSError:
            return []
        assert body["status"] == "success", f"{expr}: {body}"
        return body["data"]["result"]

    def value(self, expr: str) -> float | None:
        result = self.query(expr)
        return float(result[0]["value"][1]) if result else None

    def by_label(self, expr: str, *labels: str) -> dict[Any, float]:
        out = {}
        for r in self.query(expr):
            key = tuple(r["metric"].get(k, "") for k in labels)
            out[key[0] if len(key) == 1 else key] = float(r["value"][1])
        return out

    def fresh(self, expr: str, since: float, of: str = "learner_iteration") -> str:
        """``expr`` while the newest sample of ``of`` was scraped after ``since`` (unix s):
        never a value Prometheus kept from before a restart."""
        return f"({expr}) and on () (max(timestamp({of})) > {since:.3f})"

    def iteration(self, since: float = 0.0) -> float | None:
        return self.value(self.fresh("max(learner_iteration)", since))


def _docker_ready() -> None:
    for tool in ("docker", "debootstrap", "chromium"):
        if shutil.which(tool) is None:
            pytest.fail(f"{tool} is not installed: run the compose test with scripts/test-compose")
    if subprocess.run(["docker", "info"], capture_output=True).returncode != 0:
        pytest.fail("no Docker engine answers: run the compose test with scripts/test-compose")
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode != 0:
        pytest.fail("Docker Compose v2 is missing: run the compose test with scripts/test-compose")


def _build_images() -> None:
    """Step 1: the Debian base image (once per machine), the wheelhouse, the images."""
    have_base = subprocess.run(["docker", "image", "inspect", BASE_IMAGE], capture_output=True)
    if have_base.returncode != 0:
        subprocess.run(
            [str(ROOT / "deploy/images/build-debian-base"), BASE_IMAGE], check=True, timeout=1200
        )
    subprocess.run([str(ROOT / "deploy/images/build-wheelhouse")], check=True, timeout=1200)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    _docker_ready()
    tmp = tmp_path_factory.mktemp("compose")
    make_credentials(tmp / "credentials", actors=[f"actor-{i}" for i in range(ACTORS)])
    prometheus_port = _free_port()
    env = {
        **os.environ,
        "COMPOSE_PROJECT_NAME": f"cts-moe-test-{os.getpid()}",
        "CTS_IMAGE": "cts-moe:test",
        "CTS_CONFIG": CONFIG,
        "CTS_CREDENTIALS_DIR": str(tmp / "credentials"),
        "CTS_ROUTER_PORT": str(_free_port()),
        "CTS_PROMETHEUS_PORT": str(prometheus_port),
        "GRAFANA_ADMIN_PASSWORD": secrets.token_hex(16),
    }
    artifacts = Path(os.environ.get("CTS_COMPOSE_ARTIFACTS", tmp / "artifacts"))
    artifacts.mkdir(parents=True, exist_ok=True)
    cores = tmp / "cores.yaml"
    cores.write_text(compose_override(PLAN))
    c = Cluster(env, prometheus_port, artifacts, cores)
    _build_images()
    c.compose("build", timeout=1800)
    try:
        c.compose("up", "-d", "--scale", f"actor={ACTORS}", *SERVICES)
        yield c
    finally:
        for service in ("learner", "curriculum", "actor"):
            try:
                tail = c.logs(service).splitlines()[-40:]
                print(f"--- {service} (last lines)\n" + "\n".join(tail))
            except AssertionError as e:
                print(e)
        c.compose("down", "-v", "--remove-orphans", timeout=300)


def test_compose_up_trains_on_two_actors(cluster: Cluster) -> None:
    """Step 2: iterations appear, both actors are scraped and both feed the learner."""
    wait_until(lambda: (cluster.iteration() or 0) >= 5, 420, "the learner reaching iteration 5")
    wait_until(
        lambda: cluster.value('count(up{job="actor"} == 1)') == ACTORS,
        120,
        f"{ACTORS} actors scraped by Prometheus",
    )
    wait_until(
        lambda: cluster.value("count(rate(learner_actor_env_steps_total[1m]) > 0)") == ACTORS,
        120,
        f"{ACTORS} actors sending chunks to the learner",
    )


def test_the_services_run_unprivileged_each_actor_on_an_identity_of_its_own(
    cluster: Cluster,
) -> None:
    """Step 2: every project container's process runs as uid 10001, not root, and the two
    actors took the two identities (their actor ids are the identities' names)."""
    for service, index in [
        ("router", 1),
        ("learner", 1),
        ("curriculum", 1),
        *(("actor", i) for i in range(1, ACTORS + 1)),
    ]:
        pid = int(cluster.inspect(cluster.container(service, index), ".State.Pid"))
        status = Path(f"/proc/{pid}/status").read_text()  # the engine runs on this machine
        uids = next(ln.split()[1:] for ln in status.splitlines() if ln.startswith("Uid:"))
        assert set(uids) == {"10001"}, (service, index, uids)
    want = [f"actor-{i}" for i in range(ACTORS)]
    wait_until(
        lambda: (
            sorted(cluster.by_label("rate(learner_actor_env_steps_total[1m]) > 0", "actor")) == want
        ),
        300,
        f"chunks from the actors {want}",
    )


def test_the_core_plan_reaches_the_containers(cluster: Cluster) -> None:
    """Step 2: the learner and every actor run with the plan's torch threads and cores."""
    for service, index, threads, cpus in [
        ("learner", 1, PLAN.learner_threads, PLAN.learner_cpus),
        *(("actor", i, PLAN.actor_threads, PLAN.actor_cpus) for i in range(1, ACTORS + 1)),
    ]:
        container = cluster.container(service, index)
        env = cluster.inspect(container, "json .Config.Env")
        assert f"CTS_THREADS={threads}" in json.loads(env), (service, index, env)
        pinned = cluster.inspect(container, ".HostConfig.CpusetCpus")
        assert pinned == ("" if cpus is None else cpuset(cpus)), (service, index, pinned)


def test_prometheus_answers_the_curriculum_level_of_all_six_terrains(cluster: Cluster) -> None:
    """Step 3: the curriculum level of every training terrain, from Debian's Prometheus."""
    levels = cluster.by_label("curriculum_level_mean", "terrain")
    assert set(levels) == set(TRAIN_TASKS), levels
    assert all(0.0 <= v <= 5.0 for v in levels.values()), levels
    slots = cluster.by_label("sum by (terrain) (curriculum_slots)", "terrain")
    assert set(slots) == set(TRAIN_TASKS)
    assert sum(slots.values()) == ACTORS * cluster.cfg.env.num_envs, slots


def _dashboard_queries(run: str) -> dict[str, str]:
    """Every Grafana panel query, its ``$run`` set to ``run``: {"panel title [ref]": expr}."""
    dash = json.loads(DASHBOARD.read_text())
    out = {}
    for panel in dash["panels"]:
        for t in panel.get("targets", []):
            out[f"{panel['title']} [{t.get('refId', '')}]"] = t["expr"].replace("$run", run)
    return out


# Panels that can only show data once something has happened: {title: (what, PromQL that
# returns data once it has)}. Such a panel with no data passes only while that is so.
NEEDS = {
    "Successes with a hip or thigh contact (share of successes)": (
        "a successful episode in the last 5 min",
        'sum(rate(actor_episodes_total{run="RUN", outcome="success"}[5m])) > 0',
    ),
}


def test_every_dashboard_expression_returns_data(cluster: Cluster) -> None:
    """Step 3: each panel's PromQL returns finite data for this run (no panel reads "No
    data" or NaN), but for those in NEEDS while what they need has not happened; and the
    ``$run`` variable's query lists the run."""
    run = cluster.cfg.name
    queries = _dashboard_queries(run)
    bad: dict[str, str] = {}
    waiting: dict[str, str] = {}

    def check(name: str, expr: str) -> str | None:
        result = cluster.query(expr)
        if not result:
            title = name.rsplit(" [", 1)[0]
            if title in NEEDS and not cluster.query(NEEDS[title][1].replace("RUN", run)):
                waiting[title] = NEEDS[title][0]
                return None
            return "no data"
        values = [float(r["value"][1]) for r in result]
        return None if all(math.isfinite(v) for v in values) else f"not finite: {values}"

    end = time.monotonic() + 180
    while True:
        waiting.clear()
        bad = {n: why for n, e in queries.items() if (why := check(n, e))}
        if not bad or time.monotonic() > end:
            break
        time.sleep(5)
    assert not bad, "; ".join(f"{n}: {why} ({queries[n]})" for n, why in bad.items())
    for title, what in waiting.items():
        print(f"no data, as it should be before {what}: {title}")
    url = f"{cluster.prometheus}/api/v1/label/run/values?match[]=curriculum_level_mean"
    with urllib.request.urlopen(url, timeout=10) as r:
        assert run in json.load(r)["data"]


def _chromium(*args: str) -> str:
    profile = Path(os.environ.get("TMPDIR", "/tmp")) / f"cts-chromium-{secrets.token_hex(4)}"
    try:
        p = subprocess.run(
            ["chromium", *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


def _assert_not_blank(png: Path) -> None:
    from PIL import Image

    with Image.open(png) as im:
        assert im.size[0] >= 800 and im.size[1] >= 600, im.size
        colours = im.convert("RGB").getcolors(maxcolors=1 << 16)
        assert colours is None or len(colours) > 20, f"{png} is nearly blank"


def test_console_page_shows_all_six_terrains_with_data(cluster: Cluster) -> None:
    """The console page "curriculum per terrain", and the Grafana-free graph page, rendered
    by headless Chromium: all six terrains with a level and a success rate, and a screenshot
    of each (kept in CTS_COMPOSE_ARTIFACTS when that is set)."""
    page = f"{cluster.prometheus}/consoles/curriculum.html?run={cluster.cfg.name}"
    rows: dict[str, str] = {}

    def six_with_data() -> bool:
        rows.clear()
        rows.update(
            re.findall(
                r'<tr class="terrain" data-terrain="(\w+)">(.*?)</tr>',
                _chromium("--dump-dom", page),
                re.S,
            )
        )
        return set(rows) == set(TRAIN_TASKS) and all(
            len(re.findall(r'<td class="num">\s*[0-9.]+\s*</td>', row)) == 4
            for row in rows.values()
        )

    end = time.monotonic() + 180
    while not six_with_data() and time.monotonic() < end:
        time.sleep(5)
    assert set(rows) == set(TRAIN_TASKS), rows
    for terrain, row in rows.items():
        cells = re.findall(r'<td class="num">\s*([0-9.]+)\s*</td>', row)
        assert len(cells) == 4, f"{terrain}: {row}"  # slots, level, success rate, episodes
        slots, level, success, _ = (float(v) for v in cells)
        assert slots > 0 and 0.0 <= level <= 5.0 and 0.0 <= success <= 1.0, (terrain, cells)
    console_png = cluster.artifacts / "console_curriculum.png"
    _chromium("--window-size=1100,1000", f"--screenshot={console_png}", page)
    _assert_not_blank(console_png)

    graph = f"{cluster.prometheus}/graph?" + urllib.parse.urlencode(
        {
            "g0.expr": f'curriculum_level_mean{{run="{cluster.cfg.name}"}}',
            "g0.tab": "0",
            "g0.range_input": "15m",
        }
    )
    graph_dom = _chromium("--virtual-time-budget=15000", "--dump-dom", graph)
    for terrain in TRAIN_TASKS:
        assert f'terrain="{terrain}"' in graph_dom, f"graph page: no series for {terrain}"
    graph_png = cluster.artifacts / "prometheus_graph.png"
    _chromium(
        "--window-size=1200,900", "--virtual-time-budget=15000", f"--screenshot={graph_png}", graph
    )
    _assert_not_blank(graph_png)


def test_a_killed_actor_and_a_crashed_learner_are_recovered(cluster: Cluster) -> None:
    """Step 4. ``docker kill`` an actor: its slots go back to the pool and the learner goes
    on with the other; started again, it takes slots again. Then the learner's process dies
    (SIGKILL from the host: a crash, which the restart policy is for; a container that
    ``docker kill`` stops counts as stopped by hand and is left alone): the container
    restarts on its own, the learner resumes from its last checkpoint and trains on."""
    per_actor = cluster.cfg.env.num_envs
    actor = cluster.container("actor", 1)
    subprocess.run(["docker", "kill", actor], check=True, capture_output=True)
    wait_until(
        lambda: cluster.value("curriculum_slots_leased") == (ACTORS - 1) * per_actor,
        120,
        "the killed actor's slots back in the pool",
    )
    before = cluster.iteration() or 0
    wait_until(
        lambda: (cluster.iteration() or 0) >= before + 3, 180, "training on the remaining actor"
    )
    cluster.compose("start", "actor")
    wait_until(
        lambda: cluster.value("curriculum_slots_leased") == ACTORS * per_actor,
        240,
        "the actor started again holding slots",
    )

    save = cluster.cfg.trainer.save_interval
    wait_until(
        lambda: (cluster.iteration() or 0) > save + 2, 600, f"a checkpoint (iteration > {save})"
    )
    learner = cluster.container("learner")
    pid = int(cluster.inspect(learner, ".State.Pid"))
    # the engine runs here, so the container's process is one of this machine's
    assert b"services.learner" in Path(f"/proc/{pid}/cmdline").read_bytes(), pid
    os.kill(pid, signal.SIGKILL)
    wait_until(
        lambda: int(cluster.inspect(learner, ".RestartCount")) >= 1,
        120,
        "the learner's container restarted by its policy",
    )
    resumed = wait_until(
        lambda: re.findall(
            r"resumed from \S+model_(\d+)\.pt at iteration (\d+)", cluster.logs("learner")
        ),
        180,
        "the learner resuming from its checkpoint",
    )
    ckpt, at = (int(v) for v in resumed[-1])
    # the newest checkpoint before the crash: the last multiple of save_interval the dead
    # learner reached (or the one before it, if it died while writing that one)
    logs = cluster.logs("learner")
    before_crash = logs[: logs.rindex("resumed from")]
    reached = max(int(n) for n in re.findall(r" it (\d+) \|", before_crash))
    newest = reached // save * save
    assert ckpt == at and at >= save and at in (newest, newest - save), (resumed, reached)
    restarted = time.time()
    wait_until(
        lambda: (cluster.iteration(since=restarted) or 0) >= at + 3,
        300,
        "the restarted learner training past its checkpoint",
    )


def test_down_and_up_continue_at_the_same_iteration_and_levels(cluster: Cluster) -> None:
    """Step 5: with the actors stopped (nothing changes), ``down`` then ``up`` (the volumes
    kept): the learner comes back at the iteration it stopped at and the curriculum with the
    same levels, read only from samples scraped after the restart; then it trains on."""
    cluster.compose("stop", "actor")
    slots_q = "sum by (terrain, level) (curriculum_slots)"

    def still() -> tuple[float, dict, dict] | None:
        a = (cluster.iteration(), cluster.by_label(slots_q, "terrain", "level"))
        time.sleep(12)  # two scrapes
        b = (cluster.iteration(), cluster.by_label(slots_q, "terrain", "level"))
        levels = cluster.by_label("curriculum_level_mean", "terrain")
        return (b[0], b[1], levels) if a == b and b[0] and b[1] else None

    iteration, slots, levels = wait_until(still, 120, "the cluster holding still", every=0)
    cluster.compose("down", timeout=300)
    assert not cluster.query("up"), "Prometheus still answers after down"
    up_at = time.time()
    cluster.compose("up", "-d", "router", "learner", "curriculum", "prometheus")
    again = wait_until(lambda: cluster.iteration(since=up_at), 300, "the learner scraped after up")
    assert again == iteration
    assert re.search(rf"resumed from \S+ at iteration {iteration:.0f}\b", cluster.logs("learner"))
    fresh_slots = cluster.fresh(slots_q, up_at, of="curriculum_slots_free")
    wait_until(lambda: cluster.query(fresh_slots), 120, "the curriculum scraped after up")
    assert cluster.by_label(fresh_slots, "terrain", "level") == slots
    said = r"restored slots per level \(0/1/\.\.\.\): (.*)"
    restored = re.findall(said, cluster.logs("curriculum"))
    for terrain in TRAIN_TASKS:  # the levels the service says it restored are the ones shown
        counts = "/".join(f"{slots.get((terrain, str(lv)), 0):.0f}" for lv in range(NUM_LEVELS))
        assert f"{terrain} {counts}" in restored[-1], (terrain, restored)
    fresh_levels = cluster.fresh("curriculum_level_mean", up_at, of="curriculum_slots_free")
    assert cluster.by_label(fresh_levels, "terrain") == pytest.approx(levels)
    cluster.compose("up", "-d", "--scale", f"actor={ACTORS}", *SERVICES)
    wait_until(
        lambda: (cluster.iteration(since=up_at) or 0) >= iteration + 3,
        420,
        "training going on after up",
    )
