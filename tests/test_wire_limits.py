"""Wire limits: bombs refused before anything of them is built, real messages of every kind at
their largest still decoded, and rollout chunks held to the value bounds of the env and the
config.

A refused bomb may allocate at most ``PEAK`` (1 MiB) while ``decode`` runs, measured with
``tracemalloc``: the structural check walks the message's headers and builds nothing, where
plain msgpack turns 4 MiB of empty lists into over 250 MiB of Python objects.
"""

from __future__ import annotations

import math
import tracemalloc
from collections.abc import Callable

import msgpack
import numpy as np
import pytest
from batches import SMALL_POLICY

from common.channels import (
    ASSIGN_REQUEST,
    ASSIGNMENTS,
    CHANNELS,
    CONFIG,
    CURRICULUM_STATE,
    CURRICULUM_SUMMARY,
    OUTCOMES,
    PROGRESS,
    ROLLOUT,
    WEIGHTS,
    WIRE_LIMITS,
    Channel,
)
from common.messages import (
    Assignments,
    AssignRequest,
    ConfigReply,
    EpisodeSummary,
    Outcome,
    Outcomes,
    Progress,
    RolloutHeader,
    SlotAssignment,
    WeightsHeader,
)
from common.tasks import NUM_LEVELS, TRAIN_TASKS
from common.wire import (
    SCHEMA_VERSION,
    ArraySpec,
    DecodeError,
    WireLimits,
    check_arrays,
    check_structure,
    decode,
    encode,
)
from cts.config import RunConfig, make_config
from cts.curriculum_state import CurriculumState
from cts.modules.cts_policy import NUM_TASKS, CTSPolicy
from cts.storage.rollout import (
    ACTION_STD_RANGE,
    rollout_bounds,
    rollout_dims,
    rollout_specs,
)
from sim.obs_spec import ACTION_CLIP, RUNAWAY_SPEED

PEAK = 1 << 20  # bytes a refused message may allocate while being decoded
MAX_BYTES = RunConfig().cluster.max_message_bytes  # 64 MiB, the services' default
SESSION = "0123456789abcdef"
# one channel per kind (the latest weights share the weights' kind and limits)
KINDS = [c for i, c in enumerate(CHANNELS) if c.kind not in {d.kind for d in CHANNELS[:i]}]
MAX_EPISODES = 24 * 4096  # one per env-step of a 24-step chunk of 4096 envs


def _refused(payload: bytes, kind: Channel, max_bytes: int = MAX_BYTES) -> tuple[str, int]:
    """The reason ``decode`` refuses ``payload`` with ("accepted" if it does not), and the
    peak bytes allocated while it ran."""
    tracemalloc.start()
    try:
        decode(payload, kind, max_bytes)
        reason = "accepted"
    except DecodeError as err:
        reason = err.reason
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return reason, peak


def _envelope(kind: Channel, header: object) -> bytes:
    msg = {"schema": SCHEMA_VERSION, "kind": kind.kind, "header": header, "arrays": {}}
    return msgpack.packb(msg)


def _array_header(n: int) -> bytes:
    return msgpack.Packer().pack_array_header(n)


def _count(obj: object) -> int:
    """Values in an unpacked message, as ``check_structure`` counts them."""
    if isinstance(obj, list):
        return 1 + sum(_count(x) for x in obj)
    if isinstance(obj, dict):
        return 1 + sum(_count(k) + _count(v) for k, v in obj.items())
    return 1


# ---------------------------------------------------------------------- the table
def test_every_kind_has_one_limits_row_and_a_message_of_another_kind_is_refused() -> None:
    assert sorted(WIRE_LIMITS) == sorted(c.kind for c in KINDS)
    assert all(WIRE_LIMITS[c.kind] == c.limits for c in CHANNELS)
    payload = encode(CONFIG, ConfigReply(config={}))
    with pytest.raises(DecodeError) as err:
        decode(payload, PROGRESS, MAX_BYTES)
    assert err.value.reason == "wrong_kind"
    with pytest.raises(TypeError, match="Progress header, got ConfigReply"):
        encode(PROGRESS, ConfigReply(config={}))


