"""``liveris mav-ingest --out``: a real ground station (MAVProxy) on the far side of
the command as users run it, beside the states on the bus."""

from __future__ import annotations

import importlib.util
import select
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from liveris.kernel.procs import ProcessGroup
from liveris.lab.fakes.flight_controller import FakeFlightController
from tests.support import Bus, until

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys")

# MAVProxy is no dependency (with opencv and vtk it is about 1 GB): `pip install
# MAVProxy` to run this test.
HAS_MAVPROXY = importlib.util.find_spec("MAVProxy") is not None


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not HAS_MAVPROXY, reason="MAVProxy is not installed (pip install MAVProxy)")
def test_mavproxy_sees_the_vehicle_and_arms_it(bus: Bus, tmp_path: Path) -> None:
    """MAVProxy on ``--master=udpin:`` gets the flight controller's heartbeat and
    attitude through mav-ingest (it forwards them on its own ``--out`` to this test's
    socket, which shows it parsed them), and its ``arm throttle`` reaches the flight
    controller, while mav-ingest goes on publishing uav/state."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    states = bus.collect("uav/state")
    gcs_port = _free_udp_port()
    echo = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    echo.bind(("127.0.0.1", 0))
    common = [
        "--connect",
        bus.endpoint,
        "--mode",
        "client",
        "--namespace",
        bus.namespace,
        "--no-multicast-scouting",
    ]
    mavproxy = [
        sys.executable,
        "-m",
        "MAVProxy.mavproxy",
        f"--master=udpin:127.0.0.1:{gcs_port}",
        f"--out=udpout:127.0.0.1:{echo.getsockname()[1]}",
        "--no-state",
        "--non-interactive",
        "--streamrate=-1",  # keep its REQUEST_DATA_STREAM off mav-ingest's rates
        "--default-modules=misc,arm",
        # run once connected (a --cmd runs before MAVProxy has heard of anyone)
        "--cmd=repeat add 0.5 arm throttle",
    ]
    with (
        FakeFlightController() as fc,
        ProcessGroup(tmp_path) as group,
        open(tmp_path / "mavproxy.log", "wb") as log,
    ):
        gcs = subprocess.Popen(mavproxy, stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path)
        try:
            group.start(
                "mav-ingest",
                "mav-ingest",
                "--device",
                fc.device,
                "--out",
                f"udpout:127.0.0.1:{gcs_port}",
                *common,
            )
            parser = mavlink.MAVLink(None)
            seen: set[str] = set()

            def heard() -> bool:
                while select.select([echo], [], [], 0)[0]:
                    for m in parser.parse_buffer(echo.recv(65535)) or []:
                        if m.get_srcSystem() == 1:  # the flight controller's, not its own
                            seen.add(m.get_type())
                return {"HEARTBEAT", "ATTITUDE"} <= seen

            log_text = lambda: (tmp_path / "mavproxy.log").read_text(errors="replace")  # noqa: E731
            assert until(heard, 60), f"{seen}\n{log_text()[-2000:]}"
            assert until(lambda: any(c[:2] == (400, 1.0) for c in fc.commands), 20), log_text()
            n = len(states)
            assert until(lambda: len(states) > n + 20, 5)
            assert not group.dead(), group.procs[0].log_tail()
        finally:
            gcs.terminate()
            try:
                gcs.wait(10)
            except subprocess.TimeoutExpired:
                gcs.kill()
                gcs.wait(5)
    echo.close()
