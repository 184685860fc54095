"""The curriculum rule's statistics and the curriculum state (leases, outcomes, layout,
persistence), without any transport."""

from __future__ import annotations

import json
from collections import Counter
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from common.curriculum_rule import is_allowed, next_level
from common.messages import CurriculumStateMsg, Outcome, Outcomes
from common.tasks import NUM_LEVELS, STUDENT, TEACHER, TRAIN_TASKS
from cts.config import make_config
from cts.curriculum_state import CurriculumState, LeaseError, StateError, slot_layout

S = "0123456789abcdef"  # an actor session id

DRAWS = 20_000
TOL = 0.015


def _freq(level: int, success: bool, failure: bool, seed: int = 0) -> dict[int, float]:
    rng = np.random.default_rng(seed)
    c = Counter(next_level(level, success, failure, rng) for _ in range(DRAWS))
    return {lv: c[lv] / DRAWS for lv in range(NUM_LEVELS)}


# ---------------------------------------------------------------------- the rule
def test_success_advances_80_percent_else_uniform_easier() -> None:
    f = _freq(3, True, False)
    assert f[4] == pytest.approx(0.8, abs=TOL)
    assert f[0] + f[1] + f[2] == pytest.approx(0.2, abs=TOL)
    for lv in (0, 1, 2):
        assert f[lv] == pytest.approx(0.2 / 3, abs=TOL)
    assert f[3] == 0 and f[5] == 0


def test_failure_downgrades_90_percent_else_full_reset() -> None:
    f = _freq(3, False, True)
    assert f[2] == pytest.approx(0.9, abs=TOL)
    assert f[0] == pytest.approx(0.1, abs=TOL)
    assert f[1] == f[3] == f[4] == f[5] == 0


def test_caps_at_top_and_bottom() -> None:
    top = NUM_LEVELS - 1
    f = _freq(top, True, False)
    assert f[top] == pytest.approx(0.8, abs=TOL)  # "advance" stays at the top
    for lv in range(top):
        assert f[lv] == pytest.approx(0.2 / top, abs=TOL)
    assert _freq(0, True, False)[1] == pytest.approx(0.8, abs=TOL)
    assert _freq(0, True, False)[0] == pytest.approx(0.2, abs=TOL)  # "easier" at 0 is 0
    assert _freq(0, False, True)[0] == 1.0
    f = _freq(1, False, True)
    assert f[0] == 1.0  # down one or reset: both 0


def test_neither_keeps_the_level_and_draws_nothing() -> None:
    rng = np.random.default_rng(0)
    before = rng.bit_generator.state
    for lv in range(NUM_LEVELS):
        assert next_level(lv, False, False, rng) == lv
    assert rng.bit_generator.state == before


def test_rule_rejects_bad_input() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError):
        next_level(NUM_LEVELS, True, False, rng)
    with pytest.raises(ValueError):
        next_level(-1, True, False, rng)
    with pytest.raises(ValueError):
        next_level(2, True, True, rng)
    assert next_level(2, True, False, rng, num_levels=3) in (0, 1, 2)


# ---------------------------------------------------------------------- layout
@pytest.mark.parametrize("fraction", [0.0, 0.15, 1 / 6, 0.5, 0.37, 1.0])
@pytest.mark.parametrize("num_tasks", [1, 4, 6])
def test_layout_keeps_proportions_over_every_prefix(fraction: float, num_tasks: int) -> None:
    tasks = tuple(range(num_tasks))
    f = Fraction(fraction).limit_denominator(1_000_000)
    layout = [slot_layout(i, tasks, f) for i in range(600)]
    students = 0
    per_group: dict[int, Counter] = {TEACHER: Counter(), STUDENT: Counter()}
    for n, (task, group) in enumerate(layout, start=1):
        students += group == STUDENT
        assert students == int(n * f)  # exact: floor(n f) students in the first n slots
        per_group[group][task] += 1
        for c in per_group.values():  # each group covers the tasks within one of evenly
            counts = [c[t] for t in tasks]
            assert max(counts) - min(counts) <= 1


