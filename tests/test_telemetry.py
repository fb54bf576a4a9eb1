"""TelemetryPublisher over real Zenoh sessions on loopback (listen in the publisher, connect in
the subscriber, scouting off)."""
from __future__ import annotations

import json
import queue
import threading

import pytest
import zenoh

from hil import keys
from hil.errors import ConfigError
from hil.telemetry import LogLevel, TelemetryPublisher
from hil.zenoh_config import DEFAULT_ENDPOINT, make_zenoh_config

from _hil_records import free_port, make_cycles

JOINTS = ["j1", "j2", "j3"]
TIMEOUT = 10.0


def _patient_drop(config: zenoh.Config) -> zenoh.Config:
    """Let a DROP put wait up to 2 s for a free batch instead of 1 ms: these tests check what is
    published, not congestion, and on a loaded machine Zenoh's tx thread can be off the CPU for
    longer than 1 ms while both of a priority's batches are in flight (zenoh#847)."""
    config.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", "2000000")
    return config


@pytest.fixture
def sessions():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pub = zenoh.open(_patient_drop(make_zenoh_config(listen=[endpoint])))
    sub = zenoh.open(make_zenoh_config(connect=[endpoint]))
    yield pub, sub
    sub.close()
    pub.close()


_KEEP: list = []  # subscribers live as long as the test module (undeclared when dropped)


def _subscribe(session: zenoh.Session, key: str) -> "queue.Queue[tuple[str, dict]]":
    q: queue.Queue = queue.Queue()
    _KEEP.append(session.declare_subscriber(
        key, lambda s: q.put((str(s.key_expr), json.loads(s.payload.to_bytes())))))
    return q


def _wait_matched(tp: TelemetryPublisher, subscribed: str) -> None:
    """Wait until every publisher of ``tp`` that the subscription covers matches it: routing is
    asynchronous, and what a new publisher puts before it matches is lost (another publisher of
    the same key having matched is not enough: seen under load)."""
    for publisher in tp.publishers:
        if not zenoh.KeyExpr(subscribed).intersects(publisher.key_expr):
            continue
        matched = threading.Event()
        listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())
        try:
            assert publisher.matching_status.matching or matched.wait(TIMEOUT), \
                f"no subscriber matched {publisher.key_expr}"
        finally:
            listener.undeclare()


def test_default_config_is_loopback_only_and_quiet():
    c = make_zenoh_config()
    assert json.loads(c.get_json("listen/endpoints")) == [DEFAULT_ENDPOINT]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False
    assert json.loads(c.get_json("mode")) == "peer"
    monitor = make_zenoh_config(connect=[DEFAULT_ENDPOINT])
    assert json.loads(monitor.get_json("listen/endpoints")) == []


def test_config_file_is_authoritative_and_errors_name_the_problem(tmp_path, monkeypatch):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7448"] },'
                    ' scouting: { multicast: { enabled: false } } }')
    c = make_zenoh_config(config_file=str(path))
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7448"]
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    with pytest.raises(ConfigError, match="ZENOH_CONFIG"):
        make_zenoh_config(config_file="env")
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    assert json.loads(make_zenoh_config(config_file="env").get_json("mode")) == "client"
    with pytest.raises(ConfigError, match="no such file"):
        make_zenoh_config(config_file=str(tmp_path / "missing.json5"))
    with pytest.raises(ConfigError, match="mode"):
        make_zenoh_config(mode="satellite")
    with pytest.raises(ConfigError, match="listen"):
        make_zenoh_config(listen="tcp/127.0.0.1:1")  # a string, not a list


def test_key_layout_is_versioned_and_validated():
    assert keys.state("arm") == "hil/@v1/arm/state"
    assert keys.drive("arm", "j1") == "hil/@v1/arm/drive/j1"
    assert keys.bus("arm", "can0") == "hil/@v1/arm/bus/can0"
    for bad in ("", "a/b", "a*", "@x", "a b"):
        with pytest.raises(ConfigError):
            keys.prefix(bad)


def test_subscriber_receives_state_control_timing_on_the_decimation_grid(sessions):
    pub_s, sub_s = sessions
    q = _subscribe(sub_s, keys.everything("arm"))
    tp = TelemetryPublisher(pub_s, "arm", JOINTS, decimation=10)
    _wait_matched(tp, keys.everything("arm"))
    records = make_cycles(100, len(JOINTS))
    for start in range(0, 100, 5):  # batches of 5, as the sink's consumer would hand them
        tp.publish_cycles(records[start:start + 5])
    got: dict[str, list[dict]] = {"state": [], "control": [], "timing": []}
    while len(got["timing"]) < 10:
        key, payload = q.get(timeout=TIMEOUT)
        got[key.rsplit("/", 1)[1]].append(payload)
    seqs = [p["seq"] for p in got["state"]]
    assert seqs == list(range(0, 100, 10))
    s = got["state"][3]
    r = records[30]
    assert s["names"] == JOINTS and s["q"] == r["q"].tolist() and s["dq"] == r["dq"].tolist()
    assert s["tau"] == r["tau_meas"].tolist() and s["stamp_ns"] == int(r["stamp_ns"])
    c = [p for p in got["control"] if p["seq"] == 30][0]
    assert c["s"] == r["s"].tolist() and c["tau_cmd"] == r["tau_cmd"].tolist()
    assert c["integral"] == r["integral"].tolist()
    t = got["timing"][-1]
    assert t["seq"] == 90 and t["cycles"] == 10  # window: seqs 81..90 (batches 80-84 published 80)
    window = records[81:91]
    assert t["late_ns"]["max"] == int(window["late_ns"].max())
    assert t["overruns_total"] == int(records["overrun"][:91].sum())
    assert t["rate_hz"] == pytest.approx(1000.0)
    tp.close()


def test_events_are_never_decimated_and_status_has_its_own_keys(sessions):
    pub_s, sub_s = sessions
    q = _subscribe(sub_s, keys.everything("arm"))
    tp = TelemetryPublisher(pub_s, "arm", JOINTS, decimation=1000, bus_names=["can0"])
    _wait_matched(tp, keys.everything("arm"))
    for i in range(20):
        tp.publish_event("warning" if i % 2 else LogLevel.ERROR, "hil.test", f"event {i}", 1000 + i)
    tp.publish_status(stamp_ns=5, drives={"j2": {"state": "OPERATION_ENABLED", "statusword": 0x1237}},
                      buses={"can0": {"load": 0.42, "tx": 10}})
    events, status = [], {}
    while len(events) < 20 or len(status) < 2:
        key, payload = q.get(timeout=TIMEOUT)
        if key.endswith("/events"):
            events.append(payload)
        else:
            status[key] = payload
    assert [e["message"] for e in events] == [f"event {i}" for i in range(20)]
    assert events[1]["level"] == 3 and events[1]["level_name"] == "WARNING" and events[0]["level"] == 4
    assert status["hil/@v1/arm/drive/j2"]["statusword"] == 0x1237
    assert status["hil/@v1/arm/bus/can0"]["load"] == 0.42
    tp.close()
    tp.close()  # idempotent


def test_non_finite_values_are_sent_as_null(sessions):
    pub_s, sub_s = sessions
    q = _subscribe(sub_s, keys.state("arm"))
    tp = TelemetryPublisher(pub_s, "arm", JOINTS, decimation=1)
    _wait_matched(tp, keys.state("arm"))
    rec = make_cycles(1, len(JOINTS))
    rec["tau_meas"][0, 1] = float("nan")
    tp.publish_cycles(rec)
    _, payload = q.get(timeout=TIMEOUT)
    assert payload["tau"][1] is None and payload["tau"][0] == rec["tau_meas"][0, 0]
    tp.close()
