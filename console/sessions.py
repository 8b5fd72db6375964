"""The connected browsers: which may see anything (the passcode), and which one holds control.

One browser holds control, the others watch; with a passcode, a browser must enter it before it can see
or control anything. Thread-safe: viser's callbacks and the console's threads call in at once.
"""

from __future__ import annotations

import hmac
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from console.overlay import OverlayOptions

if TYPE_CHECKING:
    from console.gui.widgets import ClientWidgets

WRONG_PASSCODE_DELAY_S = 0.5  # slows guessing down


@dataclass
class ClientSession:
    """One connected browser and its widgets."""

    client: object  # viser.ClientHandle
    authenticated: bool
    widgets: ClientWidgets | None = None  # made by console.gui.build; None until then
    overlay: OverlayOptions = field(default_factory=OverlayOptions)
    lock: threading.Lock = field(default_factory=threading.Lock)  # one frame update at a time


class BrowserSessions:
    """Every connected browser by viser client id, and the id of the one that holds control."""

    def __init__(self, passcode: str | None) -> None:
        self.passcode = passcode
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

    def unlock(self, session: ClientSession, typed: str) -> bool:
        """Authenticate `session` if `typed` is the passcode; a wrong one costs WRONG_PASSCODE_DELAY_S."""
        if hmac.compare_digest(str(typed).encode(), self.passcode.encode()):
            session.authenticated = True
            return True
        time.sleep(WRONG_PASSCODE_DELAY_S)
        return False

    def grant_if_free(self, session: ClientSession) -> None:
        with self.lock:
            if self.controller_id is None and session.authenticated:
                self.controller_id = session.client.client_id

    def take(self, session: ClientSession) -> bool:
        """Give `session` control unless it is locked or a connected browser holds it; True when given now."""
        with self.lock:
            if not session.authenticated:
                return False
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
