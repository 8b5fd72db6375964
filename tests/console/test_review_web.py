"""Reviewing recordings: the layout stored in every recording (read back with Rerun's own reader), `review`
without a display, and the web review server's rules (passcode, loopback names, the run in progress sent as it
grows). The viewer itself in Chromium: tests/console/test_review_browser.py."""

from __future__ import annotations

import http.client
import os
import subprocess
import sys
import threading
import time
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

from console.messages import FrameMsg, InferenceResult, PlanePrediction
from console.recorder import FrameRecord, RunRecorder
from console.review_web import RecordingFiles, ReviewWebServer, RunsFolder
from console.rrd_reader import blueprint_views, read_blueprint, read_columns


def _frame_record(i: int, planes=("ap", "lat"), with_maps: bool = True) -> FrameRecord:
    image = np.full((64, 64), 100 + i % 50, np.uint8)  # (H, W)
    curve = np.stack([np.linspace(5, 50, 20), np.linspace(60, 10, 20)], axis=1).astype(np.float32)  # (S, 2)
    encoder = np.full((64, 64), 7, np.uint8) if with_maps else None
    cross = np.full((3, 32, 32), 9, np.uint8) if with_maps else None
    prediction = PlanePrediction(curve, curve[::5].copy(), curve[0].copy(), 0.9, True, encoder, cross, 5.0)
    frame = FrameMsg(i, time.monotonic(), {p: image for p in planes}, "bca", {p: np.array([30.0, 5.0]) for p in planes},
                     distance_to_target_mm=50.0 - i, inserted_mm=float(i), tip_force_n=0.1, step_index=i)
    result = InferenceResult(frame, {p: prediction for p in planes}, (0.5, 0.0), 5.0, 0.1, time.monotonic(), 0)
    return FrameRecord(i, time.time(), result, (0.5, 0.0), "policy", float(i), 0.0, "Jog", 10.0)


def _recording(path: Path, frames: int = 4, planes=("ap", "lat")) -> Path:
    recorder = RunRecorder(path, {"robot": "sim"})
    for i in range(frames):
        recorder.record_frame(_frame_record(i, planes))
    recorder.record_mode(1, "IDLE -> AUTONOMOUS: AUTONOMOUS pressed")
    recorder.record_warning(2, "stale frame")
    recorder.close()
    return path


def test_recording_holds_the_review_layout(tmp_path):
    """Both planes with their overlays side by side, the attention maps beside them, commands and robot
    position as plots, mode changes and warnings as a text log: read back from the .rrd by Rerun's reader."""
    path = _recording(tmp_path / "run.rrd")
    layout = read_blueprint(path)
    assert layout is not None and layout["kind"] == "Vertical"
    top, bottom = layout["contents"]
    assert top["kind"] == "Horizontal" and bottom["kind"] == "Horizontal"
    ap, lat, attention = top["contents"]
    for view, plane in ((ap, "ap"), (lat, "lat")):
        assert view["kind"] == "2D" and view["name"] == plane.upper() and view["origin"] == f"/{plane}"
        assert view["query"] == [f"/{plane}/{name}" for name in ("image", "spline", "control_points", "tip", "target")]
    maps = {(v["kind"], v["origin"]) for v in blueprint_views(attention)}
    assert maps == {("2D", "/ap/attention/encoder"), ("2D", "/lat/attention/encoder"),
                    ("Tensor", "/ap/attention/cross"), ("Tensor", "/lat/attention/cross")}
    by_name = {v["name"]: v for v in blueprint_views(bottom)}
    assert by_name["Commands (normalised)"]["kind"] == "TimeSeries"
    assert set(by_name["Commands (normalised)"]["query"]) == {"/action/advance", "/action/rotate", "/policy/advance",
                                                             "/policy/rotate"}
    assert by_name["Robot insertion (mm)"]["query"] == ["/robot/advance_mm"]
    assert by_name["Robot rotation (deg)"]["query"] == ["/robot/rotate_deg"]
    log = by_name["Mode changes and warnings"]
    assert log["kind"] == "TextLog" and log["query"] == ["/mode", "/warnings"]
    # Every entity a view names is one the recorder wrote.
    columns = read_columns(path)
    for view in blueprint_views(layout):
        for query in view["query"]:
            entity = view["origin"] if query == "$origin/**" else query.removesuffix("/**")
            assert any(name == entity or name.startswith(entity + "/") for name in columns), (view["name"], query)


def test_one_plane_recording_lays_out_that_plane(tmp_path):
    path = _recording(tmp_path / "video.rrd", planes=("ap",))
    views = blueprint_views(read_blueprint(path))
    assert [v["name"] for v in views if v["kind"] == "2D" and "attention" not in v["origin"]] == ["AP"]
    assert not any(v["origin"].startswith("/lat") for v in views)


