"""Command-line plumbing shared by the services: endpoints and credentials from flags or
the environment."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from common.credentials import Credentials, CredentialsError


def env_default(name: str, fallback: str | None = None) -> str | None:
    """The value of environment variable ``CTS_<NAME>``, else ``fallback`` (the flags
    below treat an empty value as unset)."""
    return os.environ.get(f"CTS_{name.upper()}", fallback)


def port_number(text: str) -> int:
    """An argparse type: a TCP port, 0 to 65535 (0: none)."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port {port} outside 0..65535")
    return port


def add_run_flags(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` (env CTS_CONFIG) and ``--run-dir DIR`` (env CTS_RUN_DIR)."""
    parser.add_argument(
        "--config",
        type=Path,
        default=env_default("config") or None,
        help="YAML overrides (env CTS_CONFIG; default: the paper's run)",
    )
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=env_default("run_dir") or None,
        help="the run folder (env CTS_RUN_DIR; default <trainer.log_dir>/<name>)",
    )


def add_metrics_port_flag(parser: argparse.ArgumentParser, default: str) -> None:
    """``--metrics-port N`` (env CTS_METRICS_PORT; 0: no endpoint); ``default`` says what
    applies without either."""
    parser.add_argument(
        "--metrics-port",
        type=port_number,
        default=env_default("metrics_port") or None,
        help=f"Prometheus port (env CTS_METRICS_PORT; 0: none; default {default})",
    )


def add_threads_flag(parser: argparse.ArgumentParser, what: str, default: str) -> None:
    """``--threads N`` (env CTS_THREADS): torch threads for ``what``."""
    parser.add_argument(
        "--threads",
        type=int,
        default=env_default("threads") or "0",
        help=f"torch threads for {what} (env CTS_THREADS; default {default})",
    )


def add_router_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--router",
        default=env_default("router"),
        help="Zenoh router endpoint (env CTS_ROUTER; default: the config's cluster.router, "
        "tls/127.0.0.1:7447, or tcp/127.0.0.1:7447 with --insecure)",
    )


def add_security_flags(parser: argparse.ArgumentParser) -> None:
    """``--credentials DIR`` (env CTS_CREDENTIALS) and ``--insecure`` (env CTS_INSECURE=1)."""
    parser.add_argument(
        "--credentials",
        default=env_default("credentials"),
        help="folder with ca.pem and this role's certificate and key (env CTS_CREDENTIALS; "
        "make one with: python -m common.credentials DIR)",
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        default=env_default("insecure", "") == "1",
        help="no TLS and no authentication: anyone who can reach the router can take the "
        "run over (env CTS_INSECURE=1)",
    )


def credentials_from_args(
    parser: argparse.ArgumentParser, args: argparse.Namespace, role: str
) -> Credentials | None:
    """The role's credentials, or None with ``--insecure`` (which wins over credentials
    named too, with a warning); exits with a clear error when neither is given or the
    folder lacks the role's files."""
    if args.insecure:
        if args.credentials:
            logging.getLogger("cli").warning("--insecure: ignoring the credentials %s",
                                             args.credentials)  # fmt: skip
        return None
    if not args.credentials:
        parser.error(
            "no credentials: pass --credentials DIR (env CTS_CREDENTIALS; make them with "
            "python -m common.credentials DIR), or --insecure to run without TLS and "
            "authentication"
        )
    try:
        return Credentials.load(args.credentials, role)
    except CredentialsError as err:
        parser.error(str(err))


def default_router(creds: Credentials | None, configured: str) -> str:
    """The config's ``cluster.router`` with the scheme that fits: tls/ with credentials,
    tcp/ without."""
    scheme, _, address = configured.partition("/")
    if scheme in ("tls", "tcp"):
        return f"{'tls' if creds else 'tcp'}/{address}"
    return configured


def setup_logging(name: str) -> None:
    logging.basicConfig(
        level=os.environ.get("CTS_LOG_LEVEL", "INFO"),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )
