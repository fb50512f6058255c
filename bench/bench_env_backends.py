"""Does pdlor/ToolAssembly-v0 behave the same through the daemon as in process?

For every seed and fixed stiffness action: one whole episode (``max_episode_steps``, or until it
ends) in process, and one through a spawned lockstep daemon (its simulated UR10 and F/T sensor,
the contact cell hosted by its world) for each ``--ticks-per-query``, each its own daemon (one
client at a time steps a lockstep world). Prints each episode's steps, failure, success, peak
|F| and |T| and mean |Fz| (``info["episode_stats"]``), then per backend: failures, the median
and largest difference of peak |F| from in process, and the lateral ripple in contact: the RMS
of the lateral force's deviation from its 32 ms moving mean over the 2 ms samples after the
first contact (|Fz| > 2 N), median over the episodes (the samples the task's own checks see:
every tick in process and at 1 tick per query; not reported at more ticks per query).

    .venv/bin/python bench/bench_env_backends.py [--task single-tool] [--one-peg] [--seeds 1,2,3]
        [--actions 0.3,0.5,0.8] [--ticks-per-query 1,10] [--arm-limits-scale 10]
        [--damping-min 300,3] [--aligned] [--daemon-sim JSON]

An action is one number (all six axes) or six joined by ``:`` (``0.1:0.1:0.3:0:0:0``).
``--damping-min T,R``: the admittance's damping floor for translation and rotation (N*s/m,
N*m*s/rad) in both backends (default: ``AdmittanceConfig``'s). ``--aligned``: no hand-off error
(the pegs go straight in). Wall time: about 1 s per in-process episode and 2-4 s per daemon
episode, plus 2-3 s per daemon start.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _action(text: str) -> np.ndarray:
    parts = [float(v) for v in text.split(":")]
    if len(parts) == 1:
        return np.full(6, parts[0])
    if len(parts) != 6:
        raise SystemExit(f"an action is 1 or 6 numbers, got {text!r}")
    return np.asarray(parts)


SAMPLES: list[np.ndarray] = []
"""Every external wrench the task's checks see (StepAccumulator.add), for the ripple figure."""


def _record_samples() -> None:
    from pdlor.learning.envs.tool_assembly import StepAccumulator

    add = StepAccumulator.add

    def recording_add(self, ext: np.ndarray) -> bool:  # noqa: ANN001
        SAMPLES.append(np.array(ext, dtype=np.float64))
        return add(self, ext)

    StepAccumulator.add = recording_add  # both backends check their samples through it


def lateral_ripple_n(samples: list[np.ndarray]) -> float:
    """RMS of |(Fx, Fy) - their 16-sample moving mean| after the first |Fz| > 2 N (N)."""
    w = np.asarray(samples)
    if len(w) == 0:
        return float("nan")
    hit = np.nonzero(np.abs(w[:, 2]) > 2.0)[0]
    if len(hit) == 0 or len(w) - hit[0] < 48:
        return float("nan")
    lat = w[hit[0]:, :2]
    k = np.ones(16) / 16.0
    mean = np.stack([np.convolve(lat[:, i], k, mode="valid") for i in range(2)], axis=1)
    dev = lat[8:8 + len(mean)] - mean
    return float(np.sqrt(np.mean(np.sum(dev * dev, axis=1))))


