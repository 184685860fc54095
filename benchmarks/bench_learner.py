"""Learner update throughput against rsl-rl-lib's own PPO update, on this CPU, in one run.

    python benchmarks/bench_learner.py [--envs 256] [--steps 24] [--threads 2] [--repeats 5]

Two sides, in one process pinned to the first ``--threads`` cores with ``--threads`` torch
(and OpenMP/MKL) threads, on the same T x N samples:
  (a) rsl-rl: ``rsl_rl.algorithms.PPO.update()`` (5 epochs x 4 mini-batches, the paper's PPO
      hyperparameters) on an MLPModel actor (Gaussian) and MLPModel critic whose hidden sizes
      are chosen so that each matches its CTS-MoE counterpart's parameter count (actor vs
      policy, critic vs multi-critic; hence also the total), over the concatenated teacher-
      side actor inputs (proprio 45 + privileged 56 + heightmap 187 + task one-hot 6). Its
      RolloutStorage is filled through the normal act / process_env_step / compute_returns
      path with random observations; only ``update()`` is timed.
  (b) ours:   ``CTSPPO.update(batch)`` at the paper's network sizes (``RunConfig()``): batch
      validation, values / GAE / POPArt, PPO epochs (5 x 4), distillation and normaliser
      update. The batch is random but valid, with 15 % student envs; its actions, log-probs,
      distribution parameters and student latents come from the current policy, so the
      importance ratios stay near 1 as in training. Only ``update()`` is timed.
Each side runs one warm-up update, then the sides take turns, ``--repeats`` timed updates
each (a fresh rollout before each, untimed; the order alternates by round), so that both
see the same machine conditions; the median is reported as samples/s (T x N samples per
update), and the ratio of each round. Our split
into PPO epochs, distillation and the rest comes from wrapping the instance's bound
``_ppo_epochs`` / ``_distill`` methods (the library code is not changed). "min cores" is the
lowest CPU-seconds / wall-seconds of a timed update: below ``--threads`` the process did not
get its cores (other work on the machine), and the run warns that its timings are not clean.
"""

from __future__ import annotations

import argparse
import itertools
import os
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STUDENT_FRACTION = 0.15
DONE_PROB = 0.02  # per step; about a third of the ends are timeouts
TIMEOUT_SHARE = 0.3


def _pin(threads: int) -> None:
    import torch

    cores = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, set(cores[:threads]))
    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)


