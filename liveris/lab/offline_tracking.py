"""The tracking loss of a simulated flight without a bus or a process (docs/tracking.md,
The offline sweep): the vehicle of docs/simulation.md flies its plan at 1 kHz, the
flight controller's state is sampled at 50 Hz, each state's pattern is latched
``latency_s`` later (the pipeline's measured source-to-latch delay), and the loss is
computed at the true pose every ``step_ms``. One flight serves every horizon swept.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from liveris.analysis.evaluate import phase_spans
from liveris.analysis.tracking import Board, Truth, loss_db, recomputed_board, summarize
from liveris.kernel.frames import euler_ned_to_nwu, ned_to_nwu
from liveris.kernel.ris import ChannelModel, RisSettings
from liveris.lab.sim.vehicle import VehicleConfig, VehicleSim
from schemas.messages import UavState

STATE_RATE_HZ = 50.0  # the flight controller's stream (docs/mavlink.md)


@dataclass
class Flight:
    """One simulated flight: the states the pipeline saw and the truth."""

    states: list[UavState]
    truth: Truth
    phases: list[tuple[int, str]]  # (t_ns, phase) at each change
    speed_m_s: np.ndarray  # the truth's RIS speed at each truth instant


def fly(vehicle: VehicleConfig, step_ms: float = 5.0) -> Flight:
    sim = VehicleSim(vehicle)
    dt_s = vehicle.dt_s
    steps = round(sim.duration_s / dt_s)
    every_state = max(1, round(1 / (STATE_RATE_HZ * dt_s)))
    every_truth = max(1, round(step_ms * 1e-3 / dt_s))
    states, t_truth, pos, att, phases = [], [], [], [], []
    phase = None
    for k in range(steps):
        sim.advance_to(k * dt_s)
        o = sim.outputs()
        t_ns = round(o.t_s * 1e9)
        if o.phase != phase:
            phase = o.phase
            phases.append((t_ns, phase))
        if k % every_state == 0:
            states.append(
                UavState(
                    seq=len(states),
                    t_rx_ns=t_ns,
                    position_ned_m=tuple(o.ekf_position_ned_m.tolist()),
                    velocity_ned_m_s=tuple(o.ekf_velocity_ned_m_s.tolist()),
                    attitude_ned_rad=tuple(o.ekf_attitude_ned_rad.tolist()),
                    accel_body_m_s2=tuple(o.imu_accel_body_m_s2.tolist()),
                    gyro_body_rad_s=tuple(o.imu_gyro_body_rad_s.tolist()),
                )
            )
        if k % every_truth == 0:
            t_truth.append(t_ns)
            pos.append(ned_to_nwu(tuple(o.true_ris_position_ned_m.tolist())))
            att.append(euler_ned_to_nwu(tuple(o.true_attitude_ned_rad.tolist())))
    t = np.array(t_truth, dtype=np.int64)
    p = np.array(pos)
    speed = np.concatenate([[0.0], np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t) * 1e9])
    return Flight(states, Truth(t, p, np.array(att)), phases, speed)


def tracking(
    flight: Flight,
    ris: RisSettings,
    t_pred_s: float,
    latency_s: float,
    methods: Sequence[str] = ("forward", "last_ekf", "static", "off"),
) -> dict[str, dict[str, dict[str, float | int | None]]]:
    """Per method and phase: mean, p95 and max dB of the tracking loss."""
    m = ris.geometry.n_elements
    boards = {}
    for method in methods:
        if method in ("forward", "last_ekf"):
            board = recomputed_board(
                flight.states, method, ris, t_pred_s, {}, round(latency_s * 1e9)
            )
            assert board is not None  # a flight has states
            boards[method] = board
        elif method == "static":
            boards[method] = Board.constant(ris.static_bits())
        elif method == "off":
            boards[method] = Board.constant(np.zeros(m, dtype=bool))
    channel = ChannelModel(ris.geometry, ris.link())
    losses, _ = loss_db(channel, ris.geometry.amplitude_180, flight.truth, boards)
    segments = phase_spans(flight.phases, int(flight.truth.t_ns[-1]) + 1)
    return summarize(flight.truth.t_ns, losses, segments)
