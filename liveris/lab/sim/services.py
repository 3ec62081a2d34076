"""The simulators' shells: sim-uav, sim-ris, sim-vna. They speak the real interfaces
(MAVLink 2 on a pty or socket, the board protocol on a pty) so the five services run
against them unchanged, and publish what only a lab would know: motion-capture truth
(mcs/pose), the pattern the board latched (ris/latched), the VNA's S21 (vna/s21)."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from liveris.errors import UsageError
from liveris.kernel.config import MAX_BAUD, host_port, require_positive
from liveris.kernel.declare import ServiceSpec, setting
from liveris.kernel.frames import euler_ned_to_nwu, ned_to_nwu
from liveris.kernel.inbox import wait_until_set
from liveris.kernel.logs import log
from liveris.kernel.options import BusOptions
from liveris.kernel.ris import MAX_ELEMENTS
from liveris.kernel.scenarios import get_scenario
from liveris.kernel.service import Received, Service
from liveris.lab.fakes.flight_controller import FakeFlightController, Kinematics
from liveris.lab.fakes.ris_board import FakeRisBoard
from liveris.lab.fakes.transport import check_pty_link, open_transport
from liveris.lab.sim.paths import flight_trajectory, load_waypoints
from liveris.lab.sim.trajectory import TrajectoryKind, YawMode
from liveris.lab.sim.vehicle import VehicleConfig, VehicleSim
from liveris.lab.sim.vna import VnaConfig, VnaModel
from schemas import keys
from schemas.messages import McsPose, RisLatched, VnaS21, hex_to_bits

SIM_PHASE = keys.SIM_PHASE  # {"phase": ..., "t_ns": ...} on every flight-plan change


def _tuple3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _check_link(link: str) -> None:
    """A settings check (ValueError, named link) of a pty link's path."""
    try:
        check_pty_link(Path(link))
    except UsageError as exc:
        raise ValueError(f"link: {exc}") from None


# --- sim-uav ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SimUavSettings:
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    highres_imu: bool = setting(
        True, flag="--scaled-imu", help="no HIGHRES_IMU, like older flight controllers"
    )
    # Where the flight controller is: a pty (with a symlink at link), or one of these.
    link: str | None = setting(
        None, help="make a pty and a symlink to it at this path (default: a pty, its path printed)"
    )
    device: str | None = setting(None, help="a real serial device instead of a pty")
    udp: str | None = setting(None, metavar="HOST:PORT", help="send to a ground station's udpin")
    tcp: str | None = setting(None, metavar="HOST:PORT", help="listen for a tcp: client")
    baud: int = setting(500000, help="serial line rate of --device")
    seed: int | None = setting(None, help="random seed of the flight (default: vehicle.seed)")
    scenario: str | None = setting(
        None, help="hover below this scenario's RIS target (default: vehicle.target_nwu_m)"
    )
    # What to fly (docs/simulation.md, Trajectories); None: the vehicle table's value.
    trajectory: TrajectoryKind | None = setting(
        None,
        help="after a settling hover: a pass through the target, a circle or a figure 8 "
        "around it, --waypoints, or the --path flown before (default: vehicle.trajectory, "
        "hover)",
    )
    speed_m_s: float | None = setting(
        None, help="cruise speed, 0.2 to 2 m/s (default: vehicle.speed_m_s, 0.5)"
    )
    yaw: YawMode | None = setting(
        None,
        help="fixed: vehicle.yaw_rad, or the waypoints' or recording's yaw; travel: face the "
        "direction of travel (default: vehicle.yaw_mode, fixed)",
    )
    laps: int | None = setting(
        None, help="passes, laps or figures 8 of the trajectory (default: vehicle.laps, 1)"
    )
    waypoints: str | None = setting(
        None,
        metavar="FILE",
        help="CSV or TOML: north_m, west_m, up_m (the RIS centre), optional yaw_deg and "
        "t_s or speed_m_s; implies --trajectory waypoints",
    )
    path: str | None = setting(
        None,
        metavar="FILE",
        help="a recording (.mcap, its mcs/pose) or a DataFlash log (.bin) to fly again; "
        "implies --trajectory recorded",
    )
    mcs_rate_hz: float = 100.0
    mcs_position_noise_m: float = 0.0002  # Vicon: < 0.2 mm RMS
    mcs_attitude_noise_rad: float = 0.0005

    def __post_init__(self) -> None:
        if not (0.1 <= self.mcs_rate_hz <= 1000):
            raise ValueError(f"mcs_rate_hz: must be in [0.1, 1000], got {self.mcs_rate_hz}")
        if self.link is not None:
            _check_link(self.link)
        if sum(x is not None for x in (self.link, self.device, self.udp, self.tcp)) > 1:
            raise ValueError("link: choose one of --link, --device, --udp, --tcp")
        for name in ("udp", "tcp"):
            if getattr(self, name) is not None:
                try:
                    host_port(getattr(self, name))
                except ValueError as exc:
                    raise ValueError(f"{name}: {exc}") from None
        if self.seed is not None and not 0 <= self.seed < 2**63:
            raise ValueError(f"seed: must be in 0..2**63-1, got {self.seed}")
        if not 0 < self.baud <= MAX_BAUD:
            raise ValueError(f"baud: must be in 1..{MAX_BAUD}, got {self.baud}")
        if self.scenario is not None:
            try:
                get_scenario(self.scenario)
            except ValueError as exc:
                raise ValueError(f"scenario: {exc}") from None
        v = self.vehicle_config()  # the vehicle's checks, the flags' values in
        if v.trajectory == "waypoints" and v.waypoints:
            load_waypoints(v.waypoints, v.lever_arm_frd_m)
        if v.trajectory == "recorded" and v.path and not Path(v.path).is_file():
            raise ValueError(f"path (--path): {v.path}: no such file")

    def vehicle_config(self) -> VehicleConfig:
        """The vehicle with the command line's seed, hover target and trajectory over
        its table."""
        v = self.vehicle
        if self.seed is not None:
            v = dataclasses.replace(v, seed=self.seed)
        if self.scenario is not None:
            v = dataclasses.replace(v, target_nwu_m=get_scenario(self.scenario).ris_target_nwu_m)
        given: dict[str, Any] = {
            "trajectory": self.trajectory,
            "speed_m_s": self.speed_m_s,
            "yaw_mode": self.yaw,
            "laps": self.laps,
            "waypoints": self.waypoints,
            "path": self.path,
        }
        if self.trajectory is None and self.waypoints is not None:
            given["trajectory"] = "waypoints"
        if self.trajectory is None and self.path is not None:
            given["trajectory"] = "recorded"
        given = {k: x for k, x in given.items() if x is not None}
        return dataclasses.replace(v, **given) if given else v