# ---------------------------------------------------------------------- the structural check
TINY = WireLimits(
    max_bytes=1 << 10,
    max_elements=12,
    max_depth=3,
    max_array_len=4,
    max_map_len=2,
    max_str_len=5,
    max_bin_len=3,
)


@pytest.mark.parametrize(
    ("obj", "reason"),
    [
        ([[["abcde"]]], None),  # depth 3, a string of 5 bytes: at the limits
        ([[[[]]]], "too_deep"),
        ([1, 2, 3, 4], None),
        ([1, 2, 3, 4, 5], "too_long"),
        ({"a": 1, "b": 2}, None),
        ({"a": 1, "b": 2, "c": 3}, "too_long"),
        ("abcdef", "too_long"),
        (b"abc", None),
        (b"abcd", "too_long"),
        ([[1, 2, 3, 4], [5, 6], [7, 8]], None),  # 12 values
        ([[1, 2, 3, 4], [5, 6, 7], [8, 9]], "too_many_elements"),
    ],
)
def test_each_limit_holds_at_its_value_and_refuses_one_more(
    obj: object, reason: str | None
) -> None:
    payload = msgpack.packb(obj)
    if reason is None:
        assert check_structure(payload, TINY) == _count(obj)
    else:
        with pytest.raises(DecodeError) as err:
            check_structure(payload, TINY)
        assert err.value.reason == reason


def test_the_structural_check_reads_every_msgpack_type_as_msgpack_does() -> None:
    obj = {
        "ints": [0, 127, 128, 255, 256, 65535, 65536, 2**32, 2**63, -1, -32, -33, -129, -(2**40)],
        "floats": [0.5, -1e300, float("inf")],
        "const": [None, True, False],
        "strs": ["", "x" * 31, "x" * 32, "x" * 255, "x" * 256, "x" * 70_000, "ü"],
        "bins": [b"", b"y" * 255, b"y" * 256, b"y" * 70_000],
        "arrays": [list(range(15)), list(range(16)), list(range(70_000))],
        "maps": [{str(i): i for i in range(15)}, {str(i): i for i in range(16)}],
        "big_map": {str(i): i for i in range(70_000)},
    }
    single = msgpack.packb(1.5, use_single_float=True)  # a float32
    payload = _array_header(2) + msgpack.packb(obj) + single
    roomy = WireLimits(1 << 30, 1 << 20, 8, 1 << 17, 1 << 17, 1 << 17, 1 << 17)
    assert msgpack.unpackb(payload) == [obj, 1.5]
    assert check_structure(payload, roomy) == _count([obj, 1.5])
    assert check_structure(memoryview(payload), roomy) == _count([obj, 1.5])
    with pytest.raises(DecodeError) as err:  # two messages back to back
        check_structure(msgpack.packb(obj) + single, roomy)
    assert err.value.reason == "not_msgpack"


@pytest.mark.parametrize(
    "payload",
    [
        msgpack.packb({"a": [1, 2]})[:-1],  # truncated
        msgpack.packb("abc")[:-1],  # a string cut short
        b"\xdd\x00\x00",  # a length field cut short
        msgpack.packb(1) + b"\x00",  # trailing bytes
        msgpack.packb(msgpack.ExtType(1, b"x")),  # extension types are not in the format
        b"\xc1",  # never used
    ],
)
def test_malformed_payloads_are_not_msgpack(payload: bytes) -> None:
    assert _refused(payload, ROLLOUT)[0] == "not_msgpack"


# ---------------------------------------------------------------------- bombs
def _empty_list_bomb(size: int = 4 << 20, width: int = 4096, leaf: bytes = b"\x90") -> bytes:
    """About ``size`` bytes: a list of lists of ``width`` empty lists (or maps) each."""
    inner = _array_header(width) + leaf * width
    k = size // len(inner)
    return _array_header(k) + inner * k


