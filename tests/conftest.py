from pathlib import Path

import pytest

import companion  # noqa: F401  (before any test module loads numpy: it sets OpenBLAS to one thread)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


@pytest.fixture
def paper_yaml() -> str:
    return (EXAMPLES / "paper_section4.yaml").read_text()


#: Test files that start real processes, sockets, zenoh sessions, MAVSDK, or fly in-process fleets (test_daemon.py's
#: on virtual time, each daemon's watchdog still a real thread): the ``process`` tier. Every other test is ``unit`` (no IO, no waiting). ``sitl`` tests carry their own
#: marker. ``pytest -m unit`` is the quick tier; .ci/run runs unit and process.
PROCESS_FILES = {
    "test_bridge.py", "test_px4_sitl.py", "test_cli.py", "test_ctl.py", "test_daemon.py", "test_daemon_process.py",
    "test_daemon_px4.py", "test_daemon_zenoh.py", "test_drivers.py", "test_entry.py", "test_ground.py",
    "test_groundstation.py", "test_liveview.py", "test_plot.py", "test_record.py", "test_record_disk.py",
    "test_security.py", "test_timesync.py", "test_zenoh.py", "test_contract.py", "test_mavsdk_driver.py",
    "test_fault_matrix.py", "test_px4_standin.py", "test_px4_standin_hil.py", "test_swarm.py",
    "test_systemd_units.py", "test_timequality.py", "test_paper_flights.py", "test_sim_mocap.py", "test_bench_swarm.py",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("sitl") is not None:
            continue
        item.add_marker(pytest.mark.process if item.path.name in PROCESS_FILES else pytest.mark.unit)
    # the slow ones first (a stable sort: the rest keep their order): the workers start the longest tests at
    # once instead of finding one at the end, when the others have nothing left to run
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
