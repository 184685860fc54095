"""The evaluation protocol: tracking error by hand, the grid, and a short end-to-end run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from batches import small_config
from PIL import Image

from common.tasks import NUM_LEVELS
from cts.algorithms.cts_ppo import CTSPPO
from cts.storage.checkpoint import learner_state, save_checkpoint
from evaluation.__main__ import main
from evaluation.protocol import (
    COMMANDS_VX,
    PROTOCOL_TERRAINS,
    EpisodeRecord,
    eta_summary,
    protocol_grid,
    success_summary,
)
from sim.terrains import TERRAIN_SPECS


def record(terrain: str, level: int, lin: float, ang: float, term: bool, ok: bool):
    return EpisodeRecord(terrain, level, 0.5, term, ok, lin, ang, 100)


def test_tracking_error_follows_the_papers_equation_with_early_terminations() -> None:
    full = record("F", 0, lin=0.3, ang=0.6, term=False, ok=True)
    assert full.eta_v == pytest.approx(0.3)
    assert full.eta_w == pytest.approx(0.6)
    assert full.eta == pytest.approx((2 * 0.3 + 0.6) / 3)
    # an early termination scores 1 whatever it tracked before falling
    fell = record("F", 1, lin=0.01, ang=0.02, term=True, ok=False)
    assert (fell.eta_v, fell.eta_w, fell.eta) == (1.0, 1.0, 1.0)
    summary = eta_summary([full, fell, record("F", 4, 0.0, 0.0, False, True)])
    mean, std, n = summary[("F", "0-1")]
    assert n == 2
    assert mean == pytest.approx((0.4 + 1.0) / 2)
    assert std == pytest.approx(0.3)
    assert summary[("F", "4-5")] == (0.0, 0.0, 1)
    rates = success_summary([full, fell, record("G", 2, 0.1, 0.1, False, False)])
    assert rates["F"] == (50.0, 2)
    assert rates["G"] == (0.0, 1)


def test_the_protocol_enumerates_exactly_the_terrain_level_command_grid() -> None:
    grid = protocol_grid(episodes=15)
    assert len(grid) == len(PROTOCOL_TERRAINS) * NUM_LEVELS * len(COMMANDS_VX) * 15
    cells = {(s.terrain, s.level, s.vx, s.episode) for s in grid}
    assert len(cells) == len(grid)
    paper = ["F", "A", "D", "G", "CU", "CD", "SL*", "R*"]  # its tables' columns, in order
    others = list(dict.fromkeys(s.label for s in TERRAIN_SPECS if s.label not in paper))
    assert list(PROTOCOL_TERRAINS) == paper + others  # a new terrain: a column after them
    assert list(dict.fromkeys(s.terrain for s in grid)) == paper + others
    assert {s.level for s in grid} == set(range(6))
    assert {s.vx for s in grid} == {0.5, 0.75, 1.0}
    slope = [s.env_terrain for s in grid if s.terrain == "SL*" and s.level == 0 and s.vx == 0.5]
    assert slope.count("slope_up") == 8 and slope.count("slope_down") == 7
    assert {s.env_terrain for s in grid if s.terrain == "R*"} == {"rough"}
    with pytest.raises(ValueError, match="unknown terrain"):
        protocol_grid(terrains=("F", "stairs"))
    with pytest.raises(ValueError, match="outside"):
        protocol_grid(levels=(6,))


def _checkpoint(folder: Path, **policy) -> Path:
    cfg = small_config(policy=policy) if policy else small_config()
    return save_checkpoint(folder, 0, learner_state(cfg, 0, CTSPPO(cfg, "cpu")), 2)


def _eval_config(tmp: Path) -> Path:
    cfg = small_config(env={"sim": {"episode_length_s": 0.4}})
    path = tmp / "eval.yaml"
    path.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    return path


def _png(path: Path) -> tuple[int, int]:
    assert path.stat().st_size > 5_000, path
    with Image.open(path) as im:
        assert im.format == "PNG"
        return im.size


def test_an_untrained_checkpoint_evaluates_end_to_end_into_tables_and_figures(
    tmp_path, capsys
) -> None:
    ckpt = _checkpoint(tmp_path / "a")
    out = tmp_path / "out"
    args = [
        "--config", str(_eval_config(tmp_path)), "--out", str(out), "--episodes", "1",
        "--levels", "0", "5", "--commands", "0.5", "1.0", "--envs", "16",
        "--checkpoint", f"moe={ckpt}", "--checkpoint", f"again={ckpt}", "--course-seconds", "0.5",
    ]  # fmt: skip
    assert main(args) == 0
    table2 = (out / "table2_tracking_error.md").read_text()
    table3 = (out / "table3_success_rate.md").read_text()
    assert "moe" in table2 and "again" in table2 and "R*" in table2 and "4-5" in table2
    assert "SL*" in table3
    csv = (out / "table2_tracking_error.csv").read_text().splitlines()
    # 2 methods x the protocol's terrains x 2 buckets (levels 0 and 5)
    assert len(csv) == 1 + 2 * len(PROTOCOL_TERRAINS) * 2
    etas = [float(row.split(",")[3]) for row in csv[1:]]
    assert all(math.isfinite(e) and e >= 0.0 for e in etas)
    for name in ("moe", "again"):
        _png(out / f"expert_usage_{name}.png")
        _png(out / f"expert_similarity_{name}.png")
        _png(out / f"router_course_{name}.png")
    # the same checkpoint and seed give the same numbers: the run is deterministic
    rows = {}
    for row in csv[1:]:
        method, bucket, terrain, mean = row.split(",")[:4]
        rows.setdefault((bucket, terrain), {})[method] = float(mean)
    assert all(v["moe"] == v["again"] for v in rows.values())
    assert "episodes" in capsys.readouterr().err  # the progress bar


def test_a_checkpoint_of_other_networks_is_refused_naming_the_difference(tmp_path, capsys) -> None:
    ckpt = _checkpoint(tmp_path / "b", num_experts=3)
    args = ["--config", str(_eval_config(tmp_path)), "--out", str(tmp_path / "out"),
            "--episodes", "1", "--terrains", "F", "--checkpoint", f"three={ckpt}"]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "policy.num_experts: checkpoint 3, config 6" in err
    assert not (tmp_path / "out" / "table2_tracking_error.md").exists()
    # other observation sizes: a longer proprioceptive history
    cfg = small_config(env={"observations": {"history_length": 7}})
    longer = save_checkpoint(tmp_path / "h", 0, learner_state(cfg, 0, CTSPPO(cfg, "cpu")), 2)
    args[-1] = f"longer={longer}"
    assert main(args) == 2
    assert "env.observations.history_length: checkpoint 7" in capsys.readouterr().err
    # weights that do not fit the networks their config describes
    state = torch.load(ckpt, weights_only=True)
    state["config"] = small_config().model_dump(mode="json")  # claims 6 experts, holds 3
    torch.save(state, tmp_path / "forged.pt")
    args[-1] = f"forged={tmp_path / 'forged.pt'}"
    assert main(args) == 2
    assert "the policy's weights do not fit" in capsys.readouterr().err


def test_evaluation_runs_are_deterministic_for_a_seed(tmp_path) -> None:
    from evaluation.episodes import EpisodeRunner, load_policy

    ckpt = _checkpoint(tmp_path / "c")
    cfg = small_config(env={"sim": {"episode_length_s": 0.4}})
    specs = protocol_grid(episodes=2, terrains=("F", "CU"), levels=(3,), commands=(0.75,))
    runs = []
    for _ in range(2):
        policy, _ = load_policy(ckpt, cfg)
        res = EpisodeRunner(cfg, policy, num_envs=3, seed=7).run(specs)
        runs.append([(r.terrain, r.lin_vel_error, r.ang_vel_error, r.length) for r in res.records])
    assert runs[0] == runs[1]
    assert len(runs[0]) == 4
    assert np.isfinite([x[1] for x in runs[0]]).all()


def test_pure_pursuit_turns_robots_towards_the_centreline() -> None:
    from evaluation.course import pure_pursuit_yaw_rate

    xy = np.array([[0.0, 3.0], [0.0, 5.0], [2.0, 4.0], [0.0, 4.0]])
    yaw = np.array([0.0, 0.0, 0.0, 0.5])
    w = pure_pursuit_yaw_rate(xy, yaw, line_y=4.0, lookahead=1.0, vx=0.5, max_rate=0.8)
    assert w[0] > 0 > w[1]  # right of the line turns left, left of it turns right
    assert w[2] == 0.0  # on the line, heading along it
    assert w[3] == pytest.approx(0.5 * 2 * np.sin(-0.5))  # on the line, turned: turn back
    # 1 m off the line: the look-ahead point lies sqrt(2) m away, 45 degrees to the left
    assert w[0] == pytest.approx(0.5 * 2 * np.sin(np.pi / 4) / np.sqrt(2))
    fast = pure_pursuit_yaw_rate(np.array([[0.0, 3.0]]), np.zeros(1), 4.0, 1.0, 5.0, 0.8)
    assert fast[0] == pytest.approx(0.8)  # clipped to the command range


def test_the_course_chains_its_tiles_with_matching_heights_at_the_joins() -> None:
    from evaluation.course import course_tiles
    from sim.terrain_map import build_course_map

    cfg = small_config().env.terrain
    for level in range(NUM_LEVELS):
        tiles = course_tiles(level)
        course, segments = build_course_map(cfg, tiles)
        tile = course.tile_size
        assert [s[2] for s in segments] == [t for t, _ in tiles]
        assert all(a == k * tile and b == (k + 1) * tile for k, (a, b, _) in enumerate(segments))
        y = tile / 2
        for k in range(1, len(tiles)):  # the last cell before each join and the first after
            x = np.array([k * tile - 0.01, k * tile + 0.01])
            before, after = course.grid.sample(x, np.full(2, y))
            assert abs(before - after) < 0.02, (level, tiles[k - 1], tiles[k], before, after)
    spawn = course.spawn_point(3, 4)  # any (terrain, level): the course start
    assert spawn[0] < tile and spawn[1] == pytest.approx(y)
    goals = course.waypoints(0, 0)
    assert np.all(np.diff(goals[:, 0]) > 0) and np.allclose(goals[:, 1], y)
    with pytest.raises(ValueError, match="distinct"):
        build_course_map(cfg, [("flat", 0), ("flat", 0)])


def test_episodes_spread_over_worker_processes_are_all_recorded(tmp_path) -> None:
    from evaluation.workers import Method, evaluate

    ckpt = _checkpoint(tmp_path / "d")
    cfg = small_config(env={"sim": {"episode_length_s": 0.3}})
    specs = protocol_grid(episodes=2, terrains=("F", "G", "R*"), levels=(1,), commands=(1.0,))
    res = evaluate(Method("m", ckpt, cfg), specs, envs=4, seed=0, student=True, workers=2)
    got = sorted((r.terrain, r.level, r.vx) for r in res.records)
    assert got == sorted((s.terrain, s.level, s.vx) for s in specs)
    terrains, usage = res.usage()
    assert terrains == ["F", "G", "R*"]
    assert np.allclose(usage.sum(1), 1.0, atol=1e-5)  # mean router weights sum to one


def test_an_episode_ends_as_a_success_where_the_robot_crosses_its_goal_line(tmp_path) -> None:
    from evaluation.episodes import EpisodeRunner, load_policy

    ckpt = _checkpoint(tmp_path / "e")
    cfg = small_config()  # 20 s episodes: only the goal line can end these early
    policy, _ = load_policy(ckpt, cfg)
    runner = EpisodeRunner(cfg, policy, num_envs=2, seed=0)
    step = runner.env.step

    def conveyor(actions):  # carries every robot 0.25 m forward per policy step
        runner.env.qpos[:, 0] += 0.25
        return step(actions)

    runner.env.step = conveyor
    specs = protocol_grid(episodes=1, terrains=("F", "R*"), levels=(0,), commands=(0.5,))
    res = runner.run(specs)
    by_terrain = {r.terrain: r for r in res.records}
    assert set(by_terrain) == {"F", "R*"}
    assert all(r.success and not r.terminated for r in res.records)
    # flat spawns mid-tile (about 3.5 m to go), rough at its start (about 6.5 m)
    assert 10 <= by_terrain["F"].length < by_terrain["R*"].length <= 32


@pytest.mark.parametrize("level", [1, 5])
def test_the_course_geometry_matches_its_height_grid_along_the_centreline(level) -> None:
    import mujoco

    from evaluation.course import course_tiles
    from sim.env import Go1VecEnv
    from sim.terrain_map import build_course_map

    cfg = small_config()
    course, segments = build_course_map(cfg.env.terrain, course_tiles(level))
    env = Go1VecEnv(cfg.env, num_envs=1, terrain=course)  # its robot waits at the start
    mujoco.mj_forward(env.model, env.data)
    y, checked, geom = course.tile_size / 2, 0, np.zeros(1, np.int32)
    for x in np.arange(2.5, segments[-1][1] - 0.5, 0.13):
        h = course.grid.sample(np.array([x - 0.04, x, x + 0.04]), np.full(3, y))
        if np.ptp(h) > 1e-4:
            continue  # next to an edge, where the grid is quantised to its cells
        down = mujoco.mj_ray(env.model, env.data, np.array([x, y, 8.0]),
                             np.array([0.0, 0.0, -1.0]), None, 1, -1, geom)  # fmt: skip
        assert down > 0, f"no terrain under x = {x:.2f} m"
        assert 8.0 - down == pytest.approx(h[1], abs=0.015), f"x = {x:.2f} m"
        checked += 1
    assert checked > 300


def test_slots_take_the_next_episode_as_soon_as_they_finish_one(tmp_path) -> None:
    from evaluation.episodes import EpisodeRunner, load_policy

    ckpt = _checkpoint(tmp_path / "f")
    cfg = small_config()
    policy, _ = load_policy(ckpt, cfg)
    runner = EpisodeRunner(cfg, policy, num_envs=2, seed=0)
    step, steps = runner.env.step, []

    def conveyor(actions):  # carries every robot 0.25 m forward per policy step
        runner.env.qpos[:, 0] += 0.25
        steps.append(1)
        return step(actions)

    runner.env.step = conveyor
    specs = protocol_grid(episodes=1, terrains=("F", "R*"), levels=(0,), commands=COMMANDS_VX)
    res = runner.run(specs)
    got = sorted((r.terrain, r.vx) for r in res.records)
    assert got == sorted((s.terrain, s.vx) for s in specs)
    assert all(r.success and not r.terminated for r in res.records)
    # each restarted slot begins at its new tile's start: flat about 3.5 m from its goal
    # line, rough about 6.5 m, at 0.25 m a step
    for r in res.records:
        assert (12 <= r.length <= 16) if r.terrain == "F" else (24 <= r.length <= 28), r
    # slot 0 runs flat, flat, rough and slot 1 flat, rough, rough, each with one step to
    # restart after a goal line: the run lasts as long as slot 1's three episodes
    assert len(steps) <= 16 + 28 + 28 + 2


def test_the_command_line_spreads_episodes_over_worker_processes(tmp_path) -> None:
    # as a user runs it: spawned workers must import what they run (not ``__main__``)
    import subprocess
    import sys

    ckpt = _checkpoint(tmp_path / "w")
    out = tmp_path / "out"
    cmd = [
        sys.executable, "-m", "evaluation", "--config", str(_eval_config(tmp_path)),
        "--out", str(out), "--episodes", "1", "--terrains", "F", "G", "--levels", "0",
        "--commands", "1.0", "--envs", "4", "--workers", "2", "--course-seconds", "0.5",
        "--checkpoint", f"moe={ckpt}",
    ]  # fmt: skip
    done = subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1], capture_output=True,
                          text=True, timeout=240)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    rows = (out / "table3_success_rate.csv").read_text().splitlines()
    assert {r.split(",")[1] for r in rows[1:]} >= {"F", "G"}
