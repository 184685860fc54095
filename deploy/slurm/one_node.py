"""A one-node Slurm cluster in a folder, to try the Slurm job on one machine (and for the
Slurm test and benchmark): this machine as controller and compute node, on loopback.

    python deploy/slurm/one_node.py DIR [--cpus 8]     # starts it; Ctrl-C stops it
    SLURM_CONF=DIR/slurm.conf sbatch --ntasks=3 deploy/slurm/train.sbatch

The node's address is 127.0.0.2 (the controller's 127.0.0.1), so that what a job finds
from its allocation cannot be mistaken for a default. Needs Debian's ``slurm-wlm`` and
``munge`` (``slurmctld``, ``slurmd``, ``munged``,
``mungekey``), run as root. Everything is the folder's own: a munge key and socket, the
controller's state, the logs, ports picked free. The plugins need no cgroups
(``proctrack/linuxproc``, ``task/none``, ``jobacct_gather/none``), and the node declares
``--cpus`` CPUs whatever the machine has (``SlurmdParameters=config_overrides``). A
requeued job waits ``cred_expire`` + 1 s before it starts again: 11 s here, against
Slurm's default of 121 s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

TOOLS = ("munged", "mungekey", "slurmctld", "slurmd", "sinfo")
SLURM_CONF = """\
ClusterName=cts
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket={folder}/munge/munge.socket,cred_expire=10
CredType=cred/munge
StateSaveLocation={folder}/state
SlurmdSpoolDir={folder}/spool
SlurmctldPidFile={folder}/slurmctld.pid
SlurmdPidFile={folder}/slurmd.pid
SlurmctldLogFile={folder}/slurmctld.log
SlurmdLogFile={folder}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SlurmdParameters=config_overrides
ReturnToService=2
MpiDefault=none
MailProg=/bin/true
KillWait=30
MinJobAge=300
NodeName={host} NodeAddr=127.0.0.2 CPUs={cpus} State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
"""


class SlurmStartError(RuntimeError):
    """A Slurm daemon did not start; the message holds its log's tail."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tail(path: Path, lines: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


class OneNodeSlurm:
    """``start()`` writes the folder's config and starts munged, slurmctld and slurmd;
    ``env`` is the environment Slurm's commands need; ``stop()`` cancels every job and
    stops the daemons."""

    def __init__(self, folder: str | Path, cpus: int = 8) -> None:
        self.folder = Path(folder).resolve()
        self.cpus = cpus
        self.host = socket.gethostname().split(".")[0]
        self.conf = self.folder / "slurm.conf"
        self.env = dict(os.environ, SLURM_CONF=str(self.conf))
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, timeout_s: float = 60.0) -> OneNodeSlurm:
        missing = [t for t in TOOLS if shutil.which(t) is None]
        if missing:
            raise SlurmStartError(
                f"not installed: {', '.join(missing)} (Debian: apt-get install slurm-wlm munge)"
            )
        munge = self.folder / "munge"
        for d in (munge, self.folder / "state", self.folder / "spool"):
            d.mkdir(parents=True, exist_ok=True)
        os.chmod(munge, 0o755)  # munged wants its socket's folder open to all; the key is 0600
        key = munge / "munge.key"
        if not key.exists():
            subprocess.run(["mungekey", "--create", f"--keyfile={key}"], check=True,
                           capture_output=True)  # fmt: skip
        self._spawn("munged", [
            "munged", "--foreground", "--force", f"--socket={munge}/munge.socket",
            f"--key-file={key}", f"--pid-file={munge}/munged.pid",
            f"--log-file={munge}/munged.log", f"--seed-file={munge}/munged.seed",
        ])  # fmt: skip
        self._wait(lambda: (munge / "munge.socket").exists(), "munged", munge / "munged.log",
                   timeout_s)  # fmt: skip
        self.conf.write_text(SLURM_CONF.format(
            host=self.host, folder=self.folder, cpus=self.cpus, ctld_port=_free_port(),
            slurmd_port=_free_port(),
        ))  # fmt: skip
        self._spawn("slurmctld", ["slurmctld", "-D", "-i", "-f", str(self.conf)])
        self._spawn("slurmd", ["slurmd", "-D", "-f", str(self.conf)])
        self._wait(self._node_ready, "slurmctld and slurmd", self.folder / "slurmctld.log",
                   timeout_s)  # fmt: skip
        return self

    def _spawn(self, name: str, cmd: list[str]) -> None:
        with open(self.folder / f"{name}.out", "ab") as out:
            self.procs[name] = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                                env=self.env, start_new_session=True)  # fmt: skip

    def _wait(self, ready: Callable[[], bool], what: str, log: Path, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while not ready():
            dead = [n for n, p in self.procs.items() if p.poll() is not None]
            if dead or time.monotonic() > end:
                why = f"{', '.join(dead)} exited" if dead else f"not ready after {timeout_s:.0f} s"
                self.stop()
                outs = "".join(f"\n--- {n}.out\n{_tail(self.folder / f'{n}.out')}"
                               for n in self.procs)  # fmt: skip
                raise SlurmStartError(f"{what}: {why}; {log.name}:\n{_tail(log)}{outs}")
            time.sleep(0.5)

    def _node_ready(self) -> bool:
        p = subprocess.run(["sinfo", "-h", "-o", "%t"], env=self.env, capture_output=True,
                           text=True)  # fmt: skip
        return p.returncode == 0 and p.stdout.strip() in ("idle", "mix", "alloc")

    def run(self, *cmd: str, check: bool = True) -> subprocess.CompletedProcess:
        """A Slurm command against this cluster."""
        p = subprocess.run(list(cmd), env=self.env, capture_output=True, text=True, timeout=60)
        if check and p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()}")
        return p

    def stop(self) -> None:
        if "slurmctld" in self.procs and self.procs["slurmctld"].poll() is None:
            subprocess.run(["scancel", "--full", "--user", "root"], env=self.env,
                           capture_output=True, timeout=60)  # fmt: skip
            end = time.monotonic() + 60
            while time.monotonic() < end:
                q = subprocess.run(["squeue", "-h"], env=self.env, capture_output=True,
                                   text=True, timeout=60)  # fmt: skip
                if q.returncode != 0 or not q.stdout.strip():
                    break
                time.sleep(1)
        for name in ("slurmd", "slurmctld", "munged"):
            p = self.procs.get(name)
            if p is None or p.poll() is not None:
                continue
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--cpus", type=int, default=8, help="CPUs the node declares")
    args = parser.parse_args()
    slurm = OneNodeSlurm(args.folder, args.cpus).start()
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})  # for sigwait
    print(f"one-node Slurm cluster up; use it with: export SLURM_CONF={slurm.conf}", flush=True)
    try:
        signal.sigwait({signal.SIGINT, signal.SIGTERM})
    finally:
        slurm.stop()


if __name__ == "__main__":
    main()