class SimUavService(Service):
    """A flight controller flying the vehicle model, plus the motion-capture system."""

    def __init__(self, settings: SimUavSettings, bus: BusOptions) -> None:
        super().__init__("sim-uav", bus)
        self.settings = settings
        vehicle = settings.vehicle_config()
        try:
            trajectory = flight_trajectory(vehicle)
        except ValueError as exc:  # a recording that cannot be flown: read only now
            raise UsageError(str(exc)) from None
        self.sim = VehicleSim(vehicle, trajectory)
        self._lock = threading.Lock()
        s = settings
        try:
            self.transport = open_transport(s.link, s.device, s.baud, s.udp, s.tcp)
        except (OSError, ValueError, OverflowError) as exc:  # SerialException is an OSError
            raise UsageError(f"cannot open the flight controller's link: {exc}") from None
        self.fc = FakeFlightController(self._script, s.highres_imu, transport=self.transport)
        self.rng = np.random.default_rng(vehicle.seed + 1000)
        self.phase = ""

    def _advance(self) -> Any:
        t_s = time.monotonic() - self.fc._boot_t0
        with self._lock:
            self.sim.advance_to(t_s)
            return self.sim.outputs()

    def _script(self, _t_s: float) -> Kinematics:
        o = self._advance()
        return Kinematics(
            _tuple3(o.ekf_position_ned_m),
            _tuple3(o.ekf_velocity_ned_m_s),
            _tuple3(o.ekf_attitude_ned_rad),
            _tuple3(o.imu_accel_body_m_s2),
            _tuple3(o.imu_gyro_body_rad_s),
            _tuple3(o.ekf_rates_body_rad_s),
        )

    def declare(self) -> None:
        self.mcs_pub = self.publisher(keys.MCS_POSE)
        self.phase_pub = self.publisher(SIM_PHASE)
        # Local time of the simulation's t = 0 (the flight controller's boot).
        self.boot_wall_ns = time.time_ns() - round((time.monotonic() - self.fc._boot_t0) * 1e9)
        self.fc.__enter__()
        print(f"sim-uav: flight controller on {self.transport.description}", flush=True)
        self.add_status(
            lambda: {
                "phase": self.phase,
                "trajectory": self.sim.config.trajectory,
                "t_s": round(self.sim.t_s, 3),
                "device": self.transport.description,
                "sent": self.fc.sent,
            }
        )

    def close(self) -> None:
        self.fc.close()
        super().close()

    def run(self) -> None:
        period = 1 / self.settings.mcs_rate_hz
        next_t = time.monotonic()
        s = self.settings
        while not self.stop.is_set():
            o = self._advance()
            if o.phase != self.phase:
                self.phase = o.phase
                log.info("sim-uav: %s at t = %.1f s", o.phase, o.t_s)
                self.put(
                    self.phase_pub,
                    json.dumps(
                        {
                            "phase": o.phase,
                            "t_ns": self.boot_wall_ns + round(o.t_s * 1e9),
                            "boot_ns": self.boot_wall_ns,
                        }
                    ),
                )
            n = self.rng.standard_normal(6)
            att = euler_ned_to_nwu(_tuple3(o.true_attitude_ned_rad))
            self.publish(
                self.mcs_pub,
                McsPose(
                    t_ns=self.boot_wall_ns + round(o.t_s * 1e9),
                    position_nwu_m=_tuple3(
                        np.array(ned_to_nwu(_tuple3(o.true_ris_position_ned_m)))
                        + s.mcs_position_noise_m * n[:3]
                    ),
                    attitude_nwu_rad=_tuple3(np.array(att) + s.mcs_attitude_noise_rad * n[3:]),
                    body_position_nwu_m=ned_to_nwu(_tuple3(o.true_position_ned_m)),
                ),
            )
            next_t += period
            self.stop.wait(max(0.0, next_t - time.monotonic()))