NESTED_EMPTY_LISTS = {
    ROLLOUT: "too_many_elements",  # within every other limit of the kind
    OUTCOMES: "too_many_elements",
    CURRICULUM_STATE: "too_many_elements",
    WEIGHTS: "too_long",  # its lists hold at most 16 items
    ASSIGN_REQUEST: "too_large",
    ASSIGNMENTS: "too_large",
    CONFIG: "too_large",
    CURRICULUM_SUMMARY: "too_large",
    PROGRESS: "too_large",
}


@pytest.mark.parametrize("kind", KINDS, ids=lambda c: c.kind)
def test_four_mib_of_nested_empty_lists_are_refused_without_being_built(kind: Channel) -> None:
    reason, peak = _refused(_empty_list_bomb(), kind)
    assert reason == NESTED_EMPTY_LISTS[kind]
    assert peak < PEAK


@pytest.mark.parametrize(
    "leaf",
    [b"\x80", b"\x91\x90", b"\x81\xa0\x90"],  # {}, [[]], {"": []}: no two alike side by side
)
def test_other_nested_empty_containers_are_refused_as_cheaply(leaf: bytes) -> None:
    """A MiB of them, as an assignment reply (its elements: at most 131072)."""
    bomb = _empty_list_bomb(size=(1 << 20) - 64, width=4096 // len(leaf), leaf=leaf)
    reason, peak = _refused(bomb, ASSIGNMENTS)
    assert reason == "too_many_elements" and peak < PEAK


@pytest.fixture(scope="module")
def fifty_mb() -> bytes:
    """A well-formed message of 50 MB: one array of 12.5 million floats."""
    arrays = {"a": ["float32", [12_500_000], bytes(50_000_000)]}
    return msgpack.packb({"schema": SCHEMA_VERSION, "kind": "", "header": {}, "arrays": arrays})


@pytest.mark.parametrize("kind", KINDS, ids=lambda c: c.kind)
def test_a_fifty_mb_payload_is_too_large_under_the_smaller_of_the_two_caps(
    kind: Channel, fifty_mb: bytes
) -> None:
    """Only rollouts and weights carry arrays: for them ``max_bytes`` decides."""
    arrays = kind in (ROLLOUT, WEIGHTS)
    max_bytes = 32 << 20 if arrays else MAX_BYTES
    reason, peak = _refused(fifty_mb, kind, max_bytes)
    assert reason == "too_large" and peak < PEAK
    if arrays:  # under the services' 64 MiB it is a message, if not of this kind
        assert _refused(fifty_mb, kind, MAX_BYTES)[0] == "wrong_kind"


@pytest.mark.parametrize("kind", KINDS, ids=lambda c: c.kind)
def test_deep_nesting_is_refused(kind: Channel) -> None:
    reason, peak = _refused(b"\x91" * 2000 + b"\xc0", kind)  # msgpack's own stack: 1024
    assert reason == "too_deep" and peak < PEAK


@pytest.mark.parametrize("kind", KINDS, ids=lambda c: c.kind)
def test_open_containers_claiming_many_items_are_refused_before_msgpack_allocates_them(
    kind: Channel,
) -> None:
    """Each array header claims the most items the kind allows: msgpack would allocate every
    open list at that length before a single item arrives (tens of MiB from a 136 KB
    payload), and its hooks would run only once a list closes."""
    width = kind.limits.max_array_len
    payload = _array_header(width) * 1000 + b"\xc0" * width
    reason, peak = _refused(payload, kind)
    assert reason in ("too_deep", "too_many_elements") and peak < PEAK


@pytest.mark.parametrize("kind", KINDS, ids=lambda c: c.kind)
def test_a_string_one_byte_over_the_kinds_limit_is_refused(kind: Channel) -> None:
    n = kind.limits.max_str_len
    assert _refused(_envelope(kind, {"actor": "a" * (n + 1)}), kind)[0] == "too_long"
    assert _refused(_envelope(kind, {"actor": "a" * n}), kind)[0] == "bad_header"


def test_a_megabyte_string_in_a_rollout_header_is_refused_unread() -> None:
    reason, peak = _refused(_envelope(ROLLOUT, {"actor": "a" * (1 << 20)}), ROLLOUT)
    assert reason == "too_long" and peak < PEAK


@pytest.mark.parametrize("kind", KINDS, ids=lambda c: c.kind)
def test_huge_maps_are_refused_by_their_header(kind: Channel) -> None:
    declared = msgpack.Packer().pack_map_header(2**32 - 1)  # 5 bytes claiming 4 G entries
    reason, peak = _refused(declared, kind)
    assert reason == "too_long" and peak < PEAK
    n = kind.limits.max_map_len + 1
    reason, peak = _refused(_envelope(kind, {f"k{i}": 0 for i in range(n)}), kind)
    assert reason == "too_long" and peak < PEAK


# ---------------------------------------------------------------------- real messages
NAMES = [f"actor-{i:04d}-" + "x" * 53 for i in range(4096)]  # 64 characters, the most allowed


def _weights() -> bytes:
    """As ``services/learner/service.py`` packs them: the full-size policy's state dict and
    the pacing figures of 4096 actors."""
    cfg = RunConfig()
    policy = CTSPolicy(cfg.policy, cfg.env)
    arrays = {k: v.detach().cpu().numpy() for k, v in policy.state_dict().items()}
    header = WeightsHeader(
        version=10**6,
        learner_session=SESSION,
        published_at=1.7e9,
        chunks_per_actor=64,
        chunks_done={name: 10**6 for name in NAMES},
    )
    return encode(WEIGHTS, header, arrays)


def _outcomes() -> bytes:
    """An actor's outcomes of one chunk in which every env-step ended an episode."""
    outcomes = [
        Outcome(
            slot=i,
            episode=10**6 + i,
            task=i % NUM_TASKS,
            level=NUM_LEVELS - 1,
            group=i % 2,
            success=i % 3 == 0,
            failure=i % 3 == 1,
            length=1000,
            next_level=NUM_LEVELS - 1,
        )
        for i in range(MAX_EPISODES)
    ]
    return encode(OUTCOMES, Outcomes(actor=NAMES[0], session=SESSION, outcomes=outcomes))


def _state() -> CurriculumState:
    """A pool of 65536 slots (``cluster.max_slots`` at its most), 16 actors holding 4096 each."""
    cfg = make_config({"cluster": {"max_slots": 1 << 16}, "env": {"num_envs": 4096}})
    state = CurriculumState(cfg)
    for name in NAMES[:16]:
        state.lease(name, 4096)
    for name in NAMES[:8]:
        state.release(name)  # their slots keep them as last_actor
    state.unconfirmed = set(NAMES)
    return state


def _real(kind: Channel) -> bytes:
    if kind == WEIGHTS:
        return _weights()
    if kind == OUTCOMES:
        return _outcomes()
    if kind == ASSIGN_REQUEST:
        return encode(kind, AssignRequest(actor=NAMES[0], session=SESSION, num_slots=4096))
    if kind == ASSIGNMENTS:
        slots = [
            SlotAssignment(slot=10**6 + i, task=i % NUM_TASKS, level=NUM_LEVELS - 1, group=i % 2)
            for i in range(4096)
        ]
        return encode(kind, Assignments(actor=NAMES[0], slots=slots))
    if kind == CONFIG:  # as the learner serves it, with a long log folder
        cfg = make_config({"trainer": {"log_dir": "/" + "d" * 1000}})
        return encode(kind, ConfigReply(config=cfg.model_dump(mode="json")))
    if kind == CURRICULUM_STATE:
        return encode(kind, _state().to_msg())
    if kind == CURRICULUM_SUMMARY:
        return encode(kind, _state().summary())
    if kind == PROGRESS:
        rewards = {t: 0.5 for t in TRAIN_TASKS}
        progress = Progress(
            iteration=10**6, samples_per_s=1e5, update_s=1.0, mean_reward=0.5,
            reward_per_task=rewards, episodes=MAX_EPISODES, actors=NAMES, dropped_stale=10**6,
        )  # fmt: skip
        return encode(kind, progress)
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", [k for k in KINDS if k != ROLLOUT], ids=lambda c: c.kind)
def test_real_messages_of_every_kind_at_their_largest_still_decode(kind: Channel) -> None:
    payload = _real(kind)
    header, arrays = decode(payload, kind, MAX_BYTES)
    assert header == kind.model.model_validate(msgpack.unpackb(payload)["header"])
    if kind == WEIGHTS:
        assert len(arrays) > 50 and len(header.chunks_done) == 4096


# ---------------------------------------------------------------------- rollout chunks
CHUNK_STEPS, CHUNK_ENVS = 8, 6
Parts = tuple[RolloutHeader, dict[str, np.ndarray]]  # a chunk's header and arrays
Change = Callable[[dict[str, np.ndarray]], None]


@pytest.fixture(scope="module")
def chunk_cfg() -> RunConfig:
    return make_config({
        "policy": SMALL_POLICY, "student_fraction": 0.5,
        "env": {"num_envs": CHUNK_ENVS}, "trainer": {"steps_per_env": CHUNK_STEPS},
    })  # fmt: skip


@pytest.fixture(scope="module")
def chunk(chunk_cfg: RunConfig) -> Parts:
    """A real chunk, collected as an actor does (``services/actor/service.py``)."""
    import torch

    from cts.runners.collector import RolloutCollector
    from services.actor.assignments import fixed_assignments
    from sim.env import Go1VecEnv

    cfg = chunk_cfg
    torch.manual_seed(0)
    env = Go1VecEnv(cfg.env, seed=0)
    env.assign(np.arange(env.num_envs), *fixed_assignments(cfg, env.rng))
    policy = CTSPolicy(cfg.policy, cfg.env).eval()
    batch, info = RolloutCollector(env, policy, cfg.trainer.steps_per_env, "cpu").collect()
    header = RolloutHeader(
        actor=NAMES[0], session=SESSION, chunk=0, policy_version=0,
        num_steps=batch.num_steps, num_envs=batch.num_envs,
        num_students=int(batch.student_ids.numel()), seconds=info.seconds,
        episodes=info.summaries(),
    )  # fmt: skip
    arrays = {f: getattr(batch, f).numpy() for f in batch.__dataclass_fields__}
    assert header.num_students > 0
    return header, arrays


def _check_chunk(payload: bytes, cfg: RunConfig) -> RolloutHeader:
    """What the learner does with a chunk on arrival (``decode_chunk``)."""
    header, arrays = decode(payload, ROLLOUT, cfg.cluster.max_message_bytes)
    dims = rollout_dims(header.num_steps, header.num_envs, header.num_students)
    check_arrays(arrays, rollout_specs(cfg), dims)
    return header


def test_a_real_chunk_from_the_collector_passes(chunk_cfg: RunConfig, chunk: Parts) -> None:
    header, arrays = chunk
    assert _check_chunk(encode(ROLLOUT, header, arrays), chunk_cfg) == header


def test_a_real_chunk_with_an_episode_summary_per_env_step_of_the_largest_chunk_passes(
    chunk_cfg: RunConfig, chunk: Parts
) -> None:
    header, arrays = chunk
    episodes = [
        EpisodeSummary(task=i % NUM_TASKS, length=10**6, ret=-1234.5678)
        for i in range(MAX_EPISODES)
    ]
    header = header.model_copy(update={"episodes": episodes})
    assert len(_check_chunk(encode(ROLLOUT, header, arrays), chunk_cfg).episodes) == MAX_EPISODES


def _set_student_beyond_envs(arrays: dict[str, np.ndarray]) -> None:
    arrays["student_ids"][0] = arrays["dones"].shape[1]


def _set(field: str, value: float, at: tuple[int, ...] = (0,)) -> Change:
    def change(arrays: dict[str, np.ndarray]) -> None:
        arrays[field][at] = value

    return change


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (_set("rewards", 1e36), "out_of_range"),  # finite, and would wreck POPArt
        (_set("rewards", -0.5), "out_of_range"),  # below the env's floor: -20 x 0.02 s
        (_set("rewards", 2e4), "out_of_range"),  # beyond cluster.max_abs_reward
        (_set("actions", 2e4), "out_of_range"),
        (_set("action_mean", -2e4), "out_of_range"),
        (_set("action_std", 0.0), "out_of_range"),
        (_set("log_prob", 200.0), "out_of_range"),  # above the density's peak
        (_set("log_prob", -2e4), "out_of_range"),
        (_set("proprio", 300.0), "out_of_range"),  # no observable value reaches 250
        (_set("history", -300.0), "out_of_range"),
        (_set("heightmap", 5.01), "out_of_range"),  # clipped at 1 m, scaled by 5
        (_set("privileged", 1e7), "out_of_range"),
        (_set("depth", 0.51), "out_of_range"),
        (_set("student_latent", 1e5), "out_of_range"),
        (_set("hidden0", 1.01), "out_of_range"),  # a GRU state lies within [-1, 1]
        (_set("task", NUM_TASKS), "bad_array"),  # not a training task
        (_set("task", -1), "bad_array"),
        (_set("student_ids", -1), "bad_array"),
        (_set_student_beyond_envs, "bad_array"),  # not one of the chunk's env columns
        (_set("rewards", np.nan), "non_finite"),
        (_set("proprio", np.inf), "non_finite"),
    ],
)
def test_a_chunk_with_a_value_out_of_its_bounds_is_refused(
    chunk_cfg: RunConfig, chunk: Parts, change: Change, reason: str
) -> None:
    header, arrays = chunk
    arrays = {k: a.copy() for k, a in arrays.items()}
    change(arrays)
    with pytest.raises(DecodeError) as err:
        _check_chunk(encode(ROLLOUT, header, arrays), chunk_cfg)
    assert err.value.reason == reason


