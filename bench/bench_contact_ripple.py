"""The daemon backend's lateral force ripple in contact, and the arm motion behind it.

One episode per seed and fixed stiffness action through a spawned lockstep daemon (one peg by
default, one query per tick). Every 2 ms reply is recorded: the external wrench at the sensor
(as the task sees it) and tool0's position from the daemon's joint state (FK, base frame).
After the first contact (|Fz| > 2 N) it prints, for the deviations from a 32 ms moving mean:

* the lateral force ripple (RMS of |(Fx, Fy)|, N) and the tilt torque ripple (|(Tx, Ty)|, N*m);
* tool0's lateral jitter (RMS, um) and the ratio force / jitter (N/m): the impedance the arm's
  motion meets (the contact cell's drive, 2e5 N/m and 500 N*s/m, when the peg is stuck);
* the joints' jitter (RMS over the six, urad);
* the strongest frequencies of the Fx deviation and its correlation with tool0's x deviation.

    .venv/bin/python bench/bench_contact_ripple.py [--seeds 1,2] [--actions 0.5,0.3] [--three-pegs]
        [--damping-min X,Y,Z,RX,RY,RZ] [--steps 100] [--daemon-sim JSON]
"""

from __future__ import annotations

import argparse

import numpy as np


def deviation(x: np.ndarray, w: int = 16) -> np.ndarray:
    """``x`` (n x d) minus its ``w``-sample moving mean (the centred samples)."""
    k = np.ones(w) / w
    mean = np.stack([np.convolve(x[:, i], k, mode="valid") for i in range(x.shape[1])], axis=1)
    return x[w // 2:w // 2 + len(mean)] - mean


def rms(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="1,2")
    p.add_argument("--actions", default="0.5,0.3", help="one fixed action (all six axes) per seed")
    p.add_argument("--three-pegs", action="store_true", help="the default task's three pegs (default: one)")
    p.add_argument("--damping-min", default=None, help="X,Y,Z,RX,RY,RZ: the admittance damping floor")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--daemon-sim", default=None, metavar="JSON",
                   help='extra [sim] keys of the spawned daemon, the hosted cell\'s under "contact_cell_config", '
                        'e.g. \'{"contact_cell_config": {"friction": 0.1}}\'')
    a = p.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    actions = [float(s) for s in a.actions.split(",")]
    if len(actions) != len(seeds):
        p.error("--actions needs one value per seed")

    from pdlor.control.admittance import AdmittanceConfig
    from pdlor.learning.envs import daemon_backend
    from pdlor.learning.envs.tool_assembly import ToolAssemblyEnv

    adm = AdmittanceConfig()
    if a.damping_min is not None:
        v = tuple(float(x) for x in a.damping_min.split(","))
        if len(v) != 6:
            p.error("--damping-min takes six values")
        adm = AdmittanceConfig(damping_min=v)
    rec: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    query = daemon_backend.DaemonBackend._query

    def recording_query(self, n, cmd=None):  # noqa: ANN001, ANN202
        r = query(self, n, cmd)
        rec.append((np.array(r.arm.tcp_pose_b[:3]), np.array(self._ext_ft(r)), np.array(r.arm.q_rad)))
        return r

    daemon_backend.DaemonBackend._query = recording_query
    print(f"daemon backend, {'three pegs' if a.three_pegs else 'one peg'}, 1 query per tick, damping floor "
          + ", ".join(f"{b:g}" for b in adm.damping_min))
    kw = {}
    if a.daemon_sim is not None:
        import json

        kw["daemon_sim_overrides"] = json.loads(a.daemon_sim)
        print(f"  daemon [sim] {a.daemon_sim}")
    env = ToolAssemblyEnv(task="single-tool", backend="daemon", one_peg=not a.three_pegs, admittance=adm, **kw)
    try:
        for seed, act in zip(seeds, actions, strict=True):
            env.reset(seed=seed)
            rec.clear()
            for _ in range(a.steps):
                _, _, term, trunc, _ = env.step(np.full(6, act))
                if term or trunc:
                    break
            pos = np.array([r[0] for r in rec])
            w = np.array([r[1] for r in rec])
            q = np.array([r[2] for r in rec])
            hit = np.nonzero(np.abs(w[:, 2]) > 2.0)[0]
            if len(hit) == 0 or len(w) - hit[0] < 64:
                print(f"  seed {seed} action {act:g}: too little contact to measure")
                continue
            h = hit[0]
            df, dt, dp, dq = (deviation(x[h:]) for x in (w[:, :2], w[:, 3:5], pos[:, :2], q))
            f_rms, p_rms = rms(df), rms(dp)
            x = df[:, 0]
            spec = np.abs(np.fft.rfft(x * np.hanning(len(x))))
            freq = np.fft.rfftfreq(len(x), 0.002)
            peaks = ", ".join(f"{freq[i]:.0f}" for i in np.argsort(spec)[-4:][::-1])
            corr = float(np.corrcoef(df[:, 0], dp[:, 0])[0, 1])
            print(f"  seed {seed} action {act:g}: lateral force ripple {f_rms:.3f} N, tilt torque ripple "
                  f"{rms(dt):.4f} N*m, tool0 lateral jitter {p_rms * 1e6:.2f} um (force / jitter "
                  f"{f_rms / max(p_rms, 1e-12):.3g} N/m), joint jitter {rms(dq) * 1e6:.2f} urad; Fx "
                  f"deviation strongest at {peaks} Hz, correlation with tool0 x {corr:.2f} ({len(x)} samples)")
    finally:
        env.close()
        daemon_backend.DaemonBackend._query = query


if __name__ == "__main__":
    main()