SIM_UAV = ServiceSpec(
    verb="sim-uav",
    summary="simulated ArduPilot flight controller + mocap",
    settings=SimUavSettings,
    table="sim_uav",
    publishes=(keys.MCS_POSE, SIM_PHASE),
    subscribes=(),
    make=SimUavService,
)


# --- sim-ris ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SimRisSettings:
    link: str | None = setting(None, help="symlink to the board's pty at this path")
    n_elements: int = setting(120, help="element count of the board")
    model_wire_time: bool = setting(
        True,
        flag="--no-wire-time",
        help="answer at once (benchmarks: the wire time is reported separately)",
    )
    baud: int = setting(115200, help="wire time is modelled at this rate")
    latency_timer_ms: float = setting(
        0.0, help="FTDI latency timer holding replies back (16 on a stock adapter)"
    )
    processing_ms: float = setting(
        0.2,
        help="the board's time from the command's last byte to the latch (benchmarks: 0, "
        "so the latch is stamped when the last byte is read)",
    )

    def __post_init__(self) -> None:
        if not 1 <= self.n_elements <= MAX_ELEMENTS or self.baud <= 0:
            raise ValueError(f"n_elements, baud: 1..{MAX_ELEMENTS} elements, a positive baud")
        if self.link is not None:  # before anything starts (liveris up checks it too)
            _check_link(self.link)
        require_positive(self, "latency_timer_ms", "processing_ms", allow_zero=True, at_most=1e4)


class SimRisService(Service):
    def __init__(self, settings: SimRisSettings, bus: BusOptions) -> None:
        super().__init__("sim-ris", bus)
        self.board = FakeRisBoard(
            settings.n_elements,
            settings.baud,
            model_wire_time=settings.model_wire_time,
            latency_timer_s=settings.latency_timer_ms / 1e3,
            processing_s=settings.processing_ms / 1e3,
            link=settings.link,
        )

    def declare(self) -> None:
        pub = self.publisher(keys.RIS_LATCHED)
        self.board.on_latch = lambda t_ns, hex_: self.publish(pub, RisLatched(t_ns=t_ns, hex=hex_))
        self.board.__enter__()
        print(f"sim-ris: RIS board on {self.board.device}", flush=True)
        self.add_status(
            lambda: {
                "device": self.board.device,
                "latched": len(self.board.log.latched),
                "dropped_busy": self.board.log.dropped_busy,
                "ignored": self.board.log.ignored,
            }
        )

    def close(self) -> None:
        self.board.close()
        super().close()

    def run(self) -> None:
        wait_until_set(self.stop)