@pytest.mark.parametrize("field", ["dones", "timeouts", "student"])
@pytest.mark.parametrize("byte", [2, 0xFF])
def test_a_bool_byte_other_than_0_or_1_is_refused_before_training(
    chunk_cfg: RunConfig, chunk: Parts, field: str, byte: int
) -> None:
    header, arrays = chunk
    arrays = {k: a.copy() for k, a in arrays.items()}
    arrays[field].view(np.uint8).flat[-1] = byte  # what numpy would never write itself
    with pytest.raises(DecodeError) as err:
        _check_chunk(encode(ROLLOUT, header, arrays), chunk_cfg)
    assert err.value.reason == "bad_array" and field in err.value.detail


def test_values_at_the_env_s_own_bounds_pass(chunk_cfg: RunConfig, chunk: Parts) -> None:
    header, arrays = chunk
    arrays = {k: a.copy() for k, a in arrays.items()}
    arrays["rewards"][0] = np.float32(-20.0 * chunk_cfg.env.sim.policy_dt)  # a gap failure
    arrays["action_std"][0] = np.float32(ACTION_STD_RANGE[0])  # the clamped std, as float32
    arrays["heightmap"][0] = 5.0
    arrays["depth"][0] = 0.5
    arrays["hidden0"][0] = -1.0
    arrays["proprio"][0] = ACTION_CLIP  # the last actions, as clipped
    _check_chunk(encode(ROLLOUT, header, arrays), chunk_cfg)


