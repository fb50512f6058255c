"""``ToolAssemblyEnv(backend="daemon")``: the same task through a lockstep ``pdlor daemon`` over
Zenoh (hardware-in-the-loop: the daemon's 500 Hz control loop, its safety supervisor and its
simulated UR10 + F/T + the contact cell hosted by its world).

What runs where
---------------
* This process: the task (:class:`~pdlor.learning.envs.tool_assembly.EpisodeTask`: seeded tool
  and hand-off sampling, the insertion drive, the scripted offset, peg depths, reward, stats:
  the same code as the in-process backend) and a :class:`pdlor.client.RobotClient`.
* The daemon (``--clock lockstep``, ``[sim] contact_cell = true``): per 2 ms tick it reads the
  simulated arm and F/T sensor, runs the ``ControlPipeline`` in ADMITTANCE mode (wrench
  compensation, safety, the admittance controller about the ``flange`` frame, IK, ruckig),
  servos the arm and steps its world: two 1 ms physics steps, each of which drives the contact
  cell's flange to the arm's flange pose (forward kinematics of the simulated joints) and adds the
  cell's contact wrench to the F/T reading.

Episode protocol (everything through ``RobotClient``; only ``step`` and ``reset`` queries, so
the order of commands and ticks is fixed)
------------------------------------------------------------------------------------------
1. ``reset`` query: world back to its initial state (contact cell rebuilt) with tool0 at the
   hand-off pose (daemon IK from home), latched stops cleared, pipeline re-referenced.
2. ``step(1, SelectController(POSITION))`` (hold), 24 more hold ticks (the teleported arm's
   drives take the load), then ``step(1, SelectController(ADMITTANCE))``: 52 ms of settling in
   all; the admittance reference is the commanded flange pose (the hand-off pose). Episodes are
   reproducible bit for bit: the same seed and actions give the same observations, rewards and
   infos whatever ran before (the reset restores the configured stiffness, its F/T reading is
   the payload's weight rather than PyBullet's last reaction, and the simulated UR times its
   motions in whole physics steps).
3. Each policy step (``n_ctrl`` = 10 ticks): the first query carries ``Stiffness(action)``
   (1 tick); the following queries carry ``TargetPose`` = the task's reference (insertion path
   + scripted offset) at the query's last tick, sent only when it changed. With
   ``ticks_per_query = 1`` every tick is its own query: the env sees the wrench of every control
   step (failure check, peaks and means exactly as in process). With a larger value the ticks
   are batched (10: one 1-tick query + one 9-tick query per policy step, about 2x fewer round
   trips); failure is then checked on the samples the replies carry, the daemon's own safety
   supervisor (latched stop = failure) watches the ticks in between.

Frames: the task's cell frame is mapped rigidly onto the daemon's base frame per episode:
``T_base_X = M @ T_cell_X`` with ``M = T_base_tool_k (z up) @ inv(T_cell_tool)`` so that the
episode's tool (with its multi-tool jitter) lands on the daemon world's tool flange ``k``. The
daemon world's tools do not move; the jitter is a yaw about the vertical plus a horizontal shift,
so gravity and every relative pose (hence contact) are those of the in-process episode, and the
observation and goals are identical functions of the relative poses. Tool poses come from the
daemon's ``info`` reply (``hardware_info.tool_poses_b``).

Differences from the in-process backend (the two are not bit-identical):
* The admittance command goes through IK, ruckig (UR10 jerk limits) and the simulated UR10's
  servo and joint motors before it reaches the cell; in process it drives the cell's flange
  directly. The arm lags its command by a few ms.
* The wrench in the observation is the daemon's F/T reading (``WRENCH.wrench_ft``, the world's
  sensor: PyBullet's joint reaction of the arm's 0.425 kg tool + the cell's contact wrench) minus
  the tool's weight at the measured orientation (:func:`~pdlor.sim_hardware.world.world_payload_ft`); in process it is the
  cell's reading minus the cell payload's weight. (Not ``wrench_ctrl``: in a step reply that is
  the pipeline's input of the last tick, one tick older than ``wrench_ft`` and the arm state.)
* The flange pose (observation, peg depths, success) is forward kinematics of the daemon's
  measured joints; the cell's flange follows it through its 2e5 N/m drive spring (0.1 mm at
  20 N); in process it is the cell's flange.
* The reference reaches each tick's target within that tick (the spawned daemon's
  ``reference_speed_m_s`` = 0.25 m/s); the first tick of a policy step carries the stiffness, so
  the reference advances one tick later there (0.03 mm at 15 mm/s).
* The daemon's force/torque limits are 1.5x the task's (backstop); the task's own limits decide.
* ``arm_limits_scale`` (default 10) multiplies ruckig's UR10 joint acceleration/jerk limits in
  the spawned daemon (joint speed limits kept). At 1 (the UR10's 10-15 rad/s^2, 1000-1500
  rad/s^3) the arm cannot follow the task's admittance (2 kg virtual mass against the cell's 2e5
  N/m drive spring) on the tool face and the torque limit ends the episode; at 100 the simulated
  UR's own servo limit (15 rad/s^2, not scaled) makes the arm ring; 10 follows the in-process
  force trace on the face and inserts aligned pegs (figures in the README, Assembly tasks,
  Backends).
* The loop through the arm lags its command by about 0.9 ms more than in process (ruckig's
  stream follower, the simulated UR's servo and motors); the admittance's damping floor (400
  N*s/m, :mod:`pdlor.control.admittance`) covers that against the cell's drive spring. With
  the former 150 N*s/m the face contact fell into a 60 Hz limit cycle, started by whatever
  small perturbation came first (the ``ticks_per_query`` cadence of the target poses, for
  one); at 300 it rippled laterally.

Spawned daemon: ``spawn=True`` (default when no endpoint is given) runs ``python -m pdlor.cli
daemon --config <generated TOML>`` (:func:`daemon_config_toml`) on a free loopback port and stops
it (SIGTERM, then SIGKILL after 10 s) on :meth:`DaemonBackend.close`. An external daemon must run
an equivalent configuration (write it with :func:`daemon_config_toml`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import weakref
from typing import Any

import numpy as np

from pdlor.control.smoothing import UR10_SMOOTH_A_MAX_RAD_S2, UR10_SMOOTH_J_MAX_RAD_S3
from pdlor.errors import ConfigError, LifecycleError, NotConnectedError
from pdlor.geometry import matrix_to_quat, quat_to_matrix
from pdlor.learning.envs.tool_assembly import EpisodeTask, StepAccumulator, ToolAssemblyConfig

_RX_PI = np.diag([1.0, -1.0, -1.0, 1.0])
SAFETY_LIMIT_FACTOR = 1.5
"""The spawned daemon's force/torque limits are this multiple of the task's (a backstop)."""
REFERENCE_SPEED_M_S = 0.25
"""Spawned daemon: reference speed limit (0.5 mm per tick: each tick's target is reached)."""
REFERENCE_SPEED_RAD_S = 5.0
"""Spawned daemon: reference angular speed limit (10 mrad per tick)."""
SETTLE_TICKS = 25
"""Ticks (50 ms) the arm holds in POSITION mode after a reset before the episode starts (the
teleported arm's joint drives settle under the payload's weight)."""
DEFAULT_ARM_LIMITS_SCALE = 10.0
"""Default factor on the UR10's ruckig joint acceleration and jerk limits in the spawned daemon."""


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ConfigError(f"cannot write {v!r} to TOML")


def _toml(tables: dict[str, dict[str, Any]]) -> str:
    out = []
    for name, kv in tables.items():
        out.append(f"[{name}]")
        out.extend(f"{k} = {_toml_value(v)}" for k, v in kv.items())
        out.append("")
    return "\n".join(out)


def daemon_sim_config(cfg: ToolAssemblyConfig) -> Any:
    """The :class:`~pdlor.sim_hardware.world.SimWorldConfig` of a daemon for this task: the
    contact cell hosted with the task's physics and hole geometry, the task's tools on the rack
    (``n_tools`` at ``rack_spacing_m``, centred; one for 'single-tool'), the task's peg layout."""
    from pdlor.sim_hardware.contact_cell import ContactCellConfig
    from pdlor.sim_hardware.tool_geometry import PegHoleGeometry
    from pdlor.sim_hardware.world import SimWorldConfig, ToolPlacement

    n = cfg.n_tools if cfg.task == "multi-tool" else 1
    if n > 5 or (n - 1) * cfg.rack_spacing_m > 0.45:
        raise ConfigError("the daemon's rack holds at most 5 tools within 0.45 m")
    tools = tuple(ToolPlacement((i - (n - 1) / 2.0) * cfg.rack_spacing_m) for i in range(n))
    base = SimWorldConfig()
    tg = base.tool_geometry
    if cfg.one_peg:
        tg = dataclasses.replace(tg, peg_positions_m=((0.0, 0.0),))
    return dataclasses.replace(
        base, tools=tools, tool_geometry=tg, contact_cell=True,
        contact_cell_config=ContactCellConfig(
            time_step_s=cfg.time_step_s, solver_iterations=cfg.solver_iterations,
            solver_residual_threshold_m_s=cfg.solver_residual_threshold_m_s),
        contact_cell_geometry=PegHoleGeometry(polygon_sides=cfg.hole_polygon_sides))


def daemon_config_toml(cfg: ToolAssemblyConfig, robot_id: str = "ur10",
                       listen: str = "tcp/127.0.0.1:7447",
                       sim_overrides: dict[str, Any] | None = None,
                       arm_limits_scale: float = DEFAULT_ARM_LIMITS_SCALE) -> str:
    """The daemon configuration (TOML) this backend expects: lockstep, simulated hardware with
    the contact cell (:func:`daemon_sim_config`), no camera, ``rate_hz = 1 / control_dt_s``,
    the task's admittance parameters, the world's payload in the wrench processing, a reference
    speed that reaches each tick's target, force/torque limits at 1.5x the task's. Run it with
    ``pdlor daemon --config FILE``. ``sim_overrides``: further scalar keys of the ``[sim]`` table
    (e.g. ``joint_position_gain``), and under ``contact_cell_config`` a table of keys of the hosted
    cell's :class:`~pdlor.sim_hardware.contact_cell.ContactCellConfig` (e.g. ``friction``).
    ``arm_limits_scale``: factor on the UR10's ruckig joint
    acceleration / jerk limits (10-15 rad/s^2, 1000-1500 rad/s^3; joint speed limits kept): the
    in-process task drives the cell with the admittance command itself, and with the UR10's limits
    in the loop the task's admittance (2 kg virtual mass) bounces on the tool face; see
    the README (Assembly tasks, Backends) for what 1, 10 and 100 do."""
    if not (arm_limits_scale >= 1.0 and np.isfinite(arm_limits_scale)):
        raise ConfigError(f"arm_limits_scale must be >= 1, got {arm_limits_scale!r}")
    from pdlor.sim_hardware.world import world_payload_ft

    sim = daemon_sim_config(cfg)
    mass, com = world_payload_ft(sim)
    overrides = dict(sim_overrides or {})
    cell_overrides = overrides.pop("contact_cell_config", None) or {}
    if not isinstance(cell_overrides, dict):
        raise ConfigError(f"sim_overrides['contact_cell_config'] must be a table, got {cell_overrides!r}")
    adm = {f.name: getattr(cfg.admittance, f.name) for f in dataclasses.fields(cfg.admittance)}
    tables: dict[str, dict[str, Any]] = {
        "daemon": {"robot_id": robot_id, "listen": [listen], "clock": "lockstep", "hardware": "sim",
                   "rate_hz": 1.0 / cfg.control_dt_s, "camera": False, "lockstep_camera": "off",
                   "zero_ft_on_start": True},
        "pipeline": {"control_dt_s": cfg.control_dt_s, "controlled_frame": "flange",
                     "reference_speed_m_s": REFERENCE_SPEED_M_S,
                     "reference_speed_rad_s": REFERENCE_SPEED_RAD_S},
        "pipeline.admittance": adm,
        "pipeline.smoother": {"a_max_rad_s2": [arm_limits_scale * v for v in UR10_SMOOTH_A_MAX_RAD_S2],
                              "j_max_rad_s3": [arm_limits_scale * v for v in UR10_SMOOTH_J_MAX_RAD_S3]},
        "pipeline.wrench": {"payload_mass_kg": mass, "payload_com_ft_m": list(com)},
        "pipeline.safety": {"force_limit_n": SAFETY_LIMIT_FACTOR * cfg.force_limit_n,
                            "torque_limit_nm": SAFETY_LIMIT_FACTOR * cfg.torque_limit_nm},
        "sim": {"contact_cell": True,
                "tools": [{"x_m": t.x_m, "y_m": t.y_m, "yaw_rad": t.yaw_rad} for t in sim.tools],
                **overrides},
        "sim.tool_geometry": {"peg_positions_m": [list(p) for p in sim.tool_geometry.peg_positions_m]},
        "sim.contact_cell_config": {
            "time_step_s": sim.contact_cell_config.time_step_s,
            "solver_iterations": sim.contact_cell_config.solver_iterations,
            "solver_residual_threshold_m_s": sim.contact_cell_config.solver_residual_threshold_m_s,
            **cell_overrides},
        "sim.contact_cell_geometry": {"polygon_sides": sim.contact_cell_geometry.polygon_sides},
    }
    return _toml(tables)


def _stop_process(p: subprocess.Popen[bytes] | None, tmpdir: str | None) -> None:
    """SIGTERM the spawned daemon, SIGKILL after 10 s; remove its folder (also at exit)."""
    if p is not None and p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5.0)
    if tmpdir is not None:
        shutil.rmtree(tmpdir, ignore_errors=True)