def episode(env, seed: int, action: np.ndarray) -> tuple[dict, np.ndarray, float]:  # noqa: ANN001
    """(the episode's stats, its Fz at the end of each policy step in N, its lateral ripple)."""
    env.reset(seed=seed)
    SAMPLES.clear()
    fz = []
    while True:
        obs, _, term, trunc, info = env.step(action)
        fz.append(float(obs["observation"][8]) * env.cfg.force_limit_n)
        if term or trunc:
            return info["episode_stats"], np.asarray(fz), lateral_ripple_n(SAMPLES)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="single-tool", choices=["single-tool", "multi-tool"])
    p.add_argument("--one-peg", action="store_true", help="one peg at the flange centre (default: the three)")
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--actions", default="0.3,0.5,0.8")
    p.add_argument("--ticks-per-query", default="1,10")
    p.add_argument("--arm-limits-scale", type=float, default=None, help="daemon_arm_limits_scale (default: the env's)")
    p.add_argument("--damping-min", default=None, help="T,R or X,Y,Z,RX,RY,RZ: the admittance damping floor (N*s/m, N*m*s/rad)")
    p.add_argument("--aligned", action="store_true", help="no hand-off error")
    p.add_argument("--daemon-sim", default=None, metavar="JSON",
                   help='extra [sim] keys of the spawned daemon, e.g. \'{"servo_accel_limit_rad_s2": 150}\'')
    a = p.parse_args()

    from pdlor.control.admittance import AdmittanceConfig
    from pdlor.learning.envs.tool_assembly import ToolAssemblyEnv

    seeds = [int(s) for s in a.seeds.split(",")]
    actions = [(s, _action(s)) for s in a.actions.split(",")]
    tpqs = [int(t) for t in a.ticks_per_query.split(",")]
    _record_samples()
    kw: dict = {"one_peg": a.one_peg}
    adm = AdmittanceConfig()
    if a.damping_min is not None:
        v = [float(x) for x in a.damping_min.split(",")]
        if len(v) not in (2, 6):
            p.error("--damping-min takes T,R or X,Y,Z,RX,RY,RZ")
        import dataclasses

        adm = dataclasses.replace(adm, damping_min=tuple(v) if len(v) == 6 else (v[0],) * 3 + (v[1],) * 3)
    kw["admittance"] = adm
    if a.aligned:
        kw.update(handoff_position_error_m=0.0, handoff_orientation_error_rad=0.0)
    dkw: dict = {} if a.arm_limits_scale is None else {"daemon_arm_limits_scale": a.arm_limits_scale}
    if a.daemon_sim is not None:
        import json

        dkw["daemon_sim_overrides"] = json.loads(a.daemon_sim)
    print(f"{a.task}, {'one peg' if a.one_peg else 'three pegs'}{', aligned' if a.aligned else ''}; "
          f"damping floor {', '.join(f'{b:g}' for b in adm.damping_min)} (N*s/m x3, N*m*s/rad x3)"
          + (f"; arm limits x{a.arm_limits_scale:g}" if a.arm_limits_scale is not None else "")
          + (f"; daemon [sim] {a.daemon_sim}" if a.daemon_sim is not None else ""))
    envs = {"in process": ToolAssemblyEnv(a.task, **kw)}
    try:
        for n in tpqs:
            # each its own daemon: one client at a time steps a lockstep world
            e = ToolAssemblyEnv(a.task, backend="daemon", daemon_ticks_per_query=n, **kw, **dkw)
            envs[f"daemon, {n} tick{'s' if n > 1 else ''}/query"] = e
        res: dict[str, list[dict]] = {k: [] for k in envs}
        traces: dict[str, list[np.ndarray]] = {k: [] for k in envs}
        ripple: dict[str, list[float]] = {k: [] for k in envs}
        t0 = time.perf_counter()
        for seed in seeds:
            for text, act in actions:
                for name, env in envs.items():
                    s, fz, rip = episode(env, seed, act)
                    res[name].append(s)
                    traces[name].append(fz)
                    ripple[name].append(rip)
                    print(f"  seed {seed} action {text:>5s}  {name:24s} steps {s['steps']:3.0f} "
                          f"{'FAILED ' if s['failure'] else 'success' if s['success'] else 'neither'} "
                          f"peak |F| {s['peak_f_n']:6.1f} N  peak |T| {s['peak_t_nm']:5.2f} N*m  "
                          f"mean |Fz| {s['mean_abs_fz_n']:5.1f} N", flush=True)
        ref = np.array([s["peak_f_n"] for s in res["in process"]])
        print(f"summary ({len(ref)} episodes per backend, {time.perf_counter() - t0:.0f} s):")
        for name, rs in res.items():
            fails = sum(1 for s in rs if s["failure"])
            succ = sum(1 for s in rs if s["success"])
            d = np.abs(np.array([s["peak_f_n"] for s in rs]) - ref)
            extra = ""
            if name != "in process":
                extra = f", peak |F| off in process by median {np.median(d):.1f} N, at most {d.max():.1f} N"
                # Fz step by step over the steps both episodes ran: the first 10 (the first
                # impact), then the rest
                first, rest = [], []
                for fa, fb in zip(traces["in process"], traces[name], strict=True):
                    n = min(len(fa), len(fb))
                    dd = np.abs(fa[:n] - fb[:n])
                    first.append(dd[:10].max(initial=0.0))
                    if n > 10:
                        rest.append(dd[10:])
                r = np.concatenate(rest) if rest else np.zeros(1)
                extra += (f"; Fz per step off by at most {max(first):.1f} N in steps 1-10, then "
                          f"mean {r.mean():.2f} N, at most {r.max():.1f} N")
            per_tick = name == "in process" or name.startswith("daemon, 1 tick/")
            rip = [r for r in ripple[name] if np.isfinite(r)]
            if per_tick and rip:
                extra += f"; lateral ripple in contact median {np.median(rip):.2f} N (max {max(rip):.2f})"
            print(f"  {name:24s} failures {fails}/{len(rs)}, successes {succ}/{len(rs)}{extra}")
    finally:
        for env in reversed(list(envs.values())):
            env.close()


if __name__ == "__main__":
    main()
