"""Offline example of both cores on a synthetic hover (docs/simulation.md, Offline demo;
the simulated flight lab is the full version): the vehicle sways around the scenario's
target by sums of sinusoids of the size an indoor hover has (cm, hundredths of a rad;
docs/simulation.md, Vehicle); the IMU reads the exact specific force and body rate
plus white noise; the RIS pose is predicted t_pred ahead and the pattern chosen for it
is scored at the true pose."""

from __future__ import annotations

import math

import numpy as np

from liveris.kernel.frames import G_NED_M_S2, euler_zyx_to_matrix
from liveris.kernel.ris import DEFAULT_LEVER_ARM_FRD_M, RisSettings, h_effective
from schemas.messages import UavState
from services.optimizer.core import Optimizer, OptimizerConfig
from services.predictor.core import DEFAULT_T_PRED_S, propagate

RATE_HZ = 50.0


class _Sway:
    """q(t) = sum a_i sin(2 pi f_i t + p_i) per channel, with exact derivatives."""

    def __init__(self, rng: np.random.Generator, amplitude: np.ndarray) -> None:
        self.f = rng.uniform(0.2, 1.5, size=(len(amplitude), 3))
        self.p = rng.uniform(0, 2 * math.pi, size=(len(amplitude), 3))
        self.a = amplitude[:, None] / math.sqrt(3) * np.ones((1, 3))

    def __call__(self, t: float, order: int = 0) -> np.ndarray:
        w = 2 * math.pi * self.f
        arg = w * t + self.p + order * math.pi / 2  # d/dt sin = sin(. + pi/2) * w
        return (self.a * w**order * np.sin(arg)).sum(axis=1)


def _truth(sway_p: _Sway, sway_e: _Sway, base_ned: np.ndarray, t: float):
    p, v, a = base_ned + sway_p(t), sway_p(t, 1), sway_p(t, 2)
    e, de = sway_e(t), sway_e(t, 1)
    roll, pitch, _ = e
    # ZYX Euler rates to body rates.
    w = np.array(
        [
            de[0] - de[2] * math.sin(pitch),
            de[1] * math.cos(roll) + de[2] * math.sin(roll) * math.cos(pitch),
            -de[1] * math.sin(roll) + de[2] * math.cos(roll) * math.cos(pitch),
        ]
    )
    R = euler_zyx_to_matrix(*e)
    f_body = R.T @ (a - np.array(G_NED_M_S2))
    return p, v, e, f_body, w


def run_offline_demo(
    ris: RisSettings, duration_s: float, seed: int, t_pred_s: float = DEFAULT_T_PRED_S
) -> int:
    """Both cores on a synthetic hover of ``duration_s``, the RIS and solver of ``ris``."""
    scenario = ris.preset
    rng = np.random.default_rng(seed)
    lever = np.array(DEFAULT_LEVER_ARM_FRD_M)
    target_ned = np.array(scenario.ris_target_nwu_m) * np.array([1, -1, -1])
    base_ned = target_ned - lever  # level: the lever arm points straight down
    sway_p = _Sway(rng, np.array([0.04, 0.04, 0.015]))
    sway_e = _Sway(rng, np.array([0.02, 0.02, 0.01]))
    opt = Optimizer(
        OptimizerConfig(
            link=ris.link(),
            geometry=ris.geometry,
            solver=ris.solver,
            static_position_nwu_m=scenario.ris_target_nwu_m,
        )
    )
    channel = opt.channel
    amp = opt.config.geometry.amplitude_180
    T = t_pred_s
    n = int(duration_s * RATE_HZ)
    err_cm: dict[str, list[float]] = {"forward": [], "last_ekf": []}
    gain_db: dict[str, list[float]] = {"forward": [], "last_ekf": [], "static": [], "off": []}
    print(
        f"offline demo: scenario ({scenario.name}) {scenario.title}, {n} samples at 50 Hz, "
        f"t_pred {T * 1e3:.0f} ms"
    )
    for k in range(n):
        t = k / RATE_HZ
        p, v, e, f, w = _truth(sway_p, sway_e, base_ned, t)
        state = UavState(
            seq=k,
            t_rx_ns=round(t * 1e9),
            position_ned_m=tuple(p),
            velocity_ned_m_s=tuple(v),
            attitude_ned_rad=tuple(e),
            accel_body_m_s2=tuple(f + rng.normal(0, 0.02, 3)),
            gyro_body_rad_s=tuple(w + rng.normal(0, 0.002, 3)),
        )
        p_true, _, e_true, _, _ = _truth(sway_p, sway_e, base_ned, t + T)
        ris_true_ned = p_true + euler_zyx_to_matrix(*e_true) @ lever
        true_pos_nwu = ris_true_ned * np.array([1, -1, -1])
        true_att_nwu = (e_true[0], -e_true[1], -e_true[2])
        h_true = channel.cascaded(tuple(true_pos_nwu), true_att_nwu)
        for method in ("forward", "last_ekf"):
            pose = propagate(state, T, method)
            miss_m = np.subtract(pose.position_nwu_m, true_pos_nwu)
            err_cm[method].append(100 * float(np.linalg.norm(miss_m)))
            bits = opt.update(pose.position_nwu_m, pose.attitude_nwu_rad).bits
            gain_db[method].append(20 * math.log10(abs(h_effective(h_true, bits, amp))))
        gain_db["static"].append(20 * math.log10(abs(h_effective(h_true, opt.static_bits, amp))))
        gain_db["off"].append(20 * math.log10(abs(h_true.sum())))
    print("\nprediction error of the RIS position vs truth (cm)")
    for method, errs in err_cm.items():
        print(f"  {method:9s} avg {np.mean(errs):5.2f}  max {np.max(errs):5.2f}")
    print("\n|h_eff| at the true pose (dB, no antenna gains), mean over the flight")
    labels = {
        "forward": "active, forward prediction",
        "last_ekf": "active, last EKF pose",
        "static": "static (solved for target)",
        "off": "off-state",
    }
    for key, values in gain_db.items():
        print(f"  {labels[key]:28s} {np.mean(values):7.2f}")
    gain = np.mean(gain_db["forward"]) - np.mean(gain_db["off"])
    print(f"\n  gain of active over off: {gain:.2f} dB")
    return 0