def test_layout_spreads_students_over_tasks() -> None:
    n = len(TRAIN_TASKS)  # one student in n: i % n would put them all on one task
    cfg = make_config({"student_fraction": 1 / n, "env": {"num_envs": 20 * n}})
    st = CurriculumState(cfg)
    slots = st.lease("a", 20 * n)
    student_tasks = Counter(s.task for s in slots if s.group == STUDENT)
    assert sorted(student_tasks) == list(range(n)) and sum(student_tasks.values()) == 20
    assert max(student_tasks.values()) - min(student_tasks.values()) <= 1


def test_config_tasks_and_initial_levels() -> None:
    cfg = make_config({"trainer": {"tasks": ["gap", "flat"], "max_initial_level": 2}, "seed": 3})
    st = CurriculumState(cfg)
    slots = st.lease("a", 50)
    assert {s.task for s in slots} == {TRAIN_TASKS.index("gap"), TRAIN_TASKS.index("flat")}
    assert {s.level for s in slots} == {0, 1, 2}
    again = CurriculumState(cfg).lease("b", 50)
    assert [s.level for s in again] == [s.level for s in slots]  # per-slot deterministic


# ---------------------------------------------------------------------- leases
def _state(**over) -> CurriculumState:
    return CurriculumState(make_config(over or None))


def test_lease_creates_then_reuses_free_slots_with_levels() -> None:
    st = _state()
    a = st.lease("a1", 8)
    assert [s.slot for s in a] == list(range(8))
    b = st.lease("b1", 4)
    assert [s.slot for s in b] == [8, 9, 10, 11]
    _run(st, "a1")  # slots that ran an episode: the free ones the figures count
    st.slots[3].level = 4
    assert st.release("a1") == list(range(8))
    assert st.summary().free_slots == 8 and st.summary().leased_slots == 4
    c = st.lease("c1", 10)  # free ones first, lowest ids, levels kept; then new ones
    assert [s.slot for s in c] == [*range(8), 12, 13]
    assert c[3].level == 4
    assert st.release("nobody") == []


def test_lease_is_idempotent() -> None:
    st = _state()
    first = st.lease("a1", 6)
    st.lease("b1", 3)
    assert st.lease("a1", 6) == first  # a restarted request: same slots, no new ones
    assert len(st.slots) == 9
    more = st.lease("a1", 8)  # asks for more: keeps its own, adds new ones
    assert [s.slot for s in more] == [*range(6), 9, 10]
    fewer = st.lease("a1", 2)  # asks for fewer: keeps the lowest ids, the rest go back
    assert [s.slot for s in fewer] == [0, 1]
    assert [s.slot for s in st.leased_to("a1")] == [0, 1]
    with pytest.raises(ValueError):
        st.lease("a1", 0)


def _run(st: CurriculumState, actor: str, success: bool = True) -> None:
    """One episode on each of ``actor``'s slots."""
    outs = [_outcome(s, success=success) for s in st.leased_to(actor)]
    assert st.apply(Outcomes(actor=actor, session=S, outcomes=outs)) == len(outs)


def test_lease_prefers_an_actors_former_slots() -> None:
    st = _state()
    st.lease("a1", 4)
    st.lease("a2", 4)
    _run(st, "a1")
    _run(st, "a2")
    st.release("a1")
    st.release("a2")
    assert [s.slot for s in st.lease("a2", 4)] == [4, 5, 6, 7]
    assert [s.slot for s in st.lease("a1", 4)] == [0, 1, 2, 3]


def test_leases_never_used_leave_the_pool_and_the_levels_as_they_were() -> None:
    st = _state()
    st.lease("a1", 8)
    _run(st, "a1")
    before = (len(st.slots), st.summary().mean_level, st.summary().level_counts)
    for i in range(20):  # a hostile or runaway actor: ids that lease and never run
        st.lease(f"x{i}", 64)
    assert len(st.slots) == 8 + 20 * 64  # counted while leased
    assert sum(map(sum, st.summary().level_counts.values())) == 8 + 20 * 64
    for i in range(20):
        st.release(f"x{i}")
    assert (len(st.slots), st.summary().mean_level, st.summary().level_counts) == before


