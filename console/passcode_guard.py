"""Passcode attempts: checked one at a time, slowed after each failure, locked out after too many.

Rules (defaults below):
- attempts are serialised: after a wrong passcode, no passcode is checked for FAILURE_DELAY_S (from any browser),
  and that browser's next one not before FAILURE_DELAY_S either. An attempt that comes too soon is refused
  unchecked (it learns nothing), so guessing in parallel gains nothing over guessing in turn;
- a browser (one viser connection) with MAX_FAILURES_PER_CLIENT wrong passcodes is locked out for good: it
  gets nothing more, not even a check of the right passcode (a reload opens a new connection, which the total
  limit below still counts);
- MAX_FAILURES_TOTAL wrong passcodes from all browsers within TOTAL_WINDOW_S lock unlocking for everyone for
  LOCKOUT_S (the right passcode is refused too meanwhile); browsers already unlocked keep working.
Every wrong passcode and lockout goes to Python logging (a refusal unchecked at most once a second per
browser); wrong passcodes and lockouts also to `warn` (the console's warnings,
which the controlling operator sees and the recording keeps). Never sleeps: viser's callback threads are
shared with STOP.
"""

from __future__ import annotations

import hmac
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)

FAILURE_DELAY_S = 0.5  # no passcode is checked this long after a wrong one
MAX_FAILURES_PER_CLIENT = 5  # then that browser is locked out
MAX_FAILURES_TOTAL = 20  # within TOTAL_WINDOW_S, from all browsers: then unlocking is locked for everyone ...
LOCKOUT_S = 60.0  # ... this long
TOTAL_WINDOW_S = 600.0  # wrong passcodes older than this no longer count towards the total


@dataclass(frozen=True)
class Attempt:
    """The answer to one passcode attempt; true when the passcode was accepted."""

    ok: bool
    message: str  # for the browser that tried

    def __bool__(self) -> bool:
        return self.ok


class PasscodeGuard:
    """Checks passcode attempts by client key (the viser client id) under the rules above. Thread-safe."""

    def __init__(self, passcode: str, *, failure_delay_s: float = FAILURE_DELAY_S,
                 max_failures_per_client: int = MAX_FAILURES_PER_CLIENT, max_failures_total: int = MAX_FAILURES_TOTAL,
                 lockout_s: float = LOCKOUT_S, total_window_s: float = TOTAL_WINDOW_S,
                 warn: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self._passcode = passcode.encode()
        self.failure_delay_s = failure_delay_s
        self.max_failures_per_client = max_failures_per_client
        self.max_failures_total = max_failures_total
        self.lockout_s = lockout_s
        self.total_window_s = total_window_s
        self.warn = warn
        self._clock = clock
        self._lock = threading.Lock()
        self._failures: dict[object, int] = {}  # client key -> wrong passcodes
        self._recent: deque[float] = deque()  # times of wrong passcodes (all clients) within total_window_s
        self._next_check_s = 0.0  # no passcode is checked before this (clock time)
        self._client_next_s: dict[object, float] = {}
        self._refusal_logged_s: dict[object, float] = {}
        self.locked_until_s = 0.0  # unlocking refused for everyone until this (clock time)
        self.checked = 0  # passcodes actually compared
        self.refused_unchecked = 0  # attempts refused without a comparison (too soon, locked)

    def attempt(self, client: object, typed: str, who: str = "") -> Attempt:
        """Check `typed` for `client` (`who`: how the log names it, e.g. its address)."""
        name = who or f"browser {client}"
        with self._lock:
            now = self._clock()
            if self._failures.get(client, 0) >= self.max_failures_per_client:
                return self._refuse(client, now, f"passcode attempt from locked-out {name} refused",
                                    "This browser is locked out after too many wrong passcodes.")
            if now < self.locked_until_s:
                left_s = self.locked_until_s - now
                return self._refuse(client, now, f"passcode attempt from {name} refused: unlocking is locked for "
                                    f"{left_s:.0f} s more", f"Unlocking is locked for {left_s:.0f} s after too "
                                    "many wrong passcodes.")
            if now < max(self._next_check_s, self._client_next_s.get(client, 0.0)):
                return self._refuse(client, now, f"passcode attempt from {name} refused unchecked: too soon after a wrong one",
                                    "Too fast: wait a moment and try again.")
            self.checked += 1
            if hmac.compare_digest(str(typed).encode(), self._passcode):
                self._failures.pop(client, None)
                self._client_next_s.pop(client, None)
                log.info("passcode accepted from %s", name)
                return Attempt(True, "Unlocked.")
            return self._failed(client, name, now)

    def _refuse(self, client: object, now: float, text: str, message: str) -> Attempt:
        """An attempt refused unchecked: counted, logged at most once a second per client (a flood stays readable)."""
        self.refused_unchecked += 1
        if now - self._refusal_logged_s.get(client, -1e9) >= 1.0:
            self._refusal_logged_s[client] = now
            log.warning(text)
        return Attempt(False, message)

    def _failed(self, client: object, name: str, now: float) -> Attempt:
        failures = self._failures.get(client, 0) + 1
        self._failures[client] = failures
        self._next_check_s = self._client_next_s[client] = now + self.failure_delay_s
        self._recent.append(now)
        while self._recent and self._recent[0] < now - self.total_window_s:
            self._recent.popleft()
        texts = [f"wrong passcode from {name} ({failures} of {self.max_failures_per_client}; "
                 f"{len(self._recent)} of {self.max_failures_total} in total)"]
        message = "Wrong passcode."
        if failures >= self.max_failures_per_client:
            texts.append(f"{name} locked out after {failures} wrong passcodes")
            message = "Wrong passcode. This browser is now locked out."
        if len(self._recent) >= self.max_failures_total:
            self.locked_until_s = now + self.lockout_s
            self._recent.clear()
            texts.append(f"unlocking locked for everyone for {self.lockout_s:.0f} s: "
                         f"{self.max_failures_total} wrong passcodes")
            message = f"Wrong passcode. Unlocking is locked for {self.lockout_s:.0f} s."
        for text in texts:
            log.warning(text)
            if self.warn is not None:
                try:
                    self.warn(text)
                except Exception:  # noqa: BLE001 - a failing display must not let a guess through
                    log.exception("could not show a passcode warning")
        return Attempt(False, message)

    def failures(self, client: object) -> int:
        with self._lock:
            return self._failures.get(client, 0)

    def locked_out(self, client: object) -> bool:
        with self._lock:
            return self._failures.get(client, 0) >= self.max_failures_per_client

    def forget(self, client: object) -> None:
        """A browser left: its per-client state goes (its failures still count in the total)."""
        with self._lock:
            self._client_next_s.pop(client, None)
            # failures stay: a locked-out key stays locked (viser never reuses a client id)