def _pose7(T: np.ndarray) -> np.ndarray:
    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])


class DaemonBackend(EpisodeTask):
    """The tool assembly task through a lockstep daemon; see the module docstring."""

    def __init__(self, cfg: ToolAssemblyConfig, endpoint: str | None = None, robot_id: str = "ur10",
                 spawn: bool | None = None, ticks_per_query: int = 1,
                 connect_timeout_s: float = 60.0, sim_overrides: dict[str, Any] | None = None,
                 arm_limits_scale: float = DEFAULT_ARM_LIMITS_SCALE) -> None:
        super().__init__(cfg)
        from pdlor import messages as m
        from pdlor.client import RobotClient
        from pdlor.kinematics import UR10Kinematics

        if ticks_per_query < 1:
            raise ConfigError(f"ticks_per_query must be >= 1, got {ticks_per_query}")
        if not (arm_limits_scale >= 1.0 and np.isfinite(arm_limits_scale)):
            raise ConfigError(f"arm_limits_scale must be >= 1, got {arm_limits_scale!r}")
        self._m = m
        self.ticks_per_query = int(ticks_per_query)
        self.spawn = endpoint is None if spawn is None else bool(spawn)
        if not self.spawn and endpoint is None:
            raise ConfigError("backend='daemon' needs daemon_endpoint or spawn_daemon=True")
        self.sim_overrides = dict(sim_overrides or {})
        self.arm_limits_scale = float(arm_limits_scale)
        self.proc: subprocess.Popen[bytes] | None = None
        self._tmpdir: str | None = None
        self._log_path: str | None = None
        self.robot: Any = None
        if self.spawn:
            if endpoint is None:
                endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
            self._start_daemon(robot_id, endpoint)
        self.endpoint = endpoint
        try:
            self.robot = RobotClient.connect(robot_id, [endpoint], timeout_s=connect_timeout_s)
            self._check_daemon(self._info_once_released())
        except BaseException as e:
            tail = self._log_tail()
            self.close()
            if isinstance(e, NotConnectedError) and tail:
                raise NotConnectedError(f"{e}; daemon log:\n{tail}") from e
            raise
        from pdlor.control.wrench import WrenchProcessor, WrenchProcessorConfig
        from pdlor.sim_hardware.world import world_payload_ft

        mass, com = world_payload_ft(daemon_sim_config(cfg))
        self._wp = WrenchProcessor(WrenchProcessorConfig(payload_mass_kg=mass, payload_com_ft_m=com))
        self.kin = UR10Kinematics(tool=self.tool_geometry)
        q0 = np.zeros(6)
        self.T_tool0_flange = np.linalg.inv(self.kin.fk(q0, "tool0")) @ self.kin.fk(q0, "flange")
        self.T_flange_tool0 = np.linalg.inv(self.T_tool0_flange)
        self.M = np.eye(4)
        self.M_inv = np.eye(4)
        self._last_target: np.ndarray | None = None
        self._last_reply: Any = None
        self.stats = {"queries": 0, "ticks": 0}

    # ------------------------------------------------------------------ daemon process
    def _start_daemon(self, robot_id: str, endpoint: str) -> None:
        self._tmpdir = tempfile.mkdtemp(prefix="pdlor_env_daemon_")
        path = os.path.join(self._tmpdir, "daemon.toml")
        with open(path, "w") as f:
            f.write(daemon_config_toml(self.cfg, robot_id, endpoint, self.sim_overrides, self.arm_limits_scale))
        self._log_path = os.path.join(self._tmpdir, "daemon.log")
        log = open(self._log_path, "wb")  # noqa: SIM115 - the child keeps writing to it
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "pdlor.cli", "daemon", "--config", path],
                                         stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        finally:
            log.close()
        # stops the daemon even if the env is never closed (garbage collection, interpreter exit)
        self._finalizer = weakref.finalize(self, _stop_process, self.proc, self._tmpdir)

    def _log_tail(self, n: int = 3000) -> str:
        if self._log_path is None or not os.path.exists(self._log_path):
            return ""
        with open(self._log_path, "rb") as f:
            return f.read()[-n:].decode(errors="replace")

    def _info_once_released(self, wait_s: float = 0.5) -> dict[str, Any]:
        """The daemon's info; while it shows another connected holder of the world, asked again
        for up to ``wait_s`` (a holder that just closed its client may still be listed: its
        liveliness token is withdrawn asynchronously)."""
        deadline = time.monotonic() + wait_s
        while True:
            info = self.robot.info()
            world = (info.get("lockstep") or {}).get("world") or {}
            if not world.get("holder_connected") or time.monotonic() >= deadline:
                return info
            time.sleep(0.02)

    def _check_daemon(self, info: dict[str, Any]) -> None:
        problems = []
        if info.get("clock") != "lockstep":
            problems.append(f"clock {info.get('clock')!r} (need lockstep)")
        if info.get("hardware") != "sim":
            problems.append(f"hardware {info.get('hardware')!r} (need sim)")
        rate = float(info.get("rate_hz", 0.0))
        if abs(rate * self.cfg.control_dt_s - 1.0) > 1e-9:
            problems.append(f"rate_hz {rate} (need {1.0 / self.cfg.control_dt_s})")
        if info.get("controlled_frame") != "flange":
            problems.append(f"controlled_frame {info.get('controlled_frame')!r} (need flange)")
        poses = (info.get("hardware_info") or {}).get("tool_poses_b") or {}
        tools = [np.asarray(poses[k], dtype=np.float64) for k in sorted(
            (k for k in poses if k.startswith("tool_flange")), key=lambda k: int(k[len("tool_flange"):]))]
        if len(tools) < self.n_tools:
            problems.append(f"{len(tools)} tool flanges in the daemon's world (need {self.n_tools})")
        world = (info.get("lockstep") or {}).get("world") or {}
        if world.get("holder_connected"):
            # One client at a time steps a lockstep world: say so now, not at the first reset.
            raise LifecycleError(f"daemon's world is held by client {world.get('holder')}, which is still "
                                 "connected (one client at a time steps a lockstep daemon; close it, or "
                                 "spawn a daemon for this env)")
        if problems:
            raise ConfigError("daemon not usable for ToolAssembly: " + "; ".join(problems)
                              + " (start it with the config of daemon_config_toml())")
        # daemon tool k for task tool i: the same index, or the middle one for a single tool
        self._world_tools_up = [T @ _RX_PI for T in tools]
        self._world_tool_for = ([len(tools) // 2] if self.n_tools == 1 and len(tools) != 1
                                else list(range(self.n_tools)))

    # ------------------------------------------------------------------ frames
    def _to_base(self, T_cell: np.ndarray) -> np.ndarray:
        return self.M @ T_cell

    def _from_base(self, T_base: np.ndarray) -> np.ndarray:
        return self.M_inv @ T_base

    def _flange_cell(self, arm: Any) -> np.ndarray:
        return self._from_base(self.kin.fk(np.asarray(arm.q_rad), "flange"))

    def _ext_ft(self, reply: Any) -> np.ndarray:
        """External wrench at the sensor origin, sensor axes (N, N*m): the reply's F/T reading
        (``wrench_ft``, read after the tick's physics, like the arm state) minus the weight of
        the world's payload at the reported sensor orientation. (The reply's ``wrench_ctrl`` is
        the pipeline's input of the tick, computed from the previous tick's reading.)"""
        R_b_ft = quat_to_matrix(np.asarray(reply.arm.tcp_pose_b[3:7], dtype=np.float64))  # = tool0 axes
        self._wp.process(np.asarray(reply.wrench.wrench_ft, dtype=np.float64), R_b_ft, self.cfg.control_dt_s)
        return self._wp.external_ft

    # ------------------------------------------------------------------ episode
    def reset_episode(self, rng: np.random.Generator) -> None:
        m = self._m
        T_start = self.sample_episode(rng)
        k = self._world_tool_for[self.tool_index]
        self.M = self._world_tools_up[k] @ np.linalg.inv(self.T_tool)
        self.M_inv = np.linalg.inv(self.M)
        T_tool0 = self._to_base(T_start) @ self.T_flange_tool0
        self.robot.reset_world(pose_b=_pose7(T_tool0))
        # Hold in POSITION mode while the teleported arm's drives take the load.
        r = self._query(1, m.SelectController(int(m.ControllerMode.POSITION)))
        r = self._query(SETTLE_TICKS - 1)
        if r.safety.latched:  # a stop the settling tripped (none is expected)
            self._query(1, m.ResetProtectiveStop())
        self._last_reply = self._query(1, m.SelectController(int(m.ControllerMode.ADMITTANCE)))
        self._last_target = None

    def _query(self, n_ticks: int, command: Any = None) -> Any:
        r = self.robot.step(n_ticks, command)
        self.stats["queries"] += 1
        self.stats["ticks"] += n_ticks
        return r

    def _target_command(self) -> tuple[Any, np.ndarray]:
        """(TargetPose for the current reference, or None when it did not change; the reference).
        The caller records the reference as sent only once the daemon took the step: a refused
        target must be sent again, not taken as the daemon's."""
        T = self._reference()
        if self._last_target is not None and np.array_equal(T, self._last_target):
            return None, T
        return self._m.TargetPose(_pose7(self._to_base(T) @ self.T_flange_tool0)), T

    def run_policy_step(self, action: np.ndarray) -> dict[str, Any]:
        m = self._m
        acc = StepAccumulator(self.cfg)
        a = np.clip(np.asarray(action, dtype=np.float64), 0.0, 1.0)
        reply = self._query(1, m.Stiffness(a))
        self._advance_reference()
        done = 1
        failed = acc.add(self._ext_ft(reply)) or reply.safety.latched
        while not failed and done < self.n_ctrl:
            n = min(self.ticks_per_query, self.n_ctrl - done)
            for _ in range(n):
                self._advance_reference()
            cmd, T_sent = self._target_command()
            reply = self._query(n, cmd)
            if cmd is not None:
                self._last_target = T_sent
            done += n
            failed = acc.add(self._ext_ft(reply)) or reply.safety.latched
        acc.failed = acc.failed or bool(reply.safety.latched)
        self._last_reply = reply
        T = self._flange_cell(reply.arm)
        return acc.result(T, self._tip_depths_for(T), self.geometry.peg_length_m, self._tip_offsets_for(T),
                          0.5 * self.geometry.hole_diameter_m)

    def observe(self) -> dict[str, Any]:
        r = self._last_reply
        return {"T_flange": self._flange_cell(r.arm), "wrench_ext_ft": self._ext_ft(r)}

    def set_reference_offset(self, offset_b_m: np.ndarray, rotvec_b_rad: np.ndarray | None = None) -> None:
        """As the in-process backend (cell/base axes of the task frame); sent to the daemon with
        the next tick's target pose."""
        self._store_reference_offset(offset_b_m, rotvec_b_rad)

    def robot_state(self) -> dict[str, np.ndarray]:
        """The flange pose from the daemon's joint state (FK), the task's admittance reference
        (what the daemon was last told; its reference reaches it within a tick) and the peg tips,
        all in the task's cell frame (m)."""
        T = self._flange_cell(self._last_reply.arm)
        ref = self._last_target if self._last_target is not None else self._reference()
        return {"T_flange": T, "T_reference": ref.copy(), "peg_tips": self._peg_tips_for(T)}

    # ------------------------------------------------------------------ teardown
    def close(self) -> None:
        """Close the client; stop the spawned daemon (SIGTERM, SIGKILL after 10 s). Idempotent."""
        if self.robot is not None:
            with contextlib.suppress(Exception):
                self.robot.close()
            self.robot = None
        if self.proc is not None:
            self._finalizer()
            self.proc = None
            self._tmpdir = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


__all__ = ["DaemonBackend", "daemon_config_toml", "daemon_sim_config"]