def test_extreme_actions_keep_the_env_s_observations_and_rewards_within_the_bounds() -> None:
    from services.actor.assignments import fixed_assignments
    from sim.env import Go1VecEnv

    cfg = make_config({"env": {"num_envs": 8}, "trainer": {"max_initial_level": NUM_LEVELS - 1}})
    bounds = rollout_bounds(cfg)
    env = Go1VecEnv(cfg.env, seed=1)
    env.assign(np.arange(8), *fixed_assignments(cfg, env.rng))  # every terrain, any level
    env.reset()
    rng = np.random.default_rng(0)
    seen: dict[str, list[float]] = {}
    for _ in range(100):
        actions = rng.choice([-1e3, 1e3], (8, 12)) * rng.random((8, 1))  # clipped to 100
        r = env.step(actions.astype(np.float32))
        for name, x in [
            ("proprio", r.obs.proprio), ("history", r.obs.proprio_history),
            ("privileged", r.obs.privileged), ("heightmap", r.obs.heightmap),
            ("rewards", r.reward),
        ]:  # fmt: skip
            seen.setdefault(name, []).extend([float(x.min()), float(x.max())])
    for name, values in seen.items():
        low, high = bounds[name]
        assert low <= min(values) and max(values) <= high, name
    assert max(seen["proprio"]) == pytest.approx(ACTION_CLIP)  # the bound is not loose