def test_the_layout_follows_the_planes_the_frames_have(tmp_path):
    """A source whose planes change mid-run gets a new layout; the reader (as the viewer) takes the newest."""
    path = tmp_path / "run.rrd"
    recorder = RunRecorder(path, {"robot": "sim"})
    recorder.record_frame(_frame_record(0, planes=("ap",)))
    time.sleep(0.05)
    recorder.record_frame(_frame_record(1, planes=("ap", "lat")))
    recorder.close()
    views = blueprint_views(read_blueprint(path))
    assert [v["name"] for v in views if v["kind"] == "2D" and "attention" not in v["origin"]] == ["AP", "LAT"]


def _cli(*argv: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "console.cli", *argv], capture_output=True, text=True, timeout=120,
                          env=env)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is Linux's")
def test_review_without_a_display_says_so_in_one_line(tmp_path):
    path = _recording(tmp_path / "run.rrd", frames=2)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")}
    result = _cli("review", str(path), env=env)
    assert result.returncode == 2, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("splineformer review: error: no display for the Rerun viewer")
    assert f"splineformer review {path} --web" in lines[0]
    assert "winit" not in result.stderr and "Traceback" not in result.stderr


def test_review_web_applies_the_consoles_passcode_rule(tmp_path):
    path = _recording(tmp_path / "run.rrd", frames=2)
    for argv, expected in (
        (["--host", "0.0.0.0"], "--host 0.0.0.0 is not a loopback address: --passcode is required"),
        (["--passcode", "abc"], "--passcode must be at least 4 characters"),
        (["--port", "70000"], "--port must be within 0..65535"),
    ):
        result = _cli("review", str(path), "--web", *argv)
        assert result.returncode == 2, (argv, result)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"splineformer review: error: {expected}"), (argv, result.stderr)


def _request(port: int, path: str, *, method: str = "GET", body: bytes | None = None, headers: dict | None = None):
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    connection.request(method, path, body=body, headers=headers or {})
    response = connection.getresponse()
    data = response.read()
    connection.close()
    return response, data


@pytest.fixture
def served(tmp_path):
    servers = []

    def start(source, **kwargs):
        server = ReviewWebServer(source, **kwargs)
        server.start()
        servers.append(server)
        return server

    yield start
    for server in servers:
        server.close()
        assert not server.child.alive()


def test_passcode_guards_every_recording(tmp_path, served):
    path = _recording(tmp_path / "run.rrd", frames=3)
    server = served(RecordingFiles([path]), passcode="open-sesame")
    port = server.port
    # Locked: the viewer and the file send the browser to the passcode form; nothing of the run comes back.
    response, _ = _request(port, "/view/")
    assert response.status == 303 and response.getheader("Location").startswith("/unlock")
    response, data = _request(port, "/rrd/run.rrd")
    assert response.status == 403 and b"RRF2" not in data
    response, _ = _request(port, "/re_viewer.js")
    assert response.status == 403
    response, data = _request(port, "/unlock?next=/view/")
    assert response.status == 200 and b'type=\'password\'' in data
    form = {"Content-Type": "application/x-www-form-urlencoded"}
    response, data = _request(port, "/unlock", method="POST", body=b"passcode=wrong&next=/view/", headers=form)
    assert response.status == 401 and b"Wrong passcode" in data and response.getheader("Set-Cookie") is None
    # The passcode sets the cookie; with it the viewer opens and the file comes whole.
    response, _ = _request(port, "/unlock", method="POST", body=b"passcode=open-sesame&next=/view/", headers=form)
    assert response.status == 303 and response.getheader("Location") == "/view/"
    cookie = response.getheader("Set-Cookie").split(";")[0]
    assert "HttpOnly" in response.getheader("Set-Cookie") and "SameSite=Strict" in response.getheader("Set-Cookie")
    response, _ = _request(port, "/view/", headers={"Cookie": cookie})
    location = response.getheader("Location")
    assert response.status == 303 and location.startswith("/?")
    (file_url,) = urllib.parse.parse_qs(urllib.parse.urlsplit(location).query)["url"]
    assert file_url.startswith(f"http://127.0.0.1:{port}/rrd/run.rrd?t=")
    response, data = _request(port, location, headers={"Cookie": cookie})
    assert response.status == 200 and b"<title>Rerun Viewer</title>" in data
    assert "connect-src 'self'" in response.getheader("Content-Security-Policy")
    response, data = _request(port, "/rrd/run.rrd", headers={"Cookie": cookie})
    assert response.status == 200 and data == path.read_bytes()
    # The viewer fetches the file without cookies: the token in its URL opens that file, and only that one.
    token_path = file_url.removeprefix(f"http://127.0.0.1:{port}")
    response, data = _request(port, token_path)
    assert response.status == 200 and data == path.read_bytes()
    response, _ = _request(port, token_path.replace("t=", "t=0"))
    assert response.status == 403
    response, _ = _request(port, "/re_viewer.js?" + token_path.split("?")[1])
    assert response.status == 403
    # A console link carries the key (only unlocked console pages get it): it sets the same cookie.
    response, _ = _request(port, server.view_path("run.rrd", with_key=True))
    assert response.status == 303 and response.getheader("Set-Cookie").split(";")[0] == cookie
    response, _ = _request(port, "/view/run.rrd?key=not-the-key")
    assert response.status == 303 and response.getheader("Location").startswith("/unlock")
    # Names outside the recordings are not served.
    for bad in ("/rrd/../run.rrd", "/rrd/%2e%2e%2frun.rrd", "/rrd/other.rrd", "/view/other.rrd"):
        response, _ = _request(port, bad, headers={"Cookie": cookie})
        assert response.status == 404, bad


