"""Held keys in a terminal: key repeat as "held", silence as "released".

Terminals send no key-up events. Holding a key sends one press, a pause (the auto-repeat delay,
typically 250-600 ms), then presses at the repeat rate (25-40 Hz). So a jog counts as held while
presses keep coming: until `first_grace` after the first press (covers the repeat delay) and then
until `release_after` after the latest repeat. A single tap therefore jogs for `first_grace`.
"""

from __future__ import annotations

from armctl.shared.messages.trajectory import JogCommand

FIRST_GRACE_S = 0.6
RELEASE_AFTER_S = 0.3


class JogHold:
    """Which jog is held now, from the times of its key presses (monotonic seconds)."""

    def __init__(self, first_grace: float = FIRST_GRACE_S, release_after: float = RELEASE_AFTER_S) -> None:
        self.first_grace = first_grace
        self.release_after = release_after
        self._jog: JogCommand | None = None
        self._first = 0.0
        self._last = 0.0

    def press(self, jog: JogCommand, now: float) -> None:
        """A key press (first or repeated); another joint's or direction's press takes over."""
        if jog != self._jog:
            self._jog = jog
            self._first = now
        self._last = now

    def release(self) -> None:
        self._jog = None

    def held(self, now: float) -> JogCommand | None:
        if self._jog is None:
            return None
        repeating = self._last > self._first
        deadline = self._last + self.release_after if repeating else self._first + self.first_grace
        if now > deadline:
            self._jog = None
        return self._jog