def test_the_bounds_follow_the_env_config() -> None:
    default = rollout_bounds(RunConfig())
    assert default["heightmap"][1] == pytest.approx(5.0, rel=1e-3)
    assert default["rewards"][0] == pytest.approx(-20.0 * 0.02, rel=1e-3)  # gap's termination
    peak_density = 12 * (math.log(1e6) - 0.5 * math.log(2 * math.pi))  # 12 dims at std 1e-6
    assert default["log_prob"][1] == pytest.approx(peak_density, rel=1e-3)
    noisy = rollout_bounds(make_config({"env": {"observations": {
        "heightmap_clip": 2.0, "noise_student": {"enabled": True, "heightmap": 0.1},
        "ang_vel_scale": 1.0,
    }}}))  # fmt: skip
    assert noisy["heightmap"][1] == pytest.approx(2.1 * 5.0, rel=1e-3)
    assert noisy["proprio"][1] > RUNAWAY_SPEED  # angular velocity, now unscaled
    shaped = make_config({"env": {"rewards": {"only_positive_rewards": False}}})
    assert rollout_bounds(shaped)["rewards"] == (-1e4, 1e4)  # cluster.max_abs_reward
    mild = {"termination": {"weights": [-1.0] * len(TRAIN_TASKS)}}
    gentle = make_config({"env": {"rewards": {"terms": mild}}})
    assert rollout_bounds(gentle)["rewards"][0] == pytest.approx(-0.02, abs=2e-4)
    looser = make_config({"cluster": {"max_abs_reward": 1e5, "max_contact_force": 1e8}})
    assert rollout_bounds(looser)["rewards"][1] == 1e5
    assert rollout_bounds(looser)["privileged"][1] >= 1e8