def test_without_a_passcode_only_loopback_names_get_in(tmp_path, served):
    """On loopback without a passcode, a page whose DNS name was rebound to 127.0.0.1 is still refused."""
    path = _recording(tmp_path / "run.rrd", frames=2)
    server = served(RecordingFiles([path]))
    for host, status in ((f"127.0.0.1:{server.port}", 200), (f"localhost:{server.port}", 200),
                         (f"evil.example:{server.port}", 421)):
        response, _ = _request(server.port, "/rrd/run.rrd", headers={"Host": host})
        assert response.status == status, host
    with pytest.raises(ValueError, match="--passcode is required"):
        from console.config import ConsoleConfig

        ConsoleConfig(host="0.0.0.0")


def test_run_in_progress_is_sent_as_it_grows(tmp_path, served):
    """The console's run being recorded: /rrd/NAME stays open and sends what the recorder writes until the
    recording is closed; the bytes received are the finished file."""
    runs = tmp_path / "runs"
    runs.mkdir()
    path = runs / "20260101-120000.rrd"
    recorder = RunRecorder(path, {"robot": "sim"}, flush_every_s=0.2)
    recorder.record_frame(_frame_record(0))
    time.sleep(0.6)
    server = served(RunsFolder(runs, live=lambda: [] if recorder.finished else [path]))
    assert server.source.default_names() == [path.name]
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    connection.request("GET", f"/rrd/{path.name}")
    response = connection.getresponse()
    assert response.status == 200 and response.getheader("Transfer-Encoding") == "chunked"
    received = bytearray()
    sizes = []

    def read_all() -> None:
        while chunk := response.read1(1 << 16):
            received.extend(chunk)

    reader = threading.Thread(target=read_all, daemon=True)
    reader.start()
    for i in range(1, 12):
        recorder.record_frame(_frame_record(i))
        time.sleep(0.1)
        sizes.append(len(received))
    assert reader.is_alive(), "the response ended while the run was still being recorded"
    assert sizes[-1] > sizes[0] > 0, sizes  # bytes arrived while frames were being recorded
    recorder.close()
    reader.join(timeout=10)
    assert not reader.is_alive(), "the response did not end after the recording was closed"
    connection.close()
    assert bytes(received) == path.read_bytes()
    assert read_columns(path)["/ap/image"]["frame"] == list(range(12))


def _segmented(runs: Path, segments: int = 3) -> RunRecorder:
    """A run of `segments` segment files (a short segment length), still being recorded."""
    recorder = RunRecorder(runs / "20260101-120000.rrd", {"robot": "sim"}, flush_every_s=0.1, segment_s=0.3)
    i = 0
    while len(recorder.segments) < segments:
        recorder.record_frame(_frame_record(i))
        i += 1
        time.sleep(0.05)
    time.sleep(0.3)
    return recorder


def test_a_run_in_segments_opens_as_one_run(tmp_path, served):
    """/view/RUN gives the viewer every segment of the run (it merges them: one recording id); each is served;
    while recording, only the newest segment is followed as it grows; `review` natively opens every segment."""
    from console.cli.console import viewer_command

    runs = tmp_path / "runs"
    recorder = _segmented(runs)
    names = [p.name for p in recorder.segments]
    server = served(RunsFolder(runs, live=lambda: [] if recorder.finished else [recorder.path]))
    assert server.source.default_names() == [names[0]]
    assert [server.source.is_live(p) for p in recorder.segments] == [False] * (len(names) - 1) + [True]
    response, _ = _request(server.port, f"/view/{names[0]}")
    urls = urllib.parse.parse_qs(urllib.parse.urlsplit(response.getheader("Location")).query)["url"]
    assert response.status == 303 and urls == [f"http://127.0.0.1:{server.port}/rrd/{name}" for name in names]
    recorder.close()
    for name, path in zip(names, recorder.segments, strict=True):
        response, data = _request(server.port, f"/rrd/{name}")
        assert response.status == 200 and data == path.read_bytes()
    assert viewer_command([recorder.path])[1:] == [str(p) for p in recorder.segments]
    files = RecordingFiles([recorder.path])
    assert files.default_names() == [names[0]] and files.segment_names(names[0]) == names
    frames = read_columns(recorder.path)["/ap/image"]["frame"]
    assert frames == list(range(recorder.frames_recorded))