def test_released_slots_beyond_the_layout_go_away_and_count_nowhere() -> None:
    st = _state(cluster={"pool_slots": 8})
    for actor in ("a1", "a2", "a3"):  # slots 0-7, 8-11, 12-15
        st.lease(actor, 8 if actor == "a1" else 4)
        _run(st, actor)
    assert st.summary().level_counts["flat"][1] > 0
    st.release("a2")  # 8-11: beyond the layout, under a3's: kept, afresh, not counted
    assert len(st.slots) == 16 and {st.slots[i].level for i in range(8, 12)} == {0}
    assert sum(map(sum, st.summary().level_counts.values())) == 12
    st.release("a3")  # now nothing above them: the pool is its layout again
    assert len(st.slots) == 8
    st.release("a1")  # within the layout: kept, with their levels
    assert len(st.slots) == 8 and sum(map(sum, st.summary().level_counts.values())) == 8
    assert [s.slot for s in st.lease("a1", 8)] == list(range(8))


def test_quotas_refuse_too_many_slots_or_actors() -> None:
    st = _state(cluster={"max_actors": 2})
    with pytest.raises(LeaseError, match="too_many_slots"):
        st.lease("a1", 65)  # an actor of the run runs env.num_envs = 64
    st.lease("a1", 64)
    st.lease("a2", 1)
    with pytest.raises(LeaseError, match="too_many_actors") as err:
        st.lease("a3", 1)
    assert err.value.reason == "too_many_actors"
    assert len(st.lease("a2", 4)) == 4  # a holder asks again: no new actor
    st.release("a1")
    assert len(st.lease("a3", 1)) == 1


def test_pool_limit() -> None:
    st = CurriculumState(make_config(), max_slots=10)
    st.lease("a", 8)
    with pytest.raises(LeaseError):
        st.lease("b", 3)
    assert len(st.slots) == 8 and st.leased_to("b") == []
    assert len(st.lease("b", 2)) == 2


# ---------------------------------------------------------------------- outcomes
def _outcome(s, success: bool = True, failure: bool = False, **over) -> Outcome:
    """An outcome of slot ``s`` at its level, with the level the rule would give after a
    success (one up) or a failure (one down) unless ``next_level`` is given."""
    fields = {"slot": s.slot, "episode": 0, "task": s.task, "level": s.level, "group": s.group}
    fields.update(over)
    lv = fields["level"]
    step = min(lv + 1, NUM_LEVELS - 1) if success else max(lv - 1, 0) if failure else lv
    fields.setdefault("next_level", step)
    return Outcome(success=success, failure=failure, length=100, **fields)


def test_is_allowed_accepts_exactly_what_the_rule_draws() -> None:
    rng = np.random.default_rng(3)
    for level in range(NUM_LEVELS):
        for success, failure in ((True, False), (False, True), (False, False)):
            drawn = {next_level(level, success, failure, rng) for _ in range(400)}
            allowed = {n for n in range(NUM_LEVELS) if is_allowed(level, n, success, failure)}
            assert drawn == allowed, (level, success, failure)
    assert not is_allowed(0, 0, True, True)
    assert not is_allowed(NUM_LEVELS, 0, False, True)
    assert not is_allowed(2, NUM_LEVELS, True, False)


def test_apply_records_the_actors_levels_and_counts() -> None:
    st = _state()
    slots = st.lease("a1", 12)
    assert st.apply(Outcomes(actor="a1", session=S, outcomes=[_outcome(s) for s in slots])) == 12
    assert all(s.level == 1 for s in st.slots)
    flat = TRAIN_TASKS.index("flat")
    n_flat = sum(s.task == flat for s in slots)
    assert st.counters[flat].episodes == n_flat and st.counters[flat].successes == n_flat
    summary = st.summary()
    assert sum(summary.episodes.values()) == 12
    assert summary.success_rate["flat"] == 1.0
    assert summary.mean_level["flat"] == 1.0
    assert sum(sum(c) for c in summary.level_counts.values()) == 12

    # a success may also send a slot to any easier level; neither keeps it
    s0 = st.slots[0]
    st.apply(Outcomes(actor="a1", session=S, outcomes=[_outcome(s0, next_level=0)]))
    assert s0.level == 0
    st.apply(Outcomes(actor="a1", session=S, outcomes=[_outcome(s0, success=False)]))
    assert s0.level == 0 and st.counters[s0.task].episodes == n_flat + 2
    assert st.resyncs == 0 and not st.ignored


