"""The result tables and the mixture-of-experts figures, against hand-computed values."""

import csv
import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from evaluation.figures import (
    expert_cosine_similarity,
    expert_similarity_heatmap,
    expert_usage_heatmap,
    router_along_course,
)
from evaluation.protocol import EpisodeRecord
from evaluation.tables import eta_table, max_level_table, success_table, write_tables

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def record(
    terrain: str,
    level: int,
    lin: float,
    ang: float,
    success: bool = True,
    terminated: bool = False,
) -> EpisodeRecord:
    return EpisodeRecord(
        terrain=terrain,
        level=level,
        vx=0.5,
        terminated=terminated,
        success=success,
        lin_vel_error=lin,
        ang_vel_error=ang,
        length=100,
    )


def results() -> dict[str, list[EpisodeRecord]]:
    # eta = (2 lin + ang) / 3 unless terminated (then 1)
    return {
        "moe": [
            record("CU", 2, 0.4, 0.1),  # eta 0.3
            record("F", 0, 0.1, 0.2),  # eta 0.4 / 3
            record("F", 0, 0.3, 0.0, success=False),  # eta 0.2
            record("F", 4, 0.0, 0.0, terminated=True),  # eta 1.0
        ],
        "mlp": [
            record("F", 1, 0.3, 0.3),  # eta 0.3
            record("F", 4, 0.15, 0.0),  # eta 0.1
        ],
    }


def parse_markdown(text: str) -> tuple[list[str], dict[str, dict[str, str]]]:
    """Header (without the method column) and method -> column -> cell text."""
    lines = [line.strip().strip("|") for line in text.strip().splitlines()]
    header = [c.strip() for c in lines[0].split("|")]
    assert set(lines[1].replace("|", "").replace(" ", "")) <= {"-", ":"}
    rows = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.split("|")]
        assert len(cells) == len(header)
        rows[cells[0]] = dict(zip(header[1:], cells[1:], strict=True))
    return header[1:], rows