def _params(module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


# ---------------------------------------------------------------------- ours (CTS-MoE)
def _our_counts() -> dict[str, int]:
    from cts.config import RunConfig
    from cts.modules.critic import MultiCritic
    from cts.modules.cts_policy import CTSPolicy

    cfg = RunConfig()
    return {
        "policy": _params(CTSPolicy(cfg.policy, cfg.env)),
        "critic": _params(MultiCritic(cfg.policy, cfg.algorithm)),
    }


def _make_batch(algo, cfg, t: int, n: int, gen):
    """A random RolloutBatch that passes ``validate``; actions and latents from the policy."""
    import torch

    from cts.modules.cts_policy import NUM_TASKS
    from cts.storage.rollout import RolloutBatch
    from sim.obs_spec import HEIGHTMAP_DIM, NUM_ACTIONS, PRIVILEGED_DIM, PROPRIO_DIM

    p = algo.policy
    s = round(STUDENT_FRACTION * n)
    hist = cfg.env.observations.history_length
    d = cfg.env.observations.depth

    def randn(*shape):
        return torch.randn(*shape, generator=gen)

    def rand(*shape):
        return torch.rand(*shape, generator=gen)

    proprio, privileged = randn(t + 1, n, PROPRIO_DIM), randn(t + 1, n, PRIVILEGED_DIM)
    heightmap = randn(t + 1, n, HEIGHTMAP_DIM).clamp(-1.0, 1.0)
    task = torch.randint(0, NUM_TASKS, (n,), generator=gen).expand(t + 1, n).contiguous()
    student_ids = torch.randperm(n, generator=gen)[:s].sort().values
    student = torch.zeros(t, n, dtype=torch.bool)
    student[:, student_ids] = True
    dones = rand(t, n) < DONE_PROB
    timeouts = dones & (rand(t, n) < TIMEOUT_SHARE)
    history = randn(t, s, hist, PROPRIO_DIM)
    depth = rand(t, s, d.height, d.width) - 0.5
    hidden0 = torch.tanh(randn(s, cfg.policy.gru_hidden))
    with torch.no_grad():
        z_s = p.student_sequence(history, depth, proprio[:-1, student_ids], hidden0,
                                 dones[:, student_ids])  # fmt: skip
        z = p.teacher_latent(privileged[:-1], heightmap[:-1], task[:-1])
        z[:, student_ids] = z_s
        mean, _, _ = p.action_mean(z.reshape(t * n, -1), proprio[:-1].reshape(t * n, -1))
        p.distribution.update(mean)
        mean = mean.view(t, n, NUM_ACTIONS)
        std = p.distribution.std.detach().reshape(t, n, NUM_ACTIONS).clone()
        actions = mean + std * randn(t, n, NUM_ACTIONS)
        log_prob = torch.distributions.Normal(mean, std).log_prob(actions).sum(-1)
    return RolloutBatch(
        proprio=proprio, privileged=privileged, heightmap=heightmap, task=task,
        student=student, actions=actions, log_prob=log_prob, action_mean=mean,
        action_std=std, rewards=0.1 * randn(t, n), dones=dones, timeouts=timeouts,
        student_ids=student_ids, history=history, depth=depth,
        student_latent=z_s.contiguous(), hidden0=hidden0,
    )  # fmt: skip


class OurSide:
    """``CTSPPO.update`` at the paper's sizes on fresh random batches (made untimed)."""

    label = "(b) CTSPPO.update (ours)"

    def __init__(self, t: int, n: int) -> None:
        import torch

        from cts.algorithms.cts_ppo import CTSPPO
        from cts.config import RunConfig

        torch.manual_seed(0)
        self.t, self.n = t, n
        self.gen = torch.Generator().manual_seed(0)
        self.cfg = RunConfig()
        self.algo = CTSPPO(self.cfg, "cpu")
        self.split = {"ppo": 0.0, "distill": 0.0}
        self.algo._ppo_epochs = self._timed("ppo", self.algo._ppo_epochs)
        self.algo._distill = self._timed("distill", self.algo._distill)
        self.params = _params(self.algo.policy) + _params(self.algo.critic)
        self.student_envs = round(STUDENT_FRACTION * n)

    def _timed(self, name: str, fn):
        def wrapper(*args):
            t0 = time.perf_counter()
            out = fn(*args)
            self.split[name] += time.perf_counter() - t0
            return out

        return wrapper

    def update(self) -> dict:
        """One timed update: seconds, CPU share, our split, skipped optimiser steps."""
        batch = _make_batch(self.algo, self.cfg, self.t, self.n, self.gen)
        batch.validate(self.cfg)
        self.split["ppo"] = self.split["distill"] = 0.0
        t0, c0 = time.perf_counter(), time.process_time()
        stats = self.algo.update(batch)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        return {"s": dt, "cpu": cpu / dt, "ppo_s": self.split["ppo"],
                "distill_s": self.split["distill"], "skipped": stats.skipped_steps}  # fmt: skip


# ---------------------------------------------------------------------- rsl-rl PPO
def _obs_dims() -> dict[str, int]:
    from cts.modules.cts_policy import NUM_TASKS
    from sim.obs_spec import HEIGHTMAP_DIM, PRIVILEGED_DIM, PROPRIO_DIM

    return {"proprio": PROPRIO_DIM, "privileged": PRIVILEGED_DIM, "heightmap": HEIGHTMAP_DIM,
            "task": NUM_TASKS}  # fmt: skip


def _mlp_params(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> int:
    dims = [in_dim, *hidden, out_dim]
    return sum(a * b + b for a, b in itertools.pairwise(dims))


def _match_hidden(target: int, in_dim: int, out_dim: int, extra: int) -> tuple[int, ...]:
    """Hidden sizes (4h, 2h, h), the shape of the paper's 512-256-128, whose MLP (plus
    ``extra`` parameters) is nearest to ``target`` parameters."""

    def count(h: int) -> int:
        return _mlp_params(in_dim, (4 * h, 2 * h, h), out_dim) + extra

    h = min(range(1, 4096), key=lambda h: abs(count(h) - target))
    return (4 * h, 2 * h, h)


def _rsl_sizes(ours: dict[str, int]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    from sim.obs_spec import NUM_ACTIONS

    obs_dim = sum(_obs_dims().values())
    actor = _match_hidden(ours["policy"], obs_dim, NUM_ACTIONS, NUM_ACTIONS)  # + std param
    critic = _match_hidden(ours["critic"], obs_dim, 1, 0)
    return actor, critic


def _random_obs(n: int, gen):
    import torch
    from tensordict import TensorDict

    from cts.modules.cts_policy import NUM_TASKS

    dims = _obs_dims()
    obs = {k: torch.randn(n, v, generator=gen) for k, v in dims.items() if k != "task"}
    task = torch.randint(0, NUM_TASKS, (n,), generator=gen)
    obs["task"] = torch.nn.functional.one_hot(task, NUM_TASKS).float()
    return TensorDict(obs, batch_size=[n])


class RslSide:
    """rsl-rl's ``PPO.update`` on an MLP actor and critic of our parameter counts, its
    storage filled through act / process_env_step / compute_returns (untimed)."""

    label = "(a) rsl-rl PPO.update, MLP"

    def __init__(self, t: int, n: int) -> None:
        import torch
        from rsl_rl.algorithms import PPO
        from rsl_rl.models import MLPModel
        from rsl_rl.storage import RolloutStorage

        from cts.config import RunConfig
        from sim.obs_spec import NUM_ACTIONS

        torch.manual_seed(0)
        self.t, self.n = t, n
        self.gen = torch.Generator().manual_seed(0)
        self.actor_hidden, self.critic_hidden = _rsl_sizes(_our_counts())
        alg = RunConfig().algorithm
        self.obs = _random_obs(n, self.gen)
        groups = {"actor": list(_obs_dims()), "critic": list(_obs_dims())}
        dist = {"class_name": "GaussianDistribution", "init_std": RunConfig().policy.init_std}
        actor = MLPModel(
            self.obs,
            groups,
            "actor",
            NUM_ACTIONS,
            hidden_dims=self.actor_hidden,
            activation="elu",
            obs_normalization=True,
            distribution_cfg=dist,
        )
        critic = MLPModel(
            self.obs,
            groups,
            "critic",
            1,
            hidden_dims=self.critic_hidden,
            activation="elu",
            obs_normalization=True,
        )
        storage = RolloutStorage("rl", n, t, self.obs, [NUM_ACTIONS], "cpu")
        self.ppo = PPO(
            actor, critic, storage, num_learning_epochs=alg.num_epochs,
            num_mini_batches=alg.num_mini_batches, clip_param=alg.clip, gamma=alg.gamma,
            lam=alg.lam, value_loss_coef=alg.value_coef, entropy_coef=alg.entropy_coef,
            learning_rate=alg.learning_rate, max_grad_norm=alg.max_grad_norm,
            schedule=alg.schedule, desired_kl=alg.desired_kl, device="cpu",
        )  # fmt: skip
        self.ppo.train_mode()
        self.actor_params, self.critic_params = _params(actor), _params(critic)
        self.params = self.actor_params + self.critic_params

    def update(self) -> dict:
        """One timed update: seconds and CPU share."""
        import torch

        n, gen = self.n, self.gen
        with torch.inference_mode():
            o = self.obs
            for _ in range(self.t):
                self.ppo.act(o)
                o = _random_obs(n, gen)
                dones = (torch.rand(n, generator=gen) < DONE_PROB).long()
                time_outs = (dones.bool() & (torch.rand(n, generator=gen) < TIMEOUT_SHARE)).float()
                rewards = 0.1 * torch.randn(n, generator=gen)
                self.ppo.process_env_step(o, rewards, dones, {"time_outs": time_outs})
            self.ppo.compute_returns(o)
            self.obs = o
        t0, c0 = time.perf_counter(), time.process_time()
        self.ppo.update()
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        return {"s": dt, "cpu": cpu / dt}


# ---------------------------------------------------------------------- driver
def measure(t: int, n: int, threads: int, repeats: int) -> dict:
    """Both sides in this process, one warm-up update each, then ``repeats`` rounds of one
    timed update per side, the order alternating by round."""
    _pin(threads)
    sides = [RslSide(t, n), OurSide(t, n)]
    runs: dict[str, list[dict]] = {side.label: [] for side in sides}
    for side in sides:
        side.update()  # warm-up
    for r in range(repeats):
        for side in sides if r % 2 == 0 else sides[::-1]:
            runs[side.label].append(side.update())
    return {"sides": sides, "runs": runs}


def _median_run(runs: list[dict]) -> dict:
    return sorted(runs, key=lambda r: r["s"])[len(runs) // 2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=256, help="N, envs per rollout")
    parser.add_argument("--steps", type=int, default=24, help="T, policy steps per rollout")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (and cores)")
    parser.add_argument("--repeats", type=int, default=5, help="timed updates per side")
    args = parser.parse_args()
    th = str(args.threads)
    if os.environ.get("OMP_NUM_THREADS") != th:  # OpenMP reads it at start: run again
        env = dict(os.environ, OMP_NUM_THREADS=th, MKL_NUM_THREADS=th, OPENBLAS_NUM_THREADS=th)
        os.execve(sys.executable, [sys.executable, *sys.argv], env)
    load = os.getloadavg()[0]  # other work on these cores makes the timings noisy
    res = measure(args.steps, args.envs, args.threads, args.repeats)
    rsl, ours = res["sides"]
    r_rsl, r_ours = (res["runs"][side.label] for side in (rsl, ours))
    samples = args.envs * args.steps
    counts = _our_counts()
    print(
        f"{args.envs} envs x {args.steps} steps = {samples:,} samples per update "
        f"({ours.student_envs} student envs), {args.threads} torch threads, one process, "
        f"warm-up 1 + {args.repeats} alternating updates per side; load average before: "
        f"{load:.2f}"
    )
    print(
        f"parameters: CTS-MoE {ours.params:,} (policy {counts['policy']:,} + critic "
        f"{counts['critic']:,}); rsl-rl {rsl.params:,} (actor {rsl.actor_params:,} "
        f"hidden {list(rsl.actor_hidden)} + critic {rsl.critic_params:,} hidden "
        f"{list(rsl.critic_hidden)}), {rsl.params / ours.params - 1:+.1%}"
    )
    print(f"{'run':<30}{'s/update':>9}{'samples/s':>11}{'min cores':>11}   runs (s)")
    for side, runs in ((rsl, r_rsl), (ours, r_ours)):
        med = _median_run(runs)["s"]
        times = " ".join(f"{r['s']:.2f}" for r in runs)
        print(f"{side.label:<30}{med:>9.2f}{samples / med:>11,.0f}"
              f"{min(r['cpu'] for r in runs):>11.2f}   {times}")  # fmt: skip
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS of the process (both sides): {peak_mb:,.0f} MB")
    if min(r["cpu"] for r in r_rsl + r_ours) < 0.9 * args.threads:
        print(f"  warning: an update got less than 90 % of {args.threads} cores (CPU s / wall s);"
              " other work on the machine, the timings are not clean")  # fmt: skip
    ratios = [a["s"] / b["s"] for a, b in zip(r_rsl, r_ours, strict=True)]
    ratio = _median_run(r_rsl)["s"] / _median_run(r_ours)["s"]
    verdict = "met" if ratio >= 1.0 else "not met"
    print(
        f"ours / rsl-rl samples/s: {ratio:.2f} (goal >= 1.0: {verdict}); per round: "
        + " ".join(f"{x:.2f}" for x in ratios)
    )
    m = _median_run(r_ours)
    rest = m["s"] - m["ppo_s"] - m["distill_s"]
    print(
        f"our split (median update): PPO epochs {m['ppo_s']:.2f} s ({m['ppo_s'] / m['s']:.0%}), "
        f"distillation {m['distill_s']:.2f} s ({m['distill_s'] / m['s']:.0%}), rest (validate, "
        f"GAE/POPArt, normalisers) {rest:.2f} s ({rest / m['s']:.0%}); skipped optimiser "
        f"steps: {sum(r['skipped'] for r in r_ours)}"
    )


if __name__ == "__main__":
    main()
