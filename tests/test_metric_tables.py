"""Each service's metrics are its table's: what its registry holds is exactly what the table
declares (with the drop counter), so the dashboard's check against the tables is a check
against what a scrape returns."""

from __future__ import annotations

import pytest

from common.metrics import COUNTER, MetricSpec, register
from common.service import Service
from services.cluster.dashboard import METRIC_TABLES


def _registered(svc: Service) -> set[str]:
    return {m.name for m in svc.registry.collect()}


def test_the_learner_registers_its_table() -> None:
    from services.learner.service import LearnerMetrics

    svc = Service("learner", "r", "tcp/127.0.0.1:1")
    LearnerMetrics(svc, max_lag=4)
    assert _registered(svc) == {m.name for m in METRIC_TABLES["learner"]}


def test_the_actor_registers_its_table() -> None:
    from services.actor.service import ActorMetrics

    svc = Service("actor", "r", "tcp/127.0.0.1:1")
    ActorMetrics(svc, "r", "a-1")
    assert _registered(svc) == {m.name for m in METRIC_TABLES["actor"]}


def test_the_curriculum_service_registers_its_table(tmp_path) -> None:
    """Its state's figures come from a collector at scrape time, by the same table."""
    from cts.config import make_config
    from services.curriculum.service import CurriculumService

    svc = CurriculumService(make_config({"name": "r"}), tmp_path, "tcp/127.0.0.1:1", 0)
    svc.state.lease("a-1", 4)
    assert _registered(svc) == {m.name for m in METRIC_TABLES["curriculum"]}
    assert svc.registry.get_sample_value("curriculum_slots_leased", {"run": "r"}) == 4


def test_a_spec_names_its_series_by_kind() -> None:
    assert MetricSpec("x_seconds", COUNTER, "x").series == ("x_seconds_total",)
    assert MetricSpec("x_lag", "histogram", "x").series == (
        "x_lag_bucket",
        "x_lag_sum",
        "x_lag_count",
    )
    with pytest.raises(ValueError, match="kind 'summary'"):
        MetricSpec("x", "summary", "x")
    svc = Service("learner", "r", "tcp/127.0.0.1:1")
    m = register(svc.registry, [MetricSpec("learner_x", COUNTER, "x", ("actor",))])
    m["learner_x"].labels("r", "a").inc(2)
    assert svc.registry.get_sample_value("learner_x_total", {"run": "r", "actor": "a"}) == 2