def test_apply_takes_the_lease_holders_level_when_they_disagree() -> None:
    """A restarted service's state may be older than the actor's last outcomes."""
    st = _state()
    (s,) = st.lease("a1", 1)
    assert st.apply(Outcomes(actor="a1", session=S, outcomes=[_outcome(s, level=3)])) == 1
    assert st.slots[0].level == 4 and st.resyncs == 1 and not st.ignored


def test_apply_ignores_foreign_stale_and_impossible_outcomes() -> None:
    st = _state()
    a = st.lease("a1", 2)
    b = st.lease("b1", 2)
    bad = [
        _outcome(b[0]),  # leased to another actor
        _outcome(a[1], task=5),  # not its task
        _outcome(a[1], group=1 - a[1].group),  # not its group
        _outcome(a[0], slot=99),  # no such slot
        _outcome(a[0], success=True, failure=True, next_level=0),
        _outcome(a[0], next_level=3),  # a success moves one level up, not three
        _outcome(a[0], success=False, failure=False, next_level=1),  # neither keeps it
    ]
    assert st.apply(Outcomes(actor="a1", session=S, outcomes=bad)) == 0
    assert st.ignored == {
        "not_leased": 1,
        "stale_assignment": 2,
        "unknown_slot": 1,
        "contradictory": 1,
        "forbidden_level": 2,
    }
    assert st.counters == {}
    assert all(s.level == 0 for s in st.slots)
    st.release("a1")
    assert st.apply(Outcomes(actor="a1", session=S, outcomes=[_outcome(a[0])])) == 0
    assert st.ignored["not_leased"] == 2


# ---------------------------------------------------------------------- persistence
def test_save_load_round_trip(tmp_path: Path) -> None:
    cfg = make_config({"name": "rt"})
    st = CurriculumState(cfg)
    st.lease("a1", 7)
    st.lease("a2", 5)
    for _ in range(5):
        outs = [_outcome(s, success=bool(s.slot % 3)) for s in st.slots if s.actor == "a1"]
        st.apply(Outcomes(actor="a1", session=S, outcomes=outs))
    _run(st, "a2", success=False)
    st.release("a2")
    st.lease("a3", 2)
    path = tmp_path / "sub" / "state.json"
    st.save(path)
    assert not [p for p in path.parent.iterdir() if p.name != "state.json"]  # no temp left
    json.loads(path.read_text())  # plain JSON

    back = CurriculumState.load(path, cfg)
    assert [(s.slot, s.task, s.level, s.group, s.actor, s.last_actor) for s in back.slots] == [
        (s.slot, s.task, s.level, s.group, s.actor, s.last_actor) for s in st.slots
    ]
    assert back.counters == st.counters and back.ignored == st.ignored
    assert back.summary() == st.summary()
    assert back.unconfirmed == {"a1", "a3"}  # restored leases await confirmation
    assert back.lease("a1", 7) == st.lease("a1", 7)  # a re-requesting actor: same slots
    assert back.unconfirmed == {"a3"}
    assert back.release_unconfirmed() == {"a3": [7, 8]}
    assert back.unconfirmed == set() and back.leased_to("a3") == []
    assert [s.slot for s in back.lease("a2", 5)] == [7, 8, 9, 10, 11]  # its former slots

    # the wire message is the same model
    msg = CurriculumStateMsg.model_validate(st.to_dict())
    assert len(msg.slots) == 12


def test_load_rejects_bad_files(tmp_path: Path) -> None:
    cfg = make_config()
    p = tmp_path / "s.json"
    p.write_text("{not json")
    with pytest.raises(StateError):
        CurriculumState.load(p, cfg)
    good = _state()
    good.lease("a", 3)
    data = good.to_dict()
    for broken in (
        {**data, "format": 99},
        {**data, "slots": data["slots"][1:]},
        {**data, "counters": {"moon": {"episodes": 1, "successes": 0, "failures": 0}}},
        {**data, "slots": [{**data["slots"][0], "level": NUM_LEVELS}]},
        [1, 2],
    ):
        with pytest.raises(StateError):
            CurriculumState.from_dict(broken, cfg)


def test_confirm() -> None:
    st = _state()
    st.lease("a1", 2)
    back = CurriculumState.from_dict(st.to_dict(), make_config())
    assert back.confirm("a1") and not back.confirm("a1")
    assert back.release_unconfirmed() == {} and len(back.leased_to("a1")) == 2