def parse_csv(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


def test_eta_table_markdown_cells_and_best() -> None:
    markdown, _ = eta_table(results())
    columns, rows = parse_markdown(markdown)
    # buckets in order, only (bucket, terrain) pairs some method has records for
    assert columns == ["0-1 F", "2-3 CU", "4-5 F"]
    assert list(rows) == ["moe", "mlp"]
    # moe 0-1 F: eta 0.1333 and 0.2 -> mean 0.1667, population std 0.0333; lower than mlp's 0.3
    assert rows["moe"]["0-1 F"] == "**0.167 ± 0.033**"
    assert rows["mlp"]["0-1 F"] == "0.300 ± 0.000"
    # 4-5 F: moe terminated (eta 1) loses to mlp's 0.1
    assert rows["moe"]["4-5 F"] == "1.000 ± 0.000"
    assert rows["mlp"]["4-5 F"] == "**0.100 ± 0.000**"
    assert rows["moe"]["2-3 CU"] == "**0.300 ± 0.000**"
    assert rows["mlp"]["2-3 CU"] == "–"


def test_eta_table_csv_rows() -> None:
    _, csv_text = eta_table(results())
    rows = parse_csv(csv_text)
    assert list(rows[0]) == [
        "method",
        "bucket",
        "terrain",
        "eta_mean",
        "eta_std",
        "episodes",
        "best",
    ]
    keyed = {(r["method"], r["bucket"], r["terrain"]): r for r in rows}
    # one row per method x bucket x terrain present; none for mlp's missing CU
    assert set(keyed) == {
        ("moe", "0-1", "F"),
        ("moe", "2-3", "CU"),
        ("moe", "4-5", "F"),
        ("mlp", "0-1", "F"),
        ("mlp", "4-5", "F"),
    }
    moe = keyed[("moe", "0-1", "F")]
    assert float(moe["eta_mean"]) == pytest.approx(1 / 6, abs=1e-6)
    assert float(moe["eta_std"]) == pytest.approx(1 / 30, abs=1e-6)
    assert moe["episodes"] == "2"
    best = {k: r["best"] for k, r in keyed.items()}
    assert best == {
        ("moe", "0-1", "F"): "1",
        ("moe", "2-3", "CU"): "1",
        ("moe", "4-5", "F"): "0",
        ("mlp", "0-1", "F"): "0",
        ("mlp", "4-5", "F"): "1",
    }
    assert float(keyed[("moe", "4-5", "F")]["eta_mean"]) == pytest.approx(1.0)


def test_eta_table_marks_all_ties() -> None:
    tied = {"a": [record("G", 5, 0.2, 0.2)], "b": [record("G", 4, 0.2, 0.2)]}
    markdown, csv_text = eta_table(tied)
    _, rows = parse_markdown(markdown)
    assert rows["a"]["4-5 G"] == rows["b"]["4-5 G"] == "**0.200 ± 0.000**"
    assert [r["best"] for r in parse_csv(csv_text)] == ["1", "1"]


def test_success_table_values_overall_and_best() -> None:
    markdown, csv_text = success_table(results())
    columns, rows = parse_markdown(markdown)
    assert columns == ["F", "CU", "Overall"]
    # moe: F 2 of 3, CU 1 of 1, overall 3 of 4; mlp: F 2 of 2, no CU
    assert rows["moe"] == {"F": "66.7", "CU": "**100.0**", "Overall": "75.0"}
    assert rows["mlp"] == {"F": "**100.0**", "CU": "–", "Overall": "**100.0**"}
    parsed = parse_csv(csv_text)
    assert list(parsed[0]) == ["method", "terrain", "success_rate", "episodes", "best"]
    keyed = {(r["method"], r["terrain"]): r for r in parsed}
    assert set(keyed) == {
        ("moe", "F"),
        ("moe", "CU"),
        ("moe", "Overall"),
        ("mlp", "F"),
        ("mlp", "Overall"),
    }
    assert float(keyed[("moe", "F")]["success_rate"]) == pytest.approx(200 / 3, abs=1e-4)
    assert keyed[("moe", "F")]["episodes"] == "3"
    assert keyed[("moe", "Overall")]["episodes"] == "4"
    assert float(keyed[("moe", "Overall")]["success_rate"]) == pytest.approx(75.0)
    assert {k: r["best"] for k, r in keyed.items()} == {
        ("moe", "F"): "0",
        ("moe", "CU"): "1",
        ("moe", "Overall"): "0",
        ("mlp", "F"): "1",
        ("mlp", "Overall"): "1",
    }


def test_max_level_table() -> None:
    levels = {
        "moe": {"gap": 5, "flat": 5, "climb_up": 3},
        "mlp": {"climb_up": 4, "flat": 5, "ascend": 2},
    }
    markdown, csv_text = max_level_table(levels)
    columns, rows = parse_markdown(markdown)
    assert columns == ["flat", "ascend", "gap", "climb_up"]  # TRAIN_TASKS order
    assert rows["moe"] == {"flat": "**5**", "ascend": "–", "gap": "**5**", "climb_up": "3"}
    assert rows["mlp"] == {"flat": "**5**", "ascend": "**2**", "gap": "–", "climb_up": "**4**"}
    parsed = parse_csv(csv_text)
    assert list(parsed[0]) == ["method", "terrain", "max_level", "best"]
    got = {(r["method"], r["terrain"]): (r["max_level"], r["best"]) for r in parsed}
    assert got == {
        ("moe", "flat"): ("5", "1"),
        ("moe", "gap"): ("5", "1"),
        ("moe", "climb_up"): ("3", "0"),
        ("mlp", "flat"): ("5", "1"),
        ("mlp", "ascend"): ("2", "1"),
        ("mlp", "climb_up"): ("4", "1"),
    }


def test_write_tables(tmp_path: Path) -> None:
    out = tmp_path / "tables"
    paths = write_tables(out, results())
    names = sorted(p.name for p in paths)
    assert names == [
        "table2_tracking_error.csv",
        "table2_tracking_error.md",
        "table3_success_rate.csv",
        "table3_success_rate.md",
    ]
    assert all(p.parent == out and p.is_file() for p in paths)
    assert (out / "table2_tracking_error.md").read_text(encoding="utf-8") == eta_table(results())[0]
    assert (out / "table3_success_rate.csv").read_text(encoding="utf-8") == success_table(
        results()
    )[1]
    paths = write_tables(out, results(), max_levels={"moe": {"flat": 3}})
    assert {p.name for p in paths} >= {"table_max_level.md", "table_max_level.csv"}
    assert "**3**" in (out / "table_max_level.md").read_text(encoding="utf-8")


def assert_png(path: Path) -> None:
    assert path.is_file()
    assert path.stat().st_size > 5_000
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    with Image.open(path) as image:
        assert image.format == "PNG"
        assert image.width > 100 and image.height > 100


def tick_texts(labels) -> list[str]:
    return [t.get_text() for t in labels]


def test_expert_usage_heatmap(tmp_path: Path) -> None:
    terrains = ["flat", "gap", "climb_up"]
    usage = np.array([[0.7, 0.1, 0.1, 0.1], [0.1, 0.6, 0.2, 0.1], [0.0, 0.1, 0.1, 0.8]])
    path = tmp_path / "usage.png"
    fig = expert_usage_heatmap(usage, terrains, path)
    assert_png(path)
    assert len(fig.axes) == 2  # heatmap and colorbar
    ax, cbar = fig.axes
    assert tick_texts(ax.get_yticklabels()) == terrains
    assert tick_texts(ax.get_xticklabels()) == ["E1", "E2", "E3", "E4"]
    assert cbar.get_ylabel() == "mean router weight"
    texts = [t.get_text() for t in ax.texts]
    assert len(texts) == usage.size and "0.70" in texts and "0.80" in texts
    with pytest.raises(ValueError, match="terrains"):
        expert_usage_heatmap(usage, terrains[:2], tmp_path / "bad.png")
    with pytest.raises(ValueError):
        expert_usage_heatmap(usage[0], terrains[:1], tmp_path / "bad.png")


def test_expert_similarity_heatmap(tmp_path: Path) -> None:
    similarity = np.array([[1.0, -0.5, 0.2], [-0.5, 1.0, 0.0], [0.2, 0.0, 1.0]])
    path = tmp_path / "similarity.png"
    fig = expert_similarity_heatmap(similarity, path)
    assert_png(path)
    assert len(fig.axes) == 2
    ax = fig.axes[0]
    assert tick_texts(ax.get_xticklabels()) == ["E1", "E2", "E3"]
    assert tick_texts(ax.get_yticklabels()) == ["E1", "E2", "E3"]
    assert "-0.50" in [t.get_text() for t in ax.texts]
    with pytest.raises(ValueError, match="square"):
        expert_similarity_heatmap(similarity[:2], tmp_path / "bad.png")


def test_router_along_course(tmp_path: Path) -> None:
    distance = np.linspace(0.0, 24.0, 200)
    phase = distance[:, None] / 4.0 + np.arange(3)[None, :]
    weights = np.exp(np.sin(phase))
    weights /= weights.sum(axis=1, keepdims=True)
    segments = [(0.0, 8.0, "F"), (8.0, 16.0, "CU"), (16.0, 24.0, "G")]
    path = tmp_path / "course.png"
    fig = router_along_course(distance, weights, segments, path)
    assert_png(path)
    ax = fig.axes[0]
    lines = ax.get_lines()
    assert [line.get_label() for line in lines] == ["E1", "E2", "E3"]
    np.testing.assert_allclose(lines[1].get_ydata(), weights[:, 1])
    assert ax.get_xlabel() == "distance along the course (m)"
    assert ax.get_ylabel() == "router weight"
    assert ax.get_ylim() == (0.0, 1.0)
    assert {"F", "CU", "G"} <= {t.get_text() for t in ax.texts}
    assert len(ax.patches) == len(segments)  # one shaded span per segment
    legend = ax.get_legend()
    assert legend is not None
    assert [t.get_text() for t in legend.get_texts()] == ["E1", "E2", "E3"]
    with pytest.raises(ValueError):
        router_along_course(distance[:-1], weights, segments, tmp_path / "bad.png")


def test_expert_cosine_similarity() -> None:
    base = np.array([1.0, 2.0, 0.0])
    orthogonal = np.array([0.0, 0.0, 3.0])
    # experts: E1 base, E2 2 * base (same direction), E3 -base, E4 orthogonal to base
    sample = np.stack([base, 2.0 * base, -base, orthogonal])
    actions = np.stack([sample, 0.5 * sample])  # [S=2, E=4, A=3]
    sim = expert_cosine_similarity(actions)
    assert sim.shape == (4, 4)
    np.testing.assert_allclose(np.diag(sim), 1.0)
    assert sim[0, 1] == pytest.approx(1.0)
    assert sim[0, 2] == pytest.approx(-1.0)
    assert sim[0, 3] == pytest.approx(0.0)
    np.testing.assert_allclose(sim, sim.T)
    # the mean over samples: +1 in one sample and -1 in the other average to 0
    flip = np.stack([np.stack([base, base]), np.stack([base, -base])])
    assert expert_cosine_similarity(flip)[0, 1] == pytest.approx(0.0)
    # a zero action vector stays finite
    zero = expert_cosine_similarity(np.stack([np.stack([base, np.zeros(3)])]))
    assert np.isfinite(zero).all() and zero[0, 1] == pytest.approx(0.0)
    with pytest.raises(ValueError):
        expert_cosine_similarity(sample)
