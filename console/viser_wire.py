"""A browser stand-in that speaks viser's websocket protocol directly (no JavaScript, no disabled buttons).

It connects as viser's own client does (subprotocol `viser-v<version>`), decodes what the server sends
(zstd-compressed msgpack windows, numpy buffers appended raw) enough to know every GUI element by label, and
sends the messages the real client would send for a click, a hold or a typed value. The fault suite uses it
for killed browsers, cut networks and click floods; the tests use it to check what the server refuses.
"""

from __future__ import annotations

import contextlib
import threading
import time

import msgspec
import viser
import zstandard
from viser import _messages
from websockets.sync.client import ClientConnection, connect


def decode_window(raw: bytes) -> list[dict]:
    """The messages of one server->client websocket frame, as dicts with a "type" key."""
    size = int.from_bytes(raw[:8], "little")
    compressed = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16:16 + compressed], max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])


class ViserWireClient:
    """One raw connection to a viser server. `elements` maps a GUI label to its uuids, newest last."""

    def __init__(self, url: str, *, origin: str | None = None, sock=None, ssl_context=None,
                 open_timeout_s: float = 10.0) -> None:
        headers = {"Origin": origin} if origin else None
        self.connection: ClientConnection = connect(
            url, sock=sock, ssl=ssl_context, subprotocols=[f"viser-v{viser.__version__}"],
            additional_headers=headers, compression=None, max_size=None, open_timeout=open_timeout_s,
            ping_interval=None, proxy=None)
        self.elements: dict[str, list[str]] = {}
        self.values: dict[str, object] = {}  # uuid -> latest "value" the server sent
        self.contents: dict[str, str] = {}  # uuid -> latest markdown/html content
        self.received = 0  # websocket frames
        self.closed_reason: str | None = None
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read_loop, name="viser-wire-rx", daemon=True)
        self._reader.start()
        # viser runs its connect callbacks (where the console builds this browser's page) on the client's first
        # camera message, as the real client sends once its 3-D view exists.
        self._send(_messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 1.0), fov=1.0, near=0.01, far=100.0, image_height=900,
            image_width=1600, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0)))

    # ----------------------------------------------------------------------------------- receiving
    def _read_loop(self) -> None:
        try:
            for raw in self.connection:
                if isinstance(raw, bytes):
                    self._take(decode_window(raw))
                self.received += 1
        except Exception as error:  # noqa: BLE001 - the connection ended: remembered, never raised here
            self.closed_reason = f"{type(error).__name__}: {error}"
        else:
            self.closed_reason = "closed"

    def _take(self, messages: list[dict]) -> None:
        with self._lock:
            for message in messages:
                uuid = message.get("uuid")
                props = message.get("props")
                if isinstance(uuid, str) and isinstance(props, dict):
                    label = props.get("label")
                    if isinstance(label, str):
                        self.elements.setdefault(label, []).append(uuid)
                    if "value" in props:
                        self.values[uuid] = props["value"]
                    if isinstance(props.get("content"), str):
                        self.contents[uuid] = props["content"]
                if message.get("type") == "GuiUpdateMessage":
                    updates = message.get("updates") or {}
                    if "value" in updates:
                        self.values[message["uuid"]] = updates["value"]
                    if isinstance(updates.get("content"), str):
                        self.contents[message["uuid"]] = updates["content"]

    def uuid(self, label: str, timeout_s: float = 10.0) -> str:
        """The newest element called `label` (waits until the server sent it)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                found = self.elements.get(label)
            if found:
                return found[-1]
            if self.closed_reason is not None:
                break
            time.sleep(0.02)
        raise LookupError(f"no GUI element labelled {label!r} arrived ({self.closed_reason or 'still open'})")

    def text(self) -> str:
        """Every markdown/html content the server sent, joined (what the page would show)."""
        with self._lock:
            return "\n".join(self.contents.values())

    # ------------------------------------------------------------------------------------- sending
    def _send(self, message) -> None:
        self.connection.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def click(self, label: str) -> None:
        """What the real client sends when a button is clicked (whether or not the page shows it enabled)."""
        self._send(_messages.GuiUpdateMessage(self.uuid(label), {"value": True}))

    def hold(self, label: str, hz: float = 20.0) -> None:
        """One 'still held' message of a hold-to-jog button."""
        self._send(_messages.GuiButtonHoldMessage(self.uuid(label), hz))

    def hold_for(self, label: str, seconds: float, hz: float = 20.0) -> None:
        """Hold a button for `seconds`, as the page does: one hold message every 1/hz s."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.hold(label, hz)
            time.sleep(1.0 / hz)

    def scene_click(self, screen_pos: tuple[float, float]) -> None:
        """What the real client sends for a click on the scene canvas at `screen_pos` (0..1, top left 0, 0)."""
        self._send(_messages.ScenePointerMessage("click", (0.0, 0.0, 0.0), (0.0, 0.0, -1.0),
                                                 ((float(screen_pos[0]), float(screen_pos[1])),), None))

    def set_value(self, label: str, value) -> None:
        self._send(_messages.GuiUpdateMessage(self.uuid(label), {"value": value}))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.connection.close()
        self._reader.join(timeout=2.0)
