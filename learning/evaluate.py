"""Evaluate a reference policy on ``pdlor/ToolAssembly-v0``.

``python -m pdlor.learning.evaluate --task single-tool --policy spiral --episodes 200 --seed 0``
prints the success rate, failure rate, mean return, mean/peak |Fz| (N) and |Tz| (N*m) (the
insertion-axis force and the torque about it, at the sensor) and the peak |F| and |T| (norms,
what the failure limits 100 N and 1 N*m apply to);
episode ``i`` is reset with seed ``seed + i``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np


def evaluate(task: str, policy_name: str, episodes: int, seed: int, **env_kwargs) -> dict:
    import gymnasium as gym

    import pdlor.learning  # noqa: F401  (registers the env)
    from pdlor.learning.envs.tool_assembly import ToolAssemblyConfig
    from pdlor.learning.reference_policies import make_policy

    make_kw: dict = {}
    if "max_episode_steps" in env_kwargs:
        # gym.make keeps that name for its TimeLimit wrapper: give the env its own copy too
        n = int(env_kwargs.pop("max_episode_steps"))
        env_kwargs["config"] = ToolAssemblyConfig(max_episode_steps=n)
        make_kw["max_episode_steps"] = n
    env = gym.make("pdlor/ToolAssembly-v0", task=task, **make_kw, **env_kwargs)
    policy = make_policy(policy_name)
    stats = []
    t0 = time.perf_counter()
    steps = 0
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        policy.reset()
        while True:
            obs, _, term, trunc, info = env.step(policy(obs, env))
            steps += 1
            if term or trunc:
                stats.append(info["episode_stats"])
                break
    wall = time.perf_counter() - t0
    env.close()
    agg = {k: float(np.mean([s[k] for s in stats])) for k in stats[0]}
    return {
        "task": task, "policy": policy_name, "episodes": episodes, "seed": seed,
        "success_rate": agg["success"], "failure_rate": agg["failure"],
        "mean_return": agg["return"], "mean_steps": agg["steps"],
        "mean_abs_fz_n": agg["mean_abs_fz_n"], "mean_peak_abs_fz_n": agg["peak_abs_fz_n"],
        "mean_abs_tz_nm": agg["mean_abs_tz_nm"], "mean_peak_abs_tz_nm": agg["peak_abs_tz_nm"],
        "mean_peak_f_n": agg["peak_f_n"], "mean_peak_t_nm": agg["peak_t_nm"],
        "max_peak_f_n": float(np.max([s["peak_f_n"] for s in stats])),
        "max_peak_t_nm": float(np.max([s["peak_t_nm"] for s in stats])),
        "policy_steps_per_s": steps / wall, "wall_s": wall,
    }


def _at_least(lo: int):  # noqa: ANN202 - an argparse type
    def parse(text: str) -> int:
        v = int(text)
        if v < lo:
            raise argparse.ArgumentTypeError(f"{text} is below {lo}")
        return v
    return parse


def _millimetres(text: str) -> float:
    v = float(text)
    if not (math.isfinite(v) and 0.0 <= v <= 100.0):
        raise argparse.ArgumentTypeError(f"{text} is not in [0, 100] mm")
    return v


def _six_floats(text: str) -> tuple[float, ...]:
    """Six comma-separated finite numbers >= 0 (an argparse type)."""
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected six comma-separated numbers, got {text!r}") from None
    if len(v) != 6 or not all(math.isfinite(x) and x >= 0.0 for x in v):
        raise argparse.ArgumentTypeError(f"expected six finite numbers >= 0, got {text!r}")
    return v


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pdlor.learning.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", choices=["single-tool", "multi-tool"], default="single-tool")
    p.add_argument("--policy", default="spiral", choices=["spiral", "fixed-low", "fixed-mid", "fixed-high"])
    p.add_argument("--episodes", type=_at_least(1), default=200)
    p.add_argument("--seed", type=_at_least(0), default=0)
    p.add_argument("--one-peg", action="store_true", help="single central peg (fast variant)")
    p.add_argument("--max-episode-steps", type=_at_least(1), default=None,
                   help="diagnostic only: override the task's 100 policy steps")
    p.add_argument("--handoff-error-mm", type=_millimetres, default=None,
                   help="diagnostic only: override the 2 mm hand-off position error (0-100 mm)")
    p.add_argument("--damping-min", type=_six_floats, default=None, metavar="X,Y,Z,RX,RY,RZ",
                   help="diagnostic only: the admittance's damping floor (N*s/m, N*m*s/rad; default "
                        "300,300,300,3,3,3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    a = p.parse_args(argv)
    kw: dict = {"one_peg": a.one_peg}
    if a.damping_min is not None:
        from pdlor.control.admittance import AdmittanceConfig

        kw["admittance"] = AdmittanceConfig(damping_min=a.damping_min)
    if a.max_episode_steps is not None:
        kw["max_episode_steps"] = a.max_episode_steps
    if a.handoff_error_mm is not None:
        kw["handoff_position_error_m"] = a.handoff_error_mm * 1e-3
    r = evaluate(a.task, a.policy, a.episodes, a.seed, **kw)
    r.update({k: v for k, v in kw.items() if k not in ("one_peg", "admittance")})
    if a.damping_min is not None:
        r["damping_min"] = list(a.damping_min)
    if a.json:
        print(json.dumps(r))
    else:
        for k, v in r.items():
            print(f"{k:22s} {v:.4g}" if isinstance(v, float) else f"{k:22s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