SIM_RIS = ServiceSpec(
    verb="sim-ris",
    summary="simulated RIS board on a pty",
    settings=SimRisSettings,
    table="sim_ris",
    publishes=(keys.RIS_LATCHED,),
    subscribes=(),
    make=SimRisService,
)


# --- sim-vna ------------------------------------------------------------------------
class SimVnaService(Service):
    """The VNA sweeps what the board held and where the RIS was at the sweep's time.
    Latches and poses reach this process over the bus a little late, so each sweep is
    computed ``SWEEP_LAG_NS`` after its time stamp, from histories of both: a sweep
    taken just after a latch then sees the new pattern, as a real VNA would."""

    SWEEP_LAG_NS = 10_000_000

    def __init__(self, config: VnaConfig, bus: BusOptions) -> None:
        super().__init__("sim-vna", bus)
        link = config.ris.link()
        target_nwu_m = config.ris.preset.ris_target_nwu_m
        geometry = config.ris.geometry
        self.model = VnaModel(config, link.tx_nwu_m, link.rx_nwu_m, target_nwu_m, geometry)
        self.n_elements = n_elements = config.ris.geometry.n_elements
        # the board boots all off
        self.latched: deque[tuple[int, np.ndarray]] = deque(
            [(0, np.zeros(n_elements, dtype=bool))], maxlen=256
        )
        self.poses: deque[tuple[int, McsPose]] = deque(maxlen=256)
        # zenoh's threads append while the sweep loop walks the histories: a deque
        # mutated during iteration raises (it killed this service within minutes).
        self._history_lock = threading.Lock()

    def _on_pose(self, item: Received) -> None:
        with self._history_lock:
            self.poses.append((item.msg.t_ns, item.msg))

    def _on_latched(self, item: Received) -> None:
        try:
            bits = np.array([c == "1" for c in hex_to_bits(item.msg.hex, self.n_elements)])
        except ValueError as exc:  # a pattern for another board
            self.malformed(f"{keys.RIS_LATCHED}: {exc}")
            return
        with self._history_lock:
            self.latched.append((item.msg.t_ns, bits))

    @staticmethod
    def _at(history: deque, t_ns: int) -> Any:
        """The newest entry at or before t_ns (the oldest if none is that old)."""
        best = history[0][1]
        for t, value in history:
            if t > t_ns:
                break
            best = value
        return best

    def declare(self) -> None:
        self.pub = self.publisher(keys.VNA_S21)
        # The VNA samples the newest pose and pattern at its own rate: kept as history,
        # not queued, so skipped poses are not drops.
        poses = _CallbackInbox(self._on_pose)
        self.subscribe(keys.MCS_POSE, poses, McsPose)
        latched = _CallbackInbox(self._on_latched)
        self.subscribe(keys.RIS_LATCHED, latched, RisLatched)

    def run(self) -> None:
        period = 1 / self.model.config.rate_hz
        next_t = time.monotonic()
        while not self.stop.is_set():
            if self.poses:
                t_sweep = time.time_ns() - self.SWEEP_LAG_NS
                with self._history_lock:
                    pose = self._at(self.poses, t_sweep)
                    bits = self._at(self.latched, t_sweep)
                s21 = self.model.s21(pose.position_nwu_m, pose.attitude_nwu_rad, bits)
                carrier, band = self.model.summary_db(s21)
                self.publish(self.pub, VnaS21(t_ns=t_sweep, s21_db=carrier, s21_band_avg_db=band))
            next_t += period
            self.stop.wait(max(0.0, next_t - time.monotonic()))


class _CallbackInbox:
    """An inbox that hands each sample straight to a function (state, not a queue)."""

    overwritten = 0

    def __init__(self, fn: Any) -> None:
        self.fn = fn

    def put(self, item: Received) -> None:
        self.fn(item)

    def wake(self) -> None:
        pass  # nothing waits on it


SIM_VNA = ServiceSpec(
    verb="sim-vna",
    summary="simulated channel and VNA -> vna/s21",
    settings=VnaConfig,
    table="sim_vna",
    publishes=(keys.VNA_S21,),
    subscribes=(keys.RIS_LATCHED, keys.MCS_POSE),
    make=SimVnaService,
    without=frozenset({"--solver"}),  # the VNA measures, it solves nothing
)
