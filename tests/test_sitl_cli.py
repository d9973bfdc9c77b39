"""`sitl-fake` as a user runs it: help, bad arguments, a timed run, Ctrl-C."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time

from conftest import free_udp_port
from sitl_fake import Scenario
from sitl_fake.faults import KINDS
from sitl_fake.truth import read_truth

CMD = [sys.executable, "-m", "sitl_fake.cli"]
EPHEMERAL = ["--bind-gcs", "0", "--bind-api", "0"]


def sitl_fake(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([*CMD, *args], capture_output=True, text=True, timeout=timeout)


def test_help_documents_every_option_and_fault_kind():
    out = sitl_fake("--help")
    assert out.returncode == 0
    for option in ("--vehicles", "--seed", "--scenario", "--fault", "--speedup", "--duration", "--signing-key",
                   "--mavlink1", "--host", "--gcs-port", "--api-port", "--bind-gcs", "--bind-api", "--no-gcs-stream",
                   "--truth", "--log-level", "--dump-scenario"):
        assert option in out.stdout
    assert all(kind in out.stdout for kind in KINDS)


def test_bad_arguments_exit_2_with_one_line_and_no_traceback(tmp_path):
    unknown_key = tmp_path / "typo.json"
    unknown_key.write_text('{"altitude": 30}')
    not_json = tmp_path / "broken.json"
    not_json.write_text("{nope")
    cases = [
        (["--vehicles", "0"], "vehicles must be in 1..250"),
        (["--fault", "3:explode@20"], "unknown kind 'explode'"),
        (["--fault", "3:drift"], "expected SYSID:KIND@ONSET"),
        (["--fault", "9:drift@5"], "there are 6 vehicles"),
        (["--speedup", "-2"], "must be > 0"),
        (["--scenario", str(tmp_path / "missing.json")], "cannot read scenario"),
        (["--scenario", str(unknown_key)], "unknown scenario key(s): altitude"),
        (["--scenario", str(not_json)], "is not JSON"),
        (["--rate", "NOPE=3"], "no such stream: NOPE"),
        (["--gcs-port", "70000"], "not a port number"),
    ]
    for args, message in cases:
        out = sitl_fake(*args, "--no-truth")
        assert out.returncode == 2, (args, out.stderr)
        assert message in out.stderr and "Traceback" not in out.stderr, (args, out.stderr)
        assert len([line for line in out.stderr.splitlines() if line.startswith("sitl-fake: error")]) == 1


def test_a_taken_port_is_a_runtime_error_exit_1():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        out = sitl_fake("--vehicles", "1", "--bind-gcs", str(port), "--bind-api", "0", "--no-truth", "--duration", "1")
    assert out.returncode == 1
    assert f"cannot bind UDP 127.0.0.1:{port}" in out.stderr and "Traceback" not in out.stderr


def test_duration_run_exits_0_logs_what_it_serves_and_writes_the_truth(tmp_path):
    truth = tmp_path / "truth.jsonl"
    port = free_udp_port()
    out = sitl_fake("--duration", "8", "--speedup", "20", "--gcs-port", str(port), *EPHEMERAL, "--truth", str(truth),
                    "--fault", "2:stall@4", "--seed", "5")
    assert out.returncode == 0, out.stderr
    for sysid in range(1, 7):
        assert f"sysid {sysid}: GCS link binds" in out.stderr
    assert f"-> 127.0.0.1:{port}" in out.stderr and "-> 127.0.0.1:14545" in out.stderr
    records = read_truth(truth)
    assert records[0]["event"] == "start" and records[0]["seed"] == 5 and len(records[0]["units"]) == 6
    assert [r["kind"] for r in records if r["event"] == "fault_onset"] == ["stall"]
    assert records[-1]["event"] == "stop" and records[-1]["t"] == 8.0


def test_ctrl_c_stops_cleanly(tmp_path):
    truth = tmp_path / "truth.jsonl"
    proc = subprocess.Popen([*CMD, "--gcs-port", str(free_udp_port()), *EPHEMERAL, "--truth", str(truth)],
                            stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:  # wait until it serves
            if "ground truth ->" in line:
                break
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0
    assert "Traceback" not in err and "stopping (Ctrl-C)" in err
    assert read_truth(truth)[-1]["event"] == "stop"


def test_dump_scenario_prints_a_loadable_scenario():
    out = sitl_fake("--dump-scenario", "--fault", "3:drift@20:8", "--no-truth")
    assert out.returncode == 0
    data = json.loads(out.stdout)
    assert data["faults"] == ["3:drift@20:8"]
    scenario = Scenario.from_json(data)
    assert scenario.to_json() == data