def test_the_policy_s_guarantee_read_without_a_policy_matches_the_policy() -> None:
    cfg = RunConfig()
    assert list(ACTION_STD_RANGE) == CTSPolicy(cfg.policy, cfg.env).distribution.std_range
    specs = rollout_specs(cfg)
    unbounded = {n for n, s in specs.items() if s.low is None and s.high is None}
    assert unbounded == {"student", "dones", "timeouts"}  # the bool fields


def test_array_bounds_check_ints_and_floats_in_their_own_type() -> None:
    specs = {
        "x": ArraySpec("float32", (3,), 1e-6, 1.0),
        "i": ArraySpec("int64", (2,), 0, 5),
        "open": ArraySpec("float32", (2,), None, 0.0),
        "wide": ArraySpec("float32", (1,), -1e300, 1e300),  # beyond float32's range
        "empty": ArraySpec("float32", (0,), 1.0, 0.0),  # nothing to check
    }
    good = {
        "x": np.array([1e-6, 0.5, 1.0], np.float32),
        "i": np.array([0, 5]),
        "open": np.array([-1e30, 0.0], np.float32),
        "wide": np.array([3e38], np.float32),
        "empty": np.zeros(0, np.float32),
    }
    check_arrays(good, specs, {})
    bad_cases = [("x", [0.0, 0.5, 1.0]), ("i", [0, 6]), ("open", [-1.0, 1e-30])]
    for name, bad in bad_cases:
        arrays = {**good, name: np.array(bad, good[name].dtype)}
        with pytest.raises(DecodeError) as err:
            check_arrays(arrays, specs, {})
        reason = "bad_array" if name == "i" else "out_of_range"  # an integer code, a float
        assert err.value.reason == reason and err.value.detail.startswith(name)
    unreachable = {"wide": ArraySpec("float32", (1,), 1e300, None)}  # no float32 is this large
    with pytest.raises(DecodeError, match="out_of_range"):
        check_arrays({"wide": good["wide"]}, unreachable, {})
