"""The connected browsers: which may see anything (the passcode), and which one holds control.

One browser holds control, the others watch; with a passcode, a browser must enter it before it can see
or control anything (console.passcode_guard limits the attempts). A command from a browser that may not give
it is refused by console.gui.callbacks and logged here (`refused`). Thread-safe: viser's callbacks and the
console's threads call in at once.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from console.overlay import OverlayOptions
from console.passcode_guard import Attempt, PasscodeGuard

if TYPE_CHECKING:
    from console.gui.widgets import ClientWidgets

log = logging.getLogger(__name__)

REFUSAL_LOG_PERIOD_S = 1.0  # the same refused command from the same browser is logged at most this often


@dataclass
class ClientSession:
    """One connected browser and its widgets."""

    client: object  # viser.ClientHandle
    authenticated: bool
    widgets: ClientWidgets | None = None  # made by console.gui.build; None until then
    overlay: OverlayOptions = field(default_factory=OverlayOptions)
    lock: threading.Lock = field(default_factory=threading.Lock)  # one frame update at a time
    shown: object = None  # console.marks.Shown: what its live image shows (a click is placed by it)


class BrowserSessions:
    """Every connected browser by viser client id, and the id of the one that holds control."""

    def __init__(self, passcode: str | None, warn: Callable[[str], None] | None = None) -> None:
        self.passcode = passcode
        self.warn = warn  # the console's warnings (ConsoleApp._warn)
        self.guard = None if passcode is None else PasscodeGuard(passcode, warn=warn)
        self.refused_commands: Counter = Counter()  # (client id, what) -> commands refused
        self._refusal_logged_s: dict[tuple[int, str], float] = {}
        self.lock = threading.RLock()
        self.sessions: dict[int, ClientSession] = {}
        self.controller_id: int | None = None
        self._attention_wanted = False

    def add(self, client) -> ClientSession:
        session = ClientSession(client=client, authenticated=self.passcode is None)
        with self.lock:
            self.sessions[client.client_id] = session
        return session

    def remove(self, client) -> bool:
        """Forget a browser that left; True when it held control."""
        with self.lock:
            self.sessions.pop(client.client_id, None)
            was_controller = self.controller_id == client.client_id
            if was_controller:
                self.controller_id = None
        return was_controller

    def all(self) -> list[ClientSession]:
        return list(self.sessions.values())

    def watching(self) -> list[ClientSession]:
        """The browsers that may see frames (authenticated)."""
        return [s for s in list(self.sessions.values()) if s.authenticated]

    def unlock(self, session: ClientSession, typed: str) -> Attempt:
        """Authenticate `session` if `typed` is the passcode and console.passcode_guard lets it be checked."""
        if self.guard is None or session.authenticated:
            return Attempt(True, "Unlocked.")
        client_id = session.client.client_id
        attempt = self.guard.attempt(client_id, typed, who=describe(session))
        if attempt.ok:
            session.authenticated = True
        return attempt

    def refused(self, session: ClientSession, what: str) -> None:
        """Record a command refused to `session` (no control, or not unlocked): logged, and shown as a warning."""
        client_id = session.client.client_id
        now = time.monotonic()
        with self.lock:
            self.refused_commands[(client_id, what)] += 1
            if now - self._refusal_logged_s.get((client_id, what), -1e9) < REFUSAL_LOG_PERIOD_S:
                return
            self._refusal_logged_s[(client_id, what)] = now
        role = "holds no control" if session.authenticated else "is not unlocked"
        text = f"refused {what!r} from {describe(session)}: it {role}"
        log.warning(text)
        if self.warn is not None:
            with contextlib.suppress(Exception):
                self.warn(text)

    def grant_if_free(self, session: ClientSession) -> None:
        with self.lock:
            if self.controller_id is None and session.authenticated:
                self.controller_id = session.client.client_id

    def take(self, session: ClientSession) -> bool:
        """Give `session` control unless it is locked or a connected browser holds it; True when given now."""
        if not session.authenticated:
            self.refused(session, "Take control")
            return False
        with self.lock:
            if self.controller_id is not None and self.controller_id in self.sessions:
                return False
            self.controller_id = session.client.client_id
        return True

    def release(self, session: ClientSession) -> bool:
        """Let go of control; True when `session` held it."""
        with self.lock:
            if self.controller_id != session.client.client_id:
                return False
            self.controller_id = None
        return True

    def may_control(self, session: ClientSession) -> bool:
        """Only the authenticated browser that holds control may change anything."""
        return session.authenticated and self.controller_id == session.client.client_id

    def may_stop(self, session: ClientSession) -> bool:
        """STOP works from any authenticated browser, also a watching one: stopping is always safe."""
        return session.authenticated

    def attention_change(self) -> bool | None:
        """Whether some browser now shows attention maps, when that changed since the last call; else None."""
        wanted = any(s.authenticated and s.overlay.show_attention for s in list(self.sessions.values()))
        if wanted == self._attention_wanted:
            return None
        self._attention_wanted = wanted
        return wanted


def describe(session: ClientSession) -> str:
    """`browser <id> (<address>)` for the logs; the address from viser's live connection when it is known."""
    client = session.client
    address = None
    with contextlib.suppress(Exception):  # viser internals: the address is only a nicety
        connection = client._viser_server._websock_server._live_connections[client.client_id]  # noqa: SLF001
        address = connection.remote_address[0]
    return f"browser {client.client_id}" + (f" ({address})" if address else "")
