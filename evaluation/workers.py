"""A method's evaluation episodes, in this process or spread over worker processes.

Workers are spawned processes; what they run lives here, in an importable module, so that
``python -m evaluation --workers N`` can pickle it (a spawned worker cannot import the
``__main__`` of ``python -m``).
"""

from __future__ import annotations

import multiprocessing as mp
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from queue import Empty

import torch

from cts.config import RunConfig
from evaluation.episodes import EpisodeRunner, EvaluationResult, load_policy
from evaluation.protocol import EpisodeSpec


@dataclass
class Method:
    name: str
    checkpoint: Path
    cfg: RunConfig  # its networks, with the evaluation's env


# ---------------------------------------------------------------------- workers
_progress = None


def _init_worker(queue, threads: int) -> None:
    global _progress
    _progress = queue
    torch.set_num_threads(threads)


def run_part(
    checkpoint: Path,
    cfg: RunConfig,
    specs: list[EpisodeSpec],
    envs: int,
    seeds: tuple[int, int],
    student: bool,
    progress,
) -> EvaluationResult:
    """``specs``' episodes with (env, terrain) ``seeds``; ``progress(n)`` as they finish."""
    policy, _ = load_policy(checkpoint, cfg)
    seed, terrain_seed = seeds
    runner = EpisodeRunner(cfg, policy, min(envs, len(specs)), seed, student, terrain_seed)
    return runner.run(specs, progress=progress)


def _worker_part(checkpoint: Path, cfg_json: dict, *args) -> EvaluationResult:
    return run_part(checkpoint, RunConfig.model_validate(cfg_json), *args, _progress.put)


def merge(parts: list[EvaluationResult]) -> EvaluationResult:
    out = EvaluationResult()
    for p in parts:
        out.records.extend(p.records)
        for t, s in p.steps.items():
            out.steps[t] = out.steps.get(t, 0) + s
            out.usage_sum[t] = out.usage_sum.get(t, 0) + p.usage_sum[t]
            out.similarity_sum[t] = out.similarity_sum.get(t, 0) + p.similarity_sum[t]
    return out


class ProgressBar:
    """A one-line bar over episodes on stderr."""

    def __init__(self, total: int, label: str) -> None:
        self.total, self.done, self.label, self.t0 = total, 0, label, time.monotonic()

    def advance(self, n: int = 1) -> None:
        self.done += n
        frac = self.done / max(self.total, 1)
        bar = "#" * int(30 * frac)
        rate = self.done / max(time.monotonic() - self.t0, 1e-9)
        sys.stderr.write(
            f"\r{self.label}: [{bar:<30}] {self.done}/{self.total} episodes ({rate:.1f}/s)"
        )
        if self.done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def evaluate(
    method: Method, specs: list[EpisodeSpec], envs: int, seed: int, student: bool, workers: int
) -> EvaluationResult:
    """The method's episodes over ``workers`` processes (1: in this process); the split and
    each part's env seed (``seed`` + part) are fixed and every part has the terrain of
    ``seed``, so a run repeats exactly."""
    bar = ProgressBar(len(specs), method.name)
    parts = [specs[i::workers] for i in range(workers) if specs[i::workers]]
    cfg_json = method.cfg.model_dump(mode="json")
    if workers == 1:
        return run_part(method.checkpoint, method.cfg, specs, envs, (seed, seed), student,
                        bar.advance)  # fmt: skip
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    threads = max(1, torch.get_num_threads() // workers)
    pool = ProcessPoolExecutor(workers, ctx, initializer=_init_worker, initargs=(queue, threads))
    with pool:
        futures = [
            pool.submit(
                _worker_part, method.checkpoint, cfg_json, part, envs, (seed + i, seed), student
            )
            for i, part in enumerate(parts)
        ]
        while bar.done < len(specs) and not all(f.done() for f in futures):
            try:
                bar.advance(queue.get(timeout=0.5))
            except Empty:
                continue
        results = [f.result() for f in futures]  # a failed part raises here
    while bar.done < len(specs) and not queue.empty():
        bar.advance(queue.get())
    return merge(results)
