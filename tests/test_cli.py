"""The flags every service shares (``common/cli.py``): flags over the environment, an empty
variable as unset, bad values named."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from common.cli import add_metrics_port_flag, add_run_flags, add_threads_flag


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_run_flags(p)
    add_metrics_port_flag(p, "the config's")
    add_threads_flag(p, "the update", "the config's")
    return p


def test_the_environment_fills_what_the_flags_leave_and_empty_means_unset(monkeypatch) -> None:
    for name in ("CONFIG", "RUN_DIR", "METRICS_PORT", "THREADS"):
        monkeypatch.setenv(f"CTS_{name}", "")
    args = _parser().parse_args([])
    assert (args.config, args.run_dir, args.metrics_port, args.threads) == (None, None, None, 0)
    monkeypatch.setenv("CTS_CONFIG", "a.yaml")
    monkeypatch.setenv("CTS_METRICS_PORT", "9200")
    monkeypatch.setenv("CTS_THREADS", "3")
    args = _parser().parse_args([])
    assert (args.config, args.metrics_port, args.threads) == (Path("a.yaml"), 9200, 3)
    args = _parser().parse_args(["--config", "b.yaml", "--metrics-port", "0"])
    assert (args.config, args.metrics_port) == (Path("b.yaml"), 0)  # flags win


@pytest.mark.parametrize(("name", "value"), [("METRICS_PORT", "70000"), ("THREADS", "x")])
def test_a_bad_value_from_the_environment_is_an_error_naming_the_flag(
    monkeypatch, capsys, name: str, value: str
) -> None:
    monkeypatch.setenv(f"CTS_{name}", value)
    with pytest.raises(SystemExit):
        _parser().parse_args([])
    assert f"--{name.lower().replace('_', '-')}" in capsys.readouterr().err
