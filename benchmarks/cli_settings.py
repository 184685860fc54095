"""``--set PATH=VALUE`` of the benchmarks: one config field of a YAML config changed, so
that the arms of an A/B differ in that field only."""

from __future__ import annotations

import yaml


def with_setting(data: dict, path: str, value: object) -> dict:
    """``data`` with the dotted ``path`` set to ``value`` (nested dicts made as needed)."""
    node = data
    keys = path.split(".")
    for k in keys[:-1]:
        node = node.setdefault(k, {})
    node[keys[-1]] = value
    return data


def apply_settings(data: dict, items: list[str]) -> dict:
    """``data`` with each ``PATH=VALUE`` of ``items`` set (VALUE read as YAML); raises
    ``SystemExit`` naming an item without ``=``."""
    for item in items:
        path, sep, text = item.partition("=")
        if not sep or not path:
            raise SystemExit(f"--set needs PATH=VALUE, got {item!r}")
        with_setting(data, path, yaml.safe_load(text))
    return data
