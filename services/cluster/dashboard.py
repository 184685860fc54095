"""The Grafana dashboard (``deploy/compose/grafana/dashboards/cts-moe.json``), generated from
one panel list.

``PANELS`` holds each panel's title, PromQL queries (``$run`` is the dashboard's run
selector) and display; ``python -m services.cluster.dashboard`` writes the JSON, and a test
keeps the file equal to it. Every metric a query names must be in one of the services'
metric tables (``METRIC_TABLES``; ``missing_metrics`` says what it reads), so a renamed or
removed metric fails the test rather than leave an empty panel. A new panel is one entry
here.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

from common.metrics import MetricSpec, drop_metric
from common.tasks import NUM_LEVELS
from services.actor.service import ACTOR_METRICS
from services.curriculum.service import CURRICULUM_METRICS
from services.learner.service import LEARNER_METRICS

DASHBOARD = Path(__file__).resolve().parents[2] / "deploy/compose/grafana/dashboards/cts-moe.json"
METRIC_TABLES: dict[str, tuple[MetricSpec, ...]] = {
    "actor": (*ACTOR_METRICS, drop_metric("actor")),
    "learner": (*LEARNER_METRICS, drop_metric("learner")),
    "curriculum": (*CURRICULUM_METRICS, drop_metric("curriculum")),
}
_DATASOURCE = {"type": "prometheus", "uid": "prometheus"}
_NAME = re.compile(r"\b((?:curriculum|learner|actor)_[a-z_]+)")
_NAME_PATTERN = re.compile(r'__name__\s*=~\s*"([^"]+)"')
_SELECTOR = re.compile(r"([A-Za-z_:][A-Za-z0-9_:]*)\s*\{")


@dataclass(frozen=True)
class Panel:
    """One panel: its queries as (PromQL, legend), its unit and value range; ``bars``: the
    last values as horizontal bars, else a time series."""

    title: str
    queries: tuple[tuple[str, str], ...]
    unit: str = "none"
    min: float | None = None
    max: float | None = None
    decimals: int | None = None
    bars: bool = False


RUN = 'run=~"$run"'


def _rate(selector: str) -> str:
    return f"sum by (terrain) (rate({selector}[5m]))"


def _ratio(part: str, whole: str) -> str:
    """Per terrain, the 5-minute rate of ``part`` over that of ``whole`` (no value where
    ``whole`` is 0)."""
    return f"{_rate(part)} / ({_rate(whole)} > 0)"


EPISODES = f"curriculum_episodes_total{{{RUN}}}"
SUCCESSES = f'curriculum_episodes_total{{{RUN}, outcome="success"}}'
FAILURES = f'curriculum_episodes_total{{{RUN}, outcome="failure"}}'
ACTOR_SUCCESSES = f'actor_episodes_total{{{RUN}, outcome="success"}}'
LEG_CONTACT_SUCCESSES = f'actor_leg_contact_episodes_total{{{RUN}, outcome="success"}}'
_FAULT_COUNTERS = "learner_bad_batches_total|learner_checkpoint_failures_total|" + (
    "curriculum_state_write_failures_total"
)
PANELS: tuple[Panel, ...] = (
    Panel(
        "Curriculum level per terrain (mean over its slots)",
        ((f"curriculum_level_mean{{{RUN}}} and on (run, terrain) "
          f"(sum by (run, terrain) (curriculum_slots{{{RUN}}}) > 0)", "{{terrain}}"),),
        min=0, max=NUM_LEVELS - 1, decimals=1,
    ),
    Panel(
        "Slots at each level, per terrain (now)",
        ((f"sum by (terrain, level) (curriculum_slots{{{RUN}}})", "{{terrain}} level {{level}}"),),
        min=0, decimals=0, bars=True,
    ),
    Panel("Success rate per terrain (episodes of the last 5 min)",
          ((_ratio(SUCCESSES, EPISODES), "{{terrain}}"),), "percentunit", 0, 1),
    Panel("Failure rate per terrain (episodes of the last 5 min)",
          ((_ratio(FAILURES, EPISODES), "{{terrain}}"),), "percentunit", 0, 1),
    Panel(
        "Throughput (env-steps/s, 1 min rate)",
        ((f"sum(rate(learner_env_steps_total{{{RUN}}}[1m]))", "into updates"),
         (f"sum(rate(actor_env_steps_total{{{RUN}}}[1m]))", "simulated by the actors")),
        "suffix: env-steps/s", 0,
    ),
    Panel(
        "Throughput per actor (env-steps/s sent, 1 min rate; remote actors too)",
        ((f"sum by (actor) (rate(learner_actor_env_steps_total{{{RUN}}}[1m]))", "{{actor}}"),),
        "suffix: env-steps/s", 0,
    ),
    Panel("Mean reward per env-step", ((f"learner_mean_reward{{{RUN}}}", "{{terrain}}"),),
          decimals=3),
    Panel("Episode return per terrain (summed reward, mean)",
          ((f"learner_episode_return{{{RUN}}}", "{{terrain}}"),)),
    Panel("Losses", ((f'learner_loss{{{RUN}, loss!="entropy"}}', "{{loss}}"),)),
    Panel("Policy entropy (nats)", ((f'learner_loss{{{RUN}, loss="entropy"}}', "entropy"),)),
    Panel("Value loss per task head", ((f"learner_task_value_loss{{{RUN}}}", "{{terrain}}"),)),
    Panel("Router entropy (nats)",
          ((f"learner_router_entropy{{{RUN}}}", "router entropy"),), min=0),
    Panel("Expert usage per terrain (mean router weight)",
          ((f"learner_expert_usage{{{RUN}}}", "{{terrain}} expert {{expert}}"),),
          "percentunit", 0, 1),
    Panel(
        "Policy lag of used chunks (versions, 90th percentile)",
        ((f"histogram_quantile(0.9, sum by (le) "
          f"(rate(learner_policy_lag_versions_bucket{{{RUN}}}[5m])))", "p90"),),
        min=0, decimals=1,
    ),
    Panel(
        "Episode ends per minute, by terrain and cause",
        ((f"sum by (terrain, cause) (rate(actor_episode_ends_total{{{RUN}}}[5m])) * 60",
          "{{terrain}} {{cause}}"),),
        min=0,
    ),
    Panel(
        "Successes with a hip or thigh contact (share of successes)",
        ((_ratio(LEG_CONTACT_SUCCESSES, ACTOR_SUCCESSES), "{{terrain}}"),),
        "percentunit", 0, 1,
    ),
    Panel(
        "Dropped messages / s (0: none)",
        ((f'sum by (channel, reason) (rate({{__name__=~".*_messages_dropped_total", {RUN}}}'
          "[1m])) or vector(0)", "{{channel}} {{reason}}"),),
        "suffix: msg/s", 0,
    ),
    Panel(
        "Undone batches and failed writes / s (0: none)",
        ((f'sum by (__name__) (rate({{__name__=~"{_FAULT_COUNTERS}", {RUN}}}[5m])) or vector(0)',
          "{{__name__}}"),),
        "suffix: /s", 0,
    ),
)  # fmt: skip


def _panel(i: int, p: Panel) -> dict:
    defaults: dict = {"unit": p.unit}
    defaults.update({k: v for k in ("min", "max", "decimals") if (v := getattr(p, k)) is not None})
    out: dict = {
        "type": "bargauge" if p.bars else "timeseries",
        "title": p.title,
        "datasource": _DATASOURCE,
        "gridPos": {"h": 8, "w": 12, "x": 12 * (i % 2), "y": 8 * (i // 2)},
    }
    if p.bars:
        out["options"] = {
            "displayMode": "basic",
            "orientation": "horizontal",
            "reduceOptions": {"calcs": ["lastNotNull"], "values": False},
        }
    out["fieldConfig"] = {"defaults": defaults, "overrides": []}
    out["targets"] = [
        {"refId": chr(ord("A") + k), "expr": expr, "legendFormat": legend}
        | ({"instant": True} if p.bars else {})
        for k, (expr, legend) in enumerate(p.queries)
    ]
    out["id"] = i + 1
    return out


def dashboard() -> dict:
    """The dashboard as Grafana provisions it: a run selector and ``PANELS``, two a row."""
    run = "label_values(curriculum_level_mean, run)"
    return {
        "uid": "cts-moe",
        "title": "CTS-MoE training",
        "schemaVersion": 39,
        "refresh": "10s",
        "time": {"from": "now-1h", "to": "now"},
        "templating": {
            "list": [
                {
                    "name": "run",
                    "label": "run",
                    "type": "query",
                    "datasource": _DATASOURCE,
                    "query": {"query": run, "refId": "run"},
                    "definition": run,
                    "includeAll": True,
                    "multi": True,
                    "allValue": ".*",
                    "current": {"text": "All", "value": "$__all"},
                    "refresh": 2,
                }
            ]
        },
        "panels": [_panel(i, p) for i, p in enumerate(PANELS)],
    }


def dashboard_json() -> str:
    return json.dumps(dashboard(), indent=2) + "\n"


def exported_series() -> set[str]:
    """Every sample name the services export (``MetricSpec.series`` of their tables)."""
    return {s for table in METRIC_TABLES.values() for spec in table for s in spec.series}


def _alternatives(pattern: str) -> list[str]:
    """The alternatives of a regex of names: ``(a|b)_total|c`` -> a_total, b_total, c."""
    group = re.search(r"\(([^()]*)\)", pattern)
    if group is None:
        return pattern.split("|")
    head, tail = pattern[: group.start()], pattern[group.end() :]
    return [n for alt in group.group(1).split("|") for n in _alternatives(head + alt + tail)]


def missing_metrics(text: str, promql: bool = True) -> set[str]:
    """What a query (or, with ``promql`` False, a page of HTML and templates) names that no
    service exports: the metric names it selects (in PromQL, every name before its label
    matchers; in both, every name with a service's prefix) and the alternatives of its
    ``__name__=~"..."`` patterns, and patterns that match no exported series. Label names
    are not checked."""
    exported = exported_series()
    patterns = _NAME_PATTERN.findall(text)
    rest = _NAME_PATTERN.sub("", text)
    names = set(_NAME.findall(rest)) | (set(_SELECTOR.findall(rest)) if promql else set())
    for pattern in patterns:
        names |= {n for n in _alternatives(pattern) if _NAME.fullmatch(n)}
    empty = {p for p in patterns if not any(re.fullmatch(p, s) for s in exported)}
    return (names - exported) | empty


if __name__ == "__main__":
    DASHBOARD.write_text(dashboard_json())
    print(f"wrote {DASHBOARD}")
